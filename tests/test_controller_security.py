"""Only the web server commands the controller; a web page in the experimenter's browser cannot
release the e-stop (issue #14, item 2). The controller runs as a real process over HTTP."""

from __future__ import annotations

import os
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest
from sqlalchemy import select

from app import signing
from app.controller.service import LOGIN_COOKIE
from app.services.controller_client import ControllerClient
from app.storage.models import AuditEvent
from tests.conftest import CHROMIUM, CHROMIUM_ARGS, start_controller

SECRET = os.environ["APP_SECRET_KEY"]


@pytest.fixture
def controller(imported_db):
    with start_controller(imported_db.url) as base:
        yield base


def _estop(base: str) -> bool:
    return httpx.get(base + "/state").json()["estop"]


def test_commands_need_the_web_servers_signature(controller, imported_db):
    base = controller
    for path in ("/episodes", "/stop"):
        r = httpx.post(base + path, json={"trial_id": 1, "mode": "wizard_of_oz"})
        assert r.status_code == 401 and "web app" in r.json()["detail"], path
    # A signature made with another secret, for another path, or used twice is refused.
    forged = signing.sign_request("another-secret-of-at-least-32-bytes!", "POST", "/stop")
    r = httpx.post(base + "/stop", headers={signing.HEADER: forged})
    assert r.status_code == 403 and r.json()["detail"] == "bad signature"
    other_path = signing.sign_request(SECRET, "POST", "/estop/release")
    assert httpx.post(base + "/stop", headers={signing.HEADER: other_path}).status_code == 403
    sig = signing.sign_request(SECRET, "POST", "/stop")
    assert httpx.post(base + "/stop", headers={signing.HEADER: sig}).status_code == 200
    r = httpx.post(base + "/stop", headers={signing.HEADER: sig})
    assert r.status_code == 403 and r.json()["detail"] == "signature already used"
    old = signing.sign_request(SECRET, "POST", "/stop", now=time.time() - 120)
    r = httpx.post(base + "/stop", headers={signing.HEADER: old})
    assert r.status_code == 403 and "expired" in r.json()["detail"]
    # The signed body is the body sent: a changed episode request is refused.
    body = b'{"trial_id": 1, "mode": "wizard_of_oz"}'
    sig = signing.sign_request(SECRET, "POST", "/episodes", body)
    r = httpx.post(
        base + "/episodes",
        content=body.replace(b"1", b"2"),
        headers={signing.HEADER: sig, "Content-Type": "application/json"},
    )
    assert r.status_code == 403
    # The live stream is for the web server or a logged-in user.
    assert httpx.get(base + "/live", params={"limit": 1}).status_code == 401


def test_estop_needs_no_login_but_release_needs_an_experimenter(controller, imported_db):
    base = controller
    assert httpx.post(base + "/estop").json()["estop"] is True  # anyone may stop the robot
    assert _estop(base)
    r = httpx.post(base + "/estop/release")
    assert r.status_code == 401 and "experimenter" in r.json()["detail"]
    # What a foreign web page can send without a CORS preflight is refused outright.
    r = httpx.post(
        base + "/estop/release",
        headers={
            "Origin": "http://evil.example",
            "Content-Type": "application/x-www-form-urlencoded",
        },
        content=b"x=1",
    )
    assert r.status_code == 415
    cookie = signing.cookie_value(SECRET, {"uid": 1, "user": "ann", "role": "experimenter"})
    r = httpx.post(
        base + "/estop/release",
        headers={"Origin": "http://evil.example", "Cookie": f"{LOGIN_COOKIE}={cookie}"},
    )
    assert r.status_code == 403 and "cross-origin" in r.json()["detail"]
    # A viewer is logged in, but does not release.
    viewer = signing.cookie_value(SECRET, {"uid": 2, "user": "vic", "role": "viewer"})
    r = httpx.post(base + "/estop/release", headers={"Cookie": f"{LOGIN_COOKIE}={viewer}"})
    assert r.status_code == 401
    assert _estop(base)
    # The experimenter on the live page releases it, and the release is audited with her name.
    r = httpx.post(base + "/estop/release", headers={"Cookie": f"{LOGIN_COOKIE}={cookie}"})
    assert r.status_code == 200 and not _estop(base)
    with imported_db.read() as s:
        ev = s.scalars(select(AuditEvent).where(AuditEvent.action == "estop_release")).all()
    assert [e.actor for e in ev] == ["ann"]
    # The web server's signed release works too (it audits it itself).
    httpx.post(base + "/estop")
    assert ControllerClient(base, SECRET).post("/estop/release").status_code == 200


