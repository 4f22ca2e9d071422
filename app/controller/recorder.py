"""Recording an episode while it runs, so that a crash loses at most the last second.

The Episode row is created at the start with ``incomplete=True``. Steps go into a queue that a
writer thread flushes in one transaction at least every ``flush_interval_s`` (0.5 s by default):
the control loop never waits for the database, and a controller killed at any moment has every
step up to at most ``flush_interval_s`` plus one write before the kill on disk. Each flush also
updates ``n_steps``. Rows are unique per (episode, t) in the schema, so a step can never be
stored twice.

At the normal end the episode is completed: ``incomplete=False``, ``n_steps`` and
``content_hash`` (``app.domain.study.episode_hash`` over the recorded step arrays, read back from
the database so the hash is of what was stored). An episode that ends otherwise (e-stop, stop
request, error) is flushed and kept incomplete with a flag saying why. Incomplete episodes are
never deleted: ``leftover_incomplete`` lists those a previous controller run left behind, and they
stay marked incomplete with their flushed steps.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from typing import Any

from sqlalchemy import func, insert, select
from sqlalchemy.exc import InterfaceError, OperationalError

from app.domain.study import episode_hash
from app.storage.db import Database
from app.storage.models import (
    STEP_ARRAYS,
    Episode,
    Section,
    Step,
    StudySession,
    Trial,
    utcnow,
)
from app.storage.repo import episode_arrays

CONTROLLER_SOURCE = "controller"


class RecorderError(RuntimeError):
    pass


def leftover_incomplete(db: Database) -> list[int]:
    """Ids of incomplete episodes this controller recorded earlier (kept, never deleted)."""
    with db.read() as s:
        return list(
            s.scalars(
                select(Episode.id)
                .where(Episode.incomplete.is_(True), Episode.source.like(f"{CONTROLLER_SOURCE}%"))
                .order_by(Episode.id)
            )
        )


class EpisodeRecorder:
    def __init__(
        self,
        db: Database,
        trial_id: int,
        step_period: float,
        flags: list[str] | None = None,
        flush_interval_s: float = 0.5,
        source: str = CONTROLLER_SOURCE,
        max_outage_s: float = 60.0,
    ) -> None:
        if flush_interval_s <= 0:
            raise ValueError("flush_interval_s must be > 0")
        self.db = db
        self.trial_id = trial_id
        self.step_period = step_period
        self.flags = list(flags or [])
        self.flush_interval_s = flush_interval_s
        self.source = source
        self.episode_id: int | None = None
        self._queue: queue.Queue[dict[str, Any] | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self.flushes = 0
        self.stored = 0
        self.max_outage_s = max_outage_s
        self.outages = 0  # times the database link dropped during this episode
        self._outage_since: float | None = None

    def start(self) -> int:
        with self.db.write() as s:
            trial = s.get(Trial, self.trial_id)
            if trial is None:
                raise RecorderError(f"trial {self.trial_id} not found (create it first)")
            study_id = s.scalar(
                select(StudySession.study_id)
                .join(Section, Section.session_id == StudySession.id)
                .where(Section.id == trial.section_id)
            )
            ep = Episode(
                trial_id=self.trial_id, study_id=study_id, n_steps=0,
                step_period=self.step_period, incomplete=True, flags=self.flags,
                source=self.source,
            )  # fmt: skip
            s.add(ep)
            s.flush()
            self.episode_id = ep.id
        self._thread = threading.Thread(target=self._writer, name="recorder", daemon=True)
        self._thread.start()
        return self.episode_id

    def add(self, row: dict[str, Any]) -> None:
        """Queue one step (a dict with t, timestamp, the step arrays and timings)."""
        if self._error is not None:
            raise RecorderError(f"recording failed: {self._error}") from self._error
        self._queue.put(row)

    __call__ = add

    def _writer(self) -> None:
        pending: list[dict[str, Any]] = []
        last = time.monotonic()
        done = False
        while not done:
            timeout = max(0.0, self.flush_interval_s - (time.monotonic() - last))
            try:
                item = self._queue.get(timeout=timeout)
                if item is None:
                    done = True
                else:
                    pending.append(item)
            except queue.Empty:
                pass
            if pending and (done or time.monotonic() - last >= self.flush_interval_s):
                try:
                    self._flush(pending)
                except BaseException as exc:  # surfaced to the loop through add()/finish()
                    self._error = exc
                    return
                pending = []
            if time.monotonic() - last >= self.flush_interval_s:
                last = time.monotonic()

    def _flush(self, rows: list[dict[str, Any]]) -> None:
        def write() -> None:
            with self.db.write() as s:
                # A retry after a lost commit acknowledgement must not store a step twice.
                have = set(
                    s.scalars(
                        select(Step.t).where(
                            Step.episode_id == self.episode_id, Step.t.in_([r["t"] for r in rows])
                        )
                    )
                )
                new = [{"episode_id": self.episode_id, **r} for r in rows if r["t"] not in have]
                if new:
                    s.execute(insert(Step), new)
                n = s.scalar(select(func.count()).where(Step.episode_id == self.episode_id))
                s.get(Episode, self.episode_id).n_steps = int(n or 0)

        self._with_retry(write)
        self.flushes += 1
        self.stored += len(rows)

    def _with_retry(self, fn) -> None:
        """Ride out a dropped link to the database server (the controller may run on the
        robot-side machine): the steps wait in memory, the loop keeps its rate, and the write is
        retried with back-off for up to ``max_outage_s``."""
        started = time.monotonic()
        delay = 0.1
        while True:
            try:
                fn()
                self._outage_since = None
                return
            except (OperationalError, InterfaceError) as exc:
                if self._outage_since is None:
                    self._outage_since = time.monotonic()
                    self.outages += 1
                if time.monotonic() - started > self.max_outage_s:
                    raise RecorderError(
                        f"database unreachable for {self.max_outage_s:.0f} s: {exc}"
                    ) from exc
                time.sleep(delay)
                delay = min(delay * 2, 2.0)

    def _drain(self) -> None:
        if self._thread is None:
            return
        self._queue.put(None)
        self._thread.join()
        self._thread = None
        if self._error is not None:
            raise RecorderError(f"recording failed: {self._error}") from self._error

    def complete(self, mode_info: dict[str, Any] | None = None) -> str:
        """Flush, then mark the episode complete with its step count and content hash."""
        self._drain()
        out: dict[str, str] = {}

        def write() -> None:
            with self.db.write() as s:
                arrays = episode_arrays(s, self.episode_id)
                out["digest"] = episode_hash({k: arrays[k] for k in STEP_ARRAYS})
                ep = s.get(Episode, self.episode_id)
                ep.n_steps = len(arrays["t"])
                ep.content_hash = out["digest"]
                ep.incomplete = False
                ep.ended_at = utcnow()
                if mode_info is not None:
                    ep.mode_info = json_safe(mode_info)

        self._with_retry(write)
        return out["digest"]

    def abort(self, reason: str, mode_info: dict[str, Any] | None = None) -> None:
        """Flush and keep the episode incomplete, flagged with ``reason``."""
        self._drain()
        with self.db.write() as s:
            ep = s.get(Episode, self.episode_id)
            ep.flags = [*(ep.flags or []), reason]
            ep.incomplete = True
            ep.ended_at = utcnow()
            if mode_info is not None:
                ep.mode_info = json_safe(mode_info)


def json_safe(info: dict[str, Any]) -> dict[str, Any]:
    # Mode infos may hold numpy scalars; the JSON column needs plain numbers.
    return json.loads(
        json.dumps(info, default=lambda o: o.item() if hasattr(o, "item") else str(o))
    )
