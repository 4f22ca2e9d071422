"""BC training as the web app offers it: checked requests become queued background jobs
(``app.services.job_queue`` starts them as slots free up), and the trained models and jobs are
listed for the API and the BC page."""

from __future__ import annotations

import threading
from typing import Any

from sqlalchemy import select

from app.services import bc_jobs, job_queue
from app.services.errors import Conflict, Invalid, NotFound
from app.services.job_queue import QueueConfig
from app.storage import audit
from app.storage.db import Database
from app.storage.models import BCModel, Job, Study


def model_dict(m: BCModel) -> dict[str, Any]:
    return {
        "id": m.id,
        "study_id": m.study_id,
        "job_id": m.job_id,
        "name": m.name,
        "dataset": m.dataset,
        "seed": m.seed,
        "file_sha256": m.file_sha256,
        "hyperparameters": m.hyperparameters,
        "n_episodes": len(m.dataset_snapshot.get("episodes", [])),
        "dataset_note": m.dataset_snapshot.get("note"),
        "final_loss": m.loss_curve[-1] if m.loss_curve else None,
        "e_imit_mean": (m.evaluation or {}).get("e_imit_mean"),
        "e_imit_sd": (m.evaluation or {}).get("e_imit_sd"),
        "e_imit_n": len((m.evaluation or {}).get("per_participant", {})),
        "train_seconds": m.train_seconds,
        "code_version": m.code_version,
        "created_at": m.created_at.isoformat() if m.created_at else None,
        "note": m.note,
        "archived": bool(m.archived),
    }


# In ``job.params``: the key of the form render that asked for the job (a page makes one per
# render), so a second POST of the same form, a double click, gets the first job back.
REQUEST_KEY = "client_request_id"
_starting = threading.Lock()  # one check-then-queue at a time in this process


def _job_for_request(db: Database, owner: str | None, key: str) -> int | None:
    with db.read() as s:
        for jid, params in s.execute(select(Job.id, Job.params).order_by(Job.id.desc())):
            p = params or {}
            if p.get(REQUEST_KEY) == key and p.get(job_queue.OWNER_KEY) == owner:
                return int(jid)
    return None


def start_training(
    db: Database,
    study_id: int,
    datasets: list[str],
    seeds: list[int],
    params: dict[str, Any],
    queue: QueueConfig,
    actor: str = "web",
    *,
    owner: str | None = None,
    retry_of: int | None = None,
    spawn: job_queue.Spawn | None = None,
) -> dict[str, Any]:
    """Queue a training job for ``owner`` and start it if a slot is free; its state.

    Every training set is built first, so a request that cannot be trained (unknown study,
    too few guided demonstrations) is refused now rather than failing in the background; an
    owner with ``queue.max_per_user`` jobs queued or running is refused (TooManyJobs, 429).
    A request with the ``client_request_id`` of an earlier one of the owner's is answered with
    that job (idempotent: a double-clicked form makes one job).
    """
    key = params.get(REQUEST_KEY)
    if not key:
        return _start(db, study_id, datasets, seeds, params, queue, actor, owner, retry_of, spawn)
    with _starting:
        found = _job_for_request(db, owner, str(key))
        if found is not None:
            return bc_jobs.get_job(db, found)
        return _start(db, study_id, datasets, seeds, params, queue, actor, owner, retry_of, spawn)


def _start(
    db: Database,
    study_id: int,
    datasets: list[str],
    seeds: list[int],
    params: dict[str, Any],
    queue: QueueConfig,
    actor: str,
    owner: str | None,
    retry_of: int | None,
    spawn: job_queue.Spawn | None,
) -> dict[str, Any]:
    try:
        for ds in datasets:
            for seed in seeds:
                bc_jobs.training_set(db, study_id, ds, seed)
    except (bc_jobs.BCError, LookupError) as e:
        raise Invalid(str(e)) from None
    job_id = job_queue.enqueue(
        db,
        "train_bc",
        params,
        owner=owner,
        max_per_user=queue.max_per_user,
        actor=actor,
        retry_of=retry_of,
    )
    job_queue.dispatch(db, queue, spawn)
    return bc_jobs.get_job(db, job_id)


