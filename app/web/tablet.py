"""The participant's tablet: paired by a token link, never logged in.

The token allows exactly two things for its own session: asking whether a rating is open
(and its question), and submitting that rating. Nothing about trajectories, other sessions or
other participants can be read with it.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Coroutine
from typing import Annotated, Any

import segno
from fastapi import APIRouter, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.routing import APIRoute
from pydantic import BaseModel, Field

from app.services import access, runner
from app.services import tablet as tablets
from app.services.errors import NotFound
from app.services.ratings import LIKERT_ANCHORS
from app.web.deps import DbDep, UserDep
from app.web.errors import ErrorOut
from app.web.pages import templates


class _TokenFirstRoute(APIRoute):
    """Checks the link's token before FastAPI reads and parses the body: an anonymous client
    with a wrong token costs a digest lookup, not a JSON parse of up to the body limit."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def token_first(request: Request) -> Response:
            token = request.path_params.get("token")
            if token is not None and request.method == "POST":
                try:
                    await run_in_threadpool(tablets.tablet_token, request.app.state.db, token)
                except NotFound as e:
                    return JSONResponse({"detail": str(e)}, status_code=404)
            return await handler(request)

        return token_first


router = APIRouter(tags=["tablet"], route_class=_TokenFirstRoute)
experimenter = APIRouter(tags=["api"])

QUESTION = tablets.QUESTION
ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorOut},
    409: {"model": ErrorOut},
    422: {"model": ErrorOut},
}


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


class TabletAnswerOut(BaseModel):
    """A stored answer: a rating of an episode, or a questionnaire item (no episode)."""

    id: int
    session_id: int
    episode_id: int | None
    item: str
    value: int
    scale_min: int
    scale_max: int
    client_request_id: str | None
    created_at: str | None
    source: str | None
    source_ref: str | None


@router.get("/t/{token}", response_class=HTMLResponse, include_in_schema=False)
def tablet_page(request: Request, token: str, db: DbDep) -> HTMLResponse:
    tablets.tablet_session(db, token)
    return templates.TemplateResponse(
        request, "tablet.html", {"token": token, "anchors": LIKERT_ANCHORS, "question": QUESTION}
    )


@router.get(
    "/api/tablet/{token}/state", response_model=TabletState, responses={404: {"model": ErrorOut}}
)
def tablet_state(token: str, db: DbDep) -> dict[str, Any]:
    return tablets.tablet_state(db, token)


# Both answers carry the stored rating: 201 when this request stored it, 200 for a retry.
@router.post(
    "/api/tablet/{token}/ratings",
    status_code=201,
    response_model=TabletAnswerOut,
    responses={
        200: {"model": TabletAnswerOut, "description": "this answer was already stored (retry)"},
        404: {"model": ErrorOut},
        409: {"model": ErrorOut, "description": "no rating open for this episode"},
    },
)
def tablet_rate(token: str, body: TabletRating, db: DbDep) -> JSONResponse:
    res = tablets.rate(db, token, body.value, body.client_request_id, body.episode_id)
    return JSONResponse(res.rating, status_code=201 if res.created else 200)


@router.post(
    "/api/tablet/{token}/answers",
    status_code=201,
    response_model=TabletAnswerOut,
    responses={
        200: {"model": TabletAnswerOut, "description": "already stored (retry)"},
        404: {"model": ErrorOut},
        409: {"model": ErrorOut},
        422: {"model": ErrorOut},
    },
)
def tablet_answer(token: str, body: TabletAnswer, db: DbDep) -> JSONResponse:
    """One questionnaire item; the questionnaire closes when every item is answered."""
    res = tablets.answer(db, token, body.item, body.value, body.client_request_id)
    return JSONResponse(res.rating, status_code=201 if res.created else 200)


# -- experimenter side --------------------------------------------------------------------------


class OpenRating(BaseModel):
    episode_id: int = Field(strict=True)
    item: str = Field("performance", min_length=1, max_length=80)


class TabletPairing(BaseModel):
    url: str = Field(description="the link the tablet opens")
    token: str
    qr_svg: str = Field(description="the link as a QR code (SVG)")


class TabletsRevoked(BaseModel):
    revoked: int = Field(description="how many live tablet links were revoked")


class QuestionnaireOpened(BaseModel):
    open_questionnaire: list[str]


class RatingOpened(BaseModel):
    open_rating: OpenRating


def _qr_svg(url: str) -> str:
    buf = io.BytesIO()
    segno.make(url, error="m").save(buf, kind="svg", scale=5, xmldecl=False, svgns=True)
    return buf.getvalue().decode()


@experimenter.post(
    "/api/sessions/{session_id}/tablet",
    status_code=201,
    response_model=TabletPairing,
    responses={404: {"model": ErrorOut}},
)
def pair_tablet(request: Request, session_id: int, db: DbDep, user: UserDep) -> dict[str, Any]:
    access.require_session(db, user, session_id, "experimenter")
    token = tablets.pair_tablet(db, session_id, user.username)
    url = str(request.base_url).rstrip("/") + f"/t/{token}"
    return {"url": url, "token": token, "qr_svg": _qr_svg(url)}


@experimenter.delete("/api/sessions/{session_id}/tablet", response_model=TabletsRevoked)
def unpair_tablet(session_id: int, db: DbDep, user: UserDep) -> dict[str, Any]:
    access.require_session(db, user, session_id, "experimenter")
    return {"revoked": tablets.revoke_tablet_tokens(db, session_id, user.username)}


@experimenter.post(
    "/api/sessions/{session_id}/open-questionnaire",
    response_model=QuestionnaireOpened,
    responses=ERRORS,
)
def open_questionnaire(session_id: int, db: DbDep, user: UserDep) -> dict[str, Any]:
    access.require_session(db, user, session_id, "experimenter")
    blocks = runner.open_questionnaire(db, session_id, user.username)
    return {"open_questionnaire": blocks}


@experimenter.post(
    "/api/sessions/{session_id}/open-rating", response_model=RatingOpened, responses=ERRORS
)
def open_rating(session_id: int, body: OpenRating, db: DbDep, user: UserDep) -> dict[str, Any]:
    access.require_session(db, user, session_id, "experimenter")
    runner.open_rating(db, session_id, body.episode_id, body.item, user.username)
    return {"open_rating": body.model_dump()}
