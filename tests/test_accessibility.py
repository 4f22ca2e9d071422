"""Issue #24 item 7: every participant and experimenter page at zero WCAG 2 A/AA violations.

axe-core (the npm package, installed by ``make setup-dev`` into build/axe) runs inside Debian's
Chromium on each page as a person sees it: the tablet at 390×844 through a whole session (consent,
locked, rating open, answered and changeable, a questionnaire item, the closing screen, unpaired),
the experimenter's pages at 1366×900 (study list and form, study and edit pages, the runner at
several steps, results of each template with the published data, episode, running, import, BC,
account, the admin's pages, login and an error page). Every violation of every page is collected
and printed (rule, help, the elements it found) before the test fails.

Without axe-core the tests skip and say how to install it, except where APP_TEST_REQUIRE_AXE=1
or CI is set: there a missing axe-core fails them.
"""

from __future__ import annotations

import json
import os
import re
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from app.config import ROOT
from app.domain import session_flow as flow
from app.domain.study import StudyConfig

pytestmark = pytest.mark.browser

AXE = ROOT / "build" / "axe" / "node_modules" / "axe-core" / "axe.min.js"
TABLET = {"width": 390, "height": 844}
DESKTOP = {"width": 1366, "height": 900}
USERNAME = "a11y-experimenter"
ADMIN = "a11y-admin"
TIMEOUT_MS = 60_000
RUN_AXE = """async () => {
  const r = await axe.run(document, {runOnly: {type: 'tag', values: ['wcag2a', 'wcag2aa']}});
  return r.violations.map((v) => ({
    id: v.id, impact: v.impact, help: v.help,
    nodes: v.nodes.map((n) => ({target: n.target.join(' '), html: n.html.slice(0, 200)})),
  }));
}"""


def _axe_file() -> Path:
    if AXE.exists():
        return AXE
    why = f"axe-core is not installed at {AXE.relative_to(ROOT)}: run `make setup-dev` (needs npm)"
    if os.environ.get("APP_TEST_REQUIRE_AXE") == "1" or os.environ.get("CI"):
        pytest.fail(why)
    pytest.skip(why)


class Axe:
    """Runs axe-core on pages and keeps every violation found, by page."""

    def __init__(self) -> None:
        self.path = _axe_file()
        self.found: dict[str, list[dict[str, Any]]] = {}
        self.checked: list[str] = []

    def check(self, page: Any, name: str) -> None:
        if not page.evaluate("() => typeof window.axe !== 'undefined'"):
            page.add_script_tag(path=str(self.path))
        violations = page.evaluate(RUN_AXE)
        self.checked.append(name)
        if violations:
            self.found[name] = violations

    def report(self) -> str:
        lines = []
        for name, violations in self.found.items():
            lines.append(f"== {name}")
            for v in violations:
                lines.append(f"  {v['id']} ({v['impact']}): {v['help']}")
                for n in v["nodes"]:
                    lines.append(f"    {n['target']}: {n['html']}")
        return "\n".join(lines)

    def assert_clean(self) -> None:
        assert self.found == {}, "WCAG 2 A/AA violations:\n" + self.report()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from tests.harness.browser import chromium

    _axe_file()
    with chromium() as b:
        yield b


@pytest.fixture(scope="module")
def stack(module_imported_db, tmp_path_factory) -> Iterator[str]:
    from tests.conftest import start_controller, start_server
    from tests.harness.members import user_id

    db = module_imported_db
    user_id(db, USERNAME)
    user_id(db, ADMIN, role="admin")
    with (
        start_controller(db.url) as ctl,
        start_server(db.url, ctl, tmp_path_factory.mktemp("a11y") / "var") as base,
    ):
        yield base


def _context(browser: Any, viewport: dict[str, int]) -> Any:
    # The app's CSP allows no inline script; axe is injected as one, for the test only.
    ctx = browser.new_context(viewport=viewport, bypass_csp=True)
    ctx.set_default_timeout(TIMEOUT_MS)
    return ctx


def _desk(browser: Any, base: str, username: str = USERNAME) -> tuple[Any, Any]:
    from playwright.sync_api import expect

    from tests.harness.browser import log_in

    ctx = _context(browser, DESKTOP)
    page = ctx.new_page()
    page.on("dialog", lambda d: d.accept("a11y test") if d.type == "prompt" else d.accept())
    log_in(page, base, username)
    expect(page).to_have_url(base + "/")
    return ctx, page


