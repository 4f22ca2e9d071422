"""What is running now, across sessions: the lab's "who is where" board.

Everything comes from the database, so the board costs no call to the controller: an episode
row without an end time is a recording in progress (the recorder writes the row when it starts
and stamps ``ended_at`` when it stops or aborts), the tablet's polls stamp its token's ``last_seen_at``
(the session page's "connected" indicator uses the same rule), and ratings carry their time.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass
from datetime import UTC, datetime

from sqlalchemy import func, select

from app.services import runner
from app.services.errors import ServiceError
from app.services.tablet import CONNECTED_WITHIN_S
from app.storage.audit import as_utc
from app.storage.db import Database
from app.storage.models import (
    Episode,
    Participant,
    Rating,
    Section,
    Study,
    StudySession,
    TabletToken,
    Trial,
)

FINISHED = ("completed", "ended_early")
# Longer than any episode (StudyConfig allows 10,000 steps; at 20 Hz that is 500 s).
RECORDING_STALE_S = 15 * 60


@dataclass(frozen=True)
class RunningSession:
    session_id: int
    study_id: int
    study_name: str
    participant: str
    status: str
    step: str
    message: str
    done: int
    total: int
    recording_episode: int | None
    tablet: str  # "connected", "last seen N s ago", "paired, never seen", "not paired"
    tablet_connected: bool
    last_rating_at: datetime | None


def _tablet_words(paired: bool, seen: datetime | None, now: datetime) -> tuple[str, bool]:
    if not paired:
        return "not paired", False
    if seen is None:
        return "paired, not connected yet", False
    ago = (now - seen).total_seconds()
    if ago <= CONNECTED_WITHIN_S:
        return "connected", True
    return f"last seen {round(ago)} s ago", False


def running_sessions(
    db: Database, study_ids: Collection[int] | None, now: datetime | None = None
) -> list[RunningSession]:
    """The sessions of ``study_ids`` (None: every study) that are not finished, newest first.

    Imported sessions (recorded elsewhere, or a re-imported export) never run here and are
    left out.
    """
    now = now or datetime.now(UTC)
    with db.read() as s:
        q = (
            select(StudySession.id, Study.id, Study.name, Participant.code, StudySession.status)
            .join(Study, Study.id == StudySession.study_id)
            .join(Participant, Participant.id == StudySession.participant_id)
            .where(
                StudySession.status.not_in(FINISHED),
                StudySession.participant_index.is_not(None),
                # Imported studies (published data, a csv export) are records: never run here.
                Study.source.is_(None),
            )
            .order_by(StudySession.id.desc())
        )
        if study_ids is not None:
            q = q.where(Study.id.in_(list(study_ids)))
        rows = s.execute(q).all()
        ids = [r[0] for r in rows]
        recording: dict[int, int] = {}
        for sid, eid, created in s.execute(
            select(Section.session_id, Episode.id, Episode.created_at)
            .join(Trial, Trial.section_id == Section.id)
            .join(Episode, Episode.trial_id == Trial.id)
            .where(Section.session_id.in_(ids), Episode.ended_at.is_(None))
            .order_by(Episode.id)
        ):
            # A controller killed mid-recording leaves its episode without an end: past the
            # longest recording a study allows it is not "recording" any more.
            if (now - as_utc(created)).total_seconds() <= RECORDING_STALE_S:
                recording[sid] = eid
        tokens = {
            sid: seen
            for sid, seen in s.execute(
                select(TabletToken.session_id, func.max(TabletToken.last_seen_at))
                .where(TabletToken.session_id.in_(ids), TabletToken.revoked_at.is_(None))
                .group_by(TabletToken.session_id)
            ).all()
        }
        rated = dict(
            s.execute(
                select(Rating.session_id, func.max(Rating.created_at))
                .where(Rating.session_id.in_(ids))
                .group_by(Rating.session_id)
            ).all()
        )
    # The step as the session page derives it (one plan per session: a lab runs a few
    # sessions at a time, not hundreds).
    steps: dict[int, tuple[str, str, int, int]] = {}
    for sid in ids:
        try:
            v = runner.session_view(db, sid)
        except ServiceError:
            continue
        pr = v["progress"]
        steps[sid] = (v["step"]["kind"], v["message"], int(pr["done"]), int(pr["total"]))
    out = []
    for sid, study_id, study_name, code, status in rows:
        kind, message, done, total = steps.get(sid, ("?", "", 0, 0))
        seen = tokens.get(sid)
        words, connected = _tablet_words(
            sid in tokens, as_utc(seen) if seen is not None else None, now
        )
        last = rated.get(sid)
        out.append(
            RunningSession(
                session_id=sid,
                study_id=study_id,
                study_name=study_name,
                participant=code,
                status=status,
                step=kind,
                message=message,
                done=done,
                total=total,
                recording_episode=recording.get(sid),
                tablet=words,
                tablet_connected=connected,
                last_rating_at=as_utc(last) if last is not None else None,
            )
        )
    return out
