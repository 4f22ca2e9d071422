"""Upload of a published-layout archive: ``POST /api/import``.

Imports exactly like ``python -m app import-published``: the archive is extracted safely
(app/services/archive.py) into a temporary folder, read and validated completely, and written
in one transaction, so a bad file writes nothing. The body is limited to
``archive.MAX_UPLOAD_BYTES``: a declared Content-Length above it is refused before anything is
read, and the bytes received are counted too, for a client that sends no length or a false one.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

from fastapi import File, HTTPException, Request, Response, UploadFile
from fastapi.routing import APIRoute, APIRouter
from pydantic import BaseModel
from starlette.types import Message

from app.services import archive
from app.services.importer import ImportConflict, import_published
from app.services.published_reader import PublishedDataError
from app.web.deps import DbDep, UserDep
from app.web.errors import CONFLICT, INVALID, TOO_LARGE

_TOO_LARGE = f"upload larger than the limit of {archive.MAX_UPLOAD_BYTES} bytes"


class _LimitedBodyRoute(APIRoute):
    """Stops reading the request body at ``archive.MAX_UPLOAD_BYTES``."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def limited(request: Request) -> Response:
            declared = request.headers.get("content-length", "")
            if declared.isdigit() and int(declared) > archive.MAX_UPLOAD_BYTES:
                raise HTTPException(413, f"{_TOO_LARGE} (Content-Length {declared})")
            received = 0
            receive = request.receive

            async def counting() -> Message:
                nonlocal received
                message = await receive()
                received += len(message.get("body", b""))
                if received > archive.MAX_UPLOAD_BYTES:
                    # Raised inside the body parser, which lets HTTPException through as is.
                    raise HTTPException(413, _TOO_LARGE)
                return message

            return await handler(Request(request.scope, counting))

        return limited


router = APIRouter(
    tags=["api"], route_class=_LimitedBodyRoute, max_body_size=archive.MAX_UPLOAD_BYTES
)


class CreatedCount(BaseModel):
    study_kind: str
    condition: str
    episodes: int


class ImportOut(BaseModel):
    created: list[CreatedCount]
    episodes_created: int
    unchanged: int
    warnings: list[str]
    study_ids: dict[str, int]


@router.post(
    "/api/import",
    response_model=ImportOut,
    responses={
        **TOO_LARGE,
        **CONFLICT,
        **INVALID,
    },
)
def import_archive(
    request: Request,
    db: DbDep,
    user: UserDep,
    archive_file: UploadFile = File(
        alias="archive",
        description="a .zip, .tar.gz or .tar.xz holding human_feature_experiment/, "
        "robot_factor_experiment/ and evaluation_experiment/ (at the top or in one folder)",
    ),
) -> ImportOut:
    with archive.work_dir(request.app.state.settings.data_dir / "tmp") as tmp:
        try:
            root = archive.extract_published(archive_file.file, Path(tmp))
            summary = import_published(db, root, actor=user.username)
        except archive.ArchiveError as e:
            raise HTTPException(e.status, str(e)) from None
        except PublishedDataError as e:
            raise HTTPException(422, str(e)) from None
        except ImportConflict as e:
            raise HTTPException(409, str(e)) from None
    return ImportOut(
        created=[
            CreatedCount(study_kind=kind, condition=cond, episodes=n)
            for (kind, cond), n in sorted(summary.created.items())
        ],
        episodes_created=sum(summary.created.values()),
        unchanged=summary.unchanged,
        warnings=summary.warnings,
        study_ids=summary.study_ids,
    )
