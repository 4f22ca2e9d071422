"""The row ledger: every row a result depends on enters the audit chain with its content.

An audit event that only names a rating by id cannot tell whether the rating was changed
afterwards. So every write transaction that inserts, updates or deletes a *tracked* row
(study, participant, session, section, trial, episode, rating, BC model) appends one ``rows``
audit event holding each touched row's key (``rating:12``) and a sha256 digest of its content
(``None`` for a deleted row). The digests chain like every other event, so ``verify`` can
replay the trail and compare it with the database: a row whose content differs from its last
digest was changed outside the app, a recorded row that is gone was deleted, and a row the
trail never saw was inserted.

The hook sits on the write session factory (``Database.write``), so no code path that writes
through the ORM can forget it. Steps are not tracked row by row: a complete episode's
``content_hash`` covers every step array, and that hash is part of the episode's digest.
``Episode.n_steps`` is left out of the digest because the recorder updates it on every flush
while an episode runs; ``verify`` checks it against the stored steps instead. Columns added
later (:data:`ADDED_LATER`) enter a row's digest once they differ from the value the rows
had before the column existed.
"""

from __future__ import annotations

import hashlib
import json
from datetime import datetime
from typing import Any

from sqlalchemy import event, inspect, select
from sqlalchemy.orm import Session

from app.storage.models import (
    AuditEvent,
    BCModel,
    Episode,
    Participant,
    Rating,
    Section,
    Study,
    StudySession,
    Trial,
)

# Per tracked model: the columns whose content enters the digest. (type[Any]: every tracked
# model has ``__tablename__`` and an ``id`` column, which the declarative Base does not declare.)
TRACKED: dict[type[Any], tuple[str, ...]] = {
    Study: ("name", "kind", "task", "config", "source", "design_version", "archived"),
    Participant: ("code", "external_ref", "excluded", "excluded_reason"),
    StudySession: (
        "study_id",
        "participant_id",
        "status",
        "consent_version",
        "consented_at",
        "started_at",
        "ended_at",
        "participant_index",
        "state",
        "design_version",
    ),
    Section: ("session_id", "position", "condition", "block"),
    Trial: ("section_id", "position", "status", "skipped_reason"),
    Episode: (
        "trial_id",
        "study_id",
        "step_period",
        "content_hash",
        "incomplete",
        "excluded",
        "excluded_reason",
        "flags",
        "source",
        "mode_info",
        "ended_at",
    ),
    Rating: (
        "session_id",
        "episode_id",
        "item",
        "value",
        "scale_min",
        "scale_max",
        "client_request_id",
        "created_at",
        "source",
        "source_ref",
    ),
    BCModel: (
        "study_id",
        "name",
        "dataset",
        "seed",
        "file_sha256",
        "hyperparameters",
        "dataset_snapshot",
        "evaluation",
    ),
}
TABLES = {m.__tablename__: m for m in TRACKED}
# Columns added after rows were first recorded, with the value every earlier row has: a row
# holding it leaves the column out of its digest, so the digests recorded before the column
# existed still vouch for it (and any other value enters the digest like every column).
ADDED_LATER: dict[tuple[type[Any], str], Any] = {
    (Study, "design_version"): 1,
    (Study, "archived"): False,
    (StudySession, "design_version"): None,
}
ROWS_ACTION = "rows"


def _canonical(v: Any) -> Any:
    if isinstance(v, datetime):
        from app.storage.audit import as_utc

        # Whole seconds: the digest must not depend on a backend's sub-second precision.
        return as_utc(v).replace(microsecond=0).isoformat()
    return v


def row_key(obj: Any) -> str:
    return f"{type(obj).__tablename__}:{obj.id}"


