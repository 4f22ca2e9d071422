"""The training-job queue: at most ``APP_MAX_TRAINING_JOBS`` jobs run at once, one user has
at most ``APP_MAX_JOBS_PER_USER`` queued or running, queued jobs start oldest first as slots
free up, and a running job whose worker stopped sending heartbeats is marked failed.

Its state is the ``job`` table and nothing else (no queue in memory), so a server restart finds
the queue where it was and several servers can share one database:

- **claim**: a queued job becomes running in one conditional ``UPDATE ... WHERE
  status='queued'`` whose row count is checked. On PostgreSQL the candidate is picked with
  ``SELECT ... FOR UPDATE SKIP LOCKED``, so two dispatchers never take the same row nor wait
  on each other, and a transaction-scoped advisory lock around "count the running jobs, claim
  one" keeps the limit exact across servers. SQLite has one writer at a time (every write
  transaction is ``BEGIN IMMEDIATE``): the count and the claim are atomic already.
- **dispatch**: mark dead jobs failed, then claim and start a worker process while a slot is
  free. The server dispatches at start-up (queued jobs left by a restart), every
  ``DISPATCH_EVERY_S`` seconds, after a job is queued and when the job list is read; a worker
  dispatches when its own job ends, so the next job starts at once.
- **heartbeat**: the worker writes ``heartbeat_at`` every ``HEARTBEAT_S`` seconds from a thread
  (so loading the data and evaluating count, not only the epochs). A running job whose last
  sign of life (heartbeat, else start) is older than ``STALE_AFTER_S`` is marked failed
  ("worker died"), which frees its slot; it can be retried as a new job.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

from sqlalchemy import CursorResult, func, select, text, update
from sqlalchemy.orm import Session

from app.config import ROOT, Settings
from app.services.errors import ServiceError
from app.storage import audit
from app.storage.db import Database
from app.storage.models import Job, utcnow

log = logging.getLogger(__name__)

HEARTBEAT_S = 2.0  # a worker's heartbeat interval
STALE_AFTER_S = 30.0  # a running job silent this long has lost its worker
DISPATCH_EVERY_S = 5.0  # the server's dispatcher thread
QUEUE_LOCK_KEY = 0x6A6F627175  # "jobqu": PostgreSQL advisory lock of "count, then claim"
ACTIVE = ("queued", "running")
OWNER_KEY = "requested_by"  # in ``job.params``: the user whose job it is
RETRY_KEY = "retry_of"  # in ``job.params``: the job this one retries
META_KEYS = (OWNER_KEY, RETRY_KEY)  # params that are not part of the training request
WORKER_DIED = (
    "worker died: no heartbeat for {s:g} s (its process was killed or its machine stopped)"
)


class TooManyJobs(ServiceError):
    """The user already has as many queued or running jobs as allowed."""

    status = 429


@dataclass(frozen=True)
class QueueConfig:
    data_dir: Path
    max_running: int
    max_per_user: int

    @classmethod
    def from_settings(cls, settings: Settings) -> QueueConfig:
        return cls(
            data_dir=Path(settings.data_dir),
            max_running=settings.max_training_jobs,
            max_per_user=settings.max_jobs_per_user,
        )


Spawn = Callable[[int, str, QueueConfig], int]


def _rowcount(result: Any) -> int:
    assert isinstance(result, CursorResult)
    return int(result.rowcount)


def _is_pg(s: Session) -> bool:
    return s.get_bind().dialect.name == "postgresql"


def _lock_queue(s: Session) -> None:
    """Serialise "count, then act" on the queue across PostgreSQL transactions (SQLite's write
    transactions are serial already)."""
    if _is_pg(s):
        s.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": QUEUE_LOCK_KEY})


def owner_of(params: dict[str, Any] | None) -> str | None:
    owner = (params or {}).get(OWNER_KEY)
    return str(owner) if owner is not None else None


def request_of(params: dict[str, Any]) -> dict[str, Any]:
    """A job's training request: its params without the queue's own keys."""
    return {k: v for k, v in params.items() if k not in META_KEYS}


# -- queueing -----------------------------------------------------------------------------------


def enqueue(
    db: Database,
    kind: str,
    params: dict[str, Any],
    *,
    owner: str | None,
    max_per_user: int,
    actor: str,
    retry_of: int | None = None,
) -> int:
    """Queue a job for ``owner``; TooManyJobs when they have ``max_per_user`` active already."""
    params = dict(params)
    if owner is not None:
        params[OWNER_KEY] = owner
    if retry_of is not None:
        params[RETRY_KEY] = retry_of
    with db.write() as s:
        _lock_queue(s)
        if owner is not None:
            active = s.scalars(select(Job.params).where(Job.status.in_(ACTIVE)))
            mine = sum(1 for p in active if owner_of(p) == owner)
            if mine >= max_per_user:
                raise TooManyJobs(
                    f"{owner} has {mine} training jobs queued or running, the most one user may "
                    f"have (APP_MAX_JOBS_PER_USER={max_per_user}): wait for one to end or "
                    "cancel one"
                )
        job = Job(kind=kind, status="queued", params=params, progress={})
        s.add(job)
        s.flush()
        audit.record(s, actor, "job_created", f"job:{job.id}", {"kind": kind, "params": params})
        if retry_of is not None:
            audit.record(s, actor, "job_retried", f"job:{retry_of}", {"new_job": job.id})
        return job.id


def queue_positions(s: Session) -> dict[int, int]:
    """Queued job id -> its place in the line (1: starts next)."""
    ids = s.scalars(select(Job.id).where(Job.status == "queued").order_by(Job.id))
    return {jid: i for i, jid in enumerate(ids, 1)}


def queue_position(s: Session, job: Job) -> int | None:
    if job.status != "queued":
        return None
    ahead = s.scalar(
        select(func.count()).select_from(Job).where(Job.status == "queued", Job.id < job.id)
    )
    return int(ahead or 0) + 1


def queue_state(s: Session) -> dict[str, int]:
    rows = s.execute(
        select(Job.status, func.count()).where(Job.status.in_(ACTIVE)).group_by(Job.status)
    )
    counts = {status: int(n) for status, n in rows}
    return {"running": counts.get("running", 0), "queued": counts.get("queued", 0)}


# -- claiming -----------------------------------------------------------------------------------


def claim_next(db: Database, limit: int | None = None, kind: str | None = None) -> int | None:
    """Make the oldest queued job running, unless ``limit`` jobs run already; its id or None.
    ``kind`` None: any kind (training and screening share the slots and the worker command).

    Exactly one caller gets each job, however many claim at once (see the module docstring).
    """
    with db.write() as s:
        if limit is not None:
            _lock_queue(s)
            running = s.scalar(select(func.count()).select_from(Job).where(Job.status == "running"))
            if int(running or 0) >= limit:
                return None
        pick = select(Job.id).where(Job.status == "queued")
        if kind is not None:
            pick = pick.where(Job.kind == kind)
        pick = pick.order_by(Job.id).limit(1)
        if _is_pg(s):
            pick = pick.with_for_update(skip_locked=True)
        job_id = s.scalar(pick)
        if job_id is None:
            return None
        now = utcnow()
        claimed = s.execute(
            update(Job)
            .where(Job.id == job_id, Job.status == "queued")
            .values(status="running", started_at=now, heartbeat_at=now, pid=None)
            .execution_options(synchronize_session=False)
        )
        return int(job_id) if _rowcount(claimed) == 1 else None


def spawn_job(job_id: int, database_url: str, config: QueueConfig) -> int:
    """Start ``python -m app run-job ID`` in its own session (it outlives the request and the
    server); the worker finds the same database, data folder and limit the server has."""
    env = dict(
        os.environ,
        APP_DATABASE_URL=database_url,
        APP_DATA_DIR=str(config.data_dir),
        APP_MAX_TRAINING_JOBS=str(config.max_running),
        APP_MAX_JOBS_PER_USER=str(config.max_per_user),
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "run-job", str(job_id)],
        cwd=str(ROOT),
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    return proc.pid


def _fail(db: Database, job_id: int, error: str, actor: str = "server") -> None:
    with db.write() as s:
        done = s.execute(
            update(Job)
            .where(Job.id == job_id, Job.status == "running")
            .values(status="failed", error=error, finished_at=utcnow())
            .execution_options(synchronize_session=False)
        )
        if _rowcount(done):
            audit.record(s, actor, "job_failed", f"job:{job_id}", {"error": error})


def dispatch(db: Database, config: QueueConfig, spawn: Spawn | None = None) -> list[int]:
    """Mark dead jobs failed, then start queued jobs while slots are free; the started ids.

    Cheap when there is nothing to do (two reads), so the job list may call it on every read.
    """
    spawn = spawn or spawn_job
    reap_dead(db)
    with db.read() as s:
        state = queue_state(s)
    if not state["queued"] or state["running"] >= config.max_running:
        return []
    started = []
    while (job_id := claim_next(db, config.max_running)) is not None:
        try:
            pid = spawn(job_id, db.url, config)
        except Exception as e:  # noqa: BLE001 - the job says why it never ran
            log.exception("event=job_spawn_failed job=%s", job_id)
            _fail(db, job_id, f"could not start the worker process: {type(e).__name__}: {e}")
            continue
        with db.write() as s:
            # The worker writes its own pid too; whichever comes first, it is the same pid.
            s.execute(
                update(Job)
                .where(Job.id == job_id, Job.pid.is_(None))
                .values(pid=pid)
                .execution_options(synchronize_session=False)
            )
        log.info("event=job_started job=%s pid=%s", job_id, pid)
        started.append(job_id)
    return started


def dispatch_quietly(db: Database, config: QueueConfig) -> list[int]:
    """``dispatch`` for callers whose own work must not fail with it (a worker that ended)."""
    try:
        return dispatch(db, config)
    except Exception:  # noqa: BLE001 - the server's dispatcher will try again
        log.exception("event=dispatch_failed")
        return []


# -- dead workers ------------------------------------------------------------------------------


def reap_dead(db: Database, stale_after_s: float | None = None) -> list[int]:
    """Mark failed every running job without a heartbeat for ``stale_after_s``; their ids."""
    limit = STALE_AFTER_S if stale_after_s is None else stale_after_s
    cutoff = utcnow() - timedelta(seconds=limit)
    last_sign = func.coalesce(Job.heartbeat_at, Job.started_at, Job.created_at)
    stale = (Job.status == "running", last_sign < cutoff)
    with db.read() as s:
        ids = list(s.scalars(select(Job.id).where(*stale).order_by(Job.id)))
    if not ids:
        return []
    error = WORKER_DIED.format(s=limit)
    reaped = []
    with db.write() as s:
        for job_id in ids:
            gone = s.execute(
                update(Job)
                .where(Job.id == job_id, *stale)
                .values(status="failed", error=error, finished_at=utcnow())
                .execution_options(synchronize_session=False)
            )
            if _rowcount(gone):
                audit.record(s, "server", "job_failed", f"job:{job_id}", {"error": error})
                reaped.append(job_id)
    for job_id in reaped:
        log.warning("event=job_worker_died job=%s stale_after_s=%g", job_id, limit)
    return reaped


def beat(db: Database, job_id: int) -> bool:
    """The worker's heartbeat; False when the job is no longer running (marked dead, or ended)."""
    with db.write() as s:
        alive = s.execute(
            update(Job)
            .where(Job.id == job_id, Job.status == "running")
            .values(heartbeat_at=utcnow())
            .execution_options(synchronize_session=False)
        )
        return _rowcount(alive) == 1


class Heartbeat:
    """A worker's heartbeat thread for one job; ``lost`` is set once the job is not running
    any more (the server marked it dead), and the worker then stops."""

    def __init__(self, db: Database, job_id: int, every_s: float | None = None) -> None:
        self.db, self.job_id = db, job_id
        self.every_s = HEARTBEAT_S if every_s is None else every_s
        self.lost = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"heartbeat-{job_id}", daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            try:
                if not beat(self.db, self.job_id):
                    self.lost.set()
                    return
            except Exception:  # noqa: BLE001 - a missed beat is retried; 30 s of them reap it
                log.exception("event=heartbeat_failed job=%s", self.job_id)

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=10)


class Dispatcher:
    """The server's dispatcher thread: at start, then every ``every_s`` seconds."""

    def __init__(
        self, db: Database, config: QueueConfig, every_s: float = DISPATCH_EVERY_S
    ) -> None:
        self.db, self.config, self.every_s = db, config, every_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="job-dispatcher", daemon=True)

    def _run(self) -> None:
        while True:
            dispatch_quietly(self.db, self.config)
            if self._stop.wait(self.every_s):
                return

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=30)
