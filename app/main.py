"""The ASGI app: ``app.main:app``."""

from __future__ import annotations

import logging
import tempfile
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from urllib.parse import quote

from fastapi import Depends, FastAPI, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.config import ROOT, Settings, get_settings
from app.services import archive
from app.storage.db import Database
from app.web import account, admin, api, auth, bc, errors, pages, results, runner, tablet, uploads

STATIC_PREFIX = "/static/"
NO_STORE = "no-store"
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'self'; form-action 'self'"
)


def warm_results(db: Database) -> None:
    from sqlalchemy import select

    from app.services.analyses import study_results
    from app.storage.models import Study

    try:
        with db.read() as s:
            ids = list(s.scalars(select(Study.id)))
        for sid in ids:
            study_results(db, sid)
    except Exception:  # noqa: BLE001 - a warm-up failure only costs the first visit its speed
        logging.getLogger(__name__).exception("warming the results cache failed")


def create_app(settings: Settings | None = None, db: Database | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app_: FastAPI) -> AsyncIterator[None]:
        # The results pages are cached per database state; computing them once at start-up
        # keeps even the first visit fast (tests start many apps and skip this).
        if settings.env != "test":
            threading.Thread(target=warm_results, args=(app_.state.db,), daemon=True).start()
        yield

    application = FastAPI(
        lifespan=lifespan,
        # The schema and its docs page are served below, behind the login like every page.
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
        # Every body is bounded before it is read (a declared Content-Length answers at once;
        # a chunked body stops at the limit): JSON and forms are small; the import route
        # raises its own limit to the archive's.
        max_body_size=errors.SMALL_BODY_BYTES,
        title="Process-oriented imitation learning lab",
        version="0.1.0",
        description="Studies, demonstrations, ratings and analyses for HRI imitation learning.",
    )
    application.state.settings = settings
    application.state.db = db or Database(settings.database_url, settings.sqlite_busy_timeout_ms)
    application.state.login_backoff = auth.BackOff()
    # Extraction folders of uploads a killed process left behind (another live server's stay).
    archive.clean_stale_work_dirs(settings.data_dir / "tmp")
    archive.clean_stale_work_dirs(Path(tempfile.gettempdir()))

    errors.install(application)

    application.add_middleware(SecurityHeaders)

    @application.exception_handler(auth.LoginRequired)
    async def _to_login(request: Request, _exc: auth.LoginRequired) -> RedirectResponse:
        target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
        return RedirectResponse(f"/login?next={quote(target)}", status_code=303)

    logged_in = [Depends(auth.require_user)]
    application.include_router(account.router)
    application.include_router(tablet.router)
    application.include_router(tablet.experimenter, dependencies=logged_in)
    application.include_router(admin.router)
    application.include_router(api.router, dependencies=logged_in)
    application.include_router(results.router, dependencies=logged_in)
    application.include_router(bc.router, dependencies=logged_in)
    application.include_router(uploads.router, dependencies=logged_in)
    application.include_router(runner.router, dependencies=logged_in)
    application.include_router(pages.router, dependencies=logged_in)

    @application.get("/openapi.json", include_in_schema=False, dependencies=logged_in)
    def openapi_schema() -> JSONResponse:
        return JSONResponse(application.openapi())

    @application.get("/docs", include_in_schema=False, dependencies=logged_in)
    def api_docs() -> HTMLResponse:
        return HTMLResponse(
            "<!doctype html><html lang='en'><head><meta charset='utf-8'>"
            "<title>API docs</title><link rel='stylesheet' href='/static/swagger/swagger-ui.css'>"
            "</head><body><div id='swagger-ui'></div>"
            "<script src='/static/swagger/swagger-ui-bundle.js'></script>"
            "<script src='/static/docs.js'></script></body></html>"
        )

    application.mount("/static", StaticFiles(directory=str(ROOT / "static")), name="static")
    # Outside FastAPI's own body-limit layer, which answers some 413s itself in plain text.
    build = application.build_middleware_stack
    application.build_middleware_stack = lambda: errors.JsonTooLarge(build())  # type: ignore[method-assign]
    return application


class SecurityHeaders:
    """The security headers on every HTTP response, as a plain ASGI middleware: a function
    middleware (``@app.middleware("http")``) runs each request in an extra task with its body
    streamed through memory channels, which costs a tablet poll a good part of its time."""

    # Everything is ours, the vendored API docs page included.
    HEADERS = (
        ("X-Content-Type-Options", "nosniff"),
        ("Referrer-Policy", "no-referrer"),
        ("X-Frame-Options", "DENY"),
        ("Content-Security-Policy", CSP),
    )

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        # Every answer but a static file carries a login's data or a participant's state: no
        # browser may keep it, so Back after logout asks the server again (and is sent to the
        # login page) instead of showing the cached page with the user's name on it.
        private = not str(scope.get("path", "")).startswith(STATIC_PREFIX)

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                for name, value in self.HEADERS:
                    headers.setdefault(name, value)
                if private:
                    headers["Cache-Control"] = NO_STORE
            await send(message)

        await self.app(scope, receive, with_headers)


app = create_app()
