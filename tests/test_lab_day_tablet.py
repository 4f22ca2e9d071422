"""Issue #15 on the participant's tablet: the pairing link shown again with a live indicator, a
tablet told in words that it was unpaired, an answer changed until the experimenter moves on
(a new row superseding the earlier one, both kept), a closing screen, a reconnect banner, and
the guided trial's instruction on the participant's screen.

API-level tests first (fast), then Playwright driving Debian's Chromium: the experimenter's
desktop page and the tablet at a phone's 390×844 viewport, against the real server process.
"""

from __future__ import annotations

import contextlib
import re
import time
import uuid
from collections.abc import Iterator
from typing import Any

import pytest
from sqlalchemy import select

from app.storage.models import Rating, TabletToken

# -- helpers ----------------------------------------------------------------------------------


def _rated_episode(imported_db, client_for):
    """(experimenter client, tablet client, session id, two episode ids, tablet token) on an
    own copy of a published RBF study (its recorded episodes can be rated)."""
    from app.storage import repo
    from tests.harness.members import own_copy_of_published

    exp = client_for(imported_db)
    tab = client_for(imported_db, role=None)
    own_copy_of_published(imported_db, 3)  # published data takes no ratings
    with imported_db.read() as s:
        infos = repo.list_episodes(s, 3)[0]
    sid = infos[0].session_id
    eps = [i.id for i in infos if i.session_id == sid][:2]
    tok = exp.post(f"/api/sessions/{sid}/tablet").json()["token"]
    return exp, tab, sid, eps, tok


def _rate(tab, tok, eid, value, crid=None):
    body = {"value": value, "client_request_id": crid or uuid.uuid4().hex, "episode_id": eid}
    return tab.post(f"/api/tablet/{tok}/ratings", json=body), body


def _new_session(client, kind, **config):
    r = client.post(
        "/api/studies",
        json={"name": f"tablet {kind}", "kind": kind, "config": {"master_seed": 7, **config}},
    )
    assert r.status_code == 201, r.text
    p = client.post(f"/api/studies/{r.json()['id']}/participants", json={})
    assert p.status_code == 201, p.text
    return r.json()["id"], p.json()["session_id"]


# -- item 8: a changed answer supersedes, both rows kept ----------------------------------------


