"""Likert ratings: 1..5 only; a repeated submit (same client request id) is a no-op.

An answer may be changed while its question is still open to change (the tablet decides
when: until the experimenter moves on). A change is a new row whose ``supersedes_id`` names
the row it replaces; both are kept. The effective answer of an (episode, item) — or of a
questionnaire item — is the one row nothing supersedes, which is also its latest row.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.services.errors import Conflict, Invalid, NotFound, ServiceError
from app.storage import audit
from app.storage.db import Database
from app.storage.models import Episode, Rating, Section, StudySession, Trial

LIKERT_ANCHORS = {1: "very poor", 2: "poor", 3: "fair", 4: "good", 5: "excellent"}


RatingError = ServiceError


@dataclass
class RatingResult:
    rating: dict[str, Any]
    created: bool


def _out(r: Rating, superseded_by: int | None = None) -> dict[str, Any]:
    return {
        "id": r.id,
        "session_id": r.session_id,
        "episode_id": r.episode_id,
        "item": r.item,
        "value": r.value,
        "scale_min": r.scale_min,
        "scale_max": r.scale_max,
        "client_request_id": r.client_request_id,
        "created_at": r.created_at.isoformat() if r.created_at else None,
        "source": r.source,
        "source_ref": r.source_ref,
        "supersedes_id": r.supersedes_id,
        "superseded_by": superseded_by,
    }


def _superseded_by(s: Session, rating_id: int) -> int | None:
    return s.scalar(select(Rating.id).where(Rating.supersedes_id == rating_id))


def latest_answer(s: Session, session_id: int, episode_id: int | None, item: str) -> Rating | None:
    """The effective (latest, not superseded) answer of an episode's item or of a
    questionnaire item (``episode_id`` None), or None."""
    return s.scalar(
        select(Rating)
        .where(
            Rating.session_id == session_id,
            Rating.episode_id.is_(None) if episode_id is None else Rating.episode_id == episode_id,
            Rating.item == item,
        )
        .order_by(Rating.id.desc())
        .limit(1)
    )


def submit_rating(
    db: Database,
    session_id: int,
    value: int,
    client_request_id: str,
    episode_id: int | None = None,
    item: str = "performance",
    actor: str = "tablet",
    only_existing: bool = False,
    close_open_rating: bool = False,
    scale: tuple[int, int] = (1, 5),
    source: str = "tablet",
    source_ref: str | None = None,
    allow_change: bool = False,
    refused: str = "no rating is open for this episode: wait for the experimenter",
) -> RatingResult:
    """Store one answer, once.

    ``source`` says who gave it ("tablet" or "experimenter") and ``source_ref`` which tablet
    link ("tablet_token:ID") or account; the audit event carries the same actor.

    ``only_existing``: answer a retry of an already stored answer, refuse a new one (the
    tablet's rating is no longer open). ``close_open_rating``: in the same transaction, close
    the session's open rating so the tablet locks again. ``allow_change``: an answer already
    stored is changed (a new row superseding it) instead of refused; ``refused`` is the 409
    detail when ``only_existing`` turns a new answer down.
    """
    lo, hi = scale
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise Invalid(f"value: must be an integer from {lo} to {hi}, got {value!r}")
    for attempt in range(2):
        try:
            with db.write() as s:
                existing = s.scalar(
                    select(Rating).where(Rating.client_request_id == client_request_id)
                )
                if existing is not None:
                    same = (existing.session_id, existing.episode_id, existing.item, existing.value)
                    if same != (session_id, episode_id, item, value):
                        raise Conflict(
                            f"client_request_id {client_request_id!r} was already used for a "
                            "different answer",
                        )
                    return RatingResult(
                        _out(existing, _superseded_by(s, existing.id)), created=False
                    )
                if only_existing:
                    raise Conflict(refused)
                sess = s.get(StudySession, session_id)
                if sess is None:
                    raise NotFound(f"session {session_id} not found")
                if episode_id is not None:
                    check_episode_in_session(s, episode_id, session_id)
                earlier = latest_answer(s, session_id, episode_id, item)
                if earlier is not None and allow_change and earlier.value == value:
                    # The same answer tapped again: nothing changes.
                    return RatingResult(_out(earlier), created=False)
                if earlier is not None and not allow_change:
                    what = f"episode {episode_id}" if episode_id is not None else "this session"
                    raise Conflict(f"{what} already has an answer for {item!r}")
                r = Rating(
                    session_id=session_id,
                    episode_id=episode_id,
                    item=item,
                    value=value,
                    scale_min=lo,
                    scale_max=hi,
                    client_request_id=client_request_id,
                    source=source,
                    source_ref=source_ref,
                    supersedes_id=earlier.id if earlier is not None else None,
                )
                s.add(r)
                s.flush()
                if close_open_rating and episode_id is not None:
                    _close_open_rating(sess, episode_id)
                audit.record(
                    s,
                    actor,
                    "rating",
                    f"session:{session_id}",
                    {"rating_id": r.id, "item": item, "source": source, "source_ref": source_ref}
                    | ({"supersedes_id": r.supersedes_id} if r.supersedes_id else {}),
                )
                return RatingResult(_out(r), created=True)
        except IntegrityError:
            # Another writer stored the same request id between our check and insert
            # (PostgreSQL has no database-wide write lock): read theirs on the retry.
            if attempt == 1:
                raise
    raise AssertionError("unreachable")


def _close_open_rating(sess: StudySession, episode_id: int) -> None:
    """The tablet locks again if it showed the rating of ``episode_id``: the domain's
    ``close_rating`` (app.domain.session_flow), applied to the one fact it reads and writes.
    Loading the whole session's facts for it (runner.close_rating_in: the plan, every trial,
    episode and rating of the session) was the largest part of the submit's transaction."""
    state = sess.state or {}
    opened = state.get("open_rating")
    if opened and opened.get("episode_id") == episode_id:
        sess.state = {**state, "open_rating": None}


def _owner(s: Session, episode_id: int) -> int | None:
    return s.scalar(
        select(Section.session_id)
        .join(Trial, Trial.section_id == Section.id)
        .join(Episode, Episode.trial_id == Trial.id)
        .where(Episode.id == episode_id)
    )


def check_episode_in_session(s: Session, episode_id: int, session_id: int) -> None:
    """NotFound for an unknown episode, Invalid for one of another session."""
    owner = _owner(s, episode_id)
    if owner is None:
        raise NotFound(f"episode {episode_id} not found")
    if owner != session_id:
        raise Invalid(f"episode {episode_id} does not belong to session {session_id}")


def episode_session(db: Database, episode_id: int) -> int | None:
    with db.read() as s:
        return _owner(s, episode_id)


def list_ratings(db: Database, session_id: int) -> list[dict[str, Any]]:
    """Every row, superseded ones included (``superseded_by`` names the row replacing one)."""
    with db.read() as s:
        rows = list(
            s.scalars(select(Rating).where(Rating.session_id == session_id).order_by(Rating.id))
        )
        by = {r.supersedes_id: r.id for r in rows if r.supersedes_id is not None}
        return [_out(r, by.get(r.id)) for r in rows]
