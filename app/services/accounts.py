"""User accounts: argon2id password hashes, creating users, checking a login.

The web layer keeps what belongs to HTTP (cookies, CSRF, the in-memory login rate limit); what
touches the database or the password hashes lives here, so the CLI creates users without
importing the web app.
"""

from __future__ import annotations

import hashlib
import secrets
import unicodedata
from dataclasses import dataclass
from datetime import UTC, datetime

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from sqlalchemy import func, select

from app.services.errors import Invalid, NotFound
from app.storage import audit
from app.storage.audit import as_utc
from app.storage.db import Database
from app.storage.models import ROLES, LoginSession, User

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
    username = normalise_username(username)
    check_password(password, username)
    with db.write() as s:
        taken = s.scalar(select(User.id).where(func.lower(User.username) == username.lower()))
        if taken is not None:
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


def log_in(db: Database, username: str, password: str, failures: int | None = None) -> User | None:
    """:func:`authenticate`, with the attempt in the audit trail. ``failures``: the web
    layer's count of this key's failures so far; a failure is then audited only at counts
    1, 2, 4, 8, ... (with the count), so a flood cannot fill the trail."""
    user = authenticate(db, username, password)
    if user is None:
        n = 1 if failures is None else failures + 1
        if n & (n - 1) == 0:
            with db.write() as s:
                audit.record(s, username[:80] or "?", "login_failed", None, {"failures": n})
        return None
    with db.write() as s:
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


# Among the most common passwords of 10+ characters in public breach lists; with the rules in
# check_password (few distinct characters, runs, the username) they cover the usual guesses.
COMMON_PASSWORDS = frozenset(
    [
        "1234567890",
        "0123456789",
        "9876543210",
        "12345678910",
        "1234567891",
        "123456789a",
        "123456789q",
        "1111111111",
        "0000000000",
        "1212121212",
        "123123123123",
        "1q2w3e4r5t",
        "1qaz2wsx3edc",
        "1q2w3e4r5t6y",
        "qwertyuiop",
        "qwerty1234",
        "qwerty12345",
        "qwerty123456",
        "asdfghjkl1",
        "zxcvbnm123",
        "abcdefghij",
        "abc1234567",
        "abcd123456",
        "password12",
        "password123",
        "password1234",
        "passw0rd12",
        "p@ssw0rd12",
        "iloveyou12",
        "iloveyou123",
        "welcome123",
        "letmein123",
        "changeme123",
        "football123",
        "baseball123",
        "sunshine12",
        "princess12",
        "administrator",
        "admin12345",
        "admin123456",
        "trustno1234",
        "monkey1234",
        "dragon1234",
        "superman12",
        "starwars12",
        "michael123",
        "jennifer12",
        "computer12",
        "internet12",
    ]
)


def check_password(password: str, username: str | None) -> None:
    """Refuse passwords an attacker tries first: short, common, repetitive or the username."""
    if len(password) < 10:
        raise AuthError("password: at least 10 characters")
    low = password.lower()
    if low in COMMON_PASSWORDS:
        raise AuthError("password: one of the most common passwords; choose another")
    if len(set(low)) < 5:
        raise AuthError("password: at least 5 different characters")
    codes = [ord(c) for c in low]
    steps = {b - a for a, b in zip(codes, codes[1:], strict=False)}
    if steps <= {1} or steps <= {-1}:
        raise AuthError("password: a run of consecutive characters is guessed first")
    if username and username.lower() in low:
        raise AuthError("password: must not contain the username")


def normalise_username(username: str) -> str:
    """NFKC, then plain ASCII only: look-alikes ('adminı', 'аdmin' in Cyrillic) are refused
    rather than told apart from the names they imitate."""
    name = unicodedata.normalize("NFKC", username)
    if (
        not name
        or len(name) > 80
        or not name.isascii()
        or not name.replace("_", "").replace("-", "").replace(".", "").isalnum()
    ):
        raise AuthError("username: 1-80 ASCII letters, digits, '.', '_' or '-'")
    return name


# -- login sessions, kept on the server -----------------------------------------------------

SESSION_TOUCH_S = 60  # last_seen_at is written at most this often (one writer per database)


@dataclass(frozen=True)
class SessionLogin:
    user: UserRow
    csrf: str


def _digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def start_session(db: Database, user_id: int) -> tuple[str, str]:
    """A new login session: (the cookie's token, its CSRF token). Only the digest is kept."""
    token, csrf = secrets.token_urlsafe(32), secrets.token_urlsafe(24)
    with db.write() as s:
        s.add(LoginSession(token_sha256=_digest(token), user_id=user_id, csrf=csrf))
    return token, csrf


def session_login(
    db: Database, token: str, idle_s: float, absolute_s: float, now: datetime | None = None
) -> SessionLogin | None:
    """The user of a live session, or None when it is unknown, revoked, idle for longer than
    ``idle_s`` or older than ``absolute_s`` (an expired one is marked so)."""
    now = now or datetime.now(UTC)
    with db.read() as s:
        row = s.scalar(select(LoginSession).where(LoginSession.token_sha256 == _digest(token)))
        if row is None or row.revoked_at is not None:
            return None
        sid, uid, csrf = row.id, row.user_id, row.csrf
        created, seen = as_utc(row.created_at), as_utc(row.last_seen_at)
        u = s.get(User, uid)
        user = None if u is None or u.disabled else UserRow(u.id, u.username, u.role, u.disabled)
    expired = (
        "idle" if (now - seen).total_seconds() > idle_s
        else "expired" if (now - created).total_seconds() > absolute_s else None
    )  # fmt: skip
    if expired or user is None:
        with db.write() as s:
            row = s.get(LoginSession, sid)
            if row is not None and row.revoked_at is None:
                row.revoked_at, row.revoked_reason = now, expired or "user disabled"
        return None
    if (now - seen).total_seconds() > SESSION_TOUCH_S:
        with db.write() as s:
            row = s.get(LoginSession, sid)
            if row is not None:
                row.last_seen_at = now
    return SessionLogin(user, csrf)


def end_session(db: Database, token: str, reason: str = "logout") -> None:
    with db.write() as s:
        row = s.scalar(select(LoginSession).where(LoginSession.token_sha256 == _digest(token)))
        if row is not None and row.revoked_at is None:
            row.revoked_at, row.revoked_reason = datetime.now(UTC), reason


def revoke_sessions(db: Database, user_id: int, reason: str, actor: str) -> int:
    """End every live session of a user (a password change, an admin); how many ended."""
    now = datetime.now(UTC)
    with db.write() as s:
        if s.get(User, user_id) is None:
            raise NotFound(f"user {user_id} not found")
        rows = s.scalars(
            select(LoginSession).where(
                LoginSession.user_id == user_id, LoginSession.revoked_at.is_(None)
            )
        ).all()
        for row in rows:
            row.revoked_at, row.revoked_reason = now, reason
        audit.record(
            s, actor, "sessions_revoked", f"user:{user_id}", {"reason": reason, "n": len(rows)}
        )
        return len(rows)


def set_password(db: Database, user_id: int, password: str, actor: str) -> None:
    """A new password ends every session of the user: a stolen cookie dies with the old one."""
    check_password(password, None)
    with db.write() as s:
        u = s.get(User, user_id)
        if u is None:
            raise NotFound(f"user {user_id} not found")
        u.password_hash = hash_password(password)
        audit.record(s, actor, "password_changed", f"user:{user_id}", {})
    revoke_sessions(db, user_id, "password changed", actor)
