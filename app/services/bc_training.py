"""BC training as the web app offers it: checked requests become background jobs, and the
trained models and jobs are listed for the API and the BC page."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy import select

from app.services import bc_jobs
from app.services.errors import Invalid, NotFound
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
    }


def start_training(
    db: Database,
    study_id: int,
    datasets: list[str],
    seeds: list[int],
    params: dict[str, Any],
    data_dir: Path | str,
    actor: str = "web",
) -> dict[str, Any]:
    """Queue a training job and start its process; the job's state is returned.

    Every training set is built first, so a request that cannot be trained (unknown study,
    too few guided demonstrations) is refused now rather than failing in the background.
    """
    try:
        for ds in datasets:
            for seed in seeds:
                bc_jobs.training_set(db, study_id, ds, seed)
    except (bc_jobs.BCError, LookupError) as e:
        raise Invalid(str(e)) from None
    job_id = bc_jobs.create_job(db, "train_bc", params, actor=actor)
    bc_jobs.spawn_job(job_id, db.url, data_dir)
    return bc_jobs.get_job(db, job_id)


def get_job(db: Database, job_id: int) -> dict[str, Any]:
    try:
        return bc_jobs.get_job(db, job_id)
    except bc_jobs.BCError as e:
        raise NotFound(str(e)) from None


def cancel_job(db: Database, job_id: int) -> dict[str, Any]:
    try:
        return bc_jobs.request_cancel(db, job_id)
    except bc_jobs.BCError as e:
        raise NotFound(str(e)) from None


def list_jobs(db: Database) -> list[dict[str, Any]]:
    """Newest first."""
    with db.read() as s:
        return [bc_jobs.job_dict(j) for j in s.scalars(select(Job).order_by(Job.id.desc()))]


def list_models(db: Database) -> list[dict[str, Any]]:
    with db.read() as s:
        return [model_dict(m) for m in s.scalars(select(BCModel).order_by(BCModel.id))]


def overview(db: Database, n_jobs: int = 20) -> dict[str, Any]:
    """What the BC page shows, read in one transaction: every model with its loss curve, the
    latest jobs and the studies training can use (HBF collection studies)."""
    with db.read() as s:
        models = [
            model_dict(m) | {"loss_curve": list(m.loss_curve)}
            for m in s.scalars(select(BCModel).order_by(BCModel.id))
        ]
        jobs = [
            bc_jobs.job_dict(j)
            for j in s.scalars(select(Job).order_by(Job.id.desc()).limit(n_jobs))
        ]
        studies = [
            {"id": st.id, "name": st.name}
            for st in s.scalars(
                select(Study).where(Study.kind == "hbf_collection").order_by(Study.id)
            )
        ]
    return {"models": models, "jobs": jobs, "studies": studies}