def test_live_page_needs_a_ticket_from_the_web_app(controller):
    base = controller
    r = httpx.get(base + "/")
    assert r.status_code == 401 and "/controller" in r.text
    assert httpx.get(base + "/", params={"ticket": "forged"}).status_code == 401
    r = httpx.get(
        base + "/", params={"ticket": signing.issue_ticket(SECRET, 1, "ann", "experimenter")}
    )
    # A ticket logs in and leaves the address bar at once.
    assert r.status_code == 303 and r.headers["location"] == "/"
    set_cookie = r.headers["set-cookie"]
    assert "HttpOnly" in set_cookie and "samesite=strict" in set_cookie.lower()
    with httpx.Client(base_url=base) as c:
        t = signing.issue_ticket(SECRET, 1, "ann", "experimenter")
        assert c.get("/", params={"ticket": t}, follow_redirects=True).status_code == 200
        assert "EMERGENCY STOP" in c.get("/").text
        with c.stream("GET", "/live", params={"limit": 1}) as live:
            assert live.status_code == 200


def test_ticket_expires(monkeypatch):
    t = signing.issue_ticket(SECRET, 1, "ann", "experimenter")
    assert signing.read_ticket(SECRET, t)["user"] == "ann"
    with pytest.raises(ValueError):
        signing.read_ticket(SECRET, t, max_age_s=-1)
    with pytest.raises(ValueError):
        signing.read_ticket("x" * 40, t)


class _EvilPage(BaseHTTPRequestHandler):
    """Another web site the experimenter has open: it tries every no-preflight way in."""

    target = ""

    def do_GET(self) -> None:  # noqa: N802 - the stdlib's name
        t = self.target
        page = f"""<!doctype html><title>cute cats</title>
<form id="f" method="post" action="{t}/estop/release" target="sink"><input name="x" value="1"></form>
<iframe name="sink"></iframe>
<script>
fetch("{t}/estop/release", {{method: "POST", mode: "no-cors", body: "x",
                              credentials: "include"}}).finally(() => {{
  fetch("{t}/estop/release", {{method: "POST", mode: "no-cors", credentials: "include"}})
    .finally(() => {{ document.getElementById("f").submit(); window.tried = true; }});
}});
</script>"""
        body = page.encode()
        self.send_response(200)
        self.send_header("Content-Type", "text/html")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args: object) -> None:
        pass


@pytest.mark.browser
def test_a_cross_origin_page_in_chromium_cannot_release_the_estop(controller):
    sync_api = pytest.importorskip("playwright.sync_api")
    if not CHROMIUM.exists():
        pytest.skip(f"Chromium not installed at {CHROMIUM} (set APP_TEST_CHROMIUM)")
    base = controller
    _EvilPage.target = base
    evil = ThreadingHTTPServer(("127.0.0.1", 0), _EvilPage)
    threading.Thread(target=evil.serve_forever, daemon=True).start()
    try:
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
            )
            try:
                ctx = browser.new_context()
                page = ctx.new_page()
                # The experimenter is logged in on the controller's live page, as on a lab day.
                t = signing.issue_ticket(SECRET, 1, "ann", "experimenter")
                page.goto(f"{base}/?ticket={t}")
                assert page.locator("#estop").is_visible()
                page.click("#estop")
                deadline = time.monotonic() + 5
                while not _estop(base):
                    assert time.monotonic() < deadline
                    time.sleep(0.05)
                # ... and opens another site in the same browser.
                refused = httpx.get(base + "/state").json()["refused_requests"]
                other = ctx.new_page()
                other.goto(f"http://localhost:{evil.server_address[1]}/")
                other.wait_for_function("window.tried === true", timeout=10_000)
                other.wait_for_load_state("load")
                time.sleep(0.5)
                assert _estop(base), "a foreign page released the e-stop"
                # Its three tries reached the controller and were refused there (not lost on
                # the way, which would prove nothing).
                st = httpx.get(base + "/state").json()
                assert st["refused_requests"] - refused == 3
                # The live page's own button releases it: the same browser, the same login,
                # once its confirmation is accepted.
                asked: list[str] = []
                page.once("dialog", lambda d: (asked.append(d.message), d.accept()))
                page.click("#release")
                deadline = time.monotonic() + 5
                while _estop(base):
                    assert time.monotonic() < deadline, "the live page could not release"
                    page.wait_for_timeout(50)  # (lets Playwright dispatch the dialog event)
                assert asked and "Release the emergency stop?" in asked[0], asked
            finally:
                browser.close()
    finally:
        evil.shutdown()
