"""REST API: studies, episodes (trajectories), exports, ratings."""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Callable, Sequence
from dataclasses import fields
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import JSONResponse, Response, StreamingResponse
from pydantic import BaseModel, Field
from sqlalchemy.orm import Session

from app.domain.timing import timing_summary
from app.services import access, exporter
from app.services.episode_status import episode_status
from app.services.exporter import neutralise
from app.services.outcomes import AnswerRow, RatingRow, answer_rows, rating_rows
from app.services.ratings import list_ratings, submit_rating
from app.storage import repo
from app.storage.models import STEP_ARRAYS, Study
from app.web.deps import DbDep, ReadSessionDep, UserDep
from app.web.errors import NOT_FOUND, ErrorOut, ValidationErrorOut
from app.web.schemas import EpisodeOut, EpisodeSegmentation

router = APIRouter(prefix="/api", tags=["api"])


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
    config: dict[str, Any]


class EpisodePage(BaseModel):
    items: list[EpisodeOut]
    total: int
    page: int
    page_size: int


class EpisodeExclusion(BaseModel):
    reason: str | None
    by: str | None = Field(description="who excluded it (from the audit trail)")
    at: str | None = Field(description="when (ISO 8601, UTC)")


class EpisodeIncomplete(BaseModel):
    reason: str = Field(description="how the recording ended (from its flags)")
    steps: int = Field(description="steps recorded")
    expected_steps: int = Field(description="the task's steps")


class EpisodeStatusOut(BaseModel):
    """The episode page's status box (app.services.episode_status)."""

    excluded: EpisodeExclusion | None
    incomplete: EpisodeIncomplete | None
    content_hash: str | None
    hash_note: str | None = Field(description="why there is no content hash")


class EpisodeDetail(EpisodeOut):
    """An episode with its step arrays (``null`` where the recording has none)."""

    arrays: dict[str, list[list[float]] | None]
    t: list[int]
    timestamp: list[float] | None
    status: EpisodeStatusOut
    timings: list[dict[str, float] | None] = Field(
        description="per step, the control loop's timings in ms (app.domain.timing: capture, "
        "pose, policy, send, total, late, frame_to_command, age); null for a step recorded "
        "without them (imported, simulated)"
    )
    timing_summary: dict[str, dict[str, float]] = Field(
        description="per timing: steps with it (n), p50, p99 and max in ms"
    )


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
    source: str = Field(description="tablet | experimenter | import")
    source_ref: str | None = Field(
        None, description="tablet_token:ID for a tablet, the account name for an experimenter"
    )
    supersedes_id: int | None = Field(None, description="the earlier answer this one changed")
    superseded_by: int | None = Field(
        None, description="the later answer that changed this one (None: this one stands)"
    )


@router.get("/studies", response_model=list[StudyOut])
def studies(s: ReadSessionDep, user: UserDep) -> list[dict[str, Any]]:
    """The studies the user may read: their own (as a member) and the published ones; an
    admin's list has every study."""
    return access.only_visible(s, user, repo.study_counts(s))


@router.get("/studies/{study_id}", response_model=StudyDetail, responses=NOT_FOUND)
def study(study_id: int, s: ReadSessionDep, user: UserDep) -> dict[str, Any]:
    access.require(s, user, study_id, "viewer")
    st = s.get(Study, study_id)
    if st is None:
        raise HTTPException(404, f"study {study_id} not found")
    counts = next(c for c in repo.study_counts(s) if c["id"] == study_id)
    return {**counts, "config": st.config}


@router.get("/episodes", response_model=EpisodePage, responses=NOT_FOUND)
def episodes(
    request: Request,
    s: ReadSessionDep,
    user: UserDep,
    study: int | None = Query(None, description="study id"),
    participant: str | None = Query(None, description="participant code"),
    condition: str | None = Query(
        None, description="section condition, e.g. natural, diversion or diversion:RBF-2"
    ),
    page: int = Query(1, ge=1),
    page_size: int = Query(50, ge=1),
) -> EpisodePage:
    limit = request.app.state.settings.page_size_max
    if page_size > limit:
        raise HTTPException(422, f"page_size: at most {limit}, got {page_size}")
    if study is not None:
        access.require(s, user, study, "viewer")
    items, total = repo.list_episodes(
        s,
        study,
        participant,
        condition,
        offset=(page - 1) * page_size,
        limit=page_size,
        study_ids=access.visible_study_ids(s, user),
    )
    # EpisodeOut reads the repo's EpisodeInfo by attribute: one definition of an episode.
    return EpisodePage(items=items, total=total, page=page, page_size=page_size)


