"""The study runner: studies from templates, participants, the session runner and the
controller's live view and emergency stop (proxied, so the browser talks to one origin)."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal
from urllib.parse import urlsplit

import httpx
from fastapi import APIRouter, Form, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, RedirectResponse, Response, StreamingResponse
from pydantic import BaseModel, Field, ValidationError
from sqlalchemy import func, select

from app import signing
from app.domain import session_flow as flow
from app.domain.questionnaires import BLOCKS
from app.domain.study import (
    DEFAULT_RATING_ANCHORS,
    DEFAULT_RATING_QUESTION,
    R_DIV_MAX,
    R_DIV_MIN,
    STORED,
    StudyConfig,
    r_div_problem,
)
from app.services import access, bc_training, exclusions, incidents, recording, runner
from app.services.controller_client import ControllerClient
from app.services.errors import Conflict
from app.storage.estop import describe as describe_session
from app.storage.models import Study
from app.web.deps import DbDep, UserDep
from app.web.errors import ErrorOut, error_page, in_words
from app.web.pages import templates

router = APIRouter()
ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorOut},
    409: {"model": ErrorOut},
    422: {"model": ErrorOut},
}
CONTROLLER_DOWN: dict[int | str, dict[str, Any]] = {
    502: {"model": ErrorOut, "description": "the controller is unreachable or failed"}
}


class NewStudy(BaseModel):
    name: str = Field(min_length=1, max_length=200)
    kind: Literal["hbf_collection", "rbf_interpretation", "evaluation"]
    config: StudyConfig = Field(default_factory=StudyConfig)


class NewParticipant(BaseModel):
    age_band: str | None = Field(None, max_length=20)
    gender: str | None = Field(None, max_length=40)
    robot_experience: str | None = Field(None, max_length=40)


class ActionIn(BaseModel):
    kind: str
    trial: list[int] | None = Field(None, min_length=2, max_length=2)
    episode_id: int | None = None
    reason: str | None = Field(None, max_length=500)
    consent_version: str | None = Field(None, max_length=40)
    section_position: int | None = None


class Exclusion(BaseModel):
    reason: str = Field(min_length=1, max_length=500)


class Created(BaseModel):
    id: int


class ParticipantAdded(BaseModel):
    participant_id: int
    code: str = Field(description="the participant's pseudonym")
    session_id: int
    index: int = Field(description="the participant's position in the counterbalancing")


class ExclusionOut(BaseModel):
    id: int
    excluded: bool
    reason: str | None


class StudyRef(BaseModel):
    id: int
    name: str
    kind: str


class RedoTarget(BaseModel):
    trial: list[int] = Field(description="[section position, trial position]")
    episode_id: int


class SessionView(BaseModel):
    """Where a session stands: the next step, progress, plan and what the tablet shows."""

    session_id: int
    study: StudyRef
    participant: str
    status: str
    step: dict[str, Any]
    message: str
    progress: dict[str, Any]
    plan: dict[str, Any]
    open_rating: dict[str, Any] | None
    questionnaires: list[str]
    consent_version: str = Field(description="the version consent is recorded under")
    consent_text: str = Field(description="read to the participant before consent (may be empty)")
    design_version: int = Field(description="the study's design version the session runs under")
    tablet_paired: bool
    trial_id: int | None
    redo_target: RedoTarget | None
    questionnaire_status: dict[str, Any] = Field(
        default_factory=dict,
        description="the study's questionnaire: items, answered, open, unanswered (why finish "
        "asks for a reason, in words, or None), finish_reason",
    )


class OverviewStudy(StudyRef):
    source: str | None


class OverviewRow(BaseModel):
    session_id: int
    code: str
    status: str
    excluded: bool
    # Absent for an imported session, which has no plan to make progress on.
    done: int | None = Field(
        None, description="trials finished with a recording (skipped not counted)"
    )
    skipped: int | None = None
    total: int | None = None
    step: str | None = None


class ExcludedEpisode(BaseModel):
    id: int
    reason: str | None


class SkippedTrial(BaseModel):
    session_id: int
    participant: str
    section: int
    condition: str
    trial: int
    reason: str


class Health(BaseModel):
    episodes: int
    incomplete: list[int]
    skipped: list[SkippedTrial]
    excluded: list[ExcludedEpisode]
    missing_ratings: list[int]
    orders_note: str | None = Field(None, description="why there is no order table")


class StudyOverview(BaseModel):
    study: OverviewStudy
    config: dict[str, Any]
    participants: list[OverviewRow]
    order_table: list[list[str]] = Field(description="section conditions per participant index")
    health: Health
    design_problems: list[str] = Field(
        default_factory=list, description="what keeps the design from running, in words"
    )


class RecordingRequest(BaseModel):
    trial_id: int
    mode: str
    study_id: int
    r_div: float
    steps: int
    step_period: float
    replay_episode_id: int | None


class RecordingStarted(BaseModel):
    episode_id: int
    request: RecordingRequest


@router.post(
    "/api/studies", status_code=201, tags=["api"], response_model=Created, responses=ERRORS
)
def create_study(body: NewStudy, db: DbDep, user: UserDep) -> dict[str, Any]:
    sid = runner.create_study(
        db, body.name, body.kind, body.config, user.username, owner_id=user.id
    )
    return {"id": sid}


class DesignEdit(BaseModel):
    """What PATCH changes; a field left out stays as it is. ``config`` replaces the whole
    configuration (read it from GET /api/studies/{id}/design, change it, send it back)."""

    name: str | None = Field(None, min_length=1, max_length=200)
    kind: Literal["hbf_collection", "rbf_interpretation", "evaluation"] | None = None
    config: StudyConfig | None = None


class CloneIn(BaseModel):
    name: str | None = Field(None, min_length=1, max_length=200, description="default: “… (copy)”")


class DesignOut(BaseModel):
    id: int
    name: str
    kind: str
    source: str | None
    design_version: int = Field(description="1 as created, one more per saved edit")
    archived: bool
    frozen: bool = Field(description="a session has started: the design can only be cloned")
    started_at: datetime | None = Field(description="when the first session started (UTC)")
    config: dict[str, Any]
    problems: list[str] = Field(description="what keeps the design from running, in words")


@router.get(
    "/api/studies/{study_id}/design", tags=["api"], response_model=DesignOut, responses=ERRORS
)
def get_design(study_id: int, db: DbDep, user: UserDep) -> dict[str, Any]:
    access.require(db, user, study_id, "viewer")
    return runner.design(db, study_id)


@router.patch("/api/studies/{study_id}", tags=["api"], response_model=DesignOut, responses=ERRORS)
def edit_design(study_id: int, body: DesignEdit, db: DbDep, user: UserDep) -> dict[str, Any]:
    """409 once a session of the study has started: clone it instead."""
    access.require(db, user, study_id, "owner")
    return runner.update_design(
        db, study_id, user.username, name=body.name, kind=body.kind, config=body.config
    )


@router.post(
    "/api/studies/{study_id}/clone",
    status_code=201,
    tags=["api"],
    response_model=Created,
    responses=ERRORS,
)
def clone_study(
    study_id: int, db: DbDep, user: UserDep, body: CloneIn | None = None
) -> dict[str, Any]:
    access.require(db, user, study_id, "viewer")
    name = body.name if body else None
    return {"id": runner.clone_study(db, study_id, user.username, owner_id=user.id, name=name)}


@router.post(
    "/api/studies/{study_id}/archive", tags=["api"], response_model=DesignOut, responses=ERRORS
)
def archive_study(study_id: int, db: DbDep, user: UserDep) -> dict[str, Any]:
    access.require(db, user, study_id, "owner")
    return runner.set_archived(db, study_id, True, user.username)


@router.delete(
    "/api/studies/{study_id}/archive", tags=["api"], response_model=DesignOut, responses=ERRORS
)
def unarchive_study(study_id: int, db: DbDep, user: UserDep) -> dict[str, Any]:
    access.require(db, user, study_id, "owner")
    return runner.set_archived(db, study_id, False, user.username)


@router.get(
    "/api/studies/{study_id}/overview",
    tags=["api"],
    response_model=StudyOverview,
    # Keys the service leaves out (an imported session's progress) stay out of the answer.
    response_model_exclude_unset=True,
    responses=ERRORS,
)
def overview(study_id: int, db: DbDep, user: UserDep) -> dict[str, Any]:
    access.require(db, user, study_id, "viewer")
    return runner.study_overview(db, study_id)


@router.post(
    "/api/studies/{study_id}/participants",
    status_code=201,
    tags=["api"],
    response_model=ParticipantAdded,
    responses=ERRORS,
)
def add_participant(
    study_id: int, body: NewParticipant, db: DbDep, user: UserDep
) -> dict[str, Any]:
    access.require(db, user, study_id, "experimenter")
    return runner.add_participant(db, study_id, body.model_dump(), user.username)


@router.delete(
    "/api/participants/{participant_id}/exclude",
    tags=["api"],
    response_model=ExclusionOut,
    responses=ERRORS,
)
def include_participant(participant_id: int, db: DbDep, user: UserDep) -> dict[str, Any]:
    access.require_participant(db, user, participant_id, "experimenter")
    return exclusions.include(db, "participant", participant_id, user.username)


@router.delete(
    "/api/episodes/{episode_id}/exclude",
    tags=["api"],
    response_model=ExclusionOut,
    responses=ERRORS,
)
def include_episode(episode_id: int, db: DbDep, user: UserDep) -> dict[str, Any]:
    access.require_episode(db, user, episode_id, "experimenter")
    return exclusions.include(db, "episode", episode_id, user.username)


@router.post(
    "/api/participants/{participant_id}/exclude",
    tags=["api"],
    response_model=ExclusionOut,
    responses=ERRORS,
)
def exclude_participant(
    participant_id: int, body: Exclusion, db: DbDep, user: UserDep
) -> dict[str, Any]:
    access.require_participant(db, user, participant_id, "experimenter")
    return exclusions.exclude(db, "participant", participant_id, body.reason, user.username)


@router.post(
    "/api/episodes/{episode_id}/exclude",
    tags=["api"],
    response_model=ExclusionOut,
    responses=ERRORS,
)
def exclude_episode(episode_id: int, body: Exclusion, db: DbDep, user: UserDep) -> dict[str, Any]:
    access.require_episode(db, user, episode_id, "experimenter")
    return exclusions.exclude(db, "episode", episode_id, body.reason, user.username)


@router.get(
    "/api/sessions/{session_id}", tags=["api"], response_model=SessionView, responses=ERRORS
)
def session_state(session_id: int, db: DbDep, user: UserDep) -> dict[str, Any]:
    access.require_session(db, user, session_id, "viewer")
    return runner.session_view(db, session_id)


@router.post(
    "/api/sessions/{session_id}/actions",
    tags=["api"],
    response_model=SessionView,
    responses=ERRORS,
)
def session_action(session_id: int, body: ActionIn, db: DbDep, user: UserDep) -> dict[str, Any]:
    access.require_session(db, user, session_id, "experimenter")
    action = flow.Action(
        kind=body.kind,  # type: ignore[arg-type]
        trial=(body.trial[0], body.trial[1]) if body.trial else None,
        episode_id=body.episode_id,
        reason=body.reason,
        consent_version=body.consent_version,
        section_position=body.section_position,
    )
    return runner.act(db, session_id, action, user.username)


def _controller(request: Request) -> str:
    return request.app.state.settings.controller_url.rstrip("/")


def _client(request: Request) -> ControllerClient:
    """Every command is signed: the controller takes commands from this server only."""
    settings = request.app.state.settings
    return ControllerClient(settings.controller_url, settings.secret_key)


def _unreachable(request: Request, e: httpx.HTTPError) -> HTTPException:
    return HTTPException(502, f"controller unreachable at {_controller(request)}: {e}")


RECORD_TIMEOUT_S = 20.0


@router.post(
    "/api/sessions/{session_id}/record",
    tags=["api"],
    response_model=RecordingStarted,
    responses=ERRORS | CONTROLLER_DOWN,
)
def record(request: Request, session_id: int, db: DbDep, user: UserDep) -> dict[str, Any]:
    access.require_session(db, user, session_id, "experimenter")
    req = runner.recording_request(db, session_id, recording.replay_episode(db))
    try:
        # An episode start writes its row (behind SQLite's write lock on a busy day) and may
        # load a BC policy, the first one importing torch: it gets longer than the other
        # commands (make soak: 5 s timed out on 9 of 10 fresh controllers, the episode started).
        r = _client(request).post("/episodes", req, timeout=RECORD_TIMEOUT_S)
    except httpx.TimeoutException:
        raise HTTPException(
            502,
            f"the controller did not answer within {RECORD_TIMEOUT_S:.0f} s: the episode may "
            "have started; wait for the robot panel to show the controller idle before "
            "recording again",
        ) from None
    except httpx.HTTPError as e:
        raise _unreachable(request, e) from None
    if r.status_code != 200:
        detail = (
            r.json().get("detail", r.text)
            if r.headers.get("content-type", "").startswith("application/json")
            else r.text
        )
        raise HTTPException(409 if r.status_code == 409 else 502, f"controller: {detail}")
    episode_id = r.json()["episode_id"]
    recording.recording_started(db, user.username, session_id, episode_id, req)
    return {"episode_id": episode_id, "request": req}


def _forward(request: Request, path: str, payload: Any = None) -> Any:
    try:
        r = _client(request).post(path, payload, timeout=2)
    except httpx.HTTPError as e:
        raise _unreachable(request, e) from None
    try:
        out = r.json()
    except ValueError:
        raise HTTPException(502, f"controller: {r.text[:200]}") from None
    if r.status_code != 200:
        raise HTTPException(502, f"controller: {out.get('detail', out)}")
    return out


# The app sends no Referer (Referrer-Policy: no-referrer): its pages name themselves.
PAGE = Field(None, max_length=200, description="the page it was pressed on (path), for the audit")


class EstopIn(BaseModel):
    session_id: int | None = Field(
        None, description="the session whose page sent it (used when no episode is running)"
    )
    page: str | None = PAGE


class ReleaseIn(BaseModel):
    confirm_session_id: int | None = Field(
        None,
        description="the session the e-stop concerns (GET /api/controller/estop/session): "
        "whoever releases confirms which participant is at the robot",
    )
    page: str | None = PAGE


class EstopSession(BaseModel):
    session_id: int
    participant: str | None
    study_id: int
    study: str | None
    trial: str | None = Field(
        description="the trial it was pressed during, e.g. 1.2 (normal:RBF-1)"
    )
    pressed_by: str
    pressed_at: str


class EstopConcern(BaseModel):
    session: EstopSession | None = Field(
        description="the session the engaged e-stop was pressed during (None: none known)"
    )
    describe: str | None = Field(description="that session in words, as the release names it")


def _where_from(request: Request, page: str | None) -> tuple[str | None, str | None]:
    """The client's address and the page (path) the request came from, for the audit."""
    client = request.client.host if request.client else None
    referer = request.headers.get("referer")
    if page is None and referer:
        page = urlsplit(referer).path
    return client, page


