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


# -- the user's own password --------------------------------------------------------------------


def _password_page(
    request: Request, user: auth.CurrentUser, errors: dict[str, str] | None = None
) -> HTMLResponse:
    return templates.TemplateResponse(
        request,
        "account_password.html",
        {
            "me": user,
            "csrf": user.csrf,
            "errors": errors or {},
            "done": request.query_params.get("done") == "1",
        },
        status_code=422 if errors else 200,
    )


@router.get("/account/password", response_class=HTMLResponse)
def password_form(request: Request, user: UserDep) -> HTMLResponse:
    return _password_page(request, user)


@router.post("/account/password", response_class=HTMLResponse, response_model=None)
def change_password(
    request: Request,
    db: DbDep,
    user: UserDep,
    current: str = Form(""),
    new: str = Form(""),
    confirm: str = Form(""),
) -> Response:
    """A new password ends every login session of the account (a stolen cookie dies with the
    old password); this browser is logged in again at once with a fresh session, so the one
    who changed it is not sent to the login page."""
    errors: dict[str, str] = {}
    if accounts.authenticate(db, user.username, current) is None:
        errors["current"] = "This is not your current password."
    try:
        accounts.check_password(new, user.username)
    except accounts.AuthError as e:
        errors["new"] = str(e).removeprefix("password: ").capitalize() + "."
    if "new" not in errors and new == current:
        errors["new"] = "Choose a password different from the current one."
    if new != confirm:
        errors["confirm"] = "The two new passwords differ."
    if errors:
        return _password_page(request, user, errors)
    accounts.set_password(db, user.id, new, user.username)
    value, csrf = accounts.start_session(db, user.id)
    done = RedirectResponse("/account/password?done=1", status_code=303)
    auth.set_login_cookies(done, request, value, csrf)
    log.info("password changed: %s (user %s)", user.username, user.id)
    return done