def _wait_step(c: Any, sid: int, kinds: tuple[str, ...], timeout: float = 30) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        v = c.get(f"/api/sessions/{sid}").json()
        if v["step"]["kind"] in kinds:
            return v
        assert time.monotonic() < deadline, f"session {sid} stuck at {v['step']}"
        time.sleep(0.1)


def _wait_idle(c: Any, timeout: float = 20) -> None:
    deadline = time.monotonic() + timeout
    while c.get("/api/controller/state").json()["running"]:
        assert time.monotonic() < deadline, "the controller is still recording"
        time.sleep(0.1)


def _record(c: Any, sid: int) -> dict[str, Any]:
    _wait_idle(c)
    r = c.post(f"/api/sessions/{sid}/record")
    assert r.status_code == 200, r.text
    # "record" is the step while the episode being recorded is still incomplete.
    return _wait_step(c, sid, ("rating", "instructions", "break", "done"))


def _new_study(c: Any, kind: str, **config: Any) -> tuple[int, int]:
    r = c.post(
        "/api/studies",
        json={
            "name": f"a11y {kind} {uuid.uuid4().hex[:6]}",
            "kind": kind,
            "config": {
                "step_period": 0.02,
                "consent_text": "I agree to take part.\nMy movements are recorded.",
                "questionnaires": ["godspeed_likeability"],
                **config,
            },
        },
    )
    assert r.status_code == 201, r.text
    study = r.json()["id"]
    p = c.post(f"/api/studies/{study}/participants", json={"age_band": "25-34"})
    assert p.status_code == 201, p.text
    return study, p.json()["session_id"]


def _screen(page: Any, screen: str) -> None:
    from playwright.sync_api import expect

    expect(page.locator(f"#{screen}")).to_be_visible()


def _runner_at(page: Any, base: str, sid: int, kind: str) -> None:
    from playwright.sync_api import expect

    page.goto(f"{base}/sessions/{sid}")
    expect(page.locator("#step-kind")).to_have_text(kind)
    # The runner's scripts have filled the plan and the controller's status in.
    expect(page.locator("#plan tbody tr").first).to_be_visible()
    expect(page.locator("#ctl-status")).not_to_have_text("controller: …")


