"""REST API: studies, episodes (trajectories), exports, ratings."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import JSONResponse, StreamingResponse
from pydantic import BaseModel, Field
from sqlalchemy.orm import Session

from app.services import exporter
from app.services.ratings import RatingError, list_ratings, submit_rating
from app.storage import repo
from app.storage.models import STEP_ARRAYS, Study
from app.web.deps import get_db, read_session
from app.web.errors import ErrorOut

router = APIRouter(prefix="/api", tags=["api"])
NOT_FOUND = {404: {"model": ErrorOut, "description": "not found"}}


class StudyOut(BaseModel):
    id: int
    name: str
    kind: str
    task: str
    source: str | None
    participants: int
    episodes: int
    created_at: str | None


class StudyDetail(StudyOut):
    config: dict


class EpisodeOut(BaseModel):
    id: int
    study_id: int
    participant_code: str
    session_id: int
    section_position: int
    condition: str
    block: int | None
    trial_position: int
    n_steps: int
    step_period: float
    content_hash: str | None
    incomplete: bool
    excluded: bool
    excluded_reason: str | None
    flags: list[str]
    source: str | None
    mode_info: dict[str, Any] | None = Field(
        None,
        description="what the controller's mode chose (a diversion's sizes and prior); "
        "null for imported episodes",
    )


class EpisodePage(BaseModel):
    items: list[EpisodeOut]
    total: int
    page: int
    page_size: int


class EpisodeDetail(EpisodeOut):
    arrays: dict[str, list[list[float]] | None]
    t: list[int]
    timestamp: list[float] | None


LikertValue = Annotated[
    int, Field(strict=True, ge=1, le=5, description="1 very poor … 5 excellent")
]


class RatingIn(BaseModel):
    value: LikertValue
    client_request_id: str = Field(
        min_length=8,
        max_length=64,
        pattern=r"^[A-Za-z0-9_-]+$",
        description="made once per answer by the client; a retried submit sends the same id",
    )
    episode_id: int | None = None
    item: str = Field("performance", min_length=1, max_length=80)


class RatingOut(BaseModel):
    id: int
    session_id: int
    episode_id: int | None
    item: str
    value: int
    scale_min: int
    scale_max: int
    client_request_id: str
    created_at: str | None


def _episode_out(info: repo.EpisodeInfo) -> dict:
    return {k: getattr(info, k) for k in EpisodeOut.model_fields}


@router.get("/studies", response_model=list[StudyOut])
def studies(s: Session = Depends(read_session)) -> list[dict]:
    return repo.study_counts(s)


@router.get("/studies/{study_id}", response_model=StudyDetail, responses=NOT_FOUND)
def study(study_id: int, s: Session = Depends(read_session)) -> dict:
    st = s.get(Study, study_id)
    if st is None:
        raise HTTPException(404, f"study {study_id} not found")
    counts = next(c for c in repo.study_counts(s) if c["id"] == study_id)
    return {**counts, "config": st.config}


@router.get("/episodes", response_model=EpisodePage)
def episodes(
    request: Request,
    study: int | None = Query(None, description="study id"),
    participant: str | None = Query(None, description="participant code"),
    condition: str | None = Query(
        None, description="section condition, e.g. natural, diversion or diversion:RBF-2"
    ),
    page: int = Query(1, ge=1),
    page_size: int = Query(50, ge=1),
    s: Session = Depends(read_session),
) -> dict:
    limit = request.app.state.settings.page_size_max
    if page_size > limit:
        raise HTTPException(422, f"page_size: at most {limit}, got {page_size}")
    items, total = repo.list_episodes(
        s, study, participant, condition, offset=(page - 1) * page_size, limit=page_size
    )
    return {
        "items": [_episode_out(i) for i in items],
        "total": total,
        "page": page,
        "page_size": page_size,
    }


@router.get("/episodes/{episode_id}", response_model=EpisodeDetail, responses=NOT_FOUND)
def episode(episode_id: int, s: Session = Depends(read_session)) -> dict:
    info = repo.get_episode_info(s, episode_id)
    if info is None:
        raise HTTPException(404, f"episode {episode_id} not found")
    arrays = repo.episode_arrays(s, episode_id)
    return {
        **_episode_out(info),
        "arrays": {k: None if arrays[k] is None else arrays[k].tolist() for k in STEP_ARRAYS},
        "t": arrays["t"].tolist(),
        "timestamp": None if arrays["timestamp"] is None else arrays["timestamp"].tolist(),
    }


@router.get(
    "/studies/{study_id}/export",
    response_class=StreamingResponse,
    responses={
        200: {"content": {"application/zip": {}}, "description": "zip with manifest.json"},
        **NOT_FOUND,
        422: {"model": ErrorOut, "description": "unknown format"},
    },
)
def export(
    request: Request,
    study_id: int,
    format: str = Query("published", description="published | csv"),
) -> StreamingResponse:
    try:
        stream = exporter.export_study(get_db(request), study_id, format)
    except exporter.ExportError as e:
        raise HTTPException(404 if "not found" in str(e) else 422, str(e)) from None
    name = f"study-{study_id}-{format}.zip"
    return StreamingResponse(
        stream,
        media_type="application/zip",
        headers={"Content-Disposition": f'attachment; filename="{name}"'},
    )


@router.post(
    "/sessions/{session_id}/ratings",
    response_model=RatingOut,
    status_code=201,
    responses={
        200: {"model": RatingOut, "description": "the same answer was already stored"},
        404: {"model": ErrorOut},
        409: {"model": ErrorOut, "description": "request id reused for another answer"},
    },
)
def post_rating(request: Request, session_id: int, body: RatingIn):
    try:
        res = submit_rating(
            get_db(request),
            session_id,
            body.value,
            body.client_request_id,
            body.episode_id,
            body.item,
        )
    except RatingError as e:
        raise HTTPException(e.status, e.detail) from None
    return JSONResponse(res.rating, status_code=201 if res.created else 200)


@router.get("/sessions/{session_id}/ratings", response_model=list[RatingOut])
def get_ratings(request: Request, session_id: int) -> list[dict]:
    return list_ratings(get_db(request), session_id)
