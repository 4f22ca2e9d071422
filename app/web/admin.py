"""Admin-only routes: user accounts."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends
from pydantic import BaseModel, Field

from app.services import accounts
from app.web import auth
from app.web.deps import AdminDep, DbDep

router = APIRouter(tags=["admin"], dependencies=[Depends(auth.require_admin)])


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


@router.get("/api/users", response_model=list[UserOut])
def users(db: DbDep) -> list[dict[str, Any]]:
    return [
        {"id": u.id, "username": u.username, "role": u.role, "disabled": u.disabled}
        for u in accounts.list_users(db)
    ]


@router.post("/api/users", status_code=201, response_model=CreatedUser)
def add_user(body: NewUser, db: DbDep, user: AdminDep) -> dict[str, Any]:
    # accounts.AuthError is an Invalid: answered 422 with its message, like a bad body.
    uid = accounts.create_user(db, body.username, body.password, body.role, user.username)
    return {"id": uid, "username": body.username, "role": body.role}


class SessionsEnded(BaseModel):
    ended: int


@router.delete("/api/users/{user_id}/sessions", response_model=SessionsEnded)
def end_sessions(user_id: int, db: DbDep, user: AdminDep) -> dict[str, Any]:
    """Log a user out everywhere (a lost laptop, a leaving co-worker)."""
    return {"ended": accounts.revoke_sessions(db, user_id, "revoked by admin", user.username)}