def test_a_session_on_the_tablet_and_the_runner(stack, browser):
    """The participant's every screen at 390×844 and the runner at each step, one session."""
    from tests.harness.browser import api_client

    base, axe = stack, Axe()
    desk_ctx, desk = _desk(browser, base)
    tab_ctx = _context(browser, TABLET)
    try:
        with api_client(base, USERNAME) as c:
            study, sid = _new_study(c, "rbf_interpretation", r_div=0.4, master_seed=3)
            _runner_at(desk, base, sid, "consent")
            axe.check(desk, "runner: consent")
            token = c.post(f"/api/sessions/{sid}/tablet").json()["token"]
            tablet = tab_ctx.new_page()
            errors: list[str] = []
            tablet.on("pageerror", lambda e: errors.append(str(e)))
            tablet.goto(f"{base}/t/{token}")
            _screen(tablet, "consent")
            axe.check(tablet, "tablet: consent")
            v = c.get(f"/api/sessions/{sid}").json()
            c.post(
                f"/api/sessions/{sid}/actions",
                json={"kind": "consent", "consent_version": v["consent_version"]},
            )
            _screen(tablet, "locked")
            axe.check(tablet, "tablet: locked")
            _runner_at(desk, base, sid, "instructions")
            axe.check(desk, "runner: instructions")

            v = _record(c, sid)
            assert v["step"]["kind"] == "rating"
            _runner_at(desk, base, sid, "rating")
            axe.check(desk, "runner: rating")
            c.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": v["step"]["episode_id"]})
            _screen(tablet, "form")
            axe.check(tablet, "tablet: rating open")
            tablet.locator('.choice[data-value="4"]').click()
            _screen(tablet, "saved")
            from playwright.sync_api import expect

            expect(tablet.locator("#change")).to_be_visible()
            axe.check(tablet, "tablet: answered, changeable")

            # The other trials are skipped: the questionnaire and the end are what is left.
            while (v := c.get(f"/api/sessions/{sid}").json())["step"]["kind"] != "done":
                trial = v["step"]["trial"]
                r = c.post(
                    f"/api/sessions/{sid}/actions",
                    json={
                        "kind": "skip",
                        "trial": [trial["section_position"], trial["trial_position"]],
                        "reason": "accessibility walk",
                    },
                )
                assert r.status_code == 200, r.text
            _runner_at(desk, base, sid, "done")
            axe.check(desk, "runner: done")
            assert c.post(f"/api/sessions/{sid}/open-questionnaire").status_code == 200
            _screen(tablet, "questionnaire")
            axe.check(tablet, "tablet: questionnaire item")
            axe.check(desk, "runner: questionnaire open")
            state = c.get(f"/api/tablet/{token}/state").json()
            n_items = sum(len(block["items"]) for block in state["questionnaire"])
            # Answered on the tablet, as the participant does: the Back button after the
            # first item, the done screen after the last.
            tablet.locator('.q-choice[data-value="3"]').click()
            expect(tablet.locator("#q-progress")).to_have_text(f"2 / {n_items}")
            expect(tablet.locator("#q-back")).to_be_visible()
            axe.check(tablet, "tablet: questionnaire item with Back")
            for i in range(2, n_items + 1):
                expect(tablet.locator("#q-progress")).to_have_text(f"{i} / {n_items}")
                tablet.locator('.q-choice[data-value="3"]').click()
            _screen(tablet, "q-done")
            axe.check(tablet, "tablet: questionnaire done")
            r = c.post(f"/api/sessions/{sid}/actions", json={"kind": "finish"})
            assert r.status_code == 200, r.text
            _screen(tablet, "finished")
            axe.check(tablet, "tablet: thank you, session over")
            _runner_at(desk, base, sid, "done")
            axe.check(desk, "runner: completed")
            assert c.delete(f"/api/sessions/{sid}/tablet").status_code in (200, 204)
            _screen(tablet, "unpaired")
            axe.check(tablet, "tablet: unpaired")
            assert errors == []
    finally:
        tab_ctx.close()
        desk_ctx.close()
    axe.assert_clean()


def _published(db: Any) -> tuple[dict[str, int], int]:
    """The published data set's study of each template (imported by the fixture), and one of
    its episodes."""
    from sqlalchemy import select

    from app.storage.models import Episode, Study

    with db.read() as s:
        out: dict[str, int] = {}
        for sid, kind in s.execute(
            select(Study.id, Study.kind).where(Study.source.is_not(None)).order_by(Study.id)
        ):
            out.setdefault(kind, sid)
        episode = s.scalar(
            select(Episode.id).where(Episode.study_id == out.get("rbf_interpretation")).limit(1)
        )
    assert set(out) == {"hbf_collection", "rbf_interpretation", "evaluation"}, out
    assert episode is not None
    return out, episode


