"""BC models and training jobs: JSON API and the page that follows a job's progress.

The router's lifespan runs the job queue's dispatcher thread (app.services.job_queue) for as
long as the app runs: it starts queued jobs left by a restart and then every few seconds.
"""

from __future__ import annotations

import math
import secrets
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from html import escape
from typing import Any

from fastapi import APIRouter, FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from pydantic import BaseModel, Field

from app.services import access, bc_training, job_queue, screening
from app.services.errors import Invalid, NotFound
from app.web.deps import DbDep, UserDep
from app.web.errors import ErrorOut
from app.web.pages import templates
from app.web.svg import condition_colour, condition_label, line_chart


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
    return _bc_page(request, db, user, show_archived)


def _screen_targets(db: DbDep, user: UserDep) -> list[dict[str, Any]]:
    """Studies with human streams to screen against, the user may read, screenings left out."""
    from sqlalchemy import select

    from app.storage.models import Study

    with db.read() as s:
        rows = [
            {"id": st.id, "name": st.name, "kind": st.kind}
            for st in s.scalars(
                select(Study)
                .where(Study.kind.in_(tuple(screening.DEFAULT_STREAMS)))
                .order_by(Study.id)
            )
            if not screening.is_screening(st) and not st.archived
        ]
    return access.only_visible(db, user, rows)


def _bc_page(
    request: Request,
    db: DbDep,
    user: UserDep,
    show_archived: bool = False,
    screen_values: dict[str, Any] | None = None,
    screen_errors: dict[str, str] | None = None,
) -> HTMLResponse:
    screening.dispatch(db, _queue(request))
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
            "csrf": user.csrf,
            "screen_models": [m for m in data["models"] if not m["archived"]],
            "screen_studies": _screen_targets(db, user),
            "screenings": access.only_visible(
                db, user, screening.list_screenings(db), key="study_id"
            ),
            "screen_values": screen_values or {"model_ids": [], "study_id": None},
            "screen_errors": screen_errors or {},
        },
        status_code=422 if screen_errors else 200,
    )


# -- screening (issue #16) --------------------------------------------------------------------


class ScreenRequest(BaseModel):
    model_ids: list[int] = Field(min_length=1, max_length=10)
    study_id: int = Field(description="the study whose recorded human streams are replayed")
    condition: str | None = Field(
        None,
        max_length=40,
        description="whose streams: default wizard_of_oz (evaluation) or natural (HBF study)",
    )
    tracking_speed: float = Field(
        1.0,
        gt=0,
        le=1,
        description="the simulated arm follows its commands at this fraction of its joint "
        "speed limits (1: the controller's robot)",
    )


class ScreeningModelValue(BaseModel):
    values: dict[str, float | None] = Field(description="participant -> the policy's value")
    mean: float | None
    sd: float | None
    gap_mean: float | None = Field(description="policy minus the recorded robot, mean")
    test: dict[str, Any] = Field(description="paired test, recorded robot vs policy")
    significant: bool | None


class ScreeningReference(BaseModel):
    values: dict[str, float | None]
    mean: float | None
    sd: float | None


class ScreeningRBF(BaseModel):
    name: str
    unit: str
    reference: ScreeningReference
    models: dict[str, ScreeningModelValue]
    undefined: list[dict[str, Any]]


class ScreeningOut(BaseModel):
    screening_id: int = Field(description="the screening study holding the simulated runs")
    source_study: dict[str, Any]
    condition: str
    reference: str
    models: list[dict[str, Any]]
    participants: list[str]
    n_streams: int
    rbf: dict[str, ScreeningRBF]
    e_imit: dict[str, dict[str, Any]]
    episodes: dict[str, int] = Field(description="'model:stream episode' -> simulated episode")
    settings: dict[str, Any]
    tracking_speed: float = Field(
        1.0, description="fraction of the joint speed limits the simulated arm tracked at"
    )
    note: str


def _check_screen(db: DbDep, user: UserDep, model_ids: list[int], study_id: int) -> None:
    """Screening reads the study's streams and the models: as training does, it writes nothing
    into the study."""
    access.require_training(db, user, study_id)
    for mid in model_ids:
        access.require(db, user, bc_training.get_model(db, mid)["study_id"], "viewer")


@router.post(
    "/api/bc/screenings",
    status_code=202,
    tags=["api"],
    response_model=JobOut,
    responses={404: {"model": ErrorOut}, 422: {"model": ErrorOut}, **TOO_MANY},
)
def start_screening(
    request: Request, body: ScreenRequest, db: DbDep, user: UserDep
) -> dict[str, Any]:
    """Queue a screening job: each model replayed over the study's recorded human streams in
    the simulator (nothing is queued or stored for a request that cannot be screened)."""
    _check_screen(db, user, body.model_ids, body.study_id)
    return screening.start_job(
        db,
        body.model_ids,
        body.study_id,
        _queue(request),
        body.condition,
        owner=user.username,
        actor=user.username,
        tracking_speed=body.tracking_speed,
    )


