"""Property-based API tests from the app's own OpenAPI schema (schemathesis).

A logged-in experimenter (session cookie and X-CSRF-Token header) calls every documented
operation over the imported published data, the tablet routes with a real tablet token; each
response must be no 5xx, have a declared status code, and match its declared schema.

Left out: routes that need the controller process or start background work, which a fuzzer
would only turn into stray processes: ``POST /api/bc/jobs`` (spawns a training process),
``/api/controller/*`` (proxied to the controller; ``live`` streams forever) and
``POST /api/sessions/{session_id}/record`` (asks the controller to record).
scripts/fuzz.py runs the same with many more examples.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis.specs.openapi.checks import allow_header_conformance, positive_data_acceptance
from sqlalchemy import select

from app.config import Settings
from app.main import create_app
from app.storage.db import Database
from app.storage.models import StudySession
from app.web.auth import issue_tablet_token
from tests.conftest import login

MAX_EXAMPLES = int(os.environ.get("APP_FUZZ_API_EXAMPLES", "8"))
EXCLUDED = [
    {"path_regex": r"^/api/controller/"},
    {"path": "/api/bc/jobs", "method": "POST"},
    {"path": "/api/sessions/{session_id}/record"},
]

# Checks beyond "no 5xx, declared status, conforming body" that this app fails by design:
# - positive_data_acceptance wants a schema-valid request accepted, but the app refuses
#   schema-valid requests on rules no schema states (a published study is read-only, an
#   imported session has no plan, page_size above the configured maximum, n_rep needed when
#   selection is 'fixed'), with a documented 422 that names the rule.
# - allow_header_conformance wants the Allow header of a 405 to list every method of the path;
#   Starlette lists those of the first route that matches the path only.
EXCLUDED_CHECKS = [positive_data_acceptance, allow_header_conformance]

# The schema is read when the module is collected; the fixture below gives this same app its
# database (a private copy of the imported data) before any case runs.
_UNUSED = f"sqlite:///{tempfile.gettempdir()}/schemathesis-never-opened.db"
APP = create_app(Settings(env="test", database_url=_UNUSED))
# /openapi.json needs a login (issue #14); the schema is the app's own, read directly.
schema = schemathesis.openapi.from_dict(APP.openapi())
schema.app = APP
for _rule in EXCLUDED:
    schema = schema.exclude(**_rule)


@pytest.fixture(scope="module")
def app_env(tmp_path_factory, imported_sqlite_template):
    """The app over a private copy of the imported data, logged in, with a tablet token."""
    d = tmp_path_factory.mktemp("schemathesis")
    shutil.copy(imported_sqlite_template, d / "published.db")
    db = Database(f"sqlite:///{d / 'published.db'}")
    app = APP
    app.state.db.dispose()
    app.state.db = db
    app.state.settings = Settings(env="test", database_url=db.url, data_dir=d / "var")
    with TestClient(app) as client:
        login(client, db, username="fuzzer")
        cookies = dict(client.cookies)
        headers = {"X-CSRF-Token": client.headers["X-CSRF-Token"]}
    with db.read() as s:
        session_id = s.scalar(select(StudySession.id).order_by(StudySession.id))
    token = issue_tablet_token(db, session_id, "fuzzer")
    yield {"app": app, "cookies": cookies, "headers": headers, "token": token}
    db.dispose()


@schema.parametrize()
@settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=True,
)
@pytest.mark.slow
def test_api_conforms_to_its_schema(case, app_env):
    if case.path_parameters and "token" in case.path_parameters:
        case.path_parameters["token"] = app_env["token"]
    case.call_and_validate(
        headers=app_env["headers"], cookies=app_env["cookies"], excluded_checks=EXCLUDED_CHECKS
    )


def test_excluded_routes_exist(app_env):
    """The exclusions name real operations, so a renamed route is not silently skipped."""
    paths = app_env["app"].openapi()["paths"]
    assert "/api/sessions/{session_id}/record" in paths
    assert "post" in paths["/api/bc/jobs"]
    assert any(p.startswith("/api/controller/") for p in paths)


def test_ids_beyond_the_integer_range_are_invalid_not_a_crash(app_env):
    # Found by this fuzzer: SQLite's driver raised OverflowError (a 500) for such ids.
    with TestClient(APP) as c:
        c.cookies.update(app_env["cookies"])
        r = c.post(
            "/api/participants/9223372036854775808/exclude",
            json={"reason": "x"},
            headers=app_env["headers"],
        )
        assert r.status_code == 422 and "outside the range" in r.json()["detail"]
        assert c.get("/api/episodes/9223372036854775808").status_code == 422


def test_n_rep_without_fixed_selection_is_invalid_not_a_crash(app_env):
    # Found by this fuzzer: n_rep with the default largest_gap selection raised (a 500).
    with TestClient(APP) as c:
        c.cookies.update(app_env["cookies"])
        r = c.get("/api/studies/1/results", params={"n_rep": 1})
        assert r.status_code == 422 and "n_rep" in r.json()["detail"]
