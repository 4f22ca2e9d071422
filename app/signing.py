"""Signed requests from the web server to the controller, and login tickets for its pages.

The controller moves a robot next to a person, so it takes commands only from the web server
(issue #14): every command carries ``X-Controller-Signature`` = ``ts.nonce.mac``, an HMAC over
the time, a one-use nonce, the method, the path and the body's digest, keyed by a key derived
from APP_SECRET_KEY (both processes read the same secret). A copied signature is refused after
its first use or ``MAX_SKEW_S``, and one request's signature does not fit another path or body.

The controller's own pages (live view, browser camera) are for a logged-in experimenter: the
web server hands a short-lived *ticket* to a logged-in user, and the controller turns it into
its own cookie. This module depends on nothing else in ``app``, so both sides import it.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from typing import Any

from itsdangerous import BadSignature, URLSafeTimedSerializer

HEADER = "X-Controller-Signature"
MAX_SKEW_S = 30.0
TICKET_MAX_AGE_S = 60
TICKET_SALT = "controller-ticket"
COOKIE_SALT = "controller-login"


def derive_key(secret: str, purpose: str) -> bytes:
    """A key for one purpose only, so a controller key cannot sign a login cookie."""
    return hmac.new(secret.encode(), purpose.encode(), hashlib.sha256).digest()


def _mac(key: bytes, ts: str, nonce: str, method: str, path: str, body: bytes) -> str:
    msg = "\n".join((ts, nonce, method.upper(), path, hashlib.sha256(body).hexdigest()))
    return hmac.new(key, msg.encode(), hashlib.sha256).hexdigest()


def sign_request(
    secret: str, method: str, path: str, body: bytes = b"", now: float | None = None
) -> str:
    ts = str(int(time.time() if now is None else now))
    nonce = secrets.token_hex(12)
    key = derive_key(secret, "controller-commands")
    return f"{ts}.{nonce}.{_mac(key, ts, nonce, method, path, body)}"


class RequestVerifier:
    """Checks signatures; remembers the nonces it has seen for as long as they could be valid."""

    def __init__(self, secret: str, max_skew_s: float = MAX_SKEW_S) -> None:
        self._key = derive_key(secret, "controller-commands")
        self._skew = max_skew_s
        self._seen: dict[str, float] = {}
        self._lock = threading.Lock()

    def check(
        self, header: str | None, method: str, path: str, body: bytes, now: float | None = None
    ) -> str | None:
        """None when the request is the web server's; otherwise why not, in words."""
        if not header:
            return f"missing {HEADER}: commands come from the web server"
        parts = header.split(".")
        if len(parts) != 3 or not parts[0].isdigit():
            return f"malformed {HEADER}"
        ts, nonce, mac = parts
        t = time.time() if now is None else now
        if abs(t - int(ts)) > self._skew:
            return "signature expired (or the clocks differ by more than 30 s)"
        if not hmac.compare_digest(mac, _mac(self._key, ts, nonce, method, path, body)):
            return "bad signature"
        with self._lock:
            for n, seen_at in list(self._seen.items()):
                if t - seen_at > 2 * self._skew:
                    del self._seen[n]
            if nonce in self._seen:
                return "signature already used"
            self._seen[nonce] = t
        return None


def issue_ticket(secret: str, user_id: int, username: str, role: str) -> str:
    return URLSafeTimedSerializer(secret, salt=TICKET_SALT).dumps(
        {"uid": user_id, "user": username, "role": role}
    )


def read_ticket(secret: str, ticket: str, max_age_s: int = TICKET_MAX_AGE_S) -> dict[str, Any]:
    """The user a ticket names; raises ValueError when it is forged or expired."""
    try:
        data = URLSafeTimedSerializer(secret, salt=TICKET_SALT).loads(ticket, max_age=max_age_s)
    except BadSignature as e:
        raise ValueError("invalid or expired ticket") from e
    if not isinstance(data, dict) or "user" not in data or "role" not in data:
        raise ValueError("invalid ticket")
    return data


def cookie_value(secret: str, login: dict[str, Any]) -> str:
    return URLSafeTimedSerializer(secret, salt=COOKIE_SALT).dumps(login)


def read_cookie(secret: str, value: str, max_age_s: int) -> dict[str, Any] | None:
    try:
        data = URLSafeTimedSerializer(secret, salt=COOKIE_SALT).loads(value, max_age=max_age_s)
    except BadSignature:
        return None
    return data if isinstance(data, dict) else None
