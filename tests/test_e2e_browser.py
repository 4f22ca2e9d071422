"""A whole RBF-interpretation session driven through Chromium, as the experimenter and the
participant's tablet would: the real server and the real controller process (simulated Pepper,
replayed poses) run as subprocesses on loopback ports, and the database is checked afterwards.

Screenshots of the runner page and of the tablet go to ``test-artifacts/`` (git-ignored) so a
reviewer can see what the participant saw. Debian's Chromium is used; Playwright's own browser
download is never needed.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator

import pytest
from sqlalchemy import func, select

from app.storage.models import Episode, Rating
from tests.conftest import (
    ROOT,
    TEST_PASSWORD,
    start_controller,
    start_server,
)

pytestmark = [pytest.mark.browser, pytest.mark.slow]

ARTIFACTS = ROOT / "test-artifacts"
USERNAME = "e2e-experimenter"
# Generous for a loaded 2-core machine; one episode is 60 steps of 50 ms.
STEP_TIMEOUT_MS = 30_000
# Round-trip delay for the tablet's double tap: far longer than the gap between two taps.
SLOW_WIFI = {"offline": False, "latency": 600, "downloadThroughput": -1, "uploadThroughput": -1}

sync_api = pytest.importorskip("playwright.sync_api")
expect = sync_api.expect


@pytest.fixture(scope="module")
def stack(module_imported_db, tmp_path_factory) -> Iterator[str]:
    """Controller and server on the imported published data, with an experimenter account;
    one of each for the module (a start costs seconds), the tests read only their own rows."""
    from app.web.auth import create_user

    imported_db = module_imported_db
    tmp_path = tmp_path_factory.mktemp("e2e")
    create_user(imported_db, USERNAME, TEST_PASSWORD, "experimenter", actor="test")
    # Both processes log to var/test-logs/ (tests/harness/logs.py): a failure's report ends
    # with their tails, and CI keeps the files.
    with (
        start_controller(imported_db.url) as ctl,
        start_server(imported_db.url, ctl, tmp_path / "var") as base,
    ):
        yield base


@pytest.fixture(scope="module")
def browser():
    from tests.harness.browser import chromium

    with chromium() as b:
        yield b


def _collect_errors(page, into: list[str]) -> None:
    """Uncaught script errors and failed requests are bugs the assertions might not see."""
    page.on("pageerror", lambda e: into.append(f"{page.url}: {e}"))
    page.on(
        "console",
        lambda m: into.append(f"{page.url}: console: {m.text}")
        if m.type == "error" and not m.text.startswith("Failed to load resource")
        else None,
    )  # fmt: skip
    # The browser asks for a favicon by itself; the app has none and needs none.
    page.on(
        "response",
        lambda r: into.append(f"{r.request.method} {r.url}: {r.status}")
        if r.status >= 400 and not r.url.endswith("/favicon.ico")
        else None,
    )  # fmt: skip


def _shot(page, name: str, full_page: bool = False) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / f"e2e-{name}.png"), full_page=full_page)


def _estop_reachable(page) -> None:
    """The e-stop must be on screen at every step, also with the page scrolled to its end."""
    estop = page.locator("#estop")
    expect(estop).to_be_visible()
    expect(estop).to_be_enabled()
    expect(estop).to_be_in_viewport()
    page.evaluate("window.scrollTo(0, document.scrollingElement.scrollHeight)")
    expect(estop).to_be_in_viewport()
    page.evaluate("window.scrollTo(0, 0)")


def _fits_width(page) -> None:
    overflow = page.evaluate("() => [document.scrollingElement.scrollWidth, window.innerWidth]")
    assert overflow[0] <= overflow[1], f"horizontal scroll on the tablet: {overflow}"


def _at_step(page, kind: str) -> None:
    expect(page.locator("#step-kind")).to_have_text(kind, timeout=STEP_TIMEOUT_MS)
    expect(page.locator("#error")).to_be_hidden()
    _estop_reachable(page)


def test_a_whole_rbf_session_in_the_browser(stack, browser, module_imported_db):
    imported_db = module_imported_db
    base = stack
    errors: list[str] = []

    # -- the experimenter logs in and sets the study up ----------------------------------------
    desk = browser.new_context(viewport={"width": 1280, "height": 900})
    page = desk.new_page()
    _collect_errors(page, errors)
    page.goto(base + "/")
    expect(page).to_have_url(re.compile(r"/login\?next="))
    page.get_by_label("Username").fill(USERNAME)
    page.get_by_label("Password").fill(TEST_PASSWORD)
    page.get_by_role("button", name="Log in").click()
    expect(page).to_have_url(base + "/")

    page.get_by_role("link", name="New study from a template").click()
    expect(page).to_have_url(base + "/studies/new")
    page.get_by_label("Name").fill("Browser RBF study")
    page.get_by_label("Template").select_option("rbf_interpretation")
    page.get_by_label("Master seed").fill("7")
    page.get_by_role("button", name="Create study").click()
    expect(page).to_have_url(re.compile(r"/studies/\d+$"))
    study_id = int(page.url.rsplit("/", 1)[1])

    page.get_by_label("age band").select_option("25-34")
    page.get_by_label("robot experience").select_option("some")
    page.locator("#add-participant").click()
    expect(page).to_have_url(re.compile(r"/sessions/\d+$"))
    session_id = int(page.url.rsplit("/", 1)[1])

    # -- the runner page: the live view arrives from the controller through the server ---------
    _at_step(page, "consent")
    expect(page.locator("#live")).not_to_have_text(re.compile("waiting for the controller"))
    expect(page.locator("#ctl-status")).to_have_text(re.compile(r"controller: \w+"))
    _shot(page, "runner-consent", full_page=True)

    # -- pairing: the link (and its QR code) open the tablet page in a phone-sized context -----
    page.get_by_role("button", name="Pair a tablet").click()
    link = page.locator("#tablet-url")
    expect(link).to_be_visible()
    expect(page.locator("#qr svg")).to_be_visible()
    tablet_url = link.get_attribute("href")
    assert tablet_url and tablet_url.startswith(base + "/t/")

    pad = browser.new_context(
        viewport={"width": 390, "height": 844}, is_mobile=True, has_touch=True
    )
    tablet = pad.new_page()
    _collect_errors(tablet, errors)
    posted: list[dict] = []
    tablet.on(
        "request",
        lambda r: posted.append(json.loads(r.post_data))
        if r.method == "POST" and r.url.endswith("/ratings")
        else None,
    )  # fmt: skip
    wifi = pad.new_cdp_session(tablet)
    tablet.goto(tablet_url)
    expect(tablet.locator("#locked")).to_be_visible()
    expect(tablet.locator("#form")).to_be_hidden()
    _fits_width(tablet)
    _shot(tablet, "tablet-locked")

    page.locator('[data-act="consent"]').click()
    _at_step(page, "instructions")

    # -- two trials: record, rate on the tablet (the second answer tapped twice) ---------------
    answers = [4, 2]
    rated: list[int] = []
    for i, value in enumerate(answers):
        record = page.locator('[data-act="record"]')
        expect(record).to_be_visible()
        record.click()
        expect(page.locator("#ctl-status")).to_have_text(re.compile("homing|running"))
        _estop_reachable(page)  # also while the robot moves
        _at_step(page, "rating")
        message = page.locator("#step-message").inner_text()
        episode_id = int(re.search(r"episode (\d+)", message).group(1))
        if i == 0:
            # A reload mid-session shows the same step: the server derives it from the records.
            page.reload()
            _at_step(page, "rating")
            expect(page.locator("#step-message")).to_have_text(message)
            _shot(page, "runner-rating", full_page=True)
        expect(tablet.locator("#locked")).to_be_visible()
        page.locator('[data-act="open_rating"]').click()

        form = tablet.locator("#form")
        expect(form).to_be_visible()
        expect(tablet.locator(".choice")).to_have_count(5)
        _fits_width(tablet)
        if i == 0:
            _shot(tablet, "tablet-form")
        choice = tablet.locator(f'.choice[data-value="{value}"]')
        if i == 1:
            # Two touches in quick succession on a slow network, so the second one lands while
            # the first answer is still being saved (on loopback the reply would beat it).
            box = choice.bounding_box()
            assert box is not None
            x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
            wifi.send("Network.emulateNetworkConditions", SLOW_WIFI)
            tablet.touchscreen.tap(x, y)
            tablet.touchscreen.tap(x, y)
        else:
            choice.tap()
        expect(tablet.locator("#saved")).to_be_visible()
        expect(tablet.locator("#saved-value")).to_have_text(str(value))
        wifi.send("Network.emulateNetworkConditions", {**SLOW_WIFI, "latency": 0})
        _fits_width(tablet)
        if i == 0:
            _shot(tablet, "tablet-saved")
        assert posted[-1]["episode_id"] == episode_id
        rated.append(episode_id)

        # The runner moves on by itself once the rating is stored (the plan has 12 trials).
        _at_step(page, "instructions")
        expect(page.locator("#progress")).to_have_text(
            re.compile(rf"^{i + 1} done, 0 skipped of \d+ trials$")
        )

    # The double tap sent one request; resending it (a retry after a lost reply) stores nothing.
    assert len([b for b in posted if b["episode_id"] == rated[1]]) == 1, posted
    again = pad.request.post(
        tablet_url.replace("/t/", "/api/tablet/") + "/ratings", data=posted[-1]
    )
    assert again.status == 200, again.text()
    with imported_db.read() as s:
        counts = dict(
            s.execute(
                select(Rating.episode_id, func.count(Rating.id))
                .where(Rating.session_id == session_id)
                .group_by(Rating.episode_id)
            ).all()
        )
        stored = dict(
            s.execute(
                select(Rating.episode_id, Rating.value).where(Rating.session_id == session_id)
            ).all()
        )
        episodes = list(s.scalars(select(Episode).where(Episode.study_id == study_id)))
    assert counts == {rated[0]: 1, rated[1]: 1}
    assert stored == dict(zip(rated, answers, strict=True))
    assert sorted(e.id for e in episodes) == sorted(rated)
    assert all(not e.incomplete and e.n_steps == 60 for e in episodes)

    # -- the e-stop reaches the controller, and the live view says so ---------------------------
    page.locator("#estop").click()
    expect(page.locator("#ctl-status")).to_contain_text("E-STOP")
    page.locator("#estop-release").click()
    page.locator("#release-confirm").click()  # the dialog naming this session
    expect(page.locator("#ctl-status")).not_to_contain_text("E-STOP")
    expect(page.locator("#error")).to_be_hidden()
    _shot(page, "runner-after-two-trials", full_page=True)

    # -- the results page counts both ratings --------------------------------------------------
    plan = page.request.get(f"{base}/api/sessions/{session_id}").json()["plan"]
    conditions = [t["condition"] for sec in plan["sections"] for t in sec["trials"]]
    # The first block is one RBF's normal and diversion run, so both trials rated give that
    # RBF one complete pair (n = 1) and every other RBF none.
    (mode_a, first_rbf), (mode_b, rbf_b) = (c.split(":") for c in conditions[:2])
    assert rbf_b == first_rbf and {mode_a, mode_b} == {"normal", "diversion"}, conditions
    by_mode = {mode_a: answers[0], mode_b: answers[1]}

    page.goto(f"{base}/studies/{study_id}/results")
    expect(page.get_by_text("2 ratings stored.")).to_be_visible()
    rbf_cell = page.locator("td", has_text=re.compile(f"^{first_rbf}$"))
    cells = page.locator("table.grid tr", has=rbf_cell).first.locator("td")
    expect(cells.nth(2)).to_have_text("1")
    expect(cells.nth(3)).to_have_text(re.compile(rf"^{by_mode['normal']}(\.0+)? "))
    expect(cells.nth(4)).to_have_text(re.compile(rf"^{by_mode['diversion']}(\.0+)? "))
    _shot(page, "results", full_page=True)

    assert errors == []
    pad.close()
    desk.close()


@pytest.mark.browser
def test_questionnaire_on_the_tablet(stack, browser, module_imported_db):
    imported_db = module_imported_db
    """The end-of-session Godspeed block, one item per screen, each stored once with its scale."""
    import httpx
    from sqlalchemy import select

    from app.storage.models import Rating

    # Set the session up over the API (the runner flow is the other test's job).
    with httpx.Client(base_url=stack) as c:
        page = c.get("/login")
        token = page.text.split('name="login_csrf" value="')[1].split('"')[0]
        c.post(
            "/login", data={"username": USERNAME, "password": TEST_PASSWORD, "login_csrf": token}
        )
        c.headers["X-CSRF-Token"] = c.cookies["csrf_token"]
        study = c.post(
            "/api/studies",
            json={
                "name": "q",
                "kind": "evaluation",
                "config": {"questionnaires": ["godspeed_likeability"]},
            },
        ).json()["id"]
        sid = c.post(f"/api/studies/{study}/participants", json={}).json()["session_id"]
        tablet_url = c.post(f"/api/sessions/{sid}/tablet").json()["url"]
        assert c.post(f"/api/sessions/{sid}/open-questionnaire").status_code == 200
    ctx = browser.new_context(
        viewport={"width": 390, "height": 844}, is_mobile=True, has_touch=True
    )
    errors: list[str] = []
    tab = ctx.new_page()
    _collect_errors(tab, errors)
    tab.goto(tablet_url)
    for i in range(5):
        tab.locator("#questionnaire").wait_for(state="visible")
        sync_api.expect(tab.locator("#q-progress")).to_have_text(f"{i + 1} / 5")
        if i == 0:
            sync_api.expect(tab.locator("#q-left")).to_have_text("Dislike")
            _fits_width(tab)
            _shot(tab, "tablet-questionnaire")
        tab.locator(f'.q-choice[data-value="{i + 1}"]').tap()
    tab.locator("#q-done").wait_for(state="visible")  # the done screen after the last item
    with imported_db.read() as s:
        rows = list(s.scalars(select(Rating).where(Rating.session_id == sid).order_by(Rating.id)))
    assert [(r.item, r.value, r.scale_min, r.scale_max) for r in rows] == [
        (f"godspeed_likeability.{i + 1}", i + 1, 1, 5) for i in range(5)
    ]
    assert errors == []
    ctx.close()