def retry_job(
    db: Database,
    job_id: int,
    queue: QueueConfig,
    actor: str = "web",
    *,
    owner: str | None = None,
    spawn: job_queue.Spawn | None = None,
) -> dict[str, Any]:
    """A new job with the same training request as a failed or cancelled one (audited as
    ``job_retried`` on the old job); the old row stays as it ended."""
    old = get_job(db, job_id)
    if old["status"] not in ("failed", "cancelled"):
        raise Conflict(
            f"job {job_id} is {old['status']}: only a failed or cancelled job is retried"
        )
    request = job_queue.request_of(old["params"])
    request.pop(REQUEST_KEY, None)  # a retry is a new request, not a repeat of the old one
    return start_training(
        db,
        int(request["study_id"]),
        list(request.get("datasets", bc_jobs.DATASETS)),
        [int(x) for x in request.get("seeds", [0])],
        request,
        queue,
        actor,
        owner=owner,
        retry_of=job_id,
        spawn=spawn,
    )


def refresh(db: Database, queue: QueueConfig | None) -> None:
    """Before the jobs are shown: dead workers are marked failed and free slots filled."""
    if queue is not None:
        job_queue.dispatch(db, queue)


def get_job(db: Database, job_id: int, queue: QueueConfig | None = None) -> dict[str, Any]:
    refresh(db, queue)
    try:
        return bc_jobs.get_job(db, job_id)
    except bc_jobs.BCError as e:
        raise NotFound(str(e)) from None


def cancel_job(db: Database, job_id: int) -> dict[str, Any]:
    try:
        return bc_jobs.request_cancel(db, job_id)
    except bc_jobs.BCError as e:
        raise NotFound(str(e)) from None


def list_jobs(db: Database, queue: QueueConfig | None = None) -> list[dict[str, Any]]:
    """Newest first, each queued one with its place in the line."""
    refresh(db, queue)
    with db.read() as s:
        where = job_queue.queue_positions(s)
        return [
            bc_jobs.job_dict(j, where.get(j.id))
            for j in s.scalars(select(Job).order_by(Job.id.desc()))
        ]


def get_model(db: Database, model_id: int) -> dict[str, Any]:
    with db.read() as s:
        m = s.get(BCModel, model_id)
        if m is None:
            raise NotFound(f"model {model_id} not found")
        return model_dict(m)


def update_model(
    db: Database,
    model_id: int,
    actor: str,
    *,
    name: str | None = None,
    note: str | None = None,
    archived: bool | None = None,
) -> dict[str, Any]:
    """Rename a model, set its note, archive or restore it (audited as ``model_updated``)."""
    with db.write() as s:
        m = s.get(BCModel, model_id)
        if m is None:
            raise NotFound(f"model {model_id} not found")
        changes: dict[str, Any] = {}
        if name is not None:
            name = name.strip()
            if not name:
                raise Invalid("name: give the model a name")
            changes["name"] = [m.name, name]
            m.name = name
        if note is not None:
            changes["note"] = note.strip() or None
            m.note = note.strip() or None
        if archived is not None:
            changes["archived"] = archived
            m.archived = archived
        if changes:
            audit.record(s, actor, "model_updated", f"bc_model:{model_id}", changes)
        s.flush()
        return model_dict(m)


def list_models(db: Database) -> list[dict[str, Any]]:
    with db.read() as s:
        return [model_dict(m) for m in s.scalars(select(BCModel).order_by(BCModel.id))]


def overview(db: Database, n_jobs: int = 20, queue: QueueConfig | None = None) -> dict[str, Any]:
    """What the BC page shows, read in one transaction: every model with its loss curve, the
    latest jobs (queued ones with their place in the line), the queue's state and the studies
    training can use (HBF collection studies)."""
    refresh(db, queue)
    with db.read() as s:
        models = [
            model_dict(m) | {"loss_curve": list(m.loss_curve)}
            for m in s.scalars(select(BCModel).order_by(BCModel.id))
        ]
        where = job_queue.queue_positions(s)
        jobs = [
            bc_jobs.job_dict(j, where.get(j.id))
            for j in s.scalars(select(Job).order_by(Job.id.desc()).limit(n_jobs))
        ]
        state = job_queue.queue_state(s) | {
            "max_running": queue.max_running if queue else None,
            "max_per_user": queue.max_per_user if queue else None,
        }
        studies = [
            {"id": st.id, "name": st.name}
            for st in s.scalars(
                select(Study).where(Study.kind == "hbf_collection").order_by(Study.id)
            )
        ]
    return {"models": models, "jobs": jobs, "studies": studies, "queue": state}
