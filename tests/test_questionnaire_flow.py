"""The questionnaire a participant can finish well (issue #24 item 6): Back to the previous item
on the tablet (its stored answer shown; a change is one superseding row, never a doubled
answer), a done screen after the last item, and "Finish session" refused while a planned
questionnaire is unanswered unless the experimenter says why (recorded: audit, timeline,
sessions.csv). Over HTTP, and walked in Chromium at the tablet's 390x844."""

from __future__ import annotations

import csv
import io
import re
import uuid
import zipfile
from typing import Any

import pytest
from sqlalchemy import select

from app.domain.questionnaires import BLOCKS
from app.services import outcomes, timeline
from app.storage.models import AuditEvent, Rating

BLOCK = "godspeed_likeability"
ITEMS = [it.id for it in BLOCKS[BLOCK].items]


def _ok(r, code: int = 200) -> Any:
    assert r.status_code == code, f"{r.request.method} {r.request.url}: {r.status_code} {r.text}"
    return r.json()


def _at_done(exp, name: str) -> tuple[int, int, str, str]:
    """A study with the questionnaire, one participant whose every trial is skipped: (study,
    session, participant code, tablet token)."""
    study = _ok(
        exp.post(
            "/api/studies",
            json={
                "name": name,
                "kind": "rbf_interpretation",
                "config": {"questionnaires": [BLOCK]},
            },
        ),
        201,
    )["id"]
    added = _ok(exp.post(f"/api/studies/{study}/participants", json={}), 201)
    sid = added["session_id"]
    token = _ok(exp.post(f"/api/sessions/{sid}/tablet"), 201)["token"]
    v = _ok(
        exp.post(f"/api/sessions/{sid}/actions", json={"kind": "consent", "consent_version": "v1"})
    )
    while v["step"]["kind"] != "done":
        t = v["step"]["trial"]
        body = {"kind": "skip", "trial": [t["section_position"], t["trial_position"]],
                "reason": "questionnaire test"}  # fmt: skip
        v = _ok(exp.post(f"/api/sessions/{sid}/actions", json=body))
    return study, sid, added["code"], token


def _answer(tab, token: str, item: str, value: int) -> Any:
    body = {"item": item, "value": value, "client_request_id": uuid.uuid4().hex}
    return tab.post(f"/api/tablet/{token}/answers", json=body)


def _zip_table(exp, study: int, name: str) -> list[dict[str, str]]:
    r = exp.get(f"/api/studies/{study}/export?format=csv")
    assert r.status_code == 200, r.text
    z = zipfile.ZipFile(io.BytesIO(r.content))
    return list(csv.DictReader(io.StringIO(z.read(name).decode())))


def test_finish_is_refused_while_the_questionnaire_is_unanswered(db, client_for):
    exp = client_for(db)
    tab = client_for(db, role=None)
    study, sid, code, token = _at_done(exp, "finish with the questionnaire")
    view = _ok(exp.get(f"/api/sessions/{sid}"))
    assert view["questionnaire_status"] | {} == {
        "items": len(ITEMS), "answered": 0, "open": False,
        "unanswered": f"the questionnaire ({len(ITEMS)} items) has not been opened and is not "
        "answered yet",
        "finish_reason": None,
    }  # fmt: skip

    # Not opened: refused in words.
    r = exp.post(f"/api/sessions/{sid}/actions", json={"kind": "finish"})
    assert r.status_code == 409, r.text
    detail = r.json()["detail"]
    assert "has not been opened" in detail and "give a reason" in detail

    # Opened, two items answered: still refused, with what is missing; a blank reason is none.
    _ok(exp.post(f"/api/sessions/{sid}/open-questionnaire"))
    for item in ITEMS[:2]:
        _ok(_answer(tab, token, item, 4), 201)
    r = exp.post(f"/api/sessions/{sid}/actions", json={"kind": "finish", "reason": "   "})
    assert r.status_code == 409, r.text
    missing = len(ITEMS) - 2
    assert (
        f"{missing} of the questionnaire's {len(ITEMS)} items are not answered yet"
        in (r.json()["detail"])
    )
    assert _ok(exp.get(f"/api/sessions/{sid}"))["status"] == "running"

    # With a reason: finished, and the reason is kept.
    why = "participant had to catch a train"
    v = _ok(exp.post(f"/api/sessions/{sid}/actions", json={"kind": "finish", "reason": why}))
    assert v["status"] == "completed"
    assert v["questionnaire_status"]["finish_reason"] == why
    with db.read() as s:
        ev = s.scalars(
            select(AuditEvent).where(
                AuditEvent.action == "session_finish", AuditEvent.target == f"session:{sid}"
            )
        ).one()
    assert ev.details["reason"] == why and ev.actor == "test-experimenter"
    events = {e.what: e for e in timeline.session_timeline(db, sid).events}
    assert events["session finished"].detail == f"questionnaire not answered, reason: {why}"
    assert why in exp.get(f"/sessions/{sid}/timeline").text
    row = next(r for r in _zip_table(exp, study, "sessions.csv") if r["participant"] == code)
    assert row["questionnaire_skipped_reason"] == why
    assert tab.get(f"/api/tablet/{token}/state").json()["finished"] is True