# The controller's own answers are relayed as they are: their shape is the controller's.
@router.post(
    "/api/controller/estop",
    tags=["api"],
    response_model=dict[str, Any],
    responses=CONTROLLER_DOWN,
)
def estop(request: Request, db: DbDep, user: UserDep, body: EstopIn | None = None) -> Any:
    out = _forward(request, "/estop")  # first: the robot stops before anything is written
    client, page = _where_from(request, body.page if body else None)
    episode_id = out.get("episode_id") if isinstance(out, dict) else None
    incidents.estop_pressed(
        db, user.username, episode_id, body.session_id if body else None, client, page
    )
    return out


@router.get(
    "/api/controller/estop/session",
    tags=["api"],
    response_model=EstopConcern,
)
def estop_session(db: DbDep, user: UserDep) -> dict[str, Any]:
    """Which session the engaged e-stop concerns: what its release must confirm."""
    label = incidents.concerned(db)
    return {"session": label, "describe": describe_session(label) if label else None}


@router.post(
    "/api/controller/estop/release",
    tags=["api"],
    response_model=dict[str, Any],
    responses=CONTROLLER_DOWN | {409: {"model": ErrorOut}},
)
def estop_release(request: Request, db: DbDep, user: UserDep, body: ReleaseIn | None = None) -> Any:
    """409 unless ``confirm_session_id`` names the session the engaged e-stop concerns (none
    needed while it concerns none, or the controller is not e-stopped)."""
    confirm = body.confirm_session_id if body else None
    try:
        engaged = bool(_client(request).get("/state", timeout=2).json().get("estop"))
    except (httpx.HTTPError, ValueError) as e:
        raise HTTPException(502, f"controller unreachable at {_controller(request)}: {e}") from None
    if engaged:
        incidents.check_release(db, confirm)
    out = _forward(request, "/estop/release")
    client, page = _where_from(request, body.page if body else None)
    incidents.estop_released(db, user.username, client, page, confirm)
    return out