def test_a_changed_rating_supersedes_the_first_and_exactly_one_stands(imported_db, client_for):
    exp, tab, sid, (e1, e2), tok = _rated_episode(imported_db, client_for)
    assert exp.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": e1}).status_code == 200
    first, first_body = _rate(tab, tok, e1, 2)
    assert first.status_code == 201 and first.json()["supersedes_id"] is None
    # The rating closed, but the answer just given may still be changed: the state says so.
    st = tab.get(f"/api/tablet/{tok}/state").json()
    assert st["open"] is False and st["episode_id"] == e1
    assert st["answer"] == {"value": 2, "rating_id": first.json()["id"], "changeable": True}

    second, second_body = _rate(tab, tok, e1, 5)
    assert second.status_code == 201, second.text
    assert second.json()["supersedes_id"] == first.json()["id"]
    # Double taps stay idempotent: the same request id again stores nothing new.
    again = tab.post(f"/api/tablet/{tok}/ratings", json=second_body)
    assert again.status_code == 200 and again.json()["id"] == second.json()["id"]
    old = tab.post(f"/api/tablet/{tok}/ratings", json=first_body)
    assert old.status_code == 200 and old.json()["superseded_by"] == second.json()["id"]
    # The same value tapped again while changeable: nothing changes.
    same, _ = _rate(tab, tok, e1, 5)
    assert same.status_code == 200 and same.json()["id"] == second.json()["id"]
    assert tab.get(f"/api/tablet/{tok}/state").json()["answer"]["value"] == 5

    with imported_db.read() as s:
        rows = list(
            s.scalars(
                select(Rating).where(Rating.session_id == sid, Rating.episode_id == e1)
                .order_by(Rating.id)
            )
        )  # fmt: skip
    assert [(r.value, r.supersedes_id) for r in rows] == [(2, None), (5, rows[0].id)]
    superseded = {r.supersedes_id for r in rows}
    assert [r.value for r in rows if r.id not in superseded] == [5]  # exactly one effective

    # Both rows stay visible in the ratings APIs, each saying which one stands.
    listed = exp.get(f"/api/sessions/{sid}/ratings").json()
    by_id = {r["id"]: r for r in listed}
    assert by_id[rows[0].id]["superseded_by"] == rows[1].id
    assert by_id[rows[1].id]["supersedes_id"] == rows[0].id
    assert by_id[rows[1].id]["superseded_by"] is None
    study = exp.get("/api/studies/3/ratings", params={"page_size": 500}).json()["items"]
    mine = [r for r in study if r["episode_id"] == e1]
    assert [(r["value"], r["superseded_by"]) for r in mine] == [(2, rows[1].id), (5, None)]
    csv_text = exp.get("/api/studies/3/ratings", params={"format": "csv"}).text
    assert "supersedes_id" in csv_text.splitlines()[0]

    # Analyses use the latest row only.
    from app.services import outcomes

    with imported_db.read() as s:
        rrows = outcomes.rating_rows(s, 3)
        summary = outcomes.outcomes_summary(s, 3)
    code = next(r.participant for r in rrows if r.episode_id == e1)
    cond = next(r.condition for r in rrows if r.episode_id == e1)
    means = outcomes.participant_condition_means(rrows)["rows"][code]
    mine_eff = [r.value for r in outcomes.effective(rrows) if r.episode_id == e1]
    assert mine_eff == [5]
    assert summary["n_ratings"] == len(outcomes.effective(rrows))
    col = f"{cond}__performance"
    same_cond = [
        r.value for r in outcomes.effective(rrows) if r.participant == code and r.condition == cond
    ]
    assert means[col] == pytest.approx(sum(same_cond) / len(same_cond))


def test_a_change_after_the_experimenter_moved_on_is_refused(imported_db, client_for):
    exp, tab, sid, (e1, e2), tok = _rated_episode(imported_db, client_for)
    exp.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": e1})
    assert _rate(tab, tok, e1, 3)[0].status_code == 201
    # Re-pairing is no moving on; but the tablet with the old link is cut off.
    tok2 = exp.post(f"/api/sessions/{sid}/tablet").json()["token"]
    assert tab.get(f"/api/tablet/{tok}/state").status_code == 404
    assert tab.get(f"/api/tablet/{tok2}/state").json()["answer"]["value"] == 3
    # The experimenter opens the next rating: the first answer is final now.
    exp.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": e2})
    late, _ = _rate(tab, tok2, e1, 4)
    assert late.status_code == 409
    assert "experimenter has moved on" in late.json()["detail"]
    st = tab.get(f"/api/tablet/{tok2}/state").json()
    assert st["open"] is True and st["episode_id"] == e2
    assert _rate(tab, tok2, e2, 1)[0].status_code == 201
    # An experimenter action on the session after it (here: an experimenter's own rating of
    # another episode would do; so does closing the session) ends the change window too.
    with imported_db.read() as s:
        n = len(list(s.scalars(select(Rating.id).where(Rating.session_id == sid))))
    assert n == 2


def test_questionnaire_item_answered_again_supersedes_while_open(imported_db, client_for):
    exp = client_for(imported_db)
    tab = client_for(imported_db, role=None)
    _, sid = _new_session(exp, "evaluation", questionnaires=["godspeed_likeability"])
    tok = exp.post(f"/api/sessions/{sid}/tablet").json()["token"]
    exp.post(f"/api/sessions/{sid}/open-questionnaire")
    item = "godspeed_likeability.1"
    a = tab.post(
        f"/api/tablet/{tok}/answers",
        json={"item": item, "value": 2, "client_request_id": "qa-00000001"},
    )
    b = tab.post(
        f"/api/tablet/{tok}/answers",
        json={"item": item, "value": 4, "client_request_id": "qa-00000002"},
    )
    assert (a.status_code, b.status_code) == (201, 201)
    assert b.json()["supersedes_id"] == a.json()["id"]
    assert tab.get(f"/api/tablet/{tok}/state").json()["answered"] == [item]


