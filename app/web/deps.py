"""Request dependencies: the database of the running app."""

from __future__ import annotations

from collections.abc import Iterator

from fastapi import Request
from sqlalchemy.orm import Session

from app.storage.db import Database


def get_db(request: Request) -> Database:
    return request.app.state.db


def read_session(request: Request) -> Iterator[Session]:
    with get_db(request).read() as s:
        yield s