@router.post(
    "/api/controller/stop", tags=["api"], response_model=dict[str, Any], responses=CONTROLLER_DOWN
)
def stop(request: Request, db: DbDep, user: UserDep) -> Any:
    out = _forward(request, "/stop")
    recording.controller_command(db, user.username, "stop")
    return out


@router.get(
    "/api/controller/state",
    tags=["api"],
    response_model=dict[str, Any],
    responses=CONTROLLER_DOWN,
)
def controller_state(request: Request) -> Any:
    try:
        return _client(request).get("/state", timeout=2).json()
    except httpx.HTTPError as e:
        raise _unreachable(request, e) from None


@router.get(
    "/api/controller/live",
    tags=["api"],
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}}},
)
async def controller_live(
    request: Request, db: DbDep, user: UserDep, session_id: int | None = None
) -> StreamingResponse:
    """``session_id``: the session page's stream; the controller out of reach while that
    session runs, and back again (restarted or not), goes into its story (its audit)."""
    client = _client(request)
    if session_id is not None:
        access.require_session(db, user, session_id, "viewer")
    actor = user.username

    async def relay():
        boot: str | None = None
        try:
            if session_id is not None:
                st = await run_in_threadpool(lambda: client.get("/state", timeout=2).json())
                boot = st.get("boot_id") if isinstance(st, dict) else None
                await run_in_threadpool(incidents.controller_reached, db, session_id, boot, actor)
            async with client.stream("/live") as r:
                async for chunk in r.aiter_bytes():
                    if await request.is_disconnected():
                        break
                    yield chunk
        except (httpx.HTTPError, ValueError) as e:
            if session_id is not None:
                await run_in_threadpool(
                    incidents.controller_lost, db, session_id, boot, str(e), actor
                )
            yield f"event: error\ndata: controller unreachable: {e}\n\n".encode()

    return StreamingResponse(relay(), media_type="text/event-stream")