# -- item 1: the link again, the indicator, the unpaired tablet ---------------------------------


def test_pairing_status_shows_the_link_again_and_when_the_tablet_was_seen(imported_db, client_for):
    exp = client_for(imported_db)
    tab = client_for(imported_db, role=None)
    _, sid = _new_session(exp, "evaluation")
    st = exp.get(f"/api/sessions/{sid}/tablet").json()
    assert st["paired"] is False and st["indicator"] == "no tablet paired"
    p = exp.post(f"/api/sessions/{sid}/tablet").json()
    st = exp.get(f"/api/sessions/{sid}/tablet").json()
    assert st["url"] == p["url"] and "<svg" in st["qr_svg"]
    assert st["connected"] is False and "not connected yet" in st["indicator"]
    # Only the hash and a nonce are stored: the token itself is nowhere in the database.
    with imported_db.read() as s:
        row = s.scalar(select(TabletToken).where(TabletToken.session_id == sid))
        assert row.link_nonce and p["token"] not in (row.link_nonce, row.token_sha256)

    assert tab.get(f"/api/tablet/{p['token']}/state").status_code == 200
    st = exp.get(f"/api/sessions/{sid}/tablet").json()
    assert st["connected"] is True and st["indicator"] == "tablet connected"
    # Polls write last_seen_at at most every few seconds, not on every poll.
    with imported_db.read() as s:
        seen = s.get(TabletToken, row.id).last_seen_at
    for _ in range(5):
        tab.get(f"/api/tablet/{p['token']}/state")
    with imported_db.read() as s:
        assert s.get(TabletToken, row.id).last_seen_at == seen

    # Pairing again: a new link is shown, the old one is refused in words.
    p2 = exp.post(f"/api/sessions/{sid}/tablet").json()
    assert p2["url"] != p["url"]
    assert exp.get(f"/api/sessions/{sid}/tablet").json()["url"] == p2["url"]
    gone = tab.get(f"/api/tablet/{p['token']}/state")
    assert gone.status_code == 404 and "pair again" in gone.json()["detail"]
    exp.delete(f"/api/sessions/{sid}/tablet")
    assert exp.get(f"/api/sessions/{sid}/tablet").json()["paired"] is False


def test_a_link_issued_without_the_secret_is_not_shown_again(imported_db, client_for):
    from app.services.tablet import issue_tablet_token

    exp = client_for(imported_db)
    _, sid = _new_session(exp, "evaluation")
    issue_tablet_token(imported_db, sid, "test")  # as before revision 0009: random, hashed
    st = exp.get(f"/api/sessions/{sid}/tablet").json()
    assert st["paired"] is True and st["url"] is None
    assert "pair again" in st["indicator"]


# -- item 3 (tablet half) and the closing screen ----------------------------------------------


def test_guided_trial_instruction_and_the_closing_state(imported_db, client_for):
    from app.domain.tasks import FISTBUMP

    exp = client_for(imported_db)
    tab = client_for(imported_db, role=None)
    _, sid = _new_session(exp, "hbf_collection")
    tok = exp.post(f"/api/sessions/{sid}/tablet").json()["token"]
    exp.post(f"/api/sessions/{sid}/actions", json={"kind": "consent", "consent_version": "v1"})
    # The natural trial: no instruction about how to greet.
    assert tab.get(f"/api/tablet/{tok}/state").json() == _locked()
    r = exp.post(
        f"/api/sessions/{sid}/actions", json={"kind": "skip", "trial": [1, 1], "reason": "test"}
    )
    assert r.status_code == 200, r.text
    v = r.json()
    trial = v["step"]["trial"]
    assert trial["condition"].startswith("guided:")
    st = tab.get(f"/api/tablet/{tok}/state").json()
    hbf = trial["condition"].split(":", 1)[1]
    assert st["instruction"] == FISTBUMP.guidance(hbf) == trial["participant_instructions"]
    exp.post(f"/api/sessions/{sid}/actions", json={"kind": "end_early", "reason": "test"})
    st = tab.get(f"/api/tablet/{tok}/state").json()
    assert st["finished"] is True and st["open"] is False