def test_every_experimenter_page(stack, browser, module_imported_db):
    from playwright.sync_api import expect

    from tests.harness.browser import api_client

    base, axe = stack, Axe()
    published, published_episode = _published(module_imported_db)
    with api_client(base, USERNAME) as c:
        # A lab study of each template, one with a recorded episode and a break.
        seed = next(
            i
            for i in range(1, 200)
            if flow.plan_session("evaluation", StudyConfig(master_seed=i), 0).sections[0].condition
            == "wizard_of_oz"
        )
        ev, ev_sid = _new_study(c, "evaluation", master_seed=seed)
        v = c.get(f"/api/sessions/{ev_sid}").json()
        c.post(
            f"/api/sessions/{ev_sid}/actions",
            json={"kind": "consent", "consent_version": v["consent_version"]},
        )
        v = _record(c, ev_sid)
        eid = v["step"]["episode_id"]
        c.post(
            f"/api/sessions/{ev_sid}/ratings",
            json={"episode_id": eid, "value": 4, "client_request_id": uuid.uuid4().hex},
        )
        hbf, hbf_sid = _new_study(c, "hbf_collection", natural_trials=2)
        rbf, _ = _new_study(c, "rbf_interpretation", r_div=0.4)
    break_step = _wait_step_via(base, ev_sid)

    pages = {
        "study list": "/",
        "new study form": "/studies/new",
        "study page (lab, evaluation)": f"/studies/{ev}",
        "study page (lab, HBF)": f"/studies/{hbf}",
        "study page (published RBF)": f"/studies/{published['rbf_interpretation']}",
        "edit page": f"/studies/{rbf}/edit",
        "edit page, frozen": f"/studies/{ev}/edit",
        "session page (HBF, consent)": f"/sessions/{hbf_sid}",
        f"session page (evaluation, {break_step})": f"/sessions/{ev_sid}",
        "results (lab evaluation)": f"/studies/{ev}/results",
        "results (lab RBF, no data)": f"/studies/{rbf}/results",
        "episode page (recorded)": f"/episodes/{eid}",
        "episode page (published)": f"/episodes/{published_episode}",
        "running": "/running",
        "import": "/import",
        "BC models": "/bc",
        "account": "/account/password",
        "error page (404)": "/studies/99999999",
        # Served by the controller process, reached through the server's ticket redirect.
        "controller live view": "/controller",
        "browser camera": "/controller?page=camera",
    }
    for kind, sid in published.items():
        pages[f"results (published {kind})"] = f"/studies/{sid}/results"
    ctx, page = _desk(browser, base)
    try:
        for name, url in pages.items():
            r = page.goto(base + url)
            assert r is not None and (r.status == 200 or name.startswith("error")), (name, r)
            page.wait_for_load_state("load")
            axe.check(page, name)
    finally:
        ctx.close()
    ctx, page = _desk(browser, base, ADMIN)
    try:
        for name, url in {"admin: users": "/admin/users", "admin: audit": "/admin/audit"}.items():
            assert page.goto(base + url).status == 200
            axe.check(page, name)
    finally:
        ctx.close()
    ctx = _context(browser, DESKTOP)
    try:
        page = ctx.new_page()
        page.goto(base + "/login")
        expect(page.get_by_label("Username")).to_be_visible()
        axe.check(page, "login")
        page.goto(base + "/login")
        page.get_by_label("Username").fill(USERNAME)
        page.get_by_label("Password").fill("not the password")
        page.get_by_role("button", name="Log in").click()
        expect(page.get_by_role("alert")).to_be_visible()
        axe.check(page, "login, wrong password")
    finally:
        ctx.close()
    print(json.dumps(axe.checked))
    axe.assert_clean()


def _wait_step_via(base: str, sid: int) -> str:
    """The evaluation session's step after its first rated trial (the break, or the next
    trial when the study has no break)."""
    from tests.harness.browser import api_client

    with api_client(base, USERNAME) as c:
        v = _wait_step(c, sid, ("break", "instructions", "done"))
    return str(v["step"]["kind"])


def test_the_tablet_page_lets_a_participant_zoom():
    html = (ROOT / "templates" / "tablet.html").read_text()
    viewports = re.findall(r'<meta name="viewport" content="([^"]+)"', html)
    assert viewports and all(
        "maximum-scale" not in v and "user-scalable" not in v for v in viewports
    )


def test_the_running_board_updates_in_place_and_can_be_paused(stack, browser):
    """The board that had a meta refresh (axe: meta-refresh, WCAG 2.2.1) updates its list
    itself, and a button stops and restarts that."""
    from playwright.sync_api import expect

    from tests.harness.browser import api_client

    base = stack
    with api_client(base, USERNAME) as c:
        _, sid = _new_study(c, "rbf_interpretation")
        ctx, page = _desk(browser, base)
        try:
            page.goto(f"{base}/running")
            assert page.locator('meta[http-equiv="refresh"]').count() == 0
            step = page.locator(f'tr[data-session="{sid}"] td').nth(3)
            expect(step).to_have_text("consent")
            v = c.get(f"/api/sessions/{sid}").json()
            c.post(
                f"/api/sessions/{sid}/actions",
                json={"kind": "consent", "consent_version": v["consent_version"]},
            )
            expect(step).to_have_text("instructions", timeout=20_000)
            pause = page.locator("#running-pause")
            pause.click()
            expect(pause).to_have_attribute("aria-pressed", "true")
            expect(pause).to_have_text("Resume updates")
            pause.click()
            expect(pause).to_have_attribute("aria-pressed", "false")
        finally:
            ctx.close()
