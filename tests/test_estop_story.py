"""The e-stop in the session's story (issue #24 item 4): an e-stop during a recording, its
release (confirmed for the session it concerns, with who and from where), the controller out of
reach and restarted while a session runs: on the session's timeline, in sessions.csv and the
episode's flags. Over the HTTP API with the real controller process; the release dialog in
Chromium."""

from __future__ import annotations

import contextlib
import csv
import io
import os
import re
import subprocess
import sys
import time
import zipfile
from typing import Any

import httpx
import pytest
from sqlalchemy import select

from app.services import timeline
from app.storage.models import AuditEvent, Episode
from tests.conftest import (
    ROOT,
    _free_port,
    login,
    start_controller,
    start_server,
    stop_process,
    wait_until_serving,
)
from tests.harness import logs as test_logs

pytestmark = [pytest.mark.slow]


def _ok(r: httpx.Response, code: int = 200) -> Any:
    assert r.status_code == code, f"{r.request.method} {r.request.url}: {r.status_code} {r.text}"
    return r.json()


def _wait(pred, what: str, timeout: float = 60.0) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        if out := pred():
            return out
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def _session(c, name: str) -> tuple[int, int, str]:
    study = _ok(c.post("/api/studies", json={"name": name, "kind": "rbf_interpretation"}), 201)
    added = _ok(c.post(f"/api/studies/{study['id']}/participants", json={}), 201)
    sid = added["session_id"]
    _ok(c.post(f"/api/sessions/{sid}/actions", json={"kind": "consent", "consent_version": "v1"}))
    return study["id"], sid, added["code"]


def _sessions_csv(c, study_id: int) -> dict[str, dict[str, str]]:
    r = c.get(f"/api/studies/{study_id}/export?format=csv")
    assert r.status_code == 200, r.text
    z = zipfile.ZipFile(io.BytesIO(r.content))
    rows = list(csv.DictReader(io.StringIO(z.read("sessions.csv").decode())))
    episodes = list(csv.DictReader(io.StringIO(z.read("episodes.csv").decode())))
    codebook = z.read("CODEBOOK.md").decode()
    return {
        "sessions": {r["session_id"]: r for r in rows},
        "episodes": {e["episode_id"]: e for e in episodes},
        "codebook": codebook,
    }