def _locked() -> dict:
    return {
        "open": False,
        "episode_id": None,
        "item": None,
        "question": None,
        "anchors": {},
        "questionnaire": None,
        "answered": [],
        "answers": {},
        "questionnaire_done": False,
        "answer": None,
        "instruction": None,
        "finished": False,
        "consent": None,
    }


# -- the browser ------------------------------------------------------------------------------

try:
    from playwright import sync_api

    expect = sync_api.expect
except ImportError:  # the API tests above still run
    sync_api = None  # type: ignore[assignment]
USERNAME = "lab-day-experimenter"
PHONE = {"viewport": {"width": 390, "height": 844}, "is_mobile": True, "has_touch": True}
STEP_TIMEOUT_MS = 30_000


# One browser, and one server and controller, per module (each start costs seconds).
@pytest.fixture(scope="module")
def browser():
    from tests.harness.browser import chromium

    with chromium() as b:
        yield b


@pytest.fixture(scope="module")
def stack(module_imported_db, tmp_path_factory) -> Iterator[str]:
    from tests.conftest import start_controller, start_server
    from tests.harness.members import user_id

    db = module_imported_db
    user_id(db, USERNAME)
    with (
        start_controller(db.url) as ctl,
        start_server(db.url, ctl, tmp_path_factory.mktemp("tablet") / "var") as base,
    ):
        yield base


def _api(base: str) -> contextlib.AbstractContextManager[Any]:
    """An httpx client logged in as the experimenter (for setting a session up)."""
    from tests.harness.browser import api_client

    return api_client(base, USERNAME)


def _desk(browser, base: str):
    from tests.harness.browser import log_in

    desk = browser.new_context(viewport={"width": 1280, "height": 900})
    page = desk.new_page()
    # "Pair again?" confirmations, and the reason a skip or an early end asks for.
    page.on("dialog", lambda d: d.accept("lab-day test") if d.type == "prompt" else d.accept())
    log_in(page, base, USERNAME)
    expect(page).to_have_url(base + "/")
    return desk, page


def _wait_step(c, sid: int, kinds: tuple[str, ...], timeout: float = 30) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = c.get(f"/api/sessions/{sid}").json()
        if v["step"]["kind"] in kinds:
            return v
        time.sleep(0.2)
    raise AssertionError(f"session {sid} stuck at {v['step']}")


@pytest.mark.browser
def test_browser_pairing_link_after_reload_indicator_and_unpaired_tablet(stack, browser):
    base = stack
    with _api(base) as c:
        _, sid = _new_session(c, "evaluation")
    desk, page = _desk(browser, base)
    page.goto(f"{base}/sessions/{sid}")
    expect(page.locator("#tablet-indicator")).to_have_text("no tablet paired")
    page.get_by_role("button", name="Pair a tablet").click()
    link = page.locator("#tablet-url")
    expect(link).to_be_visible()
    url = link.get_attribute("href")
    assert url and url.startswith(base + "/t/")
    expect(page.locator("#tablet-indicator")).to_contain_text("not connected yet")

    pad = browser.new_context(**PHONE)
    tablet = pad.new_page()
    tablet.goto(url)
    expect(tablet.locator("#locked")).to_be_visible()
    expect(page.locator("#tablet-indicator")).to_have_text("tablet connected")

    # A reload of the session page still shows the link and its QR code.
    page.reload()
    expect(page.locator("#tablet-url")).to_have_attribute("href", url)
    expect(page.locator("#qr svg")).to_be_visible()
    expect(page.locator("#tablet-indicator")).to_have_text("tablet connected")

    # Pairing again: the old tablet says in words that it was unpaired.
    page.get_by_role("button", name="Pair a tablet").click()
    expect(page.locator("#tablet-url")).not_to_have_attribute("href", url)
    expect(tablet.locator("#unpaired")).to_be_visible()
    expect(tablet.locator("#unpaired")).to_have_text(
        "This tablet was unpaired; ask the experimenter for the new link."
    )
    expect(tablet.locator("#locked")).to_be_hidden()
    # The new tablet connects; the old one's polls no longer count.
    new_url = page.locator("#tablet-url").get_attribute("href")
    fresh = pad.new_page()
    fresh.goto(new_url)
    expect(fresh.locator("#locked")).to_be_visible()
    expect(page.locator("#tablet-indicator")).to_have_text("tablet connected")
    # Unpaired altogether, the page says so.
    page.get_by_role("button", name="Revoke").click()
    expect(page.locator("#tablet-indicator")).to_have_text("no tablet paired")
    expect(fresh.locator("#unpaired")).to_be_visible()
    pad.close()
    desk.close()


