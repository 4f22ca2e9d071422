"""Login sessions and CSRF for the web app (accounts themselves: app.services.accounts).

* Passwords: argon2id (argon2-cffi), hashed and checked in app.services.accounts.
* Login session: a cookie signed with APP_SECRET_KEY (itsdangerous), HttpOnly, SameSite=Lax,
  Secure when the request came over HTTPS; it carries the user id and a CSRF token.
* CSRF: every state-changing request authenticated by that cookie must echo the token, in the
  ``X-CSRF-Token`` header (scripts) or the ``csrf_token`` form field (forms). The token is also
  readable by the page's scripts in the ``csrf_token`` cookie (double submit).
* Login rate limit: at most LOGIN_MAX_FAILURES failures per (client, username) per window.
* Tablets never log in: a random token in the link is scoped to one session (ratings in,
  nothing out) and can be revoked; only its sha256 is stored (app.services.tablet).
"""

from __future__ import annotations

import secrets
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass

from fastapi import HTTPException, Request
from itsdangerous import BadSignature, URLSafeTimedSerializer

# Besides active_user, re-exported: scripts and tests created users and tablet links through
# this module before the work moved to the services.
from app.services.accounts import (  # noqa: F401
    AuthError,
    active_user,
    authenticate,
    create_user,
    hash_password,
    verify_password,
)
from app.services.tablet import (  # noqa: F401
    issue_tablet_token,
    revoke_tablet_tokens,
    tablet_session,
    tablet_token,
)
from app.storage.models import User

COOKIE = "lab_session"
CSRF_COOKIE = "csrf_token"
SESSION_MAX_AGE_S = 12 * 3600
LOGIN_MAX_FAILURES = 5
LOGIN_WINDOW_S = 15 * 60
SAFE_METHODS = {"GET", "HEAD", "OPTIONS"}


@dataclass(frozen=True)
class CurrentUser:
    id: int
    username: str
    role: str
    csrf: str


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
    u = active_user(request.app.state.db, int(data.get("uid", 0)))
    if u is None:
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
            field = (await request.form()).get("csrf_token")
            sent = field if isinstance(field, str) else None
        if not sent or not secrets.compare_digest(str(sent), user.csrf):
            raise HTTPException(403, "CSRF token missing or wrong: reload the page and retry")
    request.state.user = user
    return user


async def require_admin(request: Request) -> CurrentUser:
    user = await require_user(request)
    if user.role != "admin":
        raise HTTPException(403, "admin role required")
    return user