@router.get("/episodes/{episode_id}", response_model=EpisodeDetail, responses=NOT_FOUND)
def episode(episode_id: int, s: ReadSessionDep, user: UserDep) -> EpisodeDetail:
    access.require_episode(s, user, episode_id, "viewer")
    info = repo.get_episode_info(s, episode_id)
    if info is None:
        raise HTTPException(404, f"episode {episode_id} not found")
    arrays = repo.episode_arrays(s, episode_id)
    t, timestamp = arrays["t"], arrays["timestamp"]
    timings = repo.load_step_timings(s, [episode_id])[episode_id]
    return EpisodeDetail.model_validate(
        {
            **info.to_dict(),
            "arrays": {k: None if (a := arrays[k]) is None else a.tolist() for k in STEP_ARRAYS},
            "t": [] if t is None else t.tolist(),
            "timestamp": None if timestamp is None else timestamp.tolist(),
            "status": episode_status(s, episode_id, info.session_id),
            "timings": timings,
            "timing_summary": timing_summary(timings),
        }
    )


@router.get(
    "/episodes/{episode_id}/segmentation",
    response_model=EpisodeSegmentation,
    responses=NOT_FOUND,
)
def episode_segmentation(episode_id: int, s: ReadSessionDep, user: UserDep) -> dict[str, Any]:
    """The episode page's segmentation, as JSON: each hand's phases and boundaries (with their
    state: observed, censored_start, censored_end, absent) and every HBF/RBF with its status."""
    from app.services.analyses import episode_segmentation as seg_of

    access.require_episode(s, user, episode_id, "viewer")
    info = repo.get_episode_info(s, episode_id)
    if info is None:
        raise HTTPException(404, f"episode {episode_id} not found")
    study = s.get(Study, info.study_id)
    task = study.task if study else "fistbump"
    return {"episode_id": episode_id, **seg_of(repo.episode_arrays(s, episode_id), task)}


@router.get(
    "/studies/{study_id}/export",
    response_class=StreamingResponse,
    responses={
        200: {
            "content": {"application/zip": {"schema": {"type": "string", "format": "binary"}}},
            "description": "zip with manifest.json",
        },
        **NOT_FOUND,
        403: {"model": ErrorOut, "description": "demographics asked for without the admin role"},
        422: {"model": ErrorOut, "description": "unknown format, or an empty study"},
    },
)
def export(
    request: Request,
    study_id: int,
    db: DbDep,
    user: UserDep,
    format: str = Query("published", description="published | csv"),
    demographics: bool = Query(
        False, description="csv only, admin only: add demographics.csv keyed by participant code"
    ),
) -> StreamingResponse:
    from app.services.verify import HEADS_LOG

    access.require(db, user, study_id, "viewer")
    if demographics and user.role != "admin":
        raise HTTPException(403, "only an admin may export demographics")
    if demographics and format != "csv":
        raise HTTPException(422, "demographics: only the csv format can include them")
    settings = request.app.state.settings
    opts = exporter.ExportOptions(
        actor=user.username,
        include_demographics=demographics,
        heads_log=settings.data_dir / HEADS_LOG,
    )
    stream = exporter.export_study(db, study_id, format, opts)
    with db.read() as s:
        st = s.get(Study, study_id)
        study_name = st.name if st is not None else ""
    name = export_filename(study_id, study_name, format, demographics, datetime.now(UTC))
    return StreamingResponse(
        stream,
        media_type="application/zip",
        headers={"Content-Disposition": f'attachment; filename="{name}"'},
    )


