"""Lab pages for every logged-in user: what is running now (``/running``) and the import
page (``/import``), the browser's way to what ``POST /api/import`` and ``python -m app
import-export`` do."""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path
from typing import Any

from fastapi import APIRouter, File, Request, UploadFile
from fastapi.responses import HTMLResponse

from app.services import access, archive, monitoring, timeline
from app.services.csv_import import CsvImportError, import_csv_export
from app.services.importer import ImportConflict, import_published
from app.services.published_reader import PublishedDataError
from app.services.timeline import fmt_duration
from app.web.deps import DbDep, UserDep
from app.web.pages import templates

router = APIRouter(include_in_schema=False)

RUNNING_REFRESH_S = 5


@router.get("/running", response_class=HTMLResponse)
def running_page(request: Request, db: DbDep, user: UserDep) -> HTMLResponse:
    rows = monitoring.running_sessions(db, access.visible_study_ids(db, user))
    return templates.TemplateResponse(
        request,
        "running.html",
        {"sessions": rows, "refresh_s": RUNNING_REFRESH_S},
    )


def _import_page(
    request: Request, result: dict[str, Any] | None = None, error: str | None = None
) -> HTMLResponse:
    return templates.TemplateResponse(
        request,
        "import.html",
        {
            "csrf": request.state.user.csrf,
            "result": result,
            "error": error,
            "limit_mb": archive.MAX_UPLOAD_BYTES // (1024 * 1024),
        },
        status_code=422 if error else 200,
    )


@router.get("/import", response_class=HTMLResponse)
def import_form(request: Request, user: UserDep) -> HTMLResponse:
    return _import_page(request)


def _platform_export(path: Path) -> bool:
    """A zip whose manifest says it is this platform's csv export, or its published export
    with the study beside it (else: the published layout, imported as a data set)."""
    try:
        with zipfile.ZipFile(path) as zf:
            fmt = json.loads(zf.read("manifest.json")).get("format")
            return bool(fmt == "csv" or (fmt == "published" and "study.json" in zf.namelist()))
    except (OSError, zipfile.BadZipFile, KeyError, json.JSONDecodeError, AttributeError):
        return False


def _export_format(path: Path) -> str:
    with zipfile.ZipFile(path) as zf:
        return str(json.loads(zf.read("manifest.json"))["format"])


@router.post("/import", response_class=HTMLResponse, max_body_size=archive.MAX_UPLOAD_BYTES)
def import_upload(
    request: Request,
    db: DbDep,
    user: UserDep,
    archive_file: UploadFile = File(alias="archive"),
) -> HTMLResponse:
    name = archive_file.filename or "the file"
    with archive.work_dir(request.app.state.settings.data_dir / "tmp") as tmp:
        upload = Path(tmp) / "upload"
        with upload.open("wb") as out:
            shutil.copyfileobj(archive_file.file, out)
        if upload.stat().st_size == 0:
            return _import_page(request, error="No file was chosen (or it is empty).")
        try:
            if _platform_export(upload):
                c = import_csv_export(db, upload, actor=user.username)
                result = {
                    "kind": f"{_export_format(upload)} export",
                    "file": name,
                    "studies": [c.study_id],
                    "lines": [
                        f"{c.sessions} sessions, {c.episodes} episodes ({c.steps} steps), "
                        f"{c.ratings} ratings, {c.answers} questionnaire answers"
                    ],
                }
            else:
                with upload.open("rb") as f:
                    root = archive.extract_published(f, Path(tmp) / "data")
                p = import_published(db, root, actor=user.username)
                created = sum(p.created.values())
                result = {
                    "kind": "published data set",
                    "file": name,
                    "studies": sorted(set(p.study_ids.values())),
                    "lines": [
                        *(f"{kind}, {cond}: {n} episodes" for (kind, cond), n in sorted(
                            p.created.items())),
                        f"{created} episodes imported, {p.unchanged} already there (unchanged)",
                        *(f"warning: {w}" for w in p.warnings),
                    ],
                }  # fmt: skip
        except archive.ArchiveError as e:
            return _import_page(request, error=f"{name}: {e}")
        except (PublishedDataError, ImportConflict, CsvImportError) as e:
            return _import_page(request, error=f"{name}: {str(e).splitlines()[0]}")
    return _import_page(request, result=result)


# -- the session page's timeline ----------------------------------------------------------------


def _timeline_context(request: Request, session_id: int) -> dict[str, Any]:
    tl = timeline.session_timeline(request.app.state.db, session_id)
    return {
        "timeline": tl,
        "tl_finished": tl.status in monitoring.FINISHED,
        "tl_csrf": request.state.user.csrf,
    }


def timeline_for(request: Request, session_id: int) -> dict[str, Any]:
    """For templates/session.html's timeline section (its page checked the access already)."""
    return _timeline_context(request, session_id)


@router.get("/sessions/{session_id}/timeline", response_class=HTMLResponse)
def timeline_fragment(request: Request, session_id: int, db: DbDep, user: UserDep) -> HTMLResponse:
    """The timeline section alone: the session page reloads it when the session moves on."""
    access.require_session(db, user, session_id, "viewer")
    return templates.TemplateResponse(
        request, "_timeline.html", _timeline_context(request, session_id)
    )


templates.env.filters["duration"] = fmt_duration
templates.env.globals["timeline_for"] = timeline_for
