"""Request dependencies: the database of the running app and the logged-in user.

Routes declare these as ``Annotated`` aliases so every signature spells a dependency the same
way (and the login guard stays the very callable ``errors._needs_login`` looks for).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session

from app.storage.db import Database
from app.web import auth


def get_db(request: Request) -> Database:
    return request.app.state.db


def read_session(request: Request) -> Iterator[Session]:
    with get_db(request).read() as s:
        yield s


DbDep = Annotated[Database, Depends(get_db)]
"""The app's database."""

ReadSessionDep = Annotated[Session, Depends(read_session)]
"""A read-only session, closed when the request ends."""

UserDep = Annotated[auth.CurrentUser, Depends(auth.require_user)]
"""The logged-in user (any role); unsafe methods must carry the CSRF token."""

AdminDep = Annotated[auth.CurrentUser, Depends(auth.require_admin)]
"""The logged-in user, who must have the admin role; CSRF as ``UserDep``."""
