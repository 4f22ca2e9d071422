"""The runner's side of talking to the controller: which recorded run the simulator replays,
and the audit events for what the experimenter asked the controller to do."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select

from app.storage import audit
from app.storage.db import Database
from app.storage.models import Episode, Study


def replay_episode(db: Database) -> int | None:
    """The simulator replays a recorded Wizard-of-Oz run as the wizard's hand and the
    participant's pose; the first published one whose pose was tracked throughout."""
    with db.read() as s:
        rows = s.execute(
            select(Episode.id, Episode.flags)
            .join(Study, Study.id == Episode.study_id)
            .where(Study.source.is_not(None), Episode.excluded.is_(False))
            .order_by(Episode.id)
        ).all()
    return next((eid for eid, flags in rows if "frozen_pose" not in (flags or [])), None)


def recording_started(
    db: Database, actor: str, session_id: int, episode_id: int, request: dict[str, Any]
) -> None:
    with db.write() as s:
        audit.record(
            s,
            actor,
            "recording_started",
            f"session:{session_id}",
            {"episode_id": episode_id, **request},
        )


def controller_command(db: Database, actor: str, command: str) -> None:
    """Audit an estop, estop release or stop the controller was sent."""
    with db.write() as s:
        audit.record(s, actor, command, None)
