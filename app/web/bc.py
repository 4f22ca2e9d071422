"""BC models and training jobs: JSON API and the page that follows a job's progress."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import HTMLResponse
from pydantic import BaseModel, Field
from sqlalchemy import select

from app.services import bc_jobs
from app.storage.models import BCModel, Job, Study
from app.web.deps import get_db
from app.web.errors import ErrorOut
from app.web.pages import templates
from app.web.svg import line_chart

router = APIRouter()


class TrainRequest(BaseModel):
    study_id: int
    datasets: list[str] = Field(default_factory=lambda: ["natural", "guided"], min_length=1)
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1, max_length=10)
    epochs: int = Field(500, ge=1, le=5000)


def _model_dict(m: BCModel) -> dict:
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


@router.post("/api/bc/jobs", status_code=202, tags=["api"], responses={422: {"model": ErrorOut}})
def start_training(request: Request, body: TrainRequest) -> dict:
    db = get_db(request)
    try:
        for ds in body.datasets:
            for seed in body.seeds:
                bc_jobs.training_set(db, body.study_id, ds, seed)
    except (bc_jobs.BCError, LookupError) as e:
        raise HTTPException(422, str(e)) from None
    job_id = bc_jobs.create_job(db, "train_bc", body.model_dump(), actor="web")
    settings = request.app.state.settings
    bc_jobs.spawn_job(job_id, db.url, settings.data_dir)
    return bc_jobs.get_job(db, job_id)


@router.get("/api/bc/jobs", tags=["api"])
def list_jobs(request: Request) -> list[dict]:
    with get_db(request).read() as s:
        return [bc_jobs.job_dict(j) for j in s.scalars(select(Job).order_by(Job.id.desc()))]


@router.get("/api/bc/jobs/{job_id}", tags=["api"], responses={404: {"model": ErrorOut}})
def job(request: Request, job_id: int) -> dict:
    try:
        return bc_jobs.get_job(get_db(request), job_id)
    except bc_jobs.BCError as e:
        raise HTTPException(404, str(e)) from None


@router.post("/api/bc/jobs/{job_id}/cancel", tags=["api"], responses={404: {"model": ErrorOut}})
def cancel(request: Request, job_id: int) -> dict:
    try:
        return bc_jobs.request_cancel(get_db(request), job_id)
    except bc_jobs.BCError as e:
        raise HTTPException(404, str(e)) from None


@router.get("/api/bc/models", tags=["api"])
def models(request: Request) -> list[dict]:
    with get_db(request).read() as s:
        return [_model_dict(m) for m in s.scalars(select(BCModel).order_by(BCModel.id))]


@router.get("/bc", response_class=HTMLResponse, include_in_schema=False)
def bc_page(request: Request) -> HTMLResponse:
    with get_db(request).read() as s:
        ms = list(s.scalars(select(BCModel).order_by(BCModel.id)))
        models_ = [
            _model_dict(m)
            | {
                "curve_svg": line_chart(
                    [(m.name, m.loss_curve)],
                    None,
                    "NLL per epoch",
                    "epoch",
                    "NLL",
                    width=360,
                    height=180,
                )
            }
            for m in ms
        ]
        curves = [(m.name, m.loss_curve) for m in ms[-6:]]
        jobs = [
            bc_jobs.job_dict(j) for j in s.scalars(select(Job).order_by(Job.id.desc()).limit(20))
        ]
        studies = [
            {"id": st.id, "name": st.name}
            for st in s.scalars(
                select(Study).where(Study.kind == "hbf_collection").order_by(Study.id)
            )
        ]
    chart = line_chart(curves, None, "Training NLL per epoch", "epoch", "NLL") if curves else ""
    return templates.TemplateResponse(
        request, "bc.html", {"models": models_, "jobs": jobs, "chart": chart, "studies": studies}
    )