def test_back_and_a_changed_answer_store_one_superseding_row(db, client_for):
    exp = client_for(db)
    tab = client_for(db, role=None)
    study, sid, code, token = _at_done(exp, "back and change")
    _ok(exp.post(f"/api/sessions/{sid}/open-questionnaire"))
    _ok(_answer(tab, token, ITEMS[0], 2), 201)
    _ok(_answer(tab, token, ITEMS[1], 4), 201)
    # Back to the first item: the stored answer is in the state the tablet shows it from.
    st = _ok(tab.get(f"/api/tablet/{token}/state"))
    assert st["answers"] == {ITEMS[0]: 2, ITEMS[1]: 4}
    # Changed: one new row superseding the old; the same answer tapped again stores nothing.
    changed = _ok(_answer(tab, token, ITEMS[0], 5), 201)
    again = _answer(tab, token, ITEMS[0], 5)
    assert again.status_code == 200 and again.json()["id"] == changed["id"]
    assert _ok(tab.get(f"/api/tablet/{token}/state"))["answers"][ITEMS[0]] == 5
    with db.read() as s:
        rows = list(
            s.scalars(
                select(Rating)
                .where(Rating.session_id == sid, Rating.item == ITEMS[0])
                .order_by(Rating.id)
            )
        )
    assert [(r.value, r.supersedes_id) for r in rows] == [(2, None), (5, rows[0].id)]

    values = {ITEMS[0]: 5, ITEMS[1]: 4}
    for i, item in enumerate(ITEMS[2:]):
        values[item] = 1 + i % 5
        _ok(_answer(tab, token, item, values[item]), 201)
    # After the last item: the done screen, the questionnaire closed, finish needs no reason.
    st = _ok(tab.get(f"/api/tablet/{token}/state"))
    assert st["open"] is False and st["questionnaire_done"] is True
    view = _ok(exp.get(f"/api/sessions/{sid}"))
    assert view["questionnaire_status"]["unanswered"] is None
    assert _ok(exp.post(f"/api/sessions/{sid}/actions", json={"kind": "finish"}))["status"] == (
        "completed"
    )

    # The API, the export and the results use the latest answer; the replaced one is listed
    # as superseded and counted nowhere.
    listed = _ok(exp.get(f"/api/studies/{study}/questionnaires?page_size=100"))["items"]
    first = [a for a in listed if a["item"] == ITEMS[0]]
    assert sorted((a["value"], a["superseded_by"] is None) for a in first) == [
        (2, False),
        (5, True),
    ]
    exported = _zip_table(exp, study, "questionnaires.csv")
    effective = {r["item"]: int(r["value"]) for r in exported if not r["superseded_by"]}
    assert effective == values and len(exported) == len(ITEMS) + 1
    with db.read() as s:
        summary = outcomes.outcomes_summary(s, study)
    assert summary["n_answers"] == len(ITEMS)
    assert summary["q_rows"][code][BLOCK]["mean"] == pytest.approx(
        sum(values.values()) / len(ITEMS)
    )


