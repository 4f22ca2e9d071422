"""User accounts: argon2id password hashes, creating users, checking a login.

The web layer keeps what belongs to HTTP (cookies, CSRF, the in-memory login rate limit); what
touches the database or the password hashes lives here, so the CLI creates users without
importing the web app.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from sqlalchemy import select

from app.services.errors import Invalid
from app.storage import audit
from app.storage.db import Database
from app.storage.models import ROLES, User

_hasher = PasswordHasher()


class AuthError(Invalid):
    """A user that cannot be created as asked (bad name, role or password, or a duplicate)."""


@dataclass(frozen=True)
class UserRow:
    """A user as callers outside a session see it (no ORM object escapes its session)."""

    id: int
    username: str
    role: str
    disabled: bool


def hash_password(password: str) -> str:
    return _hasher.hash(password)


def verify_password(password_hash: str, password: str) -> bool:
    try:
        return _hasher.verify(password_hash, password)
    except (VerificationError, InvalidHashError):
        return False


# Checked against when the user is unknown, so a missing user costs the same time.
_DUMMY_HASH = hash_password(secrets.token_hex(16))


def create_user(db: Database, username: str, password: str, role: str, actor: str = "cli") -> int:
    if role not in ROLES:
        raise AuthError(f"role must be one of {', '.join(ROLES)}, not {role!r}")
    if (
        not username
        or len(username) > 80
        or not username.replace("_", "").replace("-", "").replace(".", "").isalnum()
    ):
        raise AuthError("username: 1-80 letters, digits, '.', '_' or '-'")
    if len(password) < 10:
        raise AuthError("password: at least 10 characters")
    with db.write() as s:
        if s.scalar(select(User.id).where(User.username == username)) is not None:
            raise AuthError(f"user {username!r} already exists")
        u = User(username=username, password_hash=hash_password(password), role=role)
        s.add(u)
        s.flush()
        audit.record(s, actor, "user_created", f"user:{u.id}", {"username": username, "role": role})
        return u.id


def authenticate(db: Database, username: str, password: str) -> User | None:
    with db.read() as s:
        u = s.scalar(select(User).where(User.username == username))
    if u is None or u.disabled:
        # Same work as a real check, so a missing user is not told apart by timing.
        verify_password(_DUMMY_HASH, password)
        return None
    return u if verify_password(u.password_hash, password) else None


def log_in(db: Database, username: str, password: str) -> User | None:
    """:func:`authenticate`, with the attempt (either outcome) in the audit trail."""
    user = authenticate(db, username, password)
    with db.write() as s:
        if user is None:
            audit.record(s, username[:80] or "?", "login_failed", None)
        else:
            audit.record(s, user.username, "login", f"user:{user.id}")
    return user


def active_user(db: Database, user_id: int) -> UserRow | None:
    """The user a login session names, or None when unknown or disabled since."""
    with db.read() as s:
        u = s.get(User, user_id)
        if u is None or u.disabled:
            return None
        return UserRow(u.id, u.username, u.role, u.disabled)


def list_users(db: Database) -> list[UserRow]:
    with db.read() as s:
        return [
            UserRow(u.id, u.username, u.role, u.disabled)
            for u in s.scalars(select(User).order_by(User.id))
        ]