def export_filename(
    study_id: int, study_name: str, format: str, demographics: bool, when: datetime
) -> str:
    """The download's file name: which study, which format, with or without demographics and
    the day (UTC), so two exports of a study never share a name in a Downloads folder, e.g.
    ``study-12-rbf-pilot-csv-with-demographics-20261222.zip``. Letters, digits and hyphens only
    (the study's name lowercased, other characters made hyphens, cut to 40)."""
    slug = re.sub(r"[^a-z0-9]+", "-", study_name.lower()).strip("-")[:40].strip("-")
    parts = [f"study-{study_id}", slug, re.sub(r"[^a-z0-9]+", "-", format.lower()).strip("-")]
    if demographics:
        parts.append("with-demographics")
    parts.append(when.strftime("%Y%m%d"))
    return "-".join(p for p in parts if p) + ".zip"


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
def post_rating(session_id: int, body: RatingIn, db: DbDep, user: UserDep) -> JSONResponse:
    """A rating entered by the experimenter (e.g. from a paper form): stored with the
    account as its source, so it is never mistaken for the participant's tablet."""
    access.require_session(db, user, session_id, "experimenter")
    res = submit_rating(
        db,
        session_id,
        body.value,
        body.client_request_id,
        body.episode_id,
        body.item,
        actor=user.username,
        source="experimenter",
        source_ref=user.username,
    )
    return JSONResponse(res.rating, status_code=201 if res.created else 200)


@router.get("/sessions/{session_id}/ratings", response_model=list[RatingOut], responses=NOT_FOUND)
def get_ratings(session_id: int, db: DbDep, user: UserDep) -> list[dict[str, Any]]:
    access.require_session(db, user, session_id, "viewer")
    return list_ratings(db, session_id)


# --- outcome data: a study's ratings and questionnaire answers (rows of app.services.outcomes)


# The rows are the services' own dataclasses (app.services.outcomes), so the API, the CSV and
# the exports describe a rating with one set of fields.
class RatingRowPage(BaseModel):
    items: list[RatingRow]
    total: int
    page: int
    page_size: int


class AnswerRowPage(BaseModel):
    items: list[AnswerRow]
    total: int
    page: int
    page_size: int


OUTCOME_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "content": {"text/csv": {"schema": {"type": "string"}}},
        "description": "one page as JSON, or with Accept: text/csv (or format=csv) every "
        "matching row as CSV: a header of the field names, booleans as 0/1, empty for null",
    },
    **NOT_FOUND,
    422: {
        "model": ValidationErrorOut,
        "description": "the request is not valid (e.g. page_size above the configured maximum)",
    },
}
FORMAT_QUERY = Query(
    None, description="csv: the same as Accept: text/csv (for a plain download link)"
)


def _accepts_csv(request: Request, format: str | None) -> bool:
    """format=csv, or an Accept header that prefers text/csv to JSON."""
    if format is not None:
        return format == "csv"
    q: dict[str, float] = {}
    for part in request.headers.get("accept", "").split(","):
        media, *params = (x.strip() for x in part.split(";"))
        weight = 1.0
        for p in params:
            if p.replace(" ", "").startswith("q="):
                try:
                    weight = float(p.split("=", 1)[1])
                except ValueError:
                    weight = 0.0
        q[media.lower()] = max(q.get(media.lower(), 0.0), weight)
    csv_q = q.get("text/csv", 0.0)
    return csv_q > 0 and csv_q >= q.get("application/json", 0.0)


def _csv_cell(v: object) -> object:
    if v is None:
        return ""
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, str):
        return neutralise(v)
    return v


def _csv_response(cls: type, rows: Sequence[RatingRow | AnswerRow], name: str) -> Response:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\r\n")
    names = [f.name for f in fields(cls)]
    w.writerow(names)
    for r in rows:
        w.writerow([_csv_cell(getattr(r, n)) for n in names])
    return Response(
        buf.getvalue(),
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="{name}"'},
    )


def _outcome_page(
    request: Request,
    s: Session,
    study_id: int,
    page: int,
    page_size: int,
    fetch: Callable[[], Sequence[RatingRow | AnswerRow]],
    cls: type,
    kind: str,
    format: str | None,
) -> Response | dict[str, Any]:
    limit = request.app.state.settings.page_size_max
    if page_size > limit:
        raise HTTPException(422, f"page_size: at most {limit}, got {page_size}")
    if s.get(Study, study_id) is None:
        raise HTTPException(404, f"study {study_id} not found")
    rows = fetch()
    if _accepts_csv(request, format):
        return _csv_response(cls, rows, f"study-{study_id}-{kind}.csv")
    start = (page - 1) * page_size
    return {
        "items": [r.to_dict() for r in rows[start : start + page_size]],
        "total": len(rows),
        "page": page,
        "page_size": page_size,
    }


