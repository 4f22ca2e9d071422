"""BC models and training jobs: JSON API and the page that follows a job's progress."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse
from pydantic import BaseModel, Field

from app.services import bc_training
from app.web.deps import DbDep
from app.web.errors import ErrorOut
from app.web.pages import templates
from app.web.svg import line_chart

router = APIRouter()


class TrainRequest(BaseModel):
    study_id: int
    datasets: list[str] = Field(default_factory=lambda: ["natural", "guided"], min_length=1)
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1, max_length=10)
    epochs: int = Field(500, ge=1, le=5000)


class JobOut(BaseModel):
    id: int
    kind: str
    status: str
    params: dict[str, Any]
    progress: dict[str, Any]
    result: dict[str, Any] | None
    error: str | None
    cancel_requested: bool
    created_at: str | None
    started_at: str | None
    finished_at: str | None


class BCModelOut(BaseModel):
    id: int
    study_id: int
    job_id: int | None
    name: str
    dataset: str
    seed: int
    file_sha256: str
    hyperparameters: dict[str, Any]
    n_episodes: int
    dataset_note: str | None
    final_loss: float | None
    e_imit_mean: float | None = Field(description="imitation error on the Wizard-of-Oz runs")
    e_imit_sd: float | None
    e_imit_n: int = Field(description="participants the imitation error is over")
    train_seconds: float
    code_version: str
    created_at: str | None


@router.post(
    "/api/bc/jobs",
    status_code=202,
    tags=["api"],
    response_model=JobOut,
    responses={422: {"model": ErrorOut}},
)
def start_training(request: Request, body: TrainRequest, db: DbDep) -> dict[str, Any]:
    return bc_training.start_training(
        db,
        body.study_id,
        body.datasets,
        body.seeds,
        body.model_dump(),
        request.app.state.settings.data_dir,
        actor="web",
    )


@router.get("/api/bc/jobs", tags=["api"], response_model=list[JobOut])
def list_jobs(db: DbDep) -> list[dict[str, Any]]:
    return bc_training.list_jobs(db)


@router.get(
    "/api/bc/jobs/{job_id}",
    tags=["api"],
    response_model=JobOut,
    responses={404: {"model": ErrorOut}},
)
def job(job_id: int, db: DbDep) -> dict[str, Any]:
    return bc_training.get_job(db, job_id)


@router.post(
    "/api/bc/jobs/{job_id}/cancel",
    tags=["api"],
    response_model=JobOut,
    responses={404: {"model": ErrorOut}},
)
def cancel(job_id: int, db: DbDep) -> dict[str, Any]:
    return bc_training.cancel_job(db, job_id)


@router.get("/api/bc/models", tags=["api"], response_model=list[BCModelOut])
def models(db: DbDep) -> list[dict[str, Any]]:
    return bc_training.list_models(db)


@router.get("/bc", response_class=HTMLResponse, include_in_schema=False)
def bc_page(request: Request, db: DbDep) -> HTMLResponse:
    data = bc_training.overview(db)
    models_ = [
        m
        | {
            "curve_svg": line_chart(
                [(m["name"], m["loss_curve"])],
                None,
                "NLL per epoch",
                "epoch",
                "NLL",
                width=360,
                height=180,
            )
        }
        for m in data["models"]
    ]
    curves = [(m["name"], m["loss_curve"]) for m in data["models"][-6:]]
    chart = line_chart(curves, None, "Training NLL per epoch", "epoch", "NLL") if curves else ""
    return templates.TemplateResponse(
        request,
        "bc.html",
        {"models": models_, "jobs": data["jobs"], "chart": chart, "studies": data["studies"]},
    )