def test_an_estop_during_a_recording_and_its_confirmed_release(imported_db, client_for):
    exp = client_for(imported_db)
    study_id, sid, code = _session(exp, "estop story")
    _, other_sid, _ = _session(exp, "estop story, another study")
    page = {"Referer": f"http://testserver/sessions/{sid}"}
    with start_controller(imported_db.url) as ctl:
        exp.app.state.settings.controller_url = ctl

        def state() -> dict[str, Any]:
            return httpx.get(ctl + "/state", timeout=10).json()

        eid = _ok(exp.post(f"/api/sessions/{sid}/record"))["episode_id"]
        _wait(lambda: (st := state())["running"] and (st.get("step") or 0) >= 5, "step 5")
        out = _ok(exp.post("/api/controller/estop", json={"session_id": other_sid}, headers=page))
        # The episode it stopped decides the session, not the page's guess.
        assert out["estop"] is True and out["episode_id"] == eid
        _wait(lambda: not state()["running"], "the e-stopped episode to end")

        concern = _ok(exp.get("/api/controller/estop/session"))
        assert concern["session"]["session_id"] == sid
        assert concern["session"]["participant"] == code
        assert concern["session"]["study"] == "estop story"
        assert re.fullmatch(r"1\.1 \((normal|diversion):RBF-\d\)", concern["session"]["trial"])
        assert code in concern["describe"] and "estop story" in concern["describe"]

        # A release that names no session, or another one, is refused in words.
        r = exp.post("/api/controller/estop/release", headers=page)
        assert r.status_code == 409, r.text
        assert f"session {sid}" in r.json()["detail"] and code in r.json()["detail"]
        assert "confirm" in r.json()["detail"]
        r = exp.post(
            "/api/controller/estop/release", json={"confirm_session_id": other_sid}, headers=page
        )
        assert r.status_code == 409, r.text
        assert f"session {other_sid} is not the session the e-stop concerns" in r.json()["detail"]
        assert state()["estop"] is True
        out = _ok(
            exp.post(
                "/api/controller/estop/release", json={"confirm_session_id": sid}, headers=page
            )
        )
        assert out["estop"] is False and state()["estop"] is False
        # Nothing engaged: a release needs no confirmation (as before).
        _ok(exp.post("/api/controller/estop/release"))
        assert _ok(exp.get("/api/controller/estop/session"))["session"] is None

    with imported_db.read() as s:
        ep = s.get(Episode, eid)
        assert ep.incomplete and "estopped" in ep.flags
        evs = list(
            s.scalars(
                select(AuditEvent)
                .where(AuditEvent.action.in_(["estop", "estop_release"]))
                .order_by(AuditEvent.id)
            )
        )
    assert [(e.action, e.target) for e in evs] == [
        ("estop", f"session:{sid}"),
        ("estop_release", f"session:{sid}"),
        ("estop_release", None),
    ]
    assert evs[0].details["episode_id"] == eid and evs[0].details["page"] == f"/sessions/{sid}"
    assert evs[1].actor == "test-experimenter"
    assert evs[1].details.items() >= {"client": "testclient", "page": f"/sessions/{sid}"}.items()
    assert evs[1].details["confirmed_session"] == sid

    # The timeline: the episode stopped by the e-stop, the stop and the release (who, where,
    # how long the robot stood still).
    tl = {e.what: e for e in timeline.session_timeline(imported_db, sid).events}
    assert "stopped by the e-stop" in tl["episode recorded"].detail
    assert f"episode #{eid} stopped" in tl["e-stop pressed"].detail
    assert "by test-experimenter from testclient" in tl["e-stop released"].detail
    assert tl["e-stop released"].duration_s is not None
    html = exp.get(f"/sessions/{sid}/timeline").text
    assert "e-stop pressed" in html and "e-stop released" in html
    assert "e-stop" not in exp.get(f"/sessions/{other_sid}/timeline").text

    out = _sessions_csv(exp, study_id)
    row = out["sessions"][str(sid)]
    assert row["estops"] == "1"
    assert re.fullmatch(
        r"test-experimenter from testclient at \d\d:\d\d:\d\d", row["estop_releases"]
    )
    assert row["controller_losses"] == "0" and row["controller_restarts"] == "0"
    assert "estopped" in out["episodes"][str(eid)]["flags"].split(";")
    for col in ("estops", "estop_releases", "controller_losses", "controller_restarts",
                "episodes_cut_off"):  # fmt: skip
        assert f"| `{col}` |" in out["codebook"], col


@contextlib.contextmanager
def _controller_on(database_url: str, port: int, procs: list[Any]):
    """The controller process on ``port`` (a restart comes back where the server looks)."""
    env = {**os.environ, "APP_DATABASE_URL": database_url, "APP_ENV": "test"}
    code = "import sys; from app.controller.service import main; sys.exit(main(sys.argv[1:]))"
    log = test_logs.log_file(f"controller-{len(procs)}")
    with log.open("w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-c", code, "--port", str(port), "--robot", "sim", "--pose", "replay"],
            cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
    procs.append(proc)
    wait_until_serving(proc, f"http://127.0.0.1:{port}/state", log)
    try:
        yield
    finally:
        stop_process(proc)


