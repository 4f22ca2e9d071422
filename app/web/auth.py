"""Login sessions and CSRF for the web app (accounts themselves: app.services.accounts).

* Passwords: argon2id (argon2-cffi), hashed and checked in app.services.accounts, which also
  refuses common, repetitive and username-containing passwords and look-alike usernames.
* Login session: a random token in an HttpOnly, SameSite=Lax cookie (Secure over HTTPS) that
  names a row of ``login_session`` on the server (only its sha256 is stored). Logout, a password
  change and an admin revoke the row, so a copied cookie stops working; a session also ends
  after ``APP_SESSION_IDLE_MINUTES`` without a request and ``APP_SESSION_HOURS`` after login.
* CSRF: every state-changing request authenticated by that cookie must echo the session's
  token, in the ``X-CSRF-Token`` header (scripts) or the ``csrf_token`` form field (forms). The
  token is also readable by the page's scripts in the ``csrf_token`` cookie (double submit).
* Failed logins: an exponential back-off per (client, username) and per client, never a lock-out
  (``BackOff``): the owner of an attacked account waits at most ``BACKOFF_MAX_S`` and can log in
  from another address at once. The client is the socket's address unless the request came
  through a proxy named in ``APP_TRUSTED_PROXIES`` (``python -m app serve`` passes that list to
  uvicorn, which otherwise ignores ``X-Forwarded-For``). Failures are audited aggregated: the
  1st, 2nd, 4th, 8th ... of a key, with the count, so a flood cannot fill the audit trail.
* Tablets never log in: a random token in the link is scoped to one session (ratings in,
  nothing out) and can be revoked; only its sha256 is stored (app.services.tablet).
"""

from __future__ import annotations

import math
import secrets
import threading
import time
from dataclasses import dataclass

from fastapi import HTTPException, Request

# Besides active_user, re-exported: scripts and tests created users and tablet links through
# this module before the work moved to the services.
from app.services import accounts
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

COOKIE = "lab_session"
CSRF_COOKIE = "csrf_token"
SESSION_MAX_AGE_S = 12 * 3600  # the cookie's own lifetime; the server's limits come first
FREE_FAILURES = 3  # failures of a key before any delay
BACKOFF_MAX_S = 60.0
BACKOFF_FORGET_S = 15 * 60  # a key's failures are forgotten after this long without one
SAFE_METHODS = {"GET", "HEAD", "OPTIONS"}


@dataclass(frozen=True)
class CurrentUser:
    id: int
    username: str
    role: str
    csrf: str


class BackOff:
    """Failed logins per key: after ``FREE_FAILURES`` each further attempt must wait 1, 2, 4,
    ... up to ``BACKOFF_MAX_S`` seconds after the last failure. In memory (one server process
    per lab; several servers each slow an attacker on their own)."""

    def __init__(self, clock=time.monotonic) -> None:
        self._clock = clock
        self._fails: dict[str, tuple[int, float]] = {}
        self._lock = threading.Lock()

    def wait_s(self, key: str) -> float:
        """Seconds before ``key`` may try again (0: now)."""
        with self._lock:
            n, last = self._fails.get(key, (0, 0.0))
            now = self._clock()
            if n and now - last > BACKOFF_FORGET_S:
                self._fails.pop(key, None)
                return 0.0
            if n < FREE_FAILURES:
                return 0.0
            delay = min(BACKOFF_MAX_S, 2.0 ** (n - FREE_FAILURES))
            return max(0.0, last + delay - now)

    def failed(self, key: str) -> int:
        """Count a failure; the key's count."""
        with self._lock:
            n, _ = self._fails.get(key, (0, 0.0))
            self._fails[key] = (n + 1, self._clock())
            return n + 1

    def failures(self, key: str) -> int:
        with self._lock:
            return self._fails.get(key, (0, 0.0))[0]

    def reset(self, key: str) -> None:
        with self._lock:
            self._fails.pop(key, None)


def worth_auditing(count: int) -> bool:
    """1, 2, 4, 8, ...: a flood of failures leaves a logarithmic trail, with its count."""
    return count > 0 and math.log2(count).is_integer()


def is_https(request: Request) -> bool:
    # A forged X-Forwarded-Proto only adds Secure, which costs the forger its own cookie.
    return request.url.scheme == "https" or request.headers.get("x-forwarded-proto") == "https"


def set_login_cookies(response, request: Request, value: str, csrf: str) -> None:
    secure = is_https(request)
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
    """The user of the login session the cookie names; the session lives on the server, so
    logout, a password change or an admin ends it whatever copy of the cookie exists."""
    token = request.cookies.get(COOKIE)
    if not token or len(token) > 200:
        return None
    settings = request.app.state.settings
    login = accounts.session_login(
        request.app.state.db,
        token,
        idle_s=settings.session_idle_minutes * 60,
        absolute_s=settings.session_hours * 3600,
    )
    if login is None:
        return None
    u = login.user
    return CurrentUser(u.id, u.username, u.role, login.csrf)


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
