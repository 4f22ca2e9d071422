"""What an admin does to accounts beyond creating them (app.services.accounts): see each
user's logins, change a role, disable and enable an account, end its sessions.

Users are disabled, never deleted: the audit trail and study memberships name them, and a
disabled account keeps that record readable while it can no longer log in. Every change is
audited. The lab never loses its last admin: demoting or disabling the only active admin is
refused (the CLI's ``create-user`` would be the only way back).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.services.accounts import AuthError, revoke_sessions
from app.services.errors import Conflict, NotFound
from app.storage import audit
from app.storage.audit import as_utc
from app.storage.db import Database
from app.storage.models import ROLES, LoginSession, User


@dataclass(frozen=True)
class UserSummary:
    id: int
    username: str
    role: str
    disabled: bool
    created_at: datetime | None
    last_login: datetime | None
    active_sessions: int


def user_summaries(
    db: Database, idle_s: float, absolute_s: float, now: datetime | None = None
) -> list[UserSummary]:
    """Every account with its last login and how many of its sessions are still live (not
    revoked, not idle for ``idle_s``, not older than ``absolute_s``: the login's own rules)."""
    now = now or datetime.now(UTC)
    with db.read() as s:
        last = dict(
            s.execute(
                select(LoginSession.user_id, func.max(LoginSession.created_at)).group_by(
                    LoginSession.user_id
                )
            ).all()
        )
        live: dict[int, int] = {}
        for uid, created, seen in s.execute(
            select(LoginSession.user_id, LoginSession.created_at, LoginSession.last_seen_at).where(
                LoginSession.revoked_at.is_(None)
            )
        ):
            # In Python: SQLite keeps naive times, so a comparison in SQL would need care.
            fresh = (now - as_utc(created)).total_seconds() <= absolute_s
            if fresh and (now - as_utc(seen)).total_seconds() <= idle_s:
                live[uid] = live.get(uid, 0) + 1
        return [
            UserSummary(
                id=u.id,
                username=u.username,
                role=u.role,
                disabled=u.disabled,
                created_at=as_utc(u.created_at) if u.created_at else None,
                last_login=as_utc(last[u.id]) if last.get(u.id) else None,
                active_sessions=live.get(u.id, 0),
            )
            for u in s.scalars(select(User).order_by(User.id))
        ]


def _user(s: Session, user_id: int) -> User:
    u = s.get(User, user_id)
    if u is None:
        raise NotFound(f"user {user_id} not found")
    return u


def _other_active_admins(s: Session, user_id: int) -> int:
    return int(
        s.scalar(
            select(func.count(User.id)).where(
                User.role == "admin", User.disabled.is_(False), User.id != user_id
            )
        )
        or 0
    )


def set_role(db: Database, user_id: int, role: str, actor: str) -> None:
    if role not in ROLES:
        raise AuthError(f"role must be one of {', '.join(ROLES)}, not {role!r}")
    with db.write() as s:
        u = _user(s, user_id)
        if u.role == role:
            return
        if u.role == "admin" and not u.disabled and _other_active_admins(s, user_id) == 0:
            raise Conflict(f"{u.username} is the only active admin: make another admin first")
        was, u.role = u.role, role
        audit.record(s, actor, "user_role_changed", f"user:{user_id}", {"from": was, "to": role})


def set_disabled(db: Database, user_id: int, disabled: bool, actor: str) -> None:
    """Disable (its sessions end at once) or enable an account."""
    with db.write() as s:
        u = _user(s, user_id)
        if u.disabled == disabled:
            return
        if disabled and u.role == "admin" and _other_active_admins(s, user_id) == 0:
            raise Conflict(f"{u.username} is the only active admin: it cannot be disabled")
        u.disabled = disabled
        action = "user_disabled" if disabled else "user_enabled"
        audit.record(s, actor, action, f"user:{user_id}", {"username": u.username})
    if disabled:
        revoke_sessions(db, user_id, "user disabled", actor)
