"""Edges of the runner and the tablet (issue #24 item 7): the heading during a first recording,
an empty reason asked again, an unpaired tablet that stops polling once told, and two devices
on one tablet link flagged on the session page. Over HTTP with the real controller, and in
Chromium."""

from __future__ import annotations

import re
import time
from typing import Any

import httpx
import pytest
from sqlalchemy import select

from app.storage.models import AuditEvent
from tests.conftest import TEST_PASSWORD, start_controller, start_server


def _ok(r, code: int = 200) -> Any:
    assert r.status_code == code, f"{r.request.method} {r.request.url}: {r.status_code} {r.text}"
    return r.json()


def _wait(pred, what: str, timeout: float = 60.0) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        if out := pred():
            return out
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def _session(c, kind: str, name: str, **config: Any) -> tuple[int, int]:
    study = _ok(c.post("/api/studies", json={"name": name, "kind": kind, "config": config}), 201)
    sid = _ok(c.post(f"/api/studies/{study['id']}/participants", json={}), 201)["session_id"]
    _ok(c.post(f"/api/sessions/{sid}/actions", json={"kind": "consent", "consent_version": "v1"}))
    return study["id"], sid


@pytest.mark.slow
def test_the_heading_during_a_first_recording_and_a_second_one(imported_db, client_for):
    exp = client_for(imported_db)
    _, sid = _session(exp, "rbf_interpretation", "heading")
    with start_controller(imported_db.url) as ctl:
        exp.app.state.settings.controller_url = ctl

        def state() -> dict[str, Any]:
            return httpx.get(ctl + "/state", timeout=10).json()

        eid = _ok(exp.post(f"/api/sessions/{sid}/record"))["episode_id"]
        _wait(lambda: state()["running"], "the recording")
        step = _ok(exp.get(f"/api/sessions/{sid}"))["step"]
        where = f"trial 1.1 ({step['trial']['condition']})"
        # (the kind is "record" as before: a client waits for it to change)
        assert step["kind"] == "record" and step["recording_episode_id"] == eid
        assert step["message"] == f"Recording {where}: episode {eid} is running."
        assert "again" not in exp.get(f"/sessions/{sid}").text.split("step-message")[1][:200]
        # Stopped by the e-stop: now it is a second try.
        _ok(exp.post("/api/controller/estop", json={"session_id": sid}))
        _wait(lambda: not state()["running"], "the e-stopped episode to end")
        _ok(exp.post("/api/controller/estop/release", json={"confirm_session_id": sid}))
        step = _ok(exp.get(f"/api/sessions/{sid}"))["step"]
        assert step["kind"] == "record" and step["recording_episode_id"] is None
        assert step["message"] == f"Record {where} again: no usable episode yet."
        again = _ok(exp.post(f"/api/sessions/{sid}/record"))["episode_id"]
        _wait(lambda: state()["running"], "the second recording")
        step = _ok(exp.get(f"/api/sessions/{sid}"))["step"]
        assert step["message"] == f"Recording {where} again: episode {again} is running."
        _wait(
            lambda: _ok(exp.get(f"/api/sessions/{sid}"))["step"]["kind"] == "rating",
            "the second recording to end",
        )


def test_an_empty_reason_is_refused_in_words(db, client_for):
    exp = client_for(db)
    _, sid = _session(exp, "hbf_collection", "empty reasons")
    for reason in ("", "   ", None):
        body = {"kind": "skip", "trial": [1, 1], "reason": reason}
        r = exp.post(f"/api/sessions/{sid}/actions", json=body)
        assert r.status_code == 409 and r.json()["detail"] == "skip needs a reason", r.text
        r = exp.post(f"/api/sessions/{sid}/actions", json={"kind": "end_early", "reason": reason})
        assert r.status_code == 409 and r.json()["detail"] == "end_early needs a reason", r.text
        r = exp.post(
            f"/api/sessions/{sid}/actions",
            json={"kind": "redo", "episode_id": 1, "reason": reason},
        )
        assert r.status_code == 409 and r.json()["detail"] == "redo needs a reason", r.text