def row_digest(obj: Any) -> str:
    model = type(obj)
    values = {f: getattr(obj, f) for f in TRACKED[model]}
    content = [
        row_key(obj),
        {
            f: _canonical(v)
            for f, v in values.items()
            if (model, f) not in ADDED_LATER or v != ADDED_LATER[(model, f)]
        },
    ]
    blob = json.dumps(content, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def _changed(obj: Any) -> bool:
    state = inspect(obj)
    return any(state.attrs[f].history.has_changes() for f in TRACKED[type(obj)])


def _after_flush(s: Session, _ctx: Any) -> None:
    touched: dict[str, Any] = s.info.setdefault("ledger_touched", {})
    for obj in s.new:
        if type(obj) in TRACKED:
            touched[row_key(obj)] = obj
    for obj in s.dirty:
        if type(obj) in TRACKED and _changed(obj):
            touched[row_key(obj)] = obj
    for obj in s.deleted:
        if type(obj) in TRACKED:
            touched[row_key(obj)] = None


def _before_commit(s: Session) -> None:
    if s.info.get("ledger_busy"):
        return
    s.flush()
    touched = s.info.pop("ledger_touched", None)
    if not touched:
        return
    from app.storage import audit

    rows = {k: (None if obj is None else row_digest(obj)) for k, obj in sorted(touched.items())}
    s.info["ledger_busy"] = True
    try:
        actor = s.info.get("audit_actor") or "system"
        cause = s.info.get("audit_action")
        audit.record(s, actor, ROWS_ACTION, cause, {"rows": rows})
        s.flush()
    finally:
        s.info.pop("ledger_busy", None)
        s.info.pop("ledger_touched", None)


def _after_rollback(s: Session) -> None:
    s.info.pop("ledger_touched", None)


def install(factory: Any) -> None:
    """Attach the ledger to a session factory (a sessionmaker) used for writes."""
    event.listen(factory, "after_flush", _after_flush)
    event.listen(factory, "before_commit", _before_commit)
    event.listen(factory, "after_soft_rollback", lambda s, _t: _after_rollback(s))


# -- checking -----------------------------------------------------------------------------------


def recorded_rows(s: Session) -> tuple[dict[str, tuple[str | None, int]], bool]:
    """key -> (last digest, id of the audit event that recorded it); and whether any rows
    event exists at all."""
    out: dict[str, tuple[str | None, int]] = {}
    seen = False
    q = select(AuditEvent.id, AuditEvent.details).where(AuditEvent.action == ROWS_ACTION)
    for ev_id, details in s.execute(q.order_by(AuditEvent.id)):
        seen = True
        for k, d in ((details or {}).get("rows") or {}).items():
            out[k] = (d, ev_id)
    return out, seen


def current_rows(s: Session) -> dict[str, str]:
    out: dict[str, str] = {}
    for model in TRACKED:
        for obj in s.scalars(select(model).order_by(model.id)).yield_per(500):
            out[row_key(obj)] = row_digest(obj)
        s.expunge_all()
    return out


def _name(key: str) -> str:
    table, _, rid = key.partition(":")
    return f"{table} {rid}"


def check(s: Session) -> list[str]:
    """Rows whose content the audit trail does not vouch for, one line each."""
    recorded, _ = recorded_rows(s)
    current = current_rows(s)
    problems: list[str] = []
    for key in sorted(set(recorded) | set(current), key=_sort_key):
        want = recorded.get(key)
        have = current.get(key)
        if want is None or want[0] is None:
            if have is not None:
                how = (
                    f"deleted by audit event {want[1]} but present again"
                    if want is not None
                    else "not in the audit trail (inserted outside the app, or its rows "
                    "event was deleted)"
                )
                problems.append(f"{_name(key)}: {how}")
            continue
        if have is None:
            problems.append(
                f"{_name(key)}: deleted outside the app (last recorded by audit event {want[1]})"
            )
        elif have != want[0]:
            problems.append(
                f"{_name(key)}: changed outside the app since audit event {want[1]} "
                "recorded its content"
            )
    return problems


def _sort_key(key: str) -> tuple[str, int]:
    table, _, rid = key.partition(":")
    return (table, int(rid) if rid.isdigit() else 0)


def baseline(s: Session, actor: str = "migrate") -> int:
    """Record every tracked row once, for a database written before the ledger existed.
    Only when the trail holds no rows event at all, so it can never vouch for a later edit."""
    _, seen = recorded_rows(s)
    if seen:
        return 0
    rows = current_rows(s)
    if not rows:
        return 0
    from app.storage import audit

    audit.record(s, actor, ROWS_ACTION, "baseline", {"rows": dict(sorted(rows.items()))})
    return len(rows)