# -- pages ----------------------------------------------------------------------------------


@router.get("/controller", response_class=RedirectResponse, include_in_schema=False)
def controller_page(request: Request, user: UserDep, page: str = "live") -> RedirectResponse:
    """The controller's live (or camera) page, logged in: a one-minute ticket in the link."""
    settings = request.app.state.settings
    ticket = signing.issue_ticket(settings.secret_key, user.id, user.username, user.role)
    path = "/camera" if page == "camera" else "/"
    return RedirectResponse(f"{_controller(request)}{path}?ticket={ticket}", status_code=303)


NEW_STUDY_DEFAULTS: dict[str, Any] = {
    "name": "",
    "kind": "hbf_collection",
    "r_div": "0.5",
    "order_design": "williams",
    "master_seed": "0",
    "natural_trials": "1",
    "evaluation_trials": "1",
    "natural_model": "",
    "guided_model": "",
    "consent_text": "",
    "rating_question": DEFAULT_RATING_QUESTION,
    **{f"rating_anchor_{i}": a for i, a in enumerate(DEFAULT_RATING_ANCHORS, start=1)},
    "questionnaires": [],
}
ANCHOR_FIELDS = tuple(f"rating_anchor_{i}" for i in range(1, len(DEFAULT_RATING_ANCHORS) + 1))
# Which template reads which field: the others are kept at their defaults (and the form hides
# them), so a value typed for another template never changes this one's design.
FIELDS_OF_KIND = {
    "hbf_collection": {"natural_trials"},
    "rbf_interpretation": {"r_div", "rating_question", *ANCHOR_FIELDS},
    "evaluation": {
        "evaluation_trials", "natural_model", "guided_model", "rating_question", *ANCHOR_FIELDS
    },
}  # fmt: skip
# A StudyConfig field's error shown next to the form field that sets it.
CONFIG_FIELD = {"models": "natural_model", "rating_anchors": "rating_anchor_1", "task": "kind"}
# How an error sentence names each field of the form (as its label on the page reads).
FORM_LABELS = {
    "name": "The study's name", "kind": "The template",
    "r_div": "The diversion ratio r_div", "order_design": "The counterbalancing",
    "master_seed": "The master seed", "natural_trials": "The number of natural trials",
    "evaluation_trials": "The number of trials per section",
    "natural_model": "The natural BC model", "guided_model": "The guided BC model",
    "consent_text": "The consent text", "rating_question": "The rating question",
    **{f: f"The label of point {i}" for i, f in enumerate(ANCHOR_FIELDS, start=1)},
    "questionnaires": "The questionnaire",
}  # fmt: skip


