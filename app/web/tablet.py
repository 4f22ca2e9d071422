"""The participant's tablet: paired by a token link, never logged in.

The token allows exactly two things for its own session: asking whether a rating is open
(and its question), and submitting that rating. Nothing about trajectories, other sessions or
other participants can be read with it.
"""

from __future__ import annotations

import io
from typing import Annotated

import segno
from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import HTMLResponse, JSONResponse
from pydantic import BaseModel, Field
from sqlalchemy import select

from app.domain.questionnaires import get_block
from app.domain.questionnaires import item as questionnaire_item
from app.domain.session_flow import Action
from app.services import runner
from app.services.ratings import LIKERT_ANCHORS, submit_rating
from app.storage.models import Rating, StudySession
from app.web import auth
from app.web.deps import get_db
from app.web.errors import ErrorOut
from app.web.pages import templates

router = APIRouter(tags=["tablet"])
experimenter = APIRouter(tags=["api"])

QUESTION = "How well did the robot perform the fist bump?"


class TabletState(BaseModel):
    open: bool
    episode_id: int | None = None
    item: str | None = None
    question: str | None = None
    anchors: dict[int, str] = Field(default_factory=dict)
    # End-of-session questionnaire: the blocks open now and the item ids already answered.
    questionnaire: list[dict] | None = None
    answered: list[str] = Field(default_factory=list)