def test_the_controller_lost_mid_recording_and_restarted(imported_db, tmp_path):
    port = _free_port()
    procs: list[Any] = []
    ctl_url = f"http://127.0.0.1:{port}"
    with start_server(imported_db.url, ctl_url, tmp_path / "var") as base:
        exp = httpx.Client(base_url=base, timeout=60)
        login(exp, imported_db, username="lab-experimenter")
        study_id, sid, _ = _session(exp, "controller lost")

        def live_once() -> None:
            # The session page's stream: its first bytes (an error event when unreachable).
            with exp.stream("GET", f"/api/controller/live?session_id={sid}") as r:
                assert r.status_code == 200
                next(r.iter_bytes())

        with _controller_on(imported_db.url, port, procs):
            boot = httpx.get(ctl_url + "/state").json()["boot_id"]
            live_once()  # reachable: nothing to tell
            eid = _ok(exp.post(f"/api/sessions/{sid}/record"))["episode_id"]
            _wait(lambda: (httpx.get(ctl_url + "/state").json().get("step") or 0) >= 5, "step 5")
            procs[0].kill()  # the controller dies mid-recording
            procs[0].wait(timeout=10)
        live_once()
        live_once()  # a retry of the page's stream tells the loss once
        with _controller_on(imported_db.url, port, procs):
            assert httpx.get(ctl_url + "/state").json()["boot_id"] != boot
            live_once()
            live_once()

        tl = timeline.session_timeline(imported_db, sid).events
        told = [(e.what, e.detail) for e in tl if "controller" in e.what]
        assert [w for w, _ in told] == [
            "controller not reachable",
            "controller restarted",  # its report of the episode it found cut off
            "controller restarted",  # and the page's stream reaching the new process
        ], told
        assert f"episode #{eid} cut off (incomplete)" in told[1][1]
        back = next(e for e in tl if e.what == "controller restarted" and not e.detail)
        assert back.duration_s is not None  # how long the controller was out of reach
        ep_item = next(e for e in tl if e.what == "episode recorded")
        assert "cut off: the controller was lost (incomplete)" in ep_item.detail

        row = _sessions_csv(exp, study_id)["sessions"][str(sid)]
        assert row["controller_losses"] == "1"
        assert row["controller_restarts"] == "1"  # one restart, told twice
        assert row["episodes_cut_off"] == str(eid)


@pytest.mark.browser
def test_the_release_dialog_names_the_session(imported_db, tmp_path):
    from playwright.sync_api import expect

    from app.web.auth import create_user
    from tests.conftest import TEST_PASSWORD
    from tests.harness.browser import api_client, chromium, logged_in_page

    create_user(imported_db, "dialog-experimenter", TEST_PASSWORD, "experimenter", actor="test")
    with (
        start_controller(imported_db.url) as ctl,
        start_server(imported_db.url, ctl, tmp_path / "var") as base,
    ):
        with api_client(base, "dialog-experimenter") as c:
            _, sid, code = _session(c, "release dialog")
        with chromium() as b, logged_in_page(b, base, "dialog-experimenter") as page:
            page.goto(f"{base}/sessions/{sid}")
            expect(page.locator("#step-kind")).to_have_text("instructions")
            page.locator("#estop").click()
            expect(page.locator("#estop-banner")).to_be_visible()
            dialog = page.locator("#release-dialog")
            page.locator("#estop-release").click()
            expect(dialog).to_be_visible()
            text = page.locator("#release-session")
            expect(text).to_contain_text(f"session {sid}")
            expect(text).to_contain_text(f"participant {code}")
            expect(text).to_contain_text("study “release dialog”")
            expect(text).to_contain_text(re.compile(r"trial 1\.1 \((normal|diversion):RBF-\d\)"))
            expect(page.locator("#release-confirm")).to_have_text(f"Release for participant {code}")
            # Cancel: still stopped.
            page.locator("#release-cancel").click()
            expect(dialog).to_be_hidden()
            assert httpx.get(ctl + "/state").json()["estop"] is True
            expect(page.locator("#estop-banner")).to_be_visible()
            # Confirmed: released, and the timeline tells both.
            page.locator("#estop-release").click()
            page.locator("#release-confirm").click()
            expect(dialog).to_be_hidden()
            expect(page.locator("#estop-banner")).to_be_hidden()
            assert httpx.get(ctl + "/state").json()["estop"] is False
            page.reload()
            whats = page.locator("#timeline-table td.what")
            expect(whats.filter(has_text="e-stop pressed")).to_have_count(1)
            expect(whats.filter(has_text="e-stop released")).to_have_count(1)
            row = page.locator("#timeline-table tr", has_text="e-stop released")
            expect(row).to_contain_text("by dialog-experimenter from 127.0.0.1")
            expect(row).to_contain_text(f"/sessions/{sid}")