def _values_of(study: dict[str, Any]) -> dict[str, Any]:
    """The edit form's values: the study's design as the form's text fields."""
    cfg = study["config"]
    models = cfg.get("models") or {}
    return {
        "name": study["name"], "kind": study["kind"], "r_div": str(cfg["r_div"]),
        "order_design": cfg["order_design"], "master_seed": str(cfg["master_seed"]),
        "natural_trials": str(cfg["natural_trials"]),
        "evaluation_trials": str(cfg["evaluation_trials"]),
        "natural_model": str(models.get("natural", "")),
        "guided_model": str(models.get("guided", "")),
        "consent_text": cfg["consent_text"], "rating_question": cfg["rating_question"],
        **dict(zip(ANCHOR_FIELDS, cfg["rating_anchors"], strict=True)),
        "questionnaires": list(cfg["questionnaires"]),
    }  # fmt: skip


def _study_form(
    request: Request,
    db: DbDep,
    user: UserDep,
    values: dict[str, Any] | None = None,
    errors: dict[str, str] | None = None,
    study: dict[str, Any] | None = None,
    status: int | None = None,
) -> HTMLResponse:
    """The new-study form, or (``study``) the same form prefilled to edit its design."""
    models = access.only_visible(db, user, bc_training.list_models(db), key="study_id")
    return templates.TemplateResponse(
        request,
        "study_new.html",
        {
            "models": [m for m in models if not m.get("archived")],
            "csrf": user.csrf,
            "values": {**NEW_STUDY_DEFAULTS, **(values or {})},
            "errors": errors or {},
            "blocks": list(BLOCKS.values()),
            "study": study,
            "fields_of_kind": {k: sorted(v) for k, v in FIELDS_OF_KIND.items()},
            "r_div_range": (R_DIV_MIN, R_DIV_MAX),
        },
        status_code=status or (422 if errors else 200),
    )


