"""The audit trail: append-only events, each chained to the previous one by its hash."""

from __future__ import annotations

import hashlib
import json
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import select, text
from sqlalchemy.orm import Session

from app.storage.models import AuditEvent, utcnow

GENESIS = "0" * 64
AUDIT_LOCK_KEY = 0x6175646974  # "audit"


def as_utc(at: datetime) -> datetime:
    """SQLite hands back naive datetimes (stored as UTC), PostgreSQL aware ones in its zone."""
    return at.replace(tzinfo=UTC) if at.tzinfo is None else at.astimezone(UTC)


def event_hash(
    prev_hash: str, at: datetime, actor: str, action: str, target: str | None, details: Any
) -> str:
    blob = json.dumps(
        [prev_hash, at.isoformat(), actor, action, target, details],
        sort_keys=True,
        separators=(",", ":"),
        default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def record(
    s: Session, actor: str, action: str, target: str | None = None, details: Any = None
) -> AuditEvent:
    """Append an event inside the caller's write transaction.

    On SQLite the single write lock orders the chain. PostgreSQL lets writers overlap, so a
    transaction-scoped advisory lock makes "read the last event, append after it" atomic;
    otherwise two transactions could both chain onto the same event.
    """
    if s.get_bind().dialect.name == "postgresql":
        s.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": AUDIT_LOCK_KEY})
    last = s.scalar(select(AuditEvent).order_by(AuditEvent.id.desc()).limit(1))
    prev = last.hash if last else GENESIS
    # Microseconds are dropped: some backends store fewer, and the hash must survive a reload.
    at = utcnow().replace(microsecond=0)
    details = details or {}
    ev = AuditEvent(
        at=at,
        actor=actor,
        action=action,
        target=target,
        details=details,
        prev_hash=prev,
        hash=event_hash(prev, at, actor, action, target, details),
    )
    s.add(ev)
    s.flush()
    return ev


def verify_chain(s: Session) -> tuple[bool, str]:
    """Walk the chain; returns (ok, message naming the first broken link)."""
    prev = GENESIS
    n = 0
    for ev in s.scalars(select(AuditEvent).order_by(AuditEvent.id)):
        at = as_utc(ev.at)
        if ev.prev_hash != prev:
            return False, f"audit event {ev.id}: prev_hash does not match event before it"
        if ev.hash != event_hash(prev, at, ev.actor, ev.action, ev.target, ev.details):
            return False, f"audit event {ev.id}: content does not match its hash"
        prev = ev.hash
        n += 1
    return True, f"{n} audit events, chain intact"
