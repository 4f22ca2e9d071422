"""The participant's tablet: token links scoped to one session, and what a token may do.

A token is stored as its sha256 only; it can ask what is open in its own session and answer
that, nothing else. Unknown and revoked tokens are refused alike, so a guess learns nothing
about which tokens once existed.

Showing the link again: a token issued with the server's secret key is the HMAC-SHA256 of a
random per-pairing nonce under that key, and only the nonce is stored beside the hash. The
experimenter's page can so rebuild the live link (and its QR code) after a reload, while a
database dump without the secret key (APP_DATA_DIR/secret_key) still hands out no working
link. Changing the secret key makes the links unshowable (they keep working: the hash is
what is checked); pair again for a shown one.

The tablet's polls record ``last_seen_at`` at most every :data:`SEEN_EVERY_S` seconds: the
experimenter's "connected" indicator costs one small write every few seconds, not per poll.

Changing an answer: the tablet's latest rating may be changed until the experimenter moves
on, i.e. while no experimenter action on the session (a recording, opening the next rating,
a pause, a break, the questionnaire…) was audited after it (:func:`changeable_rating`).
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import re
import secrets
import threading
import time
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.domain.questionnaires import get_block
from app.domain.questionnaires import item as questionnaire_item
from app.domain.session_flow import Action
from app.domain.study import DEFAULT_RATING_QUESTION, STORED, StudyConfig
from app.services import runner
from app.services.errors import Invalid, NotFound, ServiceError
from app.services.ratings import RatingResult, latest_answer, submit_rating
from app.storage import audit
from app.storage.audit import as_utc
from app.storage.db import Database
from app.storage.models import AuditEvent, Rating, Study, StudySession, TabletToken, utcnow

# The question of a study that does not set its own (each study's is StudyConfig.rating_question).
QUESTION = DEFAULT_RATING_QUESTION

UNKNOWN_TOKEN = "unknown or revoked tablet link: ask the experimenter to pair again"
MOVED_ON = (
    "the experimenter has moved on: this answer can no longer be changed "
    "(ask the experimenter to redo the trial)"
)
# A poll refreshes last_seen_at when the stored one is older than this.
SEEN_EVERY_S = 3.0
# The indicator says "connected" while the last poll is at most this old.
CONNECTED_WITHIN_S = 10.0
# Two devices polling one link within this many seconds of now: the session page warns (a
# second tablet or a phone opened the link; answers could come from either).
TWO_DEVICES_WITHIN_S = 15.0
# The devices remembered per link (the most recent ones).
DEVICES_KEPT = 4


def _digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


# -- tokens -------------------------------------------------------------------------------------


def _link_token(secret: str, nonce: str) -> str:
    mac = hmac.new(secret.encode(), b"tablet-link:" + nonce.encode(), hashlib.sha256).digest()
    return base64.urlsafe_b64encode(mac).rstrip(b"=").decode()


def issue_tablet_token(db: Database, session_id: int, actor: str, secret: str | None = None) -> str:
    """A new token; with ``secret`` (the server's key) one :func:`pairing_status` can rebuild."""
    nonce = secrets.token_hex(16) if secret else None
    token = _link_token(secret, nonce) if secret and nonce else secrets.token_urlsafe(24)
    with db.write() as s:
        s.add(
            TabletToken(
                token_sha256=_digest(token),
                session_id=session_id,
                created_by=actor,
                link_nonce=nonce,
            )
        )
        audit.record(s, actor, "tablet_paired", f"session:{session_id}")
    return token


def revoke_tablet_tokens(db: Database, session_id: int, actor: str) -> int:
    with db.write() as s:
        rows = list(
            s.scalars(
                select(TabletToken).where(
                    TabletToken.session_id == session_id, TabletToken.revoked_at.is_(None)
                )
            )
        )
        for r in rows:
            r.revoked_at = utcnow()
        audit.record(s, actor, "tablet_revoked", f"session:{session_id}", {"n": len(rows)})
        return len(rows)


def pair_tablet(db: Database, session_id: int, actor: str, secret: str | None = None) -> str:
    """A new token for the session; the links issued before stop working."""
    with db.read() as s:
        if s.get(StudySession, session_id) is None:
            raise NotFound(f"session {session_id} not found")
    revoke_tablet_tokens(db, session_id, actor)
    return issue_tablet_token(db, session_id, actor, secret)


def _live_token(s: Session, session_id: int) -> TabletToken | None:
    return s.scalar(
        select(TabletToken)
        .where(TabletToken.session_id == session_id, TabletToken.revoked_at.is_(None))
        .order_by(TabletToken.id.desc())
        .limit(1)
    )


def pairing_status(db: Database, session_id: int, secret: str) -> dict[str, Any]:
    """For the experimenter's page: the live link's token (None when there is none or it
    cannot be rebuilt), when the tablet last polled and when it last answered."""
    with db.read() as s:
        if s.get(StudySession, session_id) is None:
            raise NotFound(f"session {session_id} not found")
        row = _live_token(s, session_id)
        if row is None:
            return {
                "paired": False, "token": None, "last_seen_at": None, "answered_at": None,
                "devices": 0,
            }  # fmt: skip
        token = _link_token(secret, row.link_nonce) if row.link_nonce else None
        if token is not None and _digest(token) != row.token_sha256:
            token = None  # issued under another secret key: it works but cannot be shown
        answered = s.scalar(
            select(Rating.created_at)
            .where(
                Rating.session_id == session_id,
                Rating.source_ref == f"tablet_token:{row.id}",
            )
            .order_by(Rating.id.desc())
            .limit(1)
        )
        return {
            "paired": True,
            "token": token,
            "last_seen_at": as_utc(row.last_seen_at) if row.last_seen_at else None,
            "answered_at": as_utc(answered) if answered else None,
            "devices": devices_polling(db, row.id),
        }


def _token_row(s: Session, token: str) -> TabletToken:
    row = s.scalar(select(TabletToken).where(TabletToken.token_sha256 == _digest(token)))
    if row is None or row.revoked_at is not None:
        raise NotFound(UNKNOWN_TOKEN)
    return row


def _seen_due(row: TabletToken) -> bool:
    return (
        row.last_seen_at is None
        or (utcnow() - as_utc(row.last_seen_at)).total_seconds() >= SEEN_EVERY_S
    )


# "Seen" marks waiting to be written, per database, and the one poll writing them. Under load
# the polls would otherwise queue one write each on the database's write lock (behind the
# ratings), each holding a server thread meanwhile; a poll that finds another poll writing
# leaves its mark to that write or the next.
_seen_pending: dict[str, set[int]] = {}
_seen_guard = threading.Lock()
_seen_writer = threading.Lock()


def _mark_seen(db: Database, token_id: int) -> None:
    with _seen_guard:
        _seen_pending.setdefault(db.url, set()).add(token_id)
    if not _seen_writer.acquire(blocking=False):
        return
    try:
        with _seen_guard:
            ids = sorted(_seen_pending.pop(db.url, set()))
        if not ids:
            return
        with db.write() as s:
            s.execute(
                update(TabletToken)
                .where(TabletToken.id.in_(ids))
                .values(last_seen_at=utcnow())
                .execution_options(synchronize_session=False)
            )
    finally:
        _seen_writer.release()


# Which devices polled each link and when, per database (in this process's memory: the
# warning is about now, and a server restart forgets nothing that matters): the tablet page
# sends a random id of its own with each poll (app.web.tablet, header X-Tablet-Device).
_devices: dict[tuple[str, int], dict[str, float]] = {}
_devices_guard = threading.Lock()
_DEVICE_ID = re.compile(r"[A-Za-z0-9_-]{8,64}")


def note_device(db: Database, token_id: int, device: str | None) -> None:
    """A poll of link ``token_id`` from ``device`` (None: a client that sends no id)."""
    if not device or not _DEVICE_ID.fullmatch(device):
        return
    now = time.monotonic()
    with _devices_guard:
        seen = _devices.setdefault((db.url, token_id), {})
        seen[device] = now
        if len(seen) > DEVICES_KEPT:
            for old in sorted(seen, key=seen.__getitem__)[: len(seen) - DEVICES_KEPT]:
                del seen[old]


def devices_polling(db: Database, token_id: int, within_s: float = TWO_DEVICES_WITHIN_S) -> int:
    """How many devices polled link ``token_id`` within the last ``within_s`` seconds."""
    now = time.monotonic()
    with _devices_guard:
        seen = _devices.get((db.url, token_id), {})
        return sum(1 for at in seen.values() if now - at <= within_s)


def tablet_token(db: Database, token: str, seen: bool = False) -> tuple[int, int]:
    """(session id, token row id) of a live tablet token; NotFound for any other.

    ``seen``: a poll; refresh the token's ``last_seen_at`` if it is older than
    :data:`SEEN_EVERY_S` (one conditional write every few seconds, none in between)."""
    with db.read() as s:
        row = _token_row(s, token)
        sid, token_id, due = row.session_id, row.id, seen and _seen_due(row)
    if due:
        _mark_seen(db, token_id)
    return sid, token_id


def tablet_session(db: Database, token: str) -> int:
    """The session a tablet token may rate in; NotFound as :func:`tablet_token`."""
    return tablet_token(db, token)[0]


# -- what the tablet sees and answers -----------------------------------------------------------


def _state(s: Session, session_id: int) -> dict[str, Any]:
    sess = s.get(StudySession, session_id)
    return (sess.state or {}) if sess else {}


def _open_questionnaire(db: Database, session_id: int) -> list[str]:
    with db.read() as s:
        return list(_state(s, session_id).get("open_questionnaire") or [])


def _rating_text(s: Session, session_id: int) -> dict[str, Any]:
    """The study's rating question and its scale's anchors, as the tablet shows them."""
    sess = s.get(StudySession, session_id)
    study = s.get(Study, sess.study_id) if sess else None
    cfg = StudyConfig.model_validate((study.config if study else None) or {}, context=STORED)
    return {"question": cfg.rating_question, "anchors": cfg.anchors_by_value()}


def rating_text(db: Database, session_id: int) -> dict[str, Any]:
    """The study's rating question and anchors, for the tablet page's first render."""
    with db.read() as s:
        return _rating_text(s, session_id)


def _answered_in(s: Session, session_id: int) -> list[str]:
    items = s.scalars(
        select(Rating.item).where(Rating.session_id == session_id, Rating.episode_id.is_(None))
    )
    return sorted(set(items))


def _answers_in(s: Session, session_id: int) -> dict[str, int]:
    """Each questionnaire item's effective (latest) answer: what the tablet shows when the
    participant goes back to an item."""
    rows = s.execute(
        select(Rating.item, Rating.value)
        .where(Rating.session_id == session_id, Rating.episode_id.is_(None))
        .order_by(Rating.id)
    )
    return {item: value for item, value in rows}


def questionnaire_done_in(s: Session, session_id: int, blocks: list[str]) -> bool:
    """Every item of the study's questionnaire ``blocks`` is answered (False without any)."""
    wanted = {it.id for b in blocks for it in get_block(b).items}
    return bool(wanted) and wanted <= set(_answered_in(s, session_id))


def _answered(db: Database, session_id: int) -> list[str]:
    with db.read() as s:
        return _answered_in(s, session_id)


# Audit events that do not move the session on: (re)pairing the tablet.
_NOT_MOVING_ON = ("tablet_paired", "tablet_revoked")
# How far back (in audit events, all targets) the tablet's last answer is looked for: an
# answer further back has certainly been moved on from. Bounds the poll's cost.
_AUDIT_WINDOW = 1000


def _changeable(s: Session, session_id: int) -> Rating | None:
    """The tablet's episode rating that may still be changed, or None.

    Walking the session's audit events back from the newest: events of the tablet itself and
    (re)pairing are passed over; the first other event decides. The tablet's own ``rating``
    of an episode: that answer (its latest row) may be changed. Anything else — an action of
    the experimenter (recording, opening a rating or the questionnaire, pause, break,
    finish…), an experimenter's rating, a questionnaire answer — means the session has
    moved on."""
    last = s.scalar(select(AuditEvent.id).order_by(AuditEvent.id.desc()).limit(1)) or 0
    events = s.execute(
        select(AuditEvent.actor, AuditEvent.action, AuditEvent.details)
        .where(AuditEvent.id > last - _AUDIT_WINDOW, AuditEvent.target == f"session:{session_id}")
        .order_by(AuditEvent.id.desc())
    )
    for actor, action, details in events:
        tablet = actor.startswith("tablet:")
        if action in _NOT_MOVING_ON or (tablet and action != "rating"):
            continue
        if not tablet:
            return None
        rid = (details or {}).get("rating_id")
        r = s.get(Rating, rid) if isinstance(rid, int) else None
        if r is None or r.episode_id is None:
            return None
        return latest_answer(s, session_id, r.episode_id, r.item)
    return None


def changeable_rating(db: Database, session_id: int) -> Rating | None:
    with db.read() as s:
        r = _changeable(s, session_id)
        if r is not None:
            s.expunge(r)
        return r


def _guided_instruction(db: Database, session_id: int) -> str | None:
    """The participant's instruction of the current guided trial, while it waits to be
    recorded (or re-recorded): what the experimenter is told the participant reads."""
    try:
        view = runner.session_view(db, session_id)
    except ServiceError:
        return None  # an imported session has no plan
    step = view["step"]
    trial = step.get("trial") or {}
    if step["kind"] in ("instructions", "record") and str(trial.get("condition", "")).startswith(
        "guided"
    ):
        return str(trial.get("participant_instructions") or "") or None
    return None


def tablet_state(db: Database, token: str, device: str | None = None) -> dict[str, Any]:
    """What the tablet shows now: the open questionnaire, else the open rating, else the
    answer just given (while it may be changed), else the guided trial's instruction, else the
    closing screen once the session is over, else a lock. Each poll counts as "seen".

    One read transaction answers the poll (the guided trial's step aside, which derives the
    session view); the "seen" write, when due, comes after it."""
    guided = False
    with db.read() as s:
        row = _token_row(s, token)
        sid, token_id, due = row.session_id, row.id, _seen_due(row)
        note_device(db, token_id, device)
        out = _state_in(s, sid)
        if out is None:
            sess = s.get(StudySession, sid)
            # Only HBF collection has guided trials: other studies skip deriving the step.
            study = s.get(Study, sess.study_id) if sess else None
            guided = study is not None and study.kind == "hbf_collection"
    if due:
        _mark_seen(db, token_id)
    if out is not None:
        return out
    instruction = _guided_instruction(db, sid) if guided else None
    return {"open": False, "instruction": instruction} if instruction else {"open": False}


def _state_in(s: Session, sid: int) -> dict[str, Any] | None:
    """:func:`tablet_state` in the poll's transaction; None: locked, or a guided trial's
    instruction (which the caller derives outside it)."""
    st = _state(s, sid)
    blocks = list(st.get("open_questionnaire") or [])
    if blocks:
        answers = _answers_in(s, sid)
        return {
            "open": True,
            "questionnaire": [get_block(b).to_dict() for b in blocks],
            "answered": sorted(answers),
            "answers": answers,
        }
    open_ = st.get("open_rating")
    if open_:
        return {
            "open": True,
            "episode_id": open_["episode_id"],
            "item": open_.get("item", "performance"),
            **_rating_text(s, sid),
        }
    ch = _changeable(s, sid)
    if ch is not None and ch.episode_id is not None:
        return {
            "open": False,
            "episode_id": ch.episode_id,
            "item": ch.item,
            **_rating_text(s, sid),
            "answer": {"value": ch.value, "rating_id": ch.id, "changeable": True},
        }
    sess = s.get(StudySession, sid)
    status = sess.status if sess else None
    study = s.get(Study, sess.study_id) if sess else None
    consented = sess is not None and sess.consented_at is not None
    consent_text = StudyConfig.model_validate(
        (study.config if study else None) or {}, context=STORED
    ).consent_text
    if status in ("completed", "ended_early"):
        return {"open": False, "finished": True}
    planned = list(((study.config if study else None) or {}).get("questionnaires") or [])
    if planned and questionnaire_done_in(s, sid, planned):
        # The last item answered: a done screen until the experimenter closes the session.
        return {"open": False, "questionnaire_done": True}
    if not consented and consent_text:
        # Before consent the participant reads the study's consent text on the tablet
        # while the experimenter goes through it; consent itself is recorded at the desk.
        return {"open": False, "consent": consent_text}
    return None


def rate(
    db: Database,
    token: str,
    value: int,
    client_request_id: str,
    episode_id: int,
    checked: tuple[int, int] | None = None,
) -> RatingResult:
    """The tablet's rating of ``episode_id``; closes the open rating so the tablet locks.

    While the experimenter has not moved on (:func:`_changeable`), a new answer to the rating
    just given changes it: a new row superseding the earlier one. ``checked``: (session id,
    token row id) of ``token`` as :func:`tablet_token` answered just before (the web layer
    checks the token before it parses the body), so it is not looked up twice.

    What decides how the answer is stored is read in one transaction, then stored in one."""
    with db.read() as s:
        if checked is None:
            row = _token_row(s, token)
            checked = (row.session_id, row.id)
        sid, token_id = checked
        open_ = _state(s, sid).get("open_rating")
        item = (open_ or {}).get("item", "performance")
        is_open = open_["episode_id"] == episode_id if open_ else False
        change = None if is_open else _changeable(s, sid)
        if change is not None and change.episode_id == episode_id:
            item = change.item
        else:
            change = None
        answered = not is_open and latest_answer(s, sid, episode_id, item) is not None
    # Not open (any more) and not changeable: only a retry of a stored answer is answered.
    return submit_rating(
        db,
        sid,
        value,
        client_request_id,
        episode_id,
        item,
        actor=f"tablet:{token_id}",
        only_existing=not is_open and change is None,
        close_open_rating=is_open,
        source="tablet",
        source_ref=f"tablet_token:{token_id}",
        allow_change=change is not None,
        refused=MOVED_ON
        if answered
        else "no rating is open for this episode: wait for the experimenter",
    )


def answer(db: Database, token: str, item: str, value: int, client_request_id: str) -> RatingResult:
    """One questionnaire item; the questionnaire closes when every item is answered."""
    sid, token_id = tablet_token(db, token)
    try:
        block, _ = questionnaire_item(item)
    except ValueError as e:
        raise Invalid(str(e)) from None
    open_blocks = _open_questionnaire(db, sid)
    res = submit_rating(
        db,
        sid,
        value,
        client_request_id,
        None,
        item,
        actor=f"tablet:{token_id}",
        only_existing=block.id not in open_blocks,
        # While its block is open, an item answered again is changed (a superseding row).
        allow_change=block.id in open_blocks,
        scale=(block.scale_min, block.scale_max),
        source="tablet",
        source_ref=f"tablet_token:{token_id}",
    )
    wanted = {it.id for b in open_blocks for it in get_block(b).items}
    if wanted and wanted <= set(_answered(db, sid)):
        # Every item answered: the questionnaire closes and the tablet locks again.
        with db.write() as s:
            runner.apply_in(s, sid, Action("close_questionnaire"), f"tablet:{token_id}")
    return res
