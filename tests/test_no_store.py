"""Issue #24 item 5: no data after logout.

Every answer but a static file (every logged-in page and JSON answer, the tablet's page and
state, which carry a participant's answers) says ``Cache-Control: no-store``, so the browser's
Back after logout asks the server again and lands on the login page. The route walk is a
TestClient over every GET route of the app; the Back button is Chromium's, against a real server.
"""

from __future__ import annotations

import re
import uuid
from typing import Any

import pytest
from sqlalchemy import select

from app.storage.models import Episode
from app.web.errors import _api_routes, _needs_login

NO_STORE = "no-store"


def _fill(path: str, ids: dict[str, Any]) -> str:
    """``path`` with each ``{param}`` replaced by a real id where there is one (else 1)."""
    return re.sub(r"{(\w+)(?::\w+)?}", lambda m: str(ids.get(m.group(1), 1)), path)


def _setup(client, db) -> dict[str, Any]:
    r = client.post(
        "/api/studies",
        json={"name": f"no-store {uuid.uuid4().hex[:6]}", "kind": "rbf_interpretation"},
    )
    assert r.status_code == 201, r.text
    study = r.json()["id"]
    sid = client.post(f"/api/studies/{study}/participants", json={}).json()["session_id"]
    token = client.post(f"/api/sessions/{sid}/tablet").json()["token"]
    with db.read() as s:
        episode = s.scalar(select(Episode.id).order_by(Episode.id).limit(1))
    return {"study_id": study, "session_id": sid, "token": token, "episode_id": episode}


def test_every_get_route_answers_no_store_and_static_files_cache(imported_db, client_for):
    exp = client_for(imported_db)
    # Nothing listens there: the controller's routes answer at once, in words.
    exp.app.state.settings.controller_url = "http://127.0.0.1:9"
    ids = _setup(exp, imported_db)
    # Every operation with its effective dependencies (those of include_router too).
    routes = [r for r in _api_routes(exp.app) if "GET" in (r.methods or set())]
    assert sum(_needs_login(r) for r in routes) > 30
    missing, statuses = [], {}
    for route in routes:
        url = _fill(route.path_format, ids)
        r = exp.get(url, follow_redirects=False)
        statuses[url] = r.status_code
        if r.headers.get("cache-control") != NO_STORE:
            missing.append(f"{url} ({r.status_code}): {r.headers.get('cache-control')!r}")
    assert missing == []
    # The walk reached real pages and answers, not only refusals.
    ok = [u for u, code in statuses.items() if code == 200]
    assert len(ok) > 25, statuses
    for must in (
        f"/studies/{ids['study_id']}",
        f"/studies/{ids['study_id']}/results",
        f"/sessions/{ids['session_id']}",
        f"/api/sessions/{ids['session_id']}",
        f"/t/{ids['token']}",
        f"/api/tablet/{ids['token']}/state",
        "/running",
    ):
        assert statuses.get(must) == 200, (must, statuses.get(must))

    # Logged out: the refusals (a redirect to the login page, a 401 in words) are not kept
    # either, and the login page itself is asked for afresh.
    anon = client_for(imported_db, role=None)
    for url in (f"/studies/{ids['study_id']}", "/api/studies", "/login"):
        r = anon.get(url, follow_redirects=False)
        assert r.headers.get("cache-control") == NO_STORE, (url, r.status_code)
    # Answers to writes too: a JSON answer carries the same data as a page.
    r = exp.post(f"/api/studies/{ids['study_id']}/participants", json={})
    assert r.status_code == 201 and r.headers["cache-control"] == NO_STORE
    # Static files (style, scripts) hold nothing of a login: they may be cached.
    for asset in ("/static/style.css", "/static/runner.js", "/static/tablet.css"):
        r = anon.get(asset)
        assert r.status_code == 200 and NO_STORE not in r.headers.get("cache-control", ""), asset


# -- Chromium: Back after logout -------------------------------------------------------------


@pytest.fixture(scope="module")
def browser():
    from tests.harness.browser import chromium

    with chromium() as b:
        yield b


@pytest.mark.browser
def test_back_after_logout_shows_the_login_page_not_the_data(imported_db, browser, tmp_path):
    from playwright.sync_api import expect

    from tests.conftest import start_controller, start_server
    from tests.harness.browser import api_client, log_in
    from tests.harness.members import user_id

    username = "back-button-tester"
    user_id(imported_db, username)
    with (
        start_controller(imported_db.url) as ctl,
        start_server(imported_db.url, ctl, tmp_path / "var") as base,
    ):
        with api_client(base, username) as c:
            r = c.post(
                "/api/studies",
                json={"name": f"back button {uuid.uuid4().hex[:6]}", "kind": "rbf_interpretation"},
            )
            study = r.json()["id"]
            sid = c.post(f"/api/studies/{study}/participants", json={}).json()["session_id"]
        ctx = browser.new_context(viewport={"width": 1366, "height": 900})
        page = ctx.new_page()
        try:
            log_in(page, base, username)
            expect(page).to_have_url(base + "/")
            page.goto(f"{base}/studies/{study}/results")
            expect(page.locator("#whoami")).to_have_text(username)
            page.goto(f"{base}/sessions/{sid}")
            expect(page.locator("#whoami")).to_have_text(username)
            # The runner is live (its controller stream is connected) before logging out.
            expect(page.locator("#ctl-status")).not_to_have_text("controller: …")
            page.locator("#logout").click()
            expect(page).to_have_url(re.compile(r"/login"))
            for shown in (f"/sessions/{sid}", f"/studies/{study}/results"):
                page.go_back()
                # Asked afresh, the page sends the browser to the login form: nothing of the
                # data, the user's name or the runner's controller status is on screen.
                expect(page).to_have_url(re.compile(r"/login\?next=" + re.escape(shown)))
                expect(page.get_by_label("Username")).to_be_visible()
                body = page.locator("body").inner_text()
                assert username not in body
                assert "not reachable" not in body and "Session" not in body
                assert page.locator("#whoami").count() == 0
        finally:
            ctx.close()
