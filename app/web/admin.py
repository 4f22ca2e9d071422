"""Admin-only routes: user accounts (JSON and the users page) and the audit-log viewer.

The lab pages every logged-in user has beside them (``/running``, ``/import``: app.web.lab)
are included through this module's router, which main includes, so that a new page needs no
second wiring.
"""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Depends, Form, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from pydantic import BaseModel, Field
from sqlalchemy import func, or_, select

from app.services import accounts, user_admin
from app.services.errors import ServiceError
from app.storage import audit
from app.storage.models import ROLES, AuditEvent, StudySession
from app.web import auth, lab
from app.web.deps import AdminDep, DbDep, ReadSessionDep
from app.web.pages import bounded_page, templates

router = APIRouter(tags=["admin"])
_admin = APIRouter(dependencies=[Depends(auth.require_admin)])


class NewUser(BaseModel):
    username: str = Field(min_length=1, max_length=80)
    password: str = Field(min_length=10, max_length=200)
    role: str = Field("experimenter", pattern="^(admin|experimenter)$")


class UserOut(BaseModel):
    id: int
    username: str
    role: str
    disabled: bool


class CreatedUser(BaseModel):
    id: int
    username: str
    role: str


@_admin.get("/api/users", response_model=list[UserOut])
def users(db: DbDep) -> list[dict[str, Any]]:
    return [
        {"id": u.id, "username": u.username, "role": u.role, "disabled": u.disabled}
        for u in accounts.list_users(db)
    ]


@_admin.post("/api/users", status_code=201, response_model=CreatedUser)
def add_user(body: NewUser, db: DbDep, user: AdminDep) -> dict[str, Any]:
    # accounts.AuthError is an Invalid: answered 422 with its message, like a bad body.
    uid = accounts.create_user(db, body.username, body.password, body.role, user.username)
    return {"id": uid, "username": body.username, "role": body.role}


class SessionsEnded(BaseModel):
    ended: int


@_admin.delete("/api/users/{user_id}/sessions", response_model=SessionsEnded)
def end_sessions(user_id: int, db: DbDep, user: AdminDep) -> dict[str, Any]:
    """Log a user out everywhere (a lost laptop, a leaving co-worker)."""
    return {"ended": accounts.revoke_sessions(db, user_id, "revoked by admin", user.username)}


# -- the users page ---------------------------------------------------------------------------


def _users_page(
    request: Request,
    db: DbDep,
    user: AdminDep,
    values: dict[str, str] | None = None,
    errors: dict[str, str] | None = None,
    done: str | None = None,
) -> HTMLResponse:
    settings = request.app.state.settings
    rows = user_admin.user_summaries(
        db, settings.session_idle_minutes * 60, settings.session_hours * 3600
    )
    return templates.TemplateResponse(
        request,
        "admin_users.html",
        {
            "users": rows,
            "roles": ROLES,
            "me": user,
            "csrf": user.csrf,
            "values": {"username": "", "role": "experimenter", **(values or {})},
            "errors": errors or {},
            "done": done or request.query_params.get("done"),
        },
        status_code=422 if errors else 200,
    )


@_admin.get("/admin/users", response_class=HTMLResponse, include_in_schema=False)
def users_page(request: Request, db: DbDep, user: AdminDep) -> HTMLResponse:
    return _users_page(request, db, user)


def _field_of(message: str) -> str:
    return "password" if message.startswith("password") else "username"


def _said(e: Exception) -> str:
    """An account refusal ("password: at least 10 characters") as a sentence."""
    text = str(e)
    return text[:1].upper() + text[1:] + ("" if text.endswith(".") else ".")


@_admin.post("/admin/users", response_class=HTMLResponse, include_in_schema=False)
def create_user_form(
    request: Request,
    db: DbDep,
    user: AdminDep,
    username: str = Form(""),
    role: str = Form("experimenter"),
    password: str = Form(""),
) -> Response:
    values = {"username": username, "role": role}
    errors: dict[str, str] = {}
    # Every field checked before any is reported: a wrong role does not hide a weak password.
    if role not in ROLES:
        errors["role"] = f"Choose one of {', '.join(ROLES)}."
    name = username.strip()
    try:
        name = accounts.normalise_username(name)
    except accounts.AuthError as e:
        errors["username"] = _said(e)
    try:
        accounts.check_password(password, name)
    except accounts.AuthError as e:
        errors["password"] = _said(e)
    try:
        if not errors:
            accounts.create_user(db, name, password, role, user.username)
    except accounts.AuthError as e:
        errors[_field_of(str(e))] = _said(e)
    if errors:
        return _users_page(request, db, user, values, errors)
    return RedirectResponse(
        f"/admin/users?done=User {username.strip()} created ({role}).", status_code=303
    )


def _act(request: Request, db: DbDep, user: AdminDep, do: Any, done: str) -> Response:
    try:
        do()
    except ServiceError as e:
        return _users_page(request, db, user, errors={"table": str(e)})
    return RedirectResponse(f"/admin/users?done={done}", status_code=303)


