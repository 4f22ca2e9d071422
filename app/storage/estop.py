"""The emergency stop in the audit trail: which session an engaged e-stop concerns (so that its
release is confirmed for that session, by whoever is near the robot), and which episodes a
controller restart found cut off.

The web server (for the e-stops and releases it forwards) and the controller (for those pressed
on its own live page) both audit them, so the rules live here, below both.

An e-stop concerns the session whose episode it stopped, else the session whose page sent it;
its audit event targets ``session:<id>`` and holds the trial (``1.2 (normal:RBF-1)``) it was
pressed during. It stays engaged, as far as the trail knows, until the next ``estop_release``.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.storage.audit import as_utc
from app.storage.models import (
    AuditEvent,
    Episode,
    Participant,
    Section,
    Study,
    StudySession,
    Trial,
)

ESTOP = "estop"
RELEASE = "estop_release"
# A controller process started and found episodes the previous one left unfinished.
RESTARTED = "controller_restarted"
CONTROLLER_SOURCE = "controller"


def session_target(session_id: int | None) -> str | None:
    return None if session_id is None else f"session:{session_id}"


def target_session(target: str | None) -> int | None:
    if not target or not target.startswith("session:"):
        return None
    try:
        return int(target.partition(":")[2])
    except ValueError:
        return None


def episode_place(s: Session, episode_id: int) -> tuple[int, str] | None:
    """(session id, "section.trial (condition)") of a recorded episode; None if it has none."""
    row = s.execute(
        select(Section.session_id, Section.position, Trial.position, Section.condition)
        .join(Trial, Trial.section_id == Section.id)
        .join(Episode, Episode.trial_id == Trial.id)
        .where(Episode.id == episode_id)
    ).first()
    return None if row is None else (row[0], f"{row[1]}.{row[2]} ({row[3]})")


def engaged(s: Session) -> AuditEvent | None:
    """The latest e-stop if no release came after it."""
    ev = s.scalar(
        select(AuditEvent)
        .where(AuditEvent.action.in_((ESTOP, RELEASE)))
        .order_by(AuditEvent.id.desc())
        .limit(1)
    )
    return ev if ev is not None and ev.action == ESTOP else None


def session_label(s: Session, session_id: int, trial: str | None = None) -> dict[str, Any] | None:
    sess = s.get(StudySession, session_id)
    if sess is None:
        return None
    p = s.get(Participant, sess.participant_id)
    st = s.get(Study, sess.study_id)
    return {
        "session_id": session_id,
        "participant": p.code if p else None,
        "study_id": sess.study_id,
        "study": st.name if st else None,
        "trial": trial,
    }


def concerned_session(s: Session) -> dict[str, Any] | None:
    """The session the engaged e-stop was pressed during, with who pressed it and when."""
    ev = engaged(s)
    sid = target_session(ev.target) if ev is not None else None
    if ev is None or sid is None:
        return None
    label = session_label(s, sid, (ev.details or {}).get("trial"))
    if label is None:
        return None
    return label | {"pressed_by": ev.actor, "pressed_at": as_utc(ev.at).isoformat()}


def describe(label: dict[str, Any]) -> str:
    """``session 12 (participant P-AB12, study “Fist bumps”, trial 1.2 (normal:RBF-1))``"""
    parts = [f"participant {label['participant']}", f"study “{label['study']}”"]
    if label.get("trial"):
        parts.append(f"trial {label['trial']}")
    return f"session {label['session_id']} ({', '.join(parts)})"


def release_refusal(s: Session, confirm_session_id: int | None) -> str | None:
    """Why a release that confirms ``confirm_session_id`` is refused, or None to go ahead.

    While the engaged e-stop concerns a session, the release names that session: the person
    releasing says which participant is at the robot (the robot moves again next to them)."""
    label = concerned_session(s)
    if label is None:
        return None
    sid = label["session_id"]
    if confirm_session_id is None:
        return (
            f"the e-stop was pressed during {describe(label)}: confirm that session "
            f"(confirm_session_id {sid}) to release it, once nobody is in the robot's reach"
        )
    if confirm_session_id != sid:
        return (
            f"session {confirm_session_id} is not the session the e-stop concerns: it was "
            f"pressed during {describe(label)}; confirm that session to release it"
        )
    return None


def cut_off_episodes(s: Session) -> dict[int, list[int]]:
    """Per session, the controller's episodes that never ended (the controller was killed or
    lost mid-recording) and that no earlier restart reported yet."""
    reported: set[int] = set()
    for details in s.scalars(select(AuditEvent.details).where(AuditEvent.action == RESTARTED)):
        reported.update(int(e) for e in (details or {}).get("episodes_cut_off", []))
    out: dict[int, list[int]] = {}
    for eid in s.scalars(
        select(Episode.id)
        .where(
            Episode.incomplete.is_(True),
            Episode.ended_at.is_(None),
            Episode.source.like(f"{CONTROLLER_SOURCE}%"),
        )
        .order_by(Episode.id)
    ):
        if eid in reported:
            continue
        place = episode_place(s, eid)
        if place is not None:
            out.setdefault(place[0], []).append(eid)
    return out
