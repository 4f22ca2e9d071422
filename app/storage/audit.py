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
    if action != "rows":
        # The ledger's rows event of this transaction is attributed to the same actor.
        s.info["audit_actor"], s.info["audit_action"] = actor, action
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


def head(s: Session) -> tuple[int, str] | None:
    """(id, hash) of the chain's last event; None for an empty chain."""
    row = s.execute(select(AuditEvent.id, AuditEvent.hash).order_by(AuditEvent.id.desc())).first()
    return (row[0], row[1]) if row else None


def chain_id(s: Session) -> str | None:
    """The first event's hash: names this database's chain (an export records it)."""
    return s.scalar(select(AuditEvent.hash).order_by(AuditEvent.id).limit(1))


def find(s: Session, hash_: str) -> int | None:
    return s.scalar(select(AuditEvent.id).where(AuditEvent.hash == hash_))