@router.get("/studies/new", response_class=HTMLResponse, include_in_schema=False)
def new_study_form(request: Request, db: DbDep, user: UserDep) -> HTMLResponse:
    return _study_form(request, db, user)


def _parse_number(raw: str, kind: type, what: str, errors: dict[str, str], field: str) -> Any:
    try:
        return kind(raw.strip())
    except ValueError:
        errors[field] = f"“{raw}” is not {what}."
        return None


async def _form_values(request: Request) -> dict[str, Any]:
    form = await request.form()
    values: dict[str, Any] = {}
    for key, default in NEW_STUDY_DEFAULTS.items():
        if isinstance(default, list):
            values[key] = [str(v) for v in form.getlist(key)]
        else:
            got = form.get(key)
            values[key] = got if isinstance(got, str) else ("" if key in ANCHOR_FIELDS else default)
    return values


def _design_from_form(
    values: dict[str, Any], errors: dict[str, str], base: StudyConfig | None = None
) -> StudyConfig | None:
    """The form's design as a StudyConfig over ``base`` (an edited study's own: what the form
    does not show stays as it was), or None with ``errors`` filled in by field.

    Every field is checked in one pass, so the page names every problem at once (an empty
    name does not hide a wrong ratio): a field that cannot be read keeps the base's value while
    the others are validated, and each error is a sentence naming its field and what it allows.
    """
    kind = values["kind"]
    if kind not in FIELDS_OF_KIND:
        errors["kind"] = "Choose one of the templates."
    mine = FIELDS_OF_KIND.get(kind, set())
    name = values["name"].strip()
    if not name:
        errors["name"] = "Give the study a name."
    elif len(name) > 200:
        errors["name"] = f"The study's name is longer than 200 characters ({len(name)})."
    update: dict[str, Any] = {
        "order_design": values["order_design"],
        "questionnaires": values["questionnaires"],
        "consent_text": values["consent_text"].strip(),
    }
    seed = _parse_number(values["master_seed"], int, "a whole number", errors, "master_seed")
    if seed is not None and seed < 0:
        errors["master_seed"] = "The seed must be 0 or more."
    elif seed is not None:
        update["master_seed"] = seed
    for field, parse, what in (
        ("r_div", float, "a number"),
        ("natural_trials", int, "a whole number"),
        ("evaluation_trials", int, "a whole number"),
    ):
        if field in mine:
            number = _parse_number(values[field], parse, what, errors, field)
            if number is not None:
                update[field] = number
    if "rating_question" in mine:
        update["rating_question"] = values["rating_question"]
        labels = [values[f].strip() for f in ANCHOR_FIELDS]
        for f, label in zip(ANCHOR_FIELDS, labels, strict=True):
            if not label:
                errors[f] = "Give this point of the scale a label."
            elif len(label) > 40:
                errors[f] = f"{FORM_LABELS[f]} is longer than 40 characters ({len(label)})."
        update["rating_anchors"] = labels
    picked: dict[str, int] = {}
    if "natural_model" in mine:
        for slot in runner.POLICY_SLOTS:
            raw = values[f"{slot}_model"]
            if raw.strip():
                mid = _parse_number(raw, int, "a model id", errors, f"{slot}_model")
                if mid is not None:
                    picked[slot] = mid
    update["models"] = picked
    start = (base or StudyConfig()).model_dump()
    if "r_div" not in mine and r_div_problem(start["r_div"]) is not None:
        # A template that never reads r_div, saved before its range existed: its value has
        # no effect, and the field is hidden, so it cannot be corrected there.
        start["r_div"] = StudyConfig.model_fields["r_div"].default
    try:
        cfg = StudyConfig.model_validate({**start, **update})
    except ValidationError as e:
        for err in e.errors():
            loc = str(err["loc"][0]) if err.get("loc") else "design"
            field = CONFIG_FIELD.get(loc, loc)
            if loc == "rating_anchors" and any(f in errors for f in ANCHOR_FIELDS):
                continue  # said beside the label it is about, above
            if field not in NEW_STUDY_DEFAULTS:
                # A value the form does not show (an edited study's own): say which.
                message = in_words(err, f"The design's {loc.replace('_', ' ')}")
                errors["design"] = " ".join(x for x in (errors.get("design"), message) if x)
                continue
            errors.setdefault(field, in_words(err, FORM_LABELS.get(field)))
        return None
    return None if errors else cfg


