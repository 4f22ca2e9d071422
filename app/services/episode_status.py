"""What state an episode's recording is in, in words: excluded (why, by whom, when), incomplete
(how it ended and how many of the task's steps it has) and whether it has a content hash. The
episode page and its JSON twin show the same record."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.domain.tasks import get_task
from app.storage.audit import as_utc
from app.storage.models import AuditEvent, Episode, Step, Study

# The flags app.controller.service writes when a recording stops before its last step.
STOP_REASONS = {
    "estopped": "emergency stop",
    "stopped": "stopped early by the experimenter",
    "error": "the control loop failed",
}
NO_END = "the recording never ended (the controller was killed or crashed)"
NOT_HASHED = "not hashed: incomplete recording"


def _exclusion(s: Session, ep: Episode, session_id: int) -> dict[str, Any]:
    """Who excluded the episode and when, from the audit trail: the experimenter's exclusion
    (app.services.exclusions) or the redo that replaced it (app.services.runner)."""
    by: str | None = None
    at: str | None = None
    ev = s.scalar(
        select(AuditEvent)
        .where(AuditEvent.action == "episode_excluded", AuditEvent.target == f"episode:{ep.id}")
        .order_by(AuditEvent.id.desc())
        .limit(1)
    )
    if ev is None and (ep.excluded_reason or "").startswith("redo:"):
        for redo in s.scalars(
            select(AuditEvent)
            .where(
                AuditEvent.action == "session_redo", AuditEvent.target == f"session:{session_id}"
            )
            .order_by(AuditEvent.id.desc())
        ):
            if (redo.details or {}).get("episode_id") == ep.id:
                ev = redo
                break
    if ev is not None:
        by, at = ev.actor, as_utc(ev.at).isoformat()
    return {"reason": ep.excluded_reason, "by": by, "at": at}


def episode_status(s: Session, episode_id: int, session_id: int) -> dict[str, Any]:
    """``excluded`` (reason, by, at) or None; ``incomplete`` (reason, steps, expected_steps) or
    None; ``content_hash`` or None with ``hash_note`` saying why."""
    ep = s.get(Episode, episode_id)
    if ep is None:
        return {}
    excluded = _exclusion(s, ep, session_id) if ep.excluded else None
    incomplete = None
    if ep.incomplete:
        study = s.get(Study, ep.study_id)
        expected = get_task(study.task if study else "fistbump").steps
        # An aborted recording keeps n_steps at 0: the flushed steps are what it has.
        steps = s.scalar(select(func.count(Step.id)).where(Step.episode_id == episode_id)) or 0
        why = [STOP_REASONS[f] for f in ep.flags or [] if f in STOP_REASONS]
        incomplete = {
            "reason": "; ".join(why) if why else NO_END,
            "steps": steps,
            "expected_steps": expected,
        }
    return {
        "excluded": excluded,
        "incomplete": incomplete,
        "content_hash": ep.content_hash,
        "hash_note": None if ep.content_hash else (NOT_HASHED if ep.incomplete else "not hashed"),
    }