@pytest.mark.browser
def test_browser_change_of_answer_then_thank_you_screen(stack, browser, module_imported_db):
    imported_db = module_imported_db
    base = stack
    with _api(base) as c:
        _, sid = _new_session(c, "rbf_interpretation")
        c.post(f"/api/sessions/{sid}/actions", json={"kind": "consent", "consent_version": "v1"})
        url = c.post(f"/api/sessions/{sid}/tablet").json()["url"]
        assert c.post(f"/api/sessions/{sid}/record").status_code == 200
        eid = _wait_step(c, sid, ("rating",))["step"]["episode_id"]
    desk, page = _desk(browser, base)
    page.goto(f"{base}/sessions/{sid}")
    pad = browser.new_context(**PHONE)
    tablet = pad.new_page()
    tablet.goto(url)
    expect(tablet.locator("#locked")).to_be_visible()
    expect(page.locator("#step-kind")).to_have_text("rating", timeout=STEP_TIMEOUT_MS)
    page.locator('[data-act="open_rating"]').click()
    expect(tablet.locator("#form")).to_be_visible()
    tablet.locator('.choice[data-value="2"]').tap()
    expect(tablet.locator("#saved")).to_be_visible()
    expect(tablet.locator("#saved-value")).to_have_text("2")
    expect(page.locator("#tablet-indicator")).to_contain_text("answered")

    # Change it: the form comes back with the answer marked, another tap replaces it.
    change = tablet.get_by_role("button", name="Change my answer")
    expect(change).to_be_visible()
    change.tap()
    expect(tablet.locator("#form")).to_be_visible()
    expect(tablet.locator('.choice[data-value="2"]')).to_have_attribute("aria-checked", "true")
    tablet.locator('.choice[data-value="4"]').tap()
    expect(tablet.locator("#saved-value")).to_have_text("4")
    with imported_db.read() as s:
        rows = list(s.scalars(select(Rating).where(Rating.episode_id == eid).order_by(Rating.id)))
    assert [(r.value, r.supersedes_id) for r in rows] == [(2, None), (4, rows[0].id)]

    # The experimenter moves on (ends the session here): no change any more, and the tablet
    # closes with a thank-you screen instead of "Please wait".
    page.locator('[data-act="end_early"]').click()
    expect(page.locator("#status")).to_have_text("ended_early")
    expect(tablet.locator("#finished")).to_be_visible()
    expect(tablet.locator("#finished")).to_contain_text("Thank you")
    expect(tablet.get_by_role("button", name="Change my answer")).to_be_hidden()
    pad.close()
    desk.close()


@pytest.mark.browser
def test_browser_reconnect_message_when_the_server_is_stopped(imported_db, browser, tmp_path):
    from tests.conftest import start_controller, start_server
    from tests.harness.members import user_id

    user_id(imported_db, USERNAME)
    pad = browser.new_context(**PHONE)
    tablet = pad.new_page()
    with start_controller(imported_db.url) as ctl:
        with start_server(imported_db.url, ctl, tmp_path / "var") as base:
            with _api(base) as c:
                _, sid = _new_session(c, "evaluation")
                url = c.post(f"/api/sessions/{sid}/tablet").json()["url"]
            tablet.goto(url)
            expect(tablet.locator("#locked")).to_be_visible()
            expect(tablet.locator("#offline")).to_be_hidden()
        # The server is gone: the tablet says it is reconnecting, not just "Please wait".
        expect(tablet.locator("#offline")).to_be_visible(timeout=10_000)
        expect(tablet.locator("#offline")).to_have_text(re.compile("Cannot reach the server"))
        expect(tablet.locator("#unpaired")).to_be_hidden()  # not mistaken for an unpairing
    pad.close()