def test_two_devices_on_one_link_are_flagged(db, client_for):
    exp = client_for(db)
    _, sid = _session(exp, "rbf_interpretation", "two devices")
    token = _ok(exp.post(f"/api/sessions/{sid}/tablet"), 201)["token"]
    one, two = client_for(db, role=None), client_for(db, role=None)

    def poll(c, device: str | None) -> None:
        headers = {"X-Tablet-Device": device} if device else {}
        _ok(c.get(f"/api/tablet/{token}/state", headers=headers))

    poll(one, "tablet-aaaaaaaa")
    poll(one, "tablet-aaaaaaaa")  # a reload on the same tablet keeps its id
    poll(two, None)  # a client without an id is not a device of its own
    poll(two, "bad id!")  # nor one with an id of the wrong form (and its poll still answers)
    st = _ok(exp.get(f"/api/sessions/{sid}/tablet"))
    assert (st["devices"], st["two_devices"]) == (1, False)
    assert "two devices" not in st["indicator"]

    poll(two, "phone-bbbbbbbb")
    st = _ok(exp.get(f"/api/sessions/{sid}/tablet"))
    assert (st["devices"], st["two_devices"]) == (2, True)
    assert "two devices are using this tablet link" in st["indicator"]

    # Pairing again: the new link starts with no device.
    token = _ok(exp.post(f"/api/sessions/{sid}/tablet"), 201)["token"]
    poll(one, "tablet-aaaaaaaa")
    st = _ok(exp.get(f"/api/sessions/{sid}/tablet"))
    assert (st["devices"], st["two_devices"]) == (1, False)


# -- in Chromium --------------------------------------------------------------------------------

USERNAME = "edges-experimenter"


@pytest.fixture(scope="module")
def stack(module_imported_db, tmp_path_factory):
    from app.web.auth import create_user

    db = module_imported_db
    create_user(db, USERNAME, TEST_PASSWORD, "experimenter", actor="test")
    with (
        start_controller(db.url) as ctl,
        start_server(db.url, ctl, tmp_path_factory.mktemp("edges") / "var") as base,
    ):
        yield {"base": base, "controller": ctl, "db": db}


@pytest.fixture(scope="module")
def browser(stack):
    from tests.harness.browser import chromium

    with chromium() as b:
        yield b