class TabletAnswer(BaseModel):
    item: str = Field(min_length=3, max_length=80)
    value: int = Field(strict=True)
    client_request_id: str = Field(min_length=8, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")


LikertValue = Annotated[int, Field(strict=True, ge=1, le=5)]


class TabletRating(BaseModel):
    value: LikertValue
    client_request_id: str = Field(min_length=8, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    episode_id: int = Field(strict=True)


def _open_rating(db, session_id: int) -> dict | None:
    with db.read() as s:
        sess = s.get(StudySession, session_id)
        return (sess.state or {}).get("open_rating") if sess else None


def _open_questionnaire(db, session_id: int) -> list[str]:
    with db.read() as s:
        sess = s.get(StudySession, session_id)
        return list((sess.state or {}).get("open_questionnaire") or []) if sess else []


def _answered(db, session_id: int) -> list[str]:
    with db.read() as s:
        return sorted(
            s.scalars(
                select(Rating.item).where(
                    Rating.session_id == session_id, Rating.episode_id.is_(None)
                )
            )
        )


def tablet_token_session(request: Request, token: str) -> int:
    return auth.tablet_session(get_db(request), token)


@router.get("/t/{token}", response_class=HTMLResponse, include_in_schema=False)
def tablet_page(request: Request, token: str) -> HTMLResponse:
    tablet_token_session(request, token)
    return templates.TemplateResponse(
        request, "tablet.html", {"token": token, "anchors": LIKERT_ANCHORS, "question": QUESTION}
    )


@router.get(
    "/api/tablet/{token}/state", response_model=TabletState, responses={404: {"model": ErrorOut}}
)
def tablet_state(request: Request, token: str) -> dict:
    sid = tablet_token_session(request, token)
    db = get_db(request)
    open_ = _open_rating(db, sid)
    blocks = _open_questionnaire(db, sid)
    if blocks:
        return {
            "open": True,
            "questionnaire": [get_block(b).to_dict() for b in blocks],
            "answered": _answered(db, sid),
        }
    if not open_:
        return {"open": False}
    return {
        "open": True,
        "episode_id": open_["episode_id"],
        "item": open_.get("item", "performance"),
        "question": QUESTION,
        "anchors": LIKERT_ANCHORS,
    }


@router.post(
    "/api/tablet/{token}/ratings",
    status_code=201,
    responses={
        200: {"description": "this answer was already stored (retry)"},
        404: {"model": ErrorOut},
        409: {"model": ErrorOut, "description": "no rating open for this episode"},
    },
)
def tablet_rate(request: Request, token: str, body: TabletRating):
    db = get_db(request)
    sid, token_id = auth.tablet_token(db, token)
    open_ = _open_rating(db, sid)
    item = (open_ or {}).get("item", "performance")
    is_open = bool(open_) and open_["episode_id"] == body.episode_id
    # Not open (any more): only a retry of an answer stored before it closed is answered.
    res = submit_rating(
        db,
        sid,
        body.value,
        body.client_request_id,
        body.episode_id,
        item,
        actor=f"tablet:{token_id}",
        only_existing=not is_open,
        close_open_rating=is_open,
        source="tablet",
        source_ref=f"tablet_token:{token_id}",
    )
    return JSONResponse(res.rating, status_code=201 if res.created else 200)


@router.post(
    "/api/tablet/{token}/answers",
    status_code=201,
    responses={
        200: {"description": "already stored (retry)"},
        404: {"model": ErrorOut},
        409: {"model": ErrorOut},
        422: {"model": ErrorOut},
    },
)
def tablet_answer(request: Request, token: str, body: TabletAnswer):
    """One questionnaire item; the questionnaire closes when every item is answered."""
    db = get_db(request)
    sid, token_id = auth.tablet_token(db, token)
    try:
        block, _ = questionnaire_item(body.item)
    except ValueError as e:
        raise HTTPException(422, str(e)) from None
    open_blocks = _open_questionnaire(db, sid)
    res = submit_rating(
        db,
        sid,
        body.value,
        body.client_request_id,
        None,
        body.item,
        actor=f"tablet:{token_id}",
        only_existing=block.id not in open_blocks,
        scale=(block.scale_min, block.scale_max),
        source="tablet",
        source_ref=f"tablet_token:{token_id}",
    )
    wanted = {it.id for b in open_blocks for it in get_block(b).items}
    if wanted and wanted <= set(_answered(db, sid)):
        # Every item answered: the questionnaire closes and the tablet locks again.
        with db.write() as s:
            runner.apply_in(s, sid, Action("close_questionnaire"), f"tablet:{token_id}")
    return JSONResponse(res.rating, status_code=201 if res.created else 200)


# -- experimenter side --------------------------------------------------------------------------


class OpenRating(BaseModel):
    episode_id: int = Field(strict=True)
    item: str = Field("performance", min_length=1, max_length=80)


def _qr_svg(url: str) -> str:
    buf = io.BytesIO()
    segno.make(url, error="m").save(buf, kind="svg", scale=5, xmldecl=False, svgns=True)
    return buf.getvalue().decode()


@experimenter.post("/api/sessions/{session_id}/tablet", status_code=201)
def pair_tablet(request: Request, session_id: int, user=Depends(auth.require_user)) -> dict:
    db = get_db(request)
    with db.read() as s:
        if s.get(StudySession, session_id) is None:
            raise HTTPException(404, f"session {session_id} not found")
    auth.revoke_tablet_tokens(db, session_id, user.username)
    token = auth.issue_tablet_token(db, session_id, user.username)
    url = str(request.base_url).rstrip("/") + f"/t/{token}"
    return {"url": url, "token": token, "qr_svg": _qr_svg(url)}


@experimenter.delete("/api/sessions/{session_id}/tablet")
def unpair_tablet(request: Request, session_id: int, user=Depends(auth.require_user)) -> dict:
    return {"revoked": auth.revoke_tablet_tokens(get_db(request), session_id, user.username)}


@experimenter.post(
    "/api/sessions/{session_id}/open-questionnaire",
    responses={404: {"model": ErrorOut}, 409: {"model": ErrorOut}, 422: {"model": ErrorOut}},
)
def open_questionnaire(request: Request, session_id: int, user=Depends(auth.require_user)) -> dict:
    blocks = runner.open_questionnaire(get_db(request), session_id, user.username)
    return {"open_questionnaire": blocks}


@experimenter.post(
    "/api/sessions/{session_id}/open-rating",
    responses={404: {"model": ErrorOut}, 409: {"model": ErrorOut}, 422: {"model": ErrorOut}},
)
def open_rating(
    request: Request, session_id: int, body: OpenRating, user=Depends(auth.require_user)
) -> dict:
    runner.open_rating(get_db(request), session_id, body.episode_id, body.item, user.username)
    return {"open_rating": body.model_dump()}