def _form_refusals(
    db: DbDep, values: dict[str, Any], base: StudyConfig | None, study_id: int | None
) -> dict[str, str]:
    """What saving would refuse beyond the form's own checks (a name in use, an evaluation
    study's BC models), by field: asked while other fields are wrong too, so that the page
    shows these beside the rest instead of after they are corrected."""
    out: dict[str, str] = {}
    name = values["name"].strip()
    if name:
        with db.read() as s:
            taken = s.scalar(
                select(Study.id).where(
                    func.lower(Study.name) == name.lower(),
                    Study.id != (study_id if study_id is not None else -1),
                )
            )
        if taken is not None:
            out["name"] = f"A study named “{name}” already exists: choose another."
    kind = values["kind"]
    if kind == "evaluation":
        picked: dict[str, int] = {}
        for slot in runner.POLICY_SLOTS:
            raw = values[f"{slot}_model"].strip()
            if raw.isdigit():
                picked[slot] = int(raw)
        cfg = (base or StudyConfig()).model_copy(update={"models": picked})
        with db.read() as s:
            problems = runner.design_problems(s, kind, cfg, complete=True)
        out.update({f: m for f, m in problems.items() if f in ("natural_model", "guided_model")})
    return out


def _refused_fields(e: runner.DesignInvalid, errors: dict[str, str]) -> None:
    for field, message in e.fields.items():
        errors[field if field in NEW_STUDY_DEFAULTS else "kind"] = message


@router.post("/studies/new", response_class=RedirectResponse, include_in_schema=False)
async def new_study(request: Request, db: DbDep, user: UserDep) -> Response:
    """The form's fields arrive as text and are checked here, so a wrong one comes back next to
    its field with every value kept (not as a page of validation errors). The template's
    protocol is checked before saving: an evaluation study needs both its BC models."""
    values = await _form_values(request)
    errors: dict[str, str] = {}
    cfg = _design_from_form(values, errors)
    if cfg is None:
        refused = await run_in_threadpool(_form_refusals, db, values, None, None)
        return _study_form(request, db, user, values, {**refused, **errors})
    try:
        sid = await run_in_threadpool(
            runner.create_study, db, values["name"].strip(), values["kind"], cfg,
            user.username, user.id, True,
        )  # fmt: skip
    except runner.DesignInvalid as e:
        _refused_fields(e, errors)
        return _study_form(request, db, user, values, errors)
    return RedirectResponse(f"/studies/{sid}", status_code=303)


def _frozen_page(request: Request, user: UserDep, study: dict[str, Any]) -> HTMLResponse:
    return templates.TemplateResponse(
        request, "study_frozen.html", {"study": study, "csrf": user.csrf}
    )


@router.get("/studies/{study_id}/edit", response_class=HTMLResponse, include_in_schema=False)
def edit_study_form(request: Request, study_id: int, db: DbDep, user: UserDep) -> HTMLResponse:
    """The new-study form prefilled with the design, while no session has started; after,
    a page that says the design is frozen and offers a clone instead."""
    access.require(db, user, study_id, "owner")
    study = runner.design(db, study_id)
    if study["frozen"]:
        return _frozen_page(request, user, study)
    problems = {"design": " ".join(study["problems"])} if study["problems"] else {}
    return _study_form(request, db, user, _values_of(study), problems, study=study, status=200)


