"""The ASGI app: ``app.main:app``."""

from __future__ import annotations

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from app.config import ROOT, Settings, get_settings
from app.storage.db import Database
from app.web import api, bc, errors, pages, results


def create_app(settings: Settings | None = None, db: Database | None = None) -> FastAPI:
    settings = settings or get_settings()
    application = FastAPI(
        title="Process-oriented imitation learning lab",
        version="0.1.0",
        description="Studies, demonstrations, ratings and analyses for HRI imitation learning.",
    )
    application.state.settings = settings
    application.state.db = db or Database(settings.database_url, settings.sqlite_busy_timeout_ms)
    errors.install(application)
    application.include_router(api.router)
    application.include_router(results.router)
    application.include_router(bc.router)
    application.include_router(pages.router)
    application.mount("/static", StaticFiles(directory=str(ROOT / "static")), name="static")
    return application


app = create_app()
