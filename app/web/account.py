"""Login and logout pages."""

from __future__ import annotations

import logging
import math
import secrets
from urllib.parse import urlsplit

from fastapi import APIRouter, Form, HTTPException, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response

from app.services import accounts
from app.web import auth
from app.web.deps import DbDep, UserDep
from app.web.pages import templates

router = APIRouter(include_in_schema=False)

log = logging.getLogger(__name__)

LOGIN_CSRF = "login_csrf"


def _login_csrf_cookie(resp: Response, request: Request, token: str) -> None:
    resp.set_cookie(
        LOGIN_CSRF, token, httponly=True, samesite="strict", max_age=3600,
        secure=auth.is_https(request),
    )  # fmt: skip


def _safe_next(target: str | None) -> str:
    # Only same-site paths: never redirect to another host after login.
    if (
        not target
        or not target.startswith("/")
        or target.startswith("//")
        or urlsplit(target).netloc
    ):
        return "/"
    return target


@router.get("/login", response_class=HTMLResponse)
def login_form(request: Request, next: str = "/") -> HTMLResponse:
    token = secrets.token_urlsafe(16)
    resp = templates.TemplateResponse(
        request, "login.html", {"next": _safe_next(next), "login_csrf": token, "error": None}
    )
    _login_csrf_cookie(resp, request, token)
    return resp


# A redirect on success, the form again (401) on a wrong password.
@router.post("/login", response_class=HTMLResponse, response_model=None)
def login(
    request: Request,
    db: DbDep,
    username: str = Form(...),
    password: str = Form(...),
    login_csrf: str = Form(""),
    next: str = Form("/"),
) -> Response:
    cookie = request.cookies.get(LOGIN_CSRF, "")
    if not cookie or not secrets.compare_digest(cookie, login_csrf):
        raise HTTPException(403, "CSRF token missing or wrong: reload the login page")
    backoff: auth.BackOff = request.app.state.login_backoff
    client = request.client.host if request.client else "?"
    keys = (f"{client}|{username.lower()}", f"{client}|*")
    wait = max(backoff.wait_s(k) for k in keys)
    if wait > 0:
        # Slowed, not locked: the password is not even checked until the wait is over.
        raise HTTPException(
            429,
            f"too many failed logins from here: try again in {math.ceil(wait)} s",
            headers={"Retry-After": str(math.ceil(wait))},
        )
    user = accounts.log_in(db, username, password, failures=backoff.failures(keys[0]))
    if user is None:
        for k in keys:
            backoff.failed(k)
        log.warning("login failed for %r from %s", username[:80], client)
        token = secrets.token_urlsafe(16)
        resp = templates.TemplateResponse(
            request,
            "login.html",
            {"next": _safe_next(next), "login_csrf": token, "error": "wrong username or password"},
            status_code=401,
        )
        _login_csrf_cookie(resp, request, token)
        return resp
    backoff.reset(keys[0])
    value, csrf = accounts.start_session(db, user.id)
    done = RedirectResponse(_safe_next(next), status_code=303)
    auth.set_login_cookies(done, request, value, csrf)
    done.delete_cookie(LOGIN_CSRF)
    log.info("login: %s (user %s)", user.username, user.id)
    return done


@router.post("/logout", response_class=RedirectResponse)
def logout(request: Request, db: DbDep, user: UserDep) -> RedirectResponse:
    # The server forgets the session: a copy of the cookie made before stops working too.
    accounts.end_session(db, request.cookies.get(auth.COOKIE, ""))
    resp = RedirectResponse("/login", status_code=303)
    resp.delete_cookie(auth.COOKIE)
    resp.delete_cookie(auth.CSRF_COOKIE)
    return resp