@router.post("/studies/{study_id}/edit", response_class=RedirectResponse, include_in_schema=False)
async def edit_study(request: Request, study_id: int, db: DbDep, user: UserDep) -> Response:
    await run_in_threadpool(access.require, db, user, study_id, "owner")
    study = await run_in_threadpool(runner.design, db, study_id)
    if study["frozen"]:
        page = _frozen_page(request, user, study)
        page.status_code = 409
        return page
    values = await _form_values(request)
    errors: dict[str, str] = {}
    base = StudyConfig.model_validate(study["config"], context=STORED)
    cfg = _design_from_form(values, errors, base)
    if cfg is None:
        refused = await run_in_threadpool(_form_refusals, db, values, base, study_id)
        errors = {**refused, **errors}
        return _study_form(request, db, user, values, errors, study=study)
    try:
        await run_in_threadpool(
            lambda: runner.update_design(
                db, study_id, user.username, name=values["name"].strip(), kind=values["kind"],
                config=cfg, complete=True,
            )
        )  # fmt: skip
    except runner.DesignInvalid as e:
        _refused_fields(e, errors)
        return _study_form(request, db, user, values, errors, study=study)
    except Conflict:
        # A session started between the page's load and this save.
        page = _frozen_page(request, user, await run_in_threadpool(runner.design, db, study_id))
        page.status_code = 409
        return page
    return RedirectResponse(f"/studies/{study_id}", status_code=303)


@router.post("/studies/{study_id}/clone", response_class=RedirectResponse, include_in_schema=False)
def clone_study_form(study_id: int, db: DbDep, user: UserDep) -> RedirectResponse:
    access.require(db, user, study_id, "viewer")
    new_id = runner.clone_study(db, study_id, user.username, owner_id=user.id)
    # To the copy's design: a clone is made to be changed.
    return RedirectResponse(f"/studies/{new_id}/edit", status_code=303)


@router.post(
    "/studies/{study_id}/archive", response_class=RedirectResponse, include_in_schema=False
)
def archive_study_form(study_id: int, db: DbDep, user: UserDep) -> RedirectResponse:
    access.require(db, user, study_id, "owner")
    runner.set_archived(db, study_id, True, user.username)
    return RedirectResponse(f"/studies/{study_id}", status_code=303)


@router.post(
    "/studies/{study_id}/unarchive", response_class=RedirectResponse, include_in_schema=False
)
def unarchive_study_form(study_id: int, db: DbDep, user: UserDep) -> RedirectResponse:
    access.require(db, user, study_id, "owner")
    runner.set_archived(db, study_id, False, user.username)
    return RedirectResponse(f"/studies/{study_id}", status_code=303)


@router.post(
    "/studies/{study_id}/participants", response_class=RedirectResponse, include_in_schema=False
)
def add_participant_form(
    request: Request,
    study_id: int,
    db: DbDep,
    user: UserDep,
    age_band: str = Form(""),
    gender: str = Form(""),
    robot_experience: str = Form(""),
) -> Response:
    demo = {
        "age_band": age_band.strip() or None,
        "gender": gender.strip() or None,
        "robot_experience": robot_experience.strip() or None,
    }
    access.require(db, user, study_id, "experimenter")
    try:
        # The JSON route's limits, for the form too (its columns hold no more).
        NewParticipant.model_validate(demo)
    except ValidationError as e:
        labels = {"age_band": "The age band", "gender": "Gender",
                  "robot_experience": "Robot experience"}  # fmt: skip
        return error_page(
            request, 422, [in_words(err, labels.get(str(err["loc"][0]))) for err in e.errors()]
        )
    out = runner.add_participant(db, study_id, demo, user.username)
    return RedirectResponse(f"/sessions/{out['session_id']}", status_code=303)


@router.get("/sessions/{session_id}", response_class=HTMLResponse, include_in_schema=False)
def session_page(request: Request, session_id: int, db: DbDep, user: UserDep) -> HTMLResponse:
    access.require_session(db, user, session_id, "viewer")
    view = runner.session_view(db, session_id)
    return templates.TemplateResponse(
        request, "session.html", {"v": view, "consent_version": view["consent_version"]}
    )
