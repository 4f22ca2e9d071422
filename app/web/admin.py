"""Admin-only routes: user accounts."""

from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException, Request
from pydantic import BaseModel, Field
from sqlalchemy import select

from app.storage.models import User
from app.web import auth
from app.web.deps import get_db

router = APIRouter(tags=["admin"], dependencies=[Depends(auth.require_admin)])


class NewUser(BaseModel):
    username: str = Field(min_length=1, max_length=80)
    password: str = Field(min_length=10, max_length=200)
    role: str = Field("experimenter", pattern="^(admin|experimenter)$")


@router.get("/api/users")
def users(request: Request) -> list[dict]:
    with get_db(request).read() as s:
        return [
            {"id": u.id, "username": u.username, "role": u.role, "disabled": u.disabled}
            for u in s.scalars(select(User).order_by(User.id))
        ]


@router.post("/api/users", status_code=201)
def add_user(request: Request, body: NewUser, user=Depends(auth.require_admin)) -> dict:
    try:
        uid = auth.create_user(
            get_db(request), body.username, body.password, body.role, user.username
        )
    except auth.AuthError as e:
        raise HTTPException(422, str(e)) from None
    return {"id": uid, "username": body.username, "role": body.role}