@router.get(
    "/studies/{study_id}/ratings", response_model=RatingRowPage, responses=OUTCOME_RESPONSES
)
def study_ratings(
    request: Request,
    study_id: int,
    s: ReadSessionDep,
    user: UserDep,
    participant: str | None = Query(None, description="participant code"),
    condition: str | None = Query(
        None, description="section condition; diversion matches every diversion:RBF-k"
    ),
    item: str | None = Query(None, description="rated item, e.g. performance"),
    page: int = Query(1, ge=1),
    page_size: int = Query(50, ge=1),
    format: Literal["json", "csv"] | None = FORMAT_QUERY,
) -> Response | dict[str, Any]:
    """Every episode rating of a study with its trial, condition, source and exclusions, in
    (participant, section, trial) order."""
    access.require(s, user, study_id, "viewer")
    return _outcome_page(
        request, s, study_id, page, page_size,
        lambda: rating_rows(s, study_id, participant, condition, item),
        RatingRow, "ratings", format,
    )  # fmt: skip


@router.get(
    "/studies/{study_id}/questionnaires",
    response_model=AnswerRowPage,
    responses=OUTCOME_RESPONSES,
)
def study_questionnaires(
    request: Request,
    study_id: int,
    s: ReadSessionDep,
    user: UserDep,
    participant: str | None = Query(None, description="participant code"),
    item: str | None = Query(
        None, description="an item (godspeed_likeability.1) or a whole block (godspeed_likeability)"
    ),
    page: int = Query(1, ge=1),
    page_size: int = Query(50, ge=1),
    format: Literal["json", "csv"] | None = FORMAT_QUERY,
) -> Response | dict[str, Any]:
    """Every end-of-session questionnaire answer of a study, with its item's anchors and
    version, in (participant, answer) order."""
    access.require(s, user, study_id, "viewer")
    return _outcome_page(
        request, s, study_id, page, page_size,
        lambda: answer_rows(s, study_id, participant, item),
        AnswerRow, "questionnaires", format,
    )  # fmt: skip


# --- members: who may work in a study (app.services.access) -------------------------------


class MemberIn(BaseModel):
    username: str = Field(min_length=1, max_length=80)
    role: Literal["owner", "experimenter", "viewer"] = Field(
        description="owner: also manages members; experimenter: runs sessions, rates, "
        "excludes; viewer: reads"
    )


class MemberOut(BaseModel):
    study_id: int
    user_id: int
    username: str
    role: str
    added_at: str | None


MEMBER_ERRORS: dict[int | str, dict[str, Any]] = {
    **NOT_FOUND,
    403: {"model": ErrorOut, "description": "not an owner of the study, or published data"},
    409: {"model": ErrorOut, "description": "the study's last owner cannot step down"},
}


@router.get("/studies/{study_id}/members", response_model=list[MemberOut], responses=MEMBER_ERRORS)
def members(study_id: int, db: DbDep, user: UserDep) -> list[dict[str, Any]]:
    """Every member of the study with their role (any member may read the list)."""
    access.require(db, user, study_id, "viewer")
    return access.list_members(db, study_id)


@router.post(
    "/studies/{study_id}/members",
    response_model=MemberOut,
    status_code=201,
    responses={**MEMBER_ERRORS, 200: {"model": MemberOut, "description": "a role changed"}},
)
def add_member(study_id: int, body: MemberIn, db: DbDep, user: UserDep) -> JSONResponse:
    """Add an account to the study, or change its role there (owners and admins)."""
    access.require(db, user, study_id, "owner")
    member, created = access.set_member(db, study_id, body.username, body.role, user.username)
    return JSONResponse(member, status_code=201 if created else 200)


@router.delete("/studies/{study_id}/members/{user_id}", status_code=204, responses=MEMBER_ERRORS)
def remove_member(study_id: int, user_id: int, db: DbDep, user: UserDep) -> Response:
    """Take an account out of the study (owners and admins)."""
    access.require(db, user, study_id, "owner")
    access.remove_member(db, study_id, user_id, user.username)
    return Response(status_code=204)
