"""Accounts, sessions, CSRF and tablet tokens.

* Passwords: argon2id (argon2-cffi).
* Login session: a cookie signed with APP_SECRET_KEY (itsdangerous), HttpOnly, SameSite=Lax,
  Secure when the request came over HTTPS; it carries the user id and a CSRF token.
* CSRF: every state-changing request authenticated by that cookie must echo the token, in the
  ``X-CSRF-Token`` header (scripts) or the ``csrf_token`` form field (forms). The token is also
  readable by the page's scripts in the ``csrf_token`` cookie (double submit).
* Login rate limit: at most LOGIN_MAX_FAILURES failures per (client, username) per window.
* Tablets never log in: a random token in the link is scoped to one session (ratings in,
  nothing out) and can be revoked; only its sha256 is stored.
"""

from __future__ import annotations

import hashlib
import secrets
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from fastapi import HTTPException, Request
from itsdangerous import BadSignature, URLSafeTimedSerializer
from sqlalchemy import select

from app.storage import audit
from app.storage.db import Database
from app.storage.models import ROLES, TabletToken, User, utcnow

COOKIE = "lab_session"
CSRF_COOKIE = "csrf_token"
SESSION_MAX_AGE_S = 12 * 3600
LOGIN_MAX_FAILURES = 5
LOGIN_WINDOW_S = 15 * 60
SAFE_METHODS = {"GET", "HEAD", "OPTIONS"}

_hasher = PasswordHasher()


@dataclass(frozen=True)
class CurrentUser:
    id: int
    username: str
    role: str
    csrf: str


class AuthError(ValueError):
    pass


def hash_password(password: str) -> str:
    return _hasher.hash(password)


def verify_password(password_hash: str, password: str) -> bool:
    try:
        return _hasher.verify(password_hash, password)
    except (VerificationError, InvalidHashError):
        return False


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


def _serializer(secret: str) -> URLSafeTimedSerializer:
    return URLSafeTimedSerializer(secret, salt="lab-session")


class LoginLimiter:
    """Failures per key in a sliding window; in memory (one server process per lab)."""

    def __init__(self, max_failures: int = LOGIN_MAX_FAILURES, window_s: float = LOGIN_WINDOW_S):
        self.max, self.window = max_failures, window_s
        self._fails: dict[str, deque[float]] = defaultdict(deque)
        self._lock = threading.Lock()

    def _prune(self, key: str, now: float) -> deque[float]:
        q = self._fails[key]
        while q and now - q[0] > self.window:
            q.popleft()
        return q

    def blocked(self, key: str) -> bool:
        with self._lock:
            return len(self._prune(key, time.monotonic())) >= self.max

    def failed(self, key: str) -> None:
        with self._lock:
            self._prune(key, time.monotonic()).append(time.monotonic())

    def reset(self, key: str) -> None:
        with self._lock:
            self._fails.pop(key, None)


def authenticate(db: Database, username: str, password: str) -> User | None:
    with db.read() as s:
        u = s.scalar(select(User).where(User.username == username))
    if u is None or u.disabled:
        # Same work as a real check, so a missing user is not told apart by timing.
        verify_password(_DUMMY_HASH, password)
        return None
    return u if verify_password(u.password_hash, password) else None


_DUMMY_HASH = hash_password(secrets.token_hex(16))


def session_cookie(secret: str, user: User) -> tuple[str, str]:
    csrf = secrets.token_urlsafe(24)
    return _serializer(secret).dumps({"uid": user.id, "csrf": csrf}), csrf


def set_login_cookies(response, request: Request, value: str, csrf: str) -> None:
    secure = request.url.scheme == "https" or request.headers.get("x-forwarded-proto") == "https"
    response.set_cookie(
        COOKIE, value, max_age=SESSION_MAX_AGE_S, httponly=True, samesite="lax", secure=secure
    )
    response.set_cookie(
        CSRF_COOKIE,
        csrf,
        max_age=SESSION_MAX_AGE_S,
        httponly=False,
        samesite="strict",
        secure=secure,
    )


def current_user(request: Request) -> CurrentUser | None:
    raw = request.cookies.get(COOKIE)
    if not raw:
        return None
    settings = request.app.state.settings
    try:
        data = _serializer(settings.secret_key).loads(raw, max_age=SESSION_MAX_AGE_S)
    except BadSignature:
        return None
    db: Database = request.app.state.db
    with db.read() as s:
        u = s.get(User, int(data.get("uid", 0)))
    if u is None or u.disabled:
        return None
    return CurrentUser(u.id, u.username, u.role, str(data.get("csrf", "")))


class LoginRequired(Exception):
    """Raised for a page request without a login: answered with a redirect to /login."""


async def require_user(request: Request) -> CurrentUser:
    user = current_user(request)
    if user is None:
        if request.url.path.startswith("/api/"):
            raise HTTPException(401, "login required")
        raise LoginRequired()
    if request.method not in SAFE_METHODS:
        sent = request.headers.get("x-csrf-token")
        if sent is None and request.headers.get("content-type", "").startswith(
            ("application/x-www-form-urlencoded", "multipart/form-data")
        ):
            form = await request.form()
            sent = form.get("csrf_token")
        if not sent or not secrets.compare_digest(str(sent), user.csrf):
            raise HTTPException(403, "CSRF token missing or wrong: reload the page and retry")
    request.state.user = user
    return user


async def require_admin(request: Request) -> CurrentUser:
    user = await require_user(request)
    if user.role != "admin":
        raise HTTPException(403, "admin role required")
    return user


# -- tablet tokens ------------------------------------------------------------------------------


def _digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def issue_tablet_token(db: Database, session_id: int, actor: str) -> str:
    token = secrets.token_urlsafe(24)
    with db.write() as s:
        s.add(TabletToken(token_sha256=_digest(token), session_id=session_id, created_by=actor))
        audit.record(s, actor, "tablet_paired", f"session:{session_id}")
    return token


def revoke_tablet_tokens(db: Database, session_id: int, actor: str) -> int:
    with db.write() as s:
        rows = list(
            s.scalars(
                select(TabletToken).where(
                    TabletToken.session_id == session_id, TabletToken.revoked_at.is_(None)
                )
            )
        )
        for r in rows:
            r.revoked_at = utcnow()
        audit.record(s, actor, "tablet_revoked", f"session:{session_id}", {"n": len(rows)})
        return len(rows)


def tablet_session(db: Database, token: str) -> int:
    """The session a tablet token may rate in; 404 for unknown or revoked tokens (no hint
    which)."""
    return tablet_token(db, token)[0]


def tablet_token(db: Database, token: str) -> tuple[int, int]:
    """(session id, token row id) of a live tablet token; 404 as ``tablet_session``."""
    with db.read() as s:
        row = s.scalar(select(TabletToken).where(TabletToken.token_sha256 == _digest(token)))
    if row is None or row.revoked_at is not None:
        raise HTTPException(
            404, "unknown or revoked tablet link: ask the experimenter to pair again"
        )
    return row.session_id, row.id
