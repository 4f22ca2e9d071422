"""BC models and training jobs: JSON API and the page that follows a job's progress.

The router's lifespan runs the job queue's dispatcher thread (app.services.job_queue) for as
long as the app runs: it starts queued jobs left by a restart and then every few seconds.
"""

from __future__ import annotations

import secrets
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import HTMLResponse
from pydantic import BaseModel, Field

from app.services import access, bc_training, job_queue
from app.web.deps import DbDep, UserDep
from app.web.errors import ErrorOut
from app.web.pages import templates
from app.web.svg import line_chart


def _queue(request: Request) -> job_queue.QueueConfig:
    return job_queue.QueueConfig.from_settings(request.app.state.settings)


@asynccontextmanager
async def _dispatcher(app: FastAPI) -> AsyncIterator[None]:
    queue = job_queue.QueueConfig.from_settings(app.state.settings)
    dispatcher = job_queue.Dispatcher(app.state.db, queue)
    dispatcher.start()
    try:
        yield
    finally:
        dispatcher.stop()


router = APIRouter(lifespan=_dispatcher)
TOO_MANY: dict[int | str, dict[str, Any]] = {
    429: {"model": ErrorOut, "description": "the user has too many jobs queued or running"}
}


class TrainRequest(BaseModel):
    study_id: int
    datasets: list[str] = Field(default_factory=lambda: ["natural", "guided"], min_length=1)
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1, max_length=10)
    epochs: int = Field(500, ge=1, le=5000)
    client_request_id: str | None = Field(
        None,
        max_length=80,
        description="one per form render: a repeated POST with it returns the first job",
    )


class ModelUpdate(BaseModel):
    name: str | None = Field(None, min_length=1, max_length=120)
    note: str | None = Field(None, max_length=2000)
    archived: bool | None = None


class JobOut(BaseModel):
    id: int
    kind: str
    status: str
    queue_position: int | None = Field(
        None, description="while queued: its place in the line (1 starts next)"
    )
    requested_by: str | None = Field(None, description="the user whose job it is")
    params: dict[str, Any]
    progress: dict[str, Any]
    result: dict[str, Any] | None
    error: str | None
    cancel_requested: bool
    created_at: str | None
    started_at: str | None
    finished_at: str | None
    heartbeat_at: str | None = Field(
        None, description="the worker's last sign of life; silent for 30 s: marked failed"
    )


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
    note: str | None = None
    archived: bool = Field(False, description="hidden from the lists; still loadable")


@router.post(
    "/api/bc/jobs",
    status_code=202,
    tags=["api"],
    response_model=JobOut,
    responses={422: {"model": ErrorOut}, **TOO_MANY},
)
def start_training(
    request: Request, body: TrainRequest, db: DbDep, user: UserDep
) -> dict[str, Any]:
    access.require_training(db, user, body.study_id)
    params = body.model_dump()
    if not params.get("client_request_id"):
        params.pop("client_request_id", None)
    return bc_training.start_training(
        db,
        body.study_id,
        body.datasets,
        body.seeds,
        params,
        _queue(request),
        actor=user.username,
        owner=user.username,
    )


@router.get("/api/bc/jobs", tags=["api"], response_model=list[JobOut])
def list_jobs(request: Request, db: DbDep, user: UserDep) -> list[dict[str, Any]]:
    """The jobs of the studies the user may read (an admin: every job)."""
    jobs = bc_training.list_jobs(db, _queue(request))
    return access.only_visible(db, user, jobs, key=access.job_row_study)


@router.get(
    "/api/bc/jobs/{job_id}",
    tags=["api"],
    response_model=JobOut,
    responses={404: {"model": ErrorOut}},
)
def job(request: Request, job_id: int, db: DbDep, user: UserDep) -> dict[str, Any]:
    access.require_job(db, user, job_id, "viewer")
    return bc_training.get_job(db, job_id, _queue(request))


@router.post(
    "/api/bc/jobs/{job_id}/cancel",
    tags=["api"],
    response_model=JobOut,
    responses={404: {"model": ErrorOut}},
)
def cancel(job_id: int, db: DbDep, user: UserDep) -> dict[str, Any]:
    access.require_job(db, user, job_id, "train")
    return bc_training.cancel_job(db, job_id)


@router.post(
    "/api/bc/jobs/{job_id}/retry",
    status_code=202,
    tags=["api"],
    response_model=JobOut,
    responses={404: {"model": ErrorOut}, 409: {"model": ErrorOut}, **TOO_MANY},
)
def retry(request: Request, job_id: int, db: DbDep, user: UserDep) -> dict[str, Any]:
    """A new job with the same request as a failed or cancelled one (it joins the queue)."""
    access.require_job(db, user, job_id, "train")
    return bc_training.retry_job(
        db, job_id, _queue(request), actor=user.username, owner=user.username
    )


@router.get("/api/bc/models", tags=["api"], response_model=list[BCModelOut])
def models(db: DbDep, user: UserDep) -> list[dict[str, Any]]:
    """The models trained on studies the user may read (an admin: every model)."""
    return access.only_visible(db, user, bc_training.list_models(db), key="study_id")


@router.patch(
    "/api/bc/models/{model_id}",
    tags=["api"],
    response_model=BCModelOut,
    responses={404: {"model": ErrorOut}},
)
def update_model(model_id: int, body: ModelUpdate, db: DbDep, user: UserDep) -> dict[str, Any]:
    """Rename a model, write its note, archive it (hidden from the lists) or restore it: who
    may cancel or retry the job that trained it may (a model of no job: the study's
    experimenters)."""
    m = bc_training.get_model(db, model_id)
    if m["job_id"] is not None:
        access.require_job(db, user, m["job_id"], "train")
    else:
        access.require(db, user, m["study_id"], "experimenter")
    return bc_training.update_model(
        db, model_id, user.username, name=body.name, note=body.note, archived=body.archived
    )


@router.get("/bc", response_class=HTMLResponse, include_in_schema=False)
def bc_page(
    request: Request, db: DbDep, user: UserDep, show_archived: bool = False
) -> HTMLResponse:
    data = bc_training.overview(db, queue=_queue(request))
    data["models"] = access.only_visible(db, user, data["models"], key="study_id")
    n_archived = sum(1 for m in data["models"] if m["archived"])
    if not show_archived:
        data["models"] = [m for m in data["models"] if not m["archived"]]
    data["jobs"] = access.only_visible(db, user, data["jobs"], key=access.job_row_study)
    data["studies"] = access.only_visible(db, user, data["studies"])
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
        {
            "request_id": secrets.token_urlsafe(12),
            "show_archived": show_archived,
            "models": models_,
            "jobs": data["jobs"],
            "chart": chart,
            "studies": data["studies"],
            "queue": data["queue"],
            "n_archived": n_archived,
        },
    )
