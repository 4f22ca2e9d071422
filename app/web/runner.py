"""The study runner: studies from templates, participants, the session runner and the
controller's live view and emergency stop (proxied, so the browser talks to one origin)."""

from __future__ import annotations

from typing import Literal

import httpx
from fastapi import APIRouter, Depends, Form, HTTPException, Request
from fastapi.responses import HTMLResponse, RedirectResponse, StreamingResponse
from pydantic import BaseModel, Field
from sqlalchemy import select

from app.domain import session_flow as flow
from app.domain.study import StudyConfig
from app.services import runner
from app.storage import audit
from app.storage.models import BCModel, Episode, Participant, Study
from app.web import auth
from app.web.deps import get_db
from app.web.errors import ErrorOut
from app.web.pages import templates

router = APIRouter()
ERRORS = {404: {"model": ErrorOut}, 409: {"model": ErrorOut}, 422: {"model": ErrorOut}}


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


@router.post("/api/studies", status_code=201, tags=["api"], responses=ERRORS)
def create_study(request: Request, body: NewStudy, user=Depends(auth.require_user)) -> dict:
    sid = runner.create_study(get_db(request), body.name, body.kind, body.config, user.username)
    return {"id": sid}


@router.get("/api/studies/{study_id}/overview", tags=["api"], responses=ERRORS)
def overview(request: Request, study_id: int) -> dict:
    return runner.study_overview(get_db(request), study_id)


@router.post(
    "/api/studies/{study_id}/participants", status_code=201, tags=["api"], responses=ERRORS
)
def add_participant(
    request: Request, study_id: int, body: NewParticipant, user=Depends(auth.require_user)
) -> dict:
    return runner.add_participant(get_db(request), study_id, body.model_dump(), user.username)


def _exclude(request: Request, model, row_id: int, reason: str, actor: str) -> dict:
    """Exclusion keeps the data (visible, flagged with the reason) out of training and stats."""
    name = model.__tablename__
    with get_db(request).write() as s:
        row = s.get(model, row_id)
        if row is None:
            raise HTTPException(404, f"{name} {row_id} not found")
        row.excluded, row.excluded_reason = True, reason
        audit.record(s, actor, f"{name}_excluded", f"{name}:{row_id}", {"reason": reason})
    return {"id": row_id, "excluded": True, "reason": reason}


def _include(request: Request, model, row_id: int, actor: str) -> dict:
    """Undo an exclusion; the reason it had stays in the audit trail."""
    name = model.__tablename__
    with get_db(request).write() as s:
        row = s.get(model, row_id)
        if row is None:
            raise HTTPException(404, f"{name} {row_id} not found")
        if not row.excluded:
            raise HTTPException(409, f"{name} {row_id} is not excluded")
        if name == "episode" and (row.excluded_reason or "").startswith("redo:"):
            raise HTTPException(
                409, f"episode {row_id} was replaced by a redo: its trial has a newer episode"
            )
        was = row.excluded_reason
        row.excluded, row.excluded_reason = False, None
        audit.record(s, actor, f"{name}_included", f"{name}:{row_id}", {"was": was})
    return {"id": row_id, "excluded": False, "reason": None}


@router.delete("/api/participants/{participant_id}/exclude", tags=["api"], responses=ERRORS)
def include_participant(
    request: Request, participant_id: int, user=Depends(auth.require_user)
) -> dict:
    return _include(request, Participant, participant_id, user.username)


@router.delete("/api/episodes/{episode_id}/exclude", tags=["api"], responses=ERRORS)
def include_episode(request: Request, episode_id: int, user=Depends(auth.require_user)) -> dict:
    return _include(request, Episode, episode_id, user.username)


@router.post("/api/participants/{participant_id}/exclude", tags=["api"], responses=ERRORS)
def exclude_participant(
    request: Request, participant_id: int, body: Exclusion, user=Depends(auth.require_user)
) -> dict:
    return _exclude(request, Participant, participant_id, body.reason, user.username)


@router.post("/api/episodes/{episode_id}/exclude", tags=["api"], responses=ERRORS)
def exclude_episode(
    request: Request, episode_id: int, body: Exclusion, user=Depends(auth.require_user)
) -> dict:
    return _exclude(request, Episode, episode_id, body.reason, user.username)


@router.get("/api/sessions/{session_id}", tags=["api"], responses=ERRORS)
def session_state(request: Request, session_id: int) -> dict:
    return runner.session_view(get_db(request), session_id)


@router.post("/api/sessions/{session_id}/actions", tags=["api"], responses=ERRORS)
def session_action(
    request: Request, session_id: int, body: ActionIn, user=Depends(auth.require_user)
) -> dict:
    action = flow.Action(
        kind=body.kind,  # type: ignore[arg-type]
        trial=tuple(body.trial) if body.trial else None,
        episode_id=body.episode_id,
        reason=body.reason,
        consent_version=body.consent_version,
        section_position=body.section_position,
    )
    return runner.act(get_db(request), session_id, action, user.username)


def _controller(request: Request) -> str:
    return request.app.state.settings.controller_url.rstrip("/")


def _replay_episode(request: Request) -> int | None:
    """The simulator replays a recorded Wizard-of-Oz run as the wizard's hand and the
    participant's pose; the first published one unless the session chose another."""
    with get_db(request).read() as s:
        rows = s.execute(
            select(Episode.id, Episode.flags)
            .join(Study, Study.id == Episode.study_id)
            .where(Study.source.is_not(None), Episode.excluded.is_(False))
            .order_by(Episode.id)
        ).all()
    return next((eid for eid, flags in rows if "frozen_pose" not in (flags or [])), None)