@pytest.mark.browser
def test_browser_guided_trial_shows_its_instruction_on_the_tablet(stack, browser):
    from app.domain.tasks import FISTBUMP

    base = stack
    with _api(base) as c:
        _, sid = _new_session(c, "hbf_collection")
        url = c.post(f"/api/sessions/{sid}/tablet").json()["url"]
        c.post(f"/api/sessions/{sid}/actions", json={"kind": "consent", "consent_version": "v1"})
    desk, page = _desk(browser, base)
    page.goto(f"{base}/sessions/{sid}")
    pad = browser.new_context(**PHONE)
    tablet = pad.new_page()
    tablet.goto(url)
    # The natural trial: no instruction on the tablet.
    expect(tablet.locator("#locked")).to_be_visible()
    page.locator('[data-act="skip"]').click()
    expect(page.locator("#step-message")).to_contain_text("guided:")
    hbf = re.search(r"guided:(HBF-\d+)", page.locator("#step-message").inner_text()).group(1)
    expect(tablet.locator("#instruction")).to_be_visible()
    expect(tablet.locator("#instruction-text")).to_have_text(FISTBUMP.guidance(hbf))
    expect(page.locator("#instructions")).to_contain_text(FISTBUMP.guidance(hbf))
    pad.close()
    desk.close()


def test_exports_keep_both_rows_and_the_published_layout_only_the_latest(
    imported_db, client_for, tmp_path
):
    import csv
    import io
    import zipfile

    from app.services.exporter import export_study

    exp, tab, sid, (e1, _), tok = _rated_episode(imported_db, client_for)
    exp.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": e1})
    first = _rate(tab, tok, e1, 1)[0].json()
    second = _rate(tab, tok, e1, 3)[0].json()
    blob = b"".join(export_study(imported_db, 3, "csv"))
    with zipfile.ZipFile(io.BytesIO(blob)) as z:
        rows = list(csv.DictReader(io.StringIO(z.read("ratings.csv").decode())))
    mine = [r for r in rows if r["client_request_id"] in (first["client_request_id"],
                                                           second["client_request_id"])]  # fmt: skip
    assert [(r["value"], r["supersedes_id"], r["superseded_by"]) for r in mine] == [
        ("1", "", str(second["id"])),
        ("3", str(first["id"]), ""),
    ]
    # Re-imported, the changed answer still names the row it superseded.
    from app.services.csv_import import import_csv_export
    from tests.conftest import _migrated

    fresh = _migrated(f"sqlite:///{tmp_path / 'fresh.db'}")
    try:
        (tmp_path / "export.zip").write_bytes(blob)
        import_csv_export(fresh, tmp_path / "export.zip")
        with fresh.read() as s:
            back = {
                r.client_request_id: r
                for r in s.scalars(
                    select(Rating).where(
                        Rating.client_request_id.in_(
                            [first["client_request_id"], second["client_request_id"]]
                        )
                    )
                )
            }
        assert back[second["client_request_id"]].supersedes_id == (
            back[first["client_request_id"]].id
        )
    finally:
        fresh.dispose()
    blob = b"".join(export_study(imported_db, 3, "published"))
    with zipfile.ZipFile(io.BytesIO(blob)) as z:
        published = [
            r
            for n in z.namelist()
            if n.endswith("/ratings.csv")
            for r in csv.DictReader(io.StringIO(z.read(n).decode()))
        ]
    crids = [r["client_request_id"] for r in published]
    assert second["client_request_id"] in crids and first["client_request_id"] not in crids
