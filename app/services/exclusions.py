"""Excluding participants and episodes: the data stays (visible, flagged with the reason) but
is left out of training and statistics; undoing it keeps the old reason in the audit trail."""

from __future__ import annotations

from typing import Any, Literal

from sqlalchemy.orm import Session

from app.services.errors import Conflict, NotFound
from app.storage import audit
from app.storage.db import Database
from app.storage.models import Episode, Participant

# The table names, which the audit events and messages use too.
Kind = Literal["participant", "episode"]


def _get(s: Session, kind: Kind, row_id: int) -> Participant | Episode | None:
    return s.get(Participant, row_id) if kind == "participant" else s.get(Episode, row_id)


def exclude(db: Database, kind: Kind, row_id: int, reason: str, actor: str) -> dict[str, Any]:
    with db.write() as s:
        row = _get(s, kind, row_id)
        if row is None:
            raise NotFound(f"{kind} {row_id} not found")
        row.excluded, row.excluded_reason = True, reason
        audit.record(s, actor, f"{kind}_excluded", f"{kind}:{row_id}", {"reason": reason})
    return {"id": row_id, "excluded": True, "reason": reason}


def include(db: Database, kind: Kind, row_id: int, actor: str) -> dict[str, Any]:
    with db.write() as s:
        row = _get(s, kind, row_id)
        if row is None:
            raise NotFound(f"{kind} {row_id} not found")
        if not row.excluded:
            raise Conflict(f"{kind} {row_id} is not excluded")
        # A redo's exclusion is the session flow's, not the experimenter's: undoing it would
        # leave the trial with two live episodes.
        if kind == "episode" and (row.excluded_reason or "").startswith("redo:"):
            raise Conflict(
                f"episode {row_id} was replaced by a redo: its trial has a newer episode"
            )
        was = row.excluded_reason
        row.excluded, row.excluded_reason = False, None
        audit.record(s, actor, f"{kind}_included", f"{kind}:{row_id}", {"was": was})
    return {"id": row_id, "excluded": False, "reason": None}