@pytest.mark.browser
def test_the_questionnaire_on_a_phone_sized_tablet(module_imported_db, tmp_path):
    from playwright.sync_api import expect

    from tests.conftest import start_controller, start_server
    from tests.harness.browser import api_client, chromium

    db = module_imported_db
    from app.web.auth import create_user
    from tests.conftest import TEST_PASSWORD

    create_user(db, "q-experimenter", TEST_PASSWORD, "experimenter", actor="test")
    with (
        start_controller(db.url) as ctl,
        start_server(db.url, ctl, tmp_path / "var") as base,
        api_client(base, "q-experimenter") as exp,
        chromium() as b,
    ):
        study, sid, code, token = _at_done(exp, "questionnaire walk")
        ctx = b.new_context(viewport={"width": 390, "height": 844})
        errors: list[str] = []
        try:
            pad = ctx.new_page()
            pad.on("pageerror", lambda e: errors.append(str(e)))
            pad.goto(f"{base}/t/{token}")
            expect(pad.locator("#locked")).to_be_visible()
            _ok(exp.post(f"/api/sessions/{sid}/open-questionnaire"))
            q = pad.locator("#questionnaire")
            expect(q).to_be_visible()
            expect(pad.locator("#q-progress")).to_have_text(f"1 / {len(ITEMS)}")
            expect(pad.locator("#q-back")).to_be_hidden()  # nothing before the first item
            pad.locator('.q-choice[data-value="2"]').click()
            expect(pad.locator("#q-progress")).to_have_text(f"2 / {len(ITEMS)}")
            pad.locator('.q-choice[data-value="4"]').click()
            expect(pad.locator("#q-progress")).to_have_text(f"3 / {len(ITEMS)}")
            # Back twice: the first item with its answer selected.
            pad.locator("#q-back").click()
            expect(pad.locator("#q-progress")).to_have_text(f"2 / {len(ITEMS)}")
            expect(pad.locator('.q-choice[data-value="4"]')).to_have_attribute(
                "aria-checked", "true"
            )
            pad.locator("#q-back").click()
            expect(pad.locator("#q-progress")).to_have_text(f"1 / {len(ITEMS)}")
            expect(pad.locator('.q-choice[data-value="2"]')).to_have_attribute(
                "aria-checked", "true"
            )
            expect(pad.locator("#q-status")).to_contain_text("Your answer is 2")
            # Changed to 5: on to item 2, whose answer is kept by tapping it again.
            pad.locator('.q-choice[data-value="5"]').click()
            expect(pad.locator("#q-progress")).to_have_text(f"2 / {len(ITEMS)}")
            expect(pad.locator('.q-choice[data-value="4"]')).to_have_attribute(
                "aria-checked", "true"
            )
            pad.locator('.q-choice[data-value="4"]').click()
            for i in range(3, len(ITEMS) + 1):
                expect(pad.locator("#q-progress")).to_have_text(f"{i} / {len(ITEMS)}")
                expect(pad.locator('.q-choice[aria-checked="true"]')).to_have_count(0)
                pad.locator('.q-choice[data-value="3"]').click()
            done = pad.locator("#q-done")
            expect(done).to_be_visible()
            expect(done).to_contain_text("You have answered all the questions")
            expect(pad.locator("#locked")).to_be_hidden()
            assert pad.evaluate("document.documentElement.scrollWidth") <= 390
        finally:
            ctx.close()
        assert errors == []
        with db.read() as s:
            rows = list(s.scalars(select(Rating).where(Rating.session_id == sid)))
        latest = {r.item: r.value for r in sorted(rows, key=lambda r: r.id)}
        assert latest == {ITEMS[0]: 5, ITEMS[1]: 4, **{it: 3 for it in ITEMS[2:]}}
        # One row per item, and one more for the changed answer: nothing doubled.
        assert len(rows) == len(ITEMS) + 1
        assert re.search(r"completed", exp.post(
            f"/api/sessions/{sid}/actions", json={"kind": "finish"}).text)  # fmt: skip
