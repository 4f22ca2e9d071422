"""The participant's tablet: paired by a token link, never logged in.

The token allows exactly two things for its own session: asking what the tablet shows now
(an open rating and its question, the answer just given while it may be changed, a guided
trial's instruction, the questionnaire, the closing screen), and submitting answers. Nothing
about trajectories, other sessions or other participants can be read with it.

The experimenter's page reads the live link again (``GET /api/sessions/{id}/tablet``: see
app.services.tablet for how it is rebuilt from the secret key) with a connected indicator fed
by the tablet's polls.
"""

from __future__ import annotations

import functools
import io
from collections.abc import Callable, Coroutine
from typing import Annotated, Any

import segno
from fastapi import APIRouter, Header, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.routing import APIRoute
from pydantic import BaseModel, Field

from app.config import is_loopback_url
from app.services import access, runner
from app.services import tablet as tablets
from app.services.errors import NotFound
from app.storage.models import utcnow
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
                    # Kept for the route, which need not look the token up again.
                    request.state.tablet = await run_in_threadpool(
                        tablets.tablet_token, request.app.state.db, token
                    )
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
    # Their effective answers, by item id: shown selected when the participant goes back.
    answers: dict[str, int] = Field(default_factory=dict)
    # Every item of the study's questionnaire is answered: the tablet's done screen.
    questionnaire_done: bool = False
    # The answer just given (open is False): shown with a way to change it until the
    # experimenter moves on.
    answer: dict[str, Any] | None = None
    # The instruction of the current guided trial, for the participant to read.
    instruction: str | None = None
    # The session is over: the tablet shows its closing screen.
    finished: bool = False
    # Before consent: the study's consent text, for the participant to read.
    consent: str | None = None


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
    supersedes_id: int | None = Field(None, description="the earlier answer this one changed")
    superseded_by: int | None = None


@router.get("/t/{token}", response_class=HTMLResponse, include_in_schema=False)
def tablet_page(request: Request, token: str, db: DbDep) -> HTMLResponse:
    # Rendered with the study's own question and labels: the page shows them before its
    # first poll, and a participant's browser may keep it.
    text = tablets.rating_text(db, tablets.tablet_session(db, token))
    return templates.TemplateResponse(request, "tablet.html", {"token": token, **text})


# The tablet page's own random id (static/tablet.js), so that two devices on one link show.
DeviceHeader = Annotated[
    str | None,
    Header(
        alias="X-Tablet-Device",
        description="a random id the tablet page keeps for itself (8-64 of A-Z a-z 0-9 _ -; "
        "another value is ignored, never refused: the poll must not fail for it)",
    ),
]


@router.get(
    "/api/tablet/{token}/state", response_model=TabletState, responses={404: {"model": ErrorOut}}
)
def tablet_state(token: str, db: DbDep, device: DeviceHeader = None) -> dict[str, Any]:
    return tablets.tablet_state(db, token, device)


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
def tablet_rate(request: Request, token: str, body: TabletRating, db: DbDep) -> JSONResponse:
    checked = getattr(request.state, "tablet", None)
    res = tablets.rate(db, token, body.value, body.client_request_id, body.episode_id, checked)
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
    loopback: bool = Field(
        False, description="the link names this machine's loopback address: no tablet can open it"
    )


class TabletStatus(BaseModel):
    paired: bool = Field(description="a live tablet link exists for this session")
    url: str | None = Field(None, description="the live link (None: unpaired, or not showable)")
    qr_svg: str | None = None
    loopback: bool = Field(False, description="the live link names a loopback address")
    last_seen_at: str | None = Field(None, description="the tablet's last poll (UTC)")
    seen_ago_s: float | None = Field(None, description="seconds since that poll")
    connected: bool = Field(False, description="it polled within the last few seconds")
    answered_at: str | None = Field(None, description="its latest answer (UTC)")
    devices: int = Field(
        0, description="devices that polled the link in the last few seconds (by the page's id)"
    )
    two_devices: bool = Field(False, description="more than one device is using the link now")
    indicator: str = Field(description="the indicator's words, as the session page shows them")


class TabletsRevoked(BaseModel):
    revoked: int = Field(description="how many live tablet links were revoked")


class QuestionnaireOpened(BaseModel):
    open_questionnaire: list[str]


class RatingOpened(BaseModel):
    open_rating: OpenRating


# The session page asks for the link's status every 1.5 s: the same link's QR code (pure
# Python, holding the interpreter lock for milliseconds) is drawn once, not on every ask.
@functools.lru_cache(maxsize=256)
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
    token = tablets.pair_tablet(db, session_id, user.username, _secret(request))
    url = _link(request, token)
    return {"url": url, "token": token, "qr_svg": _qr_svg(url), "loopback": is_loopback_url(url)}


def _secret(request: Request) -> str:
    return str(request.app.state.settings.secret_key)


def _link(request: Request, token: str) -> str:
    """The tablet's link: on APP_PUBLIC_URL when set (the address the lab network reaches this
    server at), else on the address the experimenter's browser used."""
    base = request.app.state.settings.public_url or str(request.base_url).rstrip("/")
    return f"{base}/t/{token}"


TWO_DEVICES = "two devices are using this tablet link"


def _ago(seconds: float) -> str:
    s = int(seconds)
    return f"{s} s ago" if s < 120 else f"{s // 60} min ago"


@experimenter.get(
    "/api/sessions/{session_id}/tablet",
    response_model=TabletStatus,
    responses={404: {"model": ErrorOut}},
)
def tablet_status(request: Request, session_id: int, db: DbDep, user: UserDep) -> dict[str, Any]:
    """The live link and QR code again (after a reload), and whether the tablet is there."""
    access.require_session(db, user, session_id, "experimenter")
    st = tablets.pairing_status(db, session_id, _secret(request))
    if not st["paired"]:
        return {"paired": False, "indicator": "no tablet paired"}
    now = utcnow()
    seen, answered = st["last_seen_at"], st["answered_at"]
    ago = (now - seen).total_seconds() if seen else None
    connected = ago is not None and ago <= tablets.CONNECTED_WITHIN_S
    if ago is None:
        words = "paired, not connected yet (open the link on the tablet)"
    elif connected:
        words = "tablet connected"
    else:
        words = f"tablet last seen {_ago(ago)}"
    if answered is not None:
        words += f" · answered {_ago((now - answered).total_seconds())}"
    two = st["devices"] > 1
    if two:
        words += (
            f" · {TWO_DEVICES} (pair again and open the new link on the participant's tablet only)"
        )
    url = _link(request, st["token"]) if st["token"] else None
    if url is None:
        words += " · this link cannot be shown again: pair again for a new one"
    return {
        "paired": True,
        "url": url,
        "qr_svg": _qr_svg(url) if url else None,
        "loopback": is_loopback_url(url) if url else False,
        "last_seen_at": seen.isoformat() if seen else None,
        "seen_ago_s": round(ago, 1) if ago is not None else None,
        "connected": connected,
        "answered_at": answered.isoformat() if answered else None,
        "devices": st["devices"],
        "two_devices": two,
        "indicator": words,
    }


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