@_admin.post("/admin/users/{user_id}/role", response_class=HTMLResponse, include_in_schema=False)
def change_role_form(
    request: Request, user_id: int, db: DbDep, user: AdminDep, role: str = Form("")
) -> Response:
    return _act(
        request,
        db,
        user,
        lambda: user_admin.set_role(db, user_id, role, user.username),
        f"Role of user {user_id} set to {role}.",
    )


@_admin.post("/admin/users/{user_id}/disable", response_class=HTMLResponse, include_in_schema=False)
def disable_form(request: Request, user_id: int, db: DbDep, user: AdminDep) -> Response:
    if user_id == user.id:
        return _users_page(request, db, user, errors={"table": "You cannot disable yourself."})
    return _act(
        request,
        db,
        user,
        lambda: user_admin.set_disabled(db, user_id, True, user.username),
        f"User {user_id} disabled: its sessions ended.",
    )


@_admin.post("/admin/users/{user_id}/enable", response_class=HTMLResponse, include_in_schema=False)
def enable_form(request: Request, user_id: int, db: DbDep, user: AdminDep) -> Response:
    return _act(
        request,
        db,
        user,
        lambda: user_admin.set_disabled(db, user_id, False, user.username),
        f"User {user_id} enabled.",
    )


@_admin.post(
    "/admin/users/{user_id}/end-sessions", response_class=HTMLResponse, include_in_schema=False
)
def end_sessions_form(request: Request, user_id: int, db: DbDep, user: AdminDep) -> Response:
    n: list[int] = []
    reply = _act(
        request,
        db,
        user,
        lambda: n.append(accounts.revoke_sessions(db, user_id, "revoked by admin", user.username)),
        "",
    )
    if isinstance(reply, RedirectResponse):
        return RedirectResponse(
            f"/admin/users?done=Sessions of user {user_id} ended: {n[0]}.", status_code=303
        )
    return reply


# -- the audit log ----------------------------------------------------------------------------

AUDIT_PAGE_SIZE = 50
# A full walk of the chain costs about 25 µs an event here (20,000 events: 0.5 s on the lab's
# 2-core machine, measured), so the page verifies it on every visit up to this many events and
# on request beyond; `python -m app verify` checks the rows and episodes besides.
AUTO_VERIFY_MAX = 20_000


@_admin.get("/admin/audit", response_class=HTMLResponse, include_in_schema=False)
def audit_page(
    request: Request,
    s: ReadSessionDep,
    user: AdminDep,
    actor: str = "",
    action: str = "",
    subject: str = "",
    study: str = "",
    page: str = "",
    verify: str = "",
) -> HTMLResponse:
    q = select(AuditEvent)
    notes: list[str] = []
    if actor.strip():
        q = q.where(AuditEvent.actor == actor.strip())
    if action.strip():
        q = q.where(AuditEvent.action == action.strip())
    if subject.strip():
        q = q.where(AuditEvent.target.like(f"%{subject.strip()}%"))
    if study.strip():
        if study.strip().isdigit():
            # The study's own events and those of its sessions (consent, pauses, finish).
            sessions = [
                f"session:{i}"
                for i in s.scalars(
                    select(StudySession.id).where(StudySession.study_id == int(study))
                )
            ]
            q = q.where(
                or_(
                    AuditEvent.target == f"study:{int(study)}",
                    AuditEvent.target.in_(sessions),
                    AuditEvent.details["study_id"].as_integer() == int(study),
                )
            )
        else:
            notes.append(f"Study “{study[:40]}” is not a study number: the filter is ignored.")
    total = int(s.scalar(select(func.count()).select_from(q.subquery())) or 0)
    pages = max(1, -(-total // AUDIT_PAGE_SIZE))
    n, why = bounded_page(page, pages)
    if why:
        notes.append(why)
    events = list(
        s.scalars(
            q.order_by(AuditEvent.id.desc())
            .offset((n - 1) * AUDIT_PAGE_SIZE)
            .limit(AUDIT_PAGE_SIZE)
        )
    )
    head = audit.head(s)
    count = head[0] if head else 0
    chain: dict[str, Any] | None = None
    if verify or count <= AUTO_VERIFY_MAX:
        t0 = time.perf_counter()
        ok, message = audit.verify_chain(s)
        chain = {"ok": ok, "message": message, "seconds": time.perf_counter() - t0}
    filters = {"actor": actor, "action": action, "subject": subject, "study": study}
    return templates.TemplateResponse(
        request,
        "admin_audit.html",
        {
            "events": events,
            "total": total,
            "page": n,
            "pages": pages,
            "notes": notes,
            "head": head,
            "chain": chain,
            "filters": filters,
            "query": {k: v for k, v in filters.items() if v},
            "actions": list(s.scalars(select(AuditEvent.action).distinct().order_by("action"))),
        },
    )


router.include_router(_admin)
router.include_router(lab.router, dependencies=[Depends(auth.require_user)])