@router.post(
    "/api/sessions/{session_id}/record", tags=["api"], responses=ERRORS | {502: {"model": ErrorOut}}
)
def record(request: Request, session_id: int, user=Depends(auth.require_user)) -> dict:
    db = get_db(request)
    req = runner.recording_request(db, session_id, _replay_episode(request))
    try:
        r = httpx.post(f"{_controller(request)}/episodes", json=req, timeout=5)
    except httpx.HTTPError as e:
        raise HTTPException(502, f"controller unreachable at {_controller(request)}: {e}") from None
    if r.status_code != 200:
        detail = (
            r.json().get("detail", r.text)
            if r.headers.get("content-type", "").startswith("application/json")
            else r.text
        )
        raise HTTPException(409 if r.status_code == 409 else 502, f"controller: {detail}")
    with db.write() as s:
        audit.record(
            s,
            user.username,
            "recording_started",
            f"session:{session_id}",
            {"episode_id": r.json()["episode_id"], **req},
        )
    return {"episode_id": r.json()["episode_id"], "request": req}


def _forward(request: Request, path: str) -> dict:
    try:
        r = httpx.post(f"{_controller(request)}{path}", timeout=2)
        return r.json()
    except httpx.HTTPError as e:
        raise HTTPException(502, f"controller unreachable at {_controller(request)}: {e}") from None


@router.post("/api/controller/estop", tags=["api"], responses={502: {"model": ErrorOut}})
def estop(request: Request, user=Depends(auth.require_user)) -> dict:
    out = _forward(request, "/estop")
    with get_db(request).write() as s:
        audit.record(s, user.username, "estop", None)
    return out


@router.post("/api/controller/estop/release", tags=["api"], responses={502: {"model": ErrorOut}})
def estop_release(request: Request, user=Depends(auth.require_user)) -> dict:
    out = _forward(request, "/estop/release")
    with get_db(request).write() as s:
        audit.record(s, user.username, "estop_release", None)
    return out


@router.post("/api/controller/stop", tags=["api"], responses={502: {"model": ErrorOut}})
def stop(request: Request, user=Depends(auth.require_user)) -> dict:
    out = _forward(request, "/stop")
    with get_db(request).write() as s:
        audit.record(s, user.username, "stop", None)
    return out


@router.get("/api/controller/state", tags=["api"], responses={502: {"model": ErrorOut}})
def controller_state(request: Request) -> dict:
    try:
        return httpx.get(f"{_controller(request)}/state", timeout=2).json()
    except httpx.HTTPError as e:
        raise HTTPException(502, f"controller unreachable at {_controller(request)}: {e}") from None


@router.get("/api/controller/live", tags=["api"], response_class=StreamingResponse)
async def controller_live(request: Request) -> StreamingResponse:
    url = f"{_controller(request)}/live"

    async def relay():
        try:
            async with httpx.AsyncClient(timeout=None) as client, client.stream("GET", url) as r:
                async for chunk in r.aiter_bytes():
                    if await request.is_disconnected():
                        break
                    yield chunk
        except httpx.HTTPError as e:
            yield f"event: error\ndata: controller unreachable: {e}\n\n".encode()

    return StreamingResponse(relay(), media_type="text/event-stream")


# -- pages ----------------------------------------------------------------------------------


@router.get("/studies/new", response_class=HTMLResponse, include_in_schema=False)
def new_study_form(request: Request) -> HTMLResponse:
    with get_db(request).read() as s:
        models = list(s.scalars(select(BCModel).order_by(BCModel.id)))
    return templates.TemplateResponse(
        request, "study_new.html", {"models": models, "csrf": request.state.user.csrf}
    )


@router.post("/studies/new", include_in_schema=False)
def new_study(
    request: Request,
    name: str = Form(...),
    kind: str = Form(...),
    r_div: float = Form(0.5),
    order_design: str = Form("williams"),
    master_seed: int = Form(0),
    natural_trials: int = Form(1),
    natural_model: int | None = Form(None),
    guided_model: int | None = Form(None),
    user=Depends(auth.require_user),
):
    models = {k: v for k, v in (("natural", natural_model), ("guided", guided_model)) if v}
    try:
        cfg = StudyConfig(
            r_div=r_div,
            order_design=order_design,  # type: ignore[arg-type]
            master_seed=master_seed,
            natural_trials=natural_trials,
            models=models,
        )
        sid = runner.create_study(get_db(request), name, kind, cfg, user.username)
    except ValueError as e:
        raise HTTPException(422, str(e).splitlines()[0]) from None
    return RedirectResponse(f"/studies/{sid}", status_code=303)


@router.post("/studies/{study_id}/participants", include_in_schema=False)
def add_participant_form(
    request: Request,
    study_id: int,
    age_band: str = Form(""),
    gender: str = Form(""),
    robot_experience: str = Form(""),
    user=Depends(auth.require_user),
):
    demo = {
        "age_band": age_band or None,
        "gender": gender or None,
        "robot_experience": robot_experience or None,
    }
    out = runner.add_participant(get_db(request), study_id, demo, user.username)
    return RedirectResponse(f"/sessions/{out['session_id']}", status_code=303)


@router.get("/sessions/{session_id}", response_class=HTMLResponse, include_in_schema=False)
def session_page(request: Request, session_id: int) -> HTMLResponse:
    view = runner.session_view(get_db(request), session_id)
    return templates.TemplateResponse(
        request, "session.html", {"v": view, "consent_version": runner.CONSENT_VERSION}
    )