@router.post("/bc/screen", response_class=RedirectResponse, include_in_schema=False)
async def screen_form(request: Request, db: DbDep, user: UserDep) -> Response:
    form = await request.form()
    raw_models = [str(v) for v in form.getlist("model_ids")]
    raw_study = str(form.get("study_id") or "")
    raw_tracking = str(form.get("tracking_speed") or "1").strip()
    values = {"model_ids": raw_models, "study_id": raw_study, "tracking_speed": raw_tracking}
    errors: dict[str, str] = {}
    model_ids = [int(v) for v in raw_models if v.isdigit()]
    if not model_ids:
        errors["model_ids"] = "Tick at least one model to screen."
    if not raw_study.isdigit():
        errors["study_id"] = "Choose the study whose human streams are replayed."
    tracking = 1.0
    try:
        tracking = screening.check_tracking_speed(raw_tracking)
    except Invalid as e:
        errors["tracking_speed"] = str(e)
    if not errors:
        try:
            await run_in_threadpool(_check_screen, db, user, model_ids, int(raw_study))
            job = await run_in_threadpool(
                screening.start_job, db, model_ids, int(raw_study), _queue(request), None,
                owner=user.username, actor=user.username, tracking_speed=tracking,
            )  # fmt: skip
        except (Invalid, NotFound) as e:  # a refusal of access stays a refusal (403 page)
            field = "model_ids" if "model" in str(e).split(":")[0] else "study_id"
            errors[field] = str(e)
    if errors:
        return _bc_page(request, db, user, screen_values=values, screen_errors=errors)
    return RedirectResponse(f"/bc?screen_job={job['id']}#job-{job['id']}", status_code=303)


def _profile(db: DbDep, user: UserDep, screening_id: int) -> dict[str, Any]:
    access.require(db, user, screening.screening_source_study(db, screening_id), "viewer")
    return screening.get_profile(db, screening_id)


@router.get(
    "/api/bc/screenings/{screening_id}",
    tags=["api"],
    response_model=ScreeningOut,
    responses={404: {"model": ErrorOut}},
)
def screening_json(screening_id: int, db: DbDep, user: UserDep) -> dict[str, Any]:
    """A policy profile: per RBF the recorded robot's value beside each policy's on the same
    human streams, per participant, paired tests and effect sizes, and e_imit."""
    return _profile(db, user, screening_id)


@router.get("/bc/screenings/{screening_id}", response_class=HTMLResponse, include_in_schema=False)
def screening_page(request: Request, screening_id: int, db: DbDep, user: UserDep) -> HTMLResponse:
    profile = _profile(db, user, screening_id)
    models = profile["models"]
    charts = {}
    for rid, r in profile["rbf"].items():
        columns = [(f"{condition_label(profile['reference'])} robot", r["reference"]["values"])] + [
            (f"#{m['id']} {m['name']}", r["models"][str(m["id"])]["values"]) for m in models
        ]
        charts[rid] = paired_dots(f"{rid} {r['name']}", r["unit"], profile["participants"], columns)
    return templates.TemplateResponse(
        request, "screening.html", {"p": profile, "models": models, "charts": charts}
    )


def paired_dots(
    title: str,
    unit: str,
    who: list[str],
    columns: list[tuple[str, dict[str, float | None]]],
    width: int = 420,
    height: int = 230,
) -> str:
    """One column per policy, one dot per participant, a participant's dots joined by a line:
    the per-participant view of a paired comparison."""
    pad_l, pad_r, top, bottom = 56, 12, 30, 42
    vals = [v for _, col in columns for v in col.values() if v is not None and math.isfinite(v)]
    if not vals:
        return f'<p class="note">{escape(title)}: undefined on every run.</p>'
    lo, hi = min(vals), max(vals)
    if hi - lo < 1e-12:
        lo, hi = lo - 1, hi + 1
    span = hi - lo
    lo, hi = lo - 0.05 * span, hi + 0.05 * span
    plot_w = width - pad_l - pad_r

    def x(i: int) -> float:
        return pad_l + plot_w * (i + 0.5) / len(columns)

    def y(v: float) -> float:
        return top + (height - top - bottom) * (hi - v) / (hi - lo)

    parts = [
        f'<svg class="chart" viewBox="0 0 {width} {height}" width="{width}" height="{height}" '
        f'role="img" aria-label="{escape(title)}" xmlns="http://www.w3.org/2000/svg">',
        f'<text x="{pad_l}" y="16" font-size="12" font-weight="bold">{escape(title)}</text>',
        f'<line x1="{pad_l}" x2="{pad_l}" y1="{top}" y2="{height - bottom}" stroke="#888"/>',
    ]
    for k in range(5):
        v = lo + (hi - lo) * k / 4
        parts.append(
            f'<text x="{pad_l - 4}" y="{y(v) + 3:.1f}" font-size="10" text-anchor="end">'
            f"{v:.3g}</text>"
        )
    parts.append(
        f'<text x="12" y="{(top + height - bottom) / 2:.1f}" font-size="10" '
        f'transform="rotate(-90 12 {(top + height - bottom) / 2:.1f})" text-anchor="middle">'
        f"{escape(unit)}</text>"
    )
    for w in who:
        pts = [(x(i), col.get(w)) for i, (_, col) in enumerate(columns)]
        line = [f"{px:.1f},{y(v):.1f}" for px, v in pts if v is not None and math.isfinite(v)]
        if len(line) > 1:
            parts.append(
                f'<polyline points="{" ".join(line)}" fill="none" stroke="#bbb" stroke-width="1"/>'
            )
    for i, (label, col) in enumerate(columns):
        colour = condition_colour("wizard_of_oz") if i == 0 else PALETTE_MODELS[(i - 1) % 4]
        for w in who:
            v = col.get(w)
            if v is None or not math.isfinite(v):
                continue
            parts.append(
                f'<circle class="dot" cx="{x(i):.1f}" cy="{y(v):.1f}" r="3.5" fill="{colour}">'
                f"<title>{escape(w)}: {v:.4g} {escape(unit)}</title></circle>"
            )
        parts.append(
            f'<text x="{x(i):.1f}" y="{height - bottom + 16}" font-size="10" '
            f'text-anchor="middle">{escape(label[:28])}</text>'
        )
    parts.append("</svg>")
    return "".join(parts)


PALETTE_MODELS = ("#CC79A7", "#D55E00", "#009E73", "#56B4E9")
