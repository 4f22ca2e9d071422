"""The participant's tablet: token links scoped to one session, and what a token may do.

A token is random, shown once and stored as its sha256 only; it can ask what is open in its
own session and answer that, nothing else. Unknown and revoked tokens are refused alike, so a
guess learns nothing about which tokens once existed.
"""

from __future__ import annotations

import hashlib
import secrets
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.domain.questionnaires import get_block
from app.domain.questionnaires import item as questionnaire_item
from app.domain.session_flow import Action
from app.services import runner
from app.services.errors import Invalid, NotFound
from app.services.ratings import LIKERT_ANCHORS, RatingResult, submit_rating
from app.storage import audit
from app.storage.db import Database
from app.storage.models import Rating, StudySession, TabletToken, utcnow

QUESTION = "How well did the robot perform the fist bump?"

UNKNOWN_TOKEN = "unknown or revoked tablet link: ask the experimenter to pair again"


def _digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


# -- tokens -------------------------------------------------------------------------------------


def issue_tablet_token(db: Database, session_id: int, actor: str) -> str:
    token = secrets.token_urlsafe(24)
    with db.write() as s:
        s.add(TabletToken(token_sha256=_digest(token), session_id=session_id, created_by=actor))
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


def pair_tablet(db: Database, session_id: int, actor: str) -> str:
    """A new token for the session; the links issued before stop working."""
    with db.read() as s:
        if s.get(StudySession, session_id) is None:
            raise NotFound(f"session {session_id} not found")
    revoke_tablet_tokens(db, session_id, actor)
    return issue_tablet_token(db, session_id, actor)


def tablet_token(db: Database, token: str) -> tuple[int, int]:
    """(session id, token row id) of a live tablet token; NotFound for any other."""
    with db.read() as s:
        row = s.scalar(select(TabletToken).where(TabletToken.token_sha256 == _digest(token)))
    if row is None or row.revoked_at is not None:
        raise NotFound(UNKNOWN_TOKEN)
    return row.session_id, row.id


def tablet_session(db: Database, token: str) -> int:
    """The session a tablet token may rate in; NotFound as :func:`tablet_token`."""
    return tablet_token(db, token)[0]


# -- what the tablet sees and answers -----------------------------------------------------------


def _state(s: Session, session_id: int) -> dict[str, Any]:
    sess = s.get(StudySession, session_id)
    return (sess.state or {}) if sess else {}


def _open_rating(db: Database, session_id: int) -> dict[str, Any] | None:
    with db.read() as s:
        return _state(s, session_id).get("open_rating")


def _open_questionnaire(db: Database, session_id: int) -> list[str]:
    with db.read() as s:
        return list(_state(s, session_id).get("open_questionnaire") or [])


def _answered(db: Database, session_id: int) -> list[str]:
    with db.read() as s:
        return sorted(
            s.scalars(
                select(Rating.item).where(
                    Rating.session_id == session_id, Rating.episode_id.is_(None)
                )
            )
        )


def tablet_state(db: Database, token: str) -> dict[str, Any]:
    """What the tablet shows now: the open questionnaire, else the open rating, else a lock."""
    sid = tablet_session(db, token)
    blocks = _open_questionnaire(db, sid)
    if blocks:
        return {
            "open": True,
            "questionnaire": [get_block(b).to_dict() for b in blocks],
            "answered": _answered(db, sid),
        }
    open_ = _open_rating(db, sid)
    if not open_:
        return {"open": False}
    return {
        "open": True,
        "episode_id": open_["episode_id"],
        "item": open_.get("item", "performance"),
        "question": QUESTION,
        "anchors": LIKERT_ANCHORS,
    }


def rate(
    db: Database, token: str, value: int, client_request_id: str, episode_id: int
) -> RatingResult:
    """The tablet's rating of ``episode_id``; closes the open rating so the tablet locks."""
    sid, token_id = tablet_token(db, token)
    open_ = _open_rating(db, sid)
    item = (open_ or {}).get("item", "performance")
    is_open = open_["episode_id"] == episode_id if open_ else False
    # Not open (any more): only a retry of an answer stored before it closed is answered.
    return submit_rating(
        db,
        sid,
        value,
        client_request_id,
        episode_id,
        item,
        actor=f"tablet:{token_id}",
        only_existing=not is_open,
        close_open_rating=is_open,
        source="tablet",
        source_ref=f"tablet_token:{token_id}",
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