@pytest.mark.browser
def test_empty_reasons_are_asked_again_in_the_runner(stack, browser):
    from playwright.sync_api import expect

    from tests.harness.browser import api_client, logged_in_page

    base, db = stack["base"], stack["db"]
    with api_client(base, USERNAME) as c:
        _, sid = _session(
            c, "hbf_collection", "reasons asked again", questionnaires=["godspeed_likeability"]
        )
    with logged_in_page(browser, base, USERNAME) as page:
        asked: list[str] = []
        answers: list[str] = []

        def on_dialog(d) -> None:
            asked.append(d.message)
            d.accept(answers.pop(0))

        page.on("dialog", on_dialog)
        page.goto(f"{base}/sessions/{sid}")
        expect(page.locator("#step-kind")).to_have_text("instructions")
        # The first recording: the heading says it is recording, not "record again".
        page.locator('[data-act="record"]').click()
        expect(page.locator("#step-kind")).to_have_text("recording", timeout=30_000)
        expect(page.locator("#step-message")).to_have_text(
            re.compile(r"^Recording trial 1\.1 \(natural\): episode \d+ is running\.$")
        )
        expect(page.locator('[data-act="record"]')).to_be_hidden()
        # The natural trial needs no rating: once recorded, the runner is at the next trial
        # and the one just recorded can be redone.
        redo = page.locator('[data-act="redo"]')
        expect(redo).to_be_visible(timeout=30_000)
        answers[:] = ["", "   ", "participant sneezed"]
        redo.click()
        expect(page.locator("#step-kind")).to_have_text("record", timeout=10_000)
        assert len(asked) == 3, asked
        assert asked[0].startswith("Why redo?")
        assert asked[1].startswith("A reason is needed (it is recorded). Why redo?")
        assert asked[2] == asked[1]
        with db.read() as s:
            ev = s.scalars(
                select(AuditEvent).where(
                    AuditEvent.action == "session_redo", AuditEvent.target == f"session:{sid}"
                )
            ).one()
        assert ev.details["reason"] == "participant sneezed"
        # Cancelled: nothing is sent.
        asked.clear()
        page.once("dialog", lambda d: (asked.append(d.message), d.dismiss()))
        page.remove_listener("dialog", on_dialog)
        page.locator('[data-act="skip"]').click()
        expect(page.locator("#step-kind")).to_have_text("record")
        assert asked and asked[0] == "Why skip this trial?"

        # Every trial skipped through the API: "Finish" asks why the questionnaire is left.
        with api_client(base, USERNAME) as c:
            v = _ok(c.get(f"/api/sessions/{sid}"))
            while v["step"]["kind"] != "done":
                t = v["step"]["trial"]
                body = {"kind": "skip", "trial": [t["section_position"], t["trial_position"]],
                        "reason": "edges"}  # fmt: skip
                v = _ok(c.post(f"/api/sessions/{sid}/actions", json=body))
        expect(page.locator("#questionnaire-note")).to_contain_text(
            "has not been opened", timeout=10_000
        )
        asked.clear()
        answers[:] = ["", "the participant had to leave"]
        page.on("dialog", on_dialog)
        page.locator('[data-act="finish"]').click()
        expect(page.locator("#status")).to_have_text("completed", timeout=10_000)
        assert len(asked) == 2 and "Why finish the session without it?" in asked[0], asked
        assert asked[1].startswith("A reason is needed")
        page.reload()
        expect(page.locator("#timeline-table")).to_contain_text(
            "questionnaire not answered, reason: the participant had to leave"
        )


@pytest.mark.browser
def test_an_unpaired_tablet_stops_polling_and_two_devices_show(stack, browser):
    from playwright.sync_api import expect

    from tests.harness.browser import api_client, logged_in_page

    base = stack["base"]
    with api_client(base, USERNAME) as c:
        _, sid = _session(c, "rbf_interpretation", "unpaired tablet")
        url = _ok(c.post(f"/api/sessions/{sid}/tablet"), 201)["url"]
    with logged_in_page(browser, base, USERNAME) as desk:
        desk.goto(f"{base}/sessions/{sid}")
        # The participant's tablet and a phone that opened the same link: two devices.
        pads = [browser.new_context(viewport={"width": 390, "height": 844}) for _ in range(2)]
        try:
            polls: list[list[str]] = [[], []]
            pages = []
            for i, ctx in enumerate(pads):
                p = ctx.new_page()
                p.on(
                    "request",
                    lambda r, i=i: polls[i].append(r.url) if r.url.endswith("/state") else None,
                )
                p.goto(url)
                expect(p.locator("#locked")).to_be_visible()
                pages.append(p)
            indicator = desk.locator("#tablet-indicator")
            expect(indicator).to_contain_text(
                "two devices are using this tablet link", timeout=10_000
            )
            pages[1].close()  # the phone is put away: only the tablet polls
            with api_client(base, USERNAME) as c:
                _wait(
                    lambda: not _ok(c.get(f"/api/sessions/{sid}/tablet"))["two_devices"],
                    "the phone's polls to age out",
                    timeout=30,
                )
                expect(indicator).not_to_contain_text("two devices", timeout=10_000)
                # Revoked: the tablet says so, and asks no more.
                _ok(c.delete(f"/api/sessions/{sid}/tablet"))
            expect(pages[0].locator("#unpaired")).to_be_visible(timeout=10_000)
            told = len(polls[0])
            # (an observation window: no poll may come in it; the page polls every 0.7 s)
            pages[0].wait_for_timeout(3_000)
            assert len(polls[0]) == told, polls[0][told - 1 :]
            expect(pages[0].locator("#unpaired")).to_be_visible()
        finally:
            for ctx in pads:
                ctx.close()
