"""Accounts and monitoring on a lab day (issue #15, item 9), as they are seen: the account
menu and logout, the password change, the users page, the audit-log viewer, the import page,
the "now running" board, a participant's timeline with the "Next participant" button, the
study page's episode filters and bounded pages, and the study list's names and columns.

The page tests drive Debian's Chromium (desktop viewport, 1280×900) against one real server
and controller for the module; the timeline, the page bounds and the filters are also tested
on their functions.
"""

from __future__ import annotations

import contextlib
import io
import re
import shutil
import time
import uuid
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import select

from app.storage.db import Database
from app.storage.models import AuditEvent, Study, User
from tests.conftest import (
    ROOT,
    TEST_PASSWORD,
    start_controller,
    start_server,
)
from tests.harness.browser import api_client, chromium, log_in, logged_in_page

ADMIN, EXPERIMENTER = "acc-admin", "acc-experimenter"
DESKTOP = {"width": 1280, "height": 900}
STEP_TIMEOUT_MS = 30_000

browser_test = pytest.mark.browser


# -- fixtures -----------------------------------------------------------------------------------


@dataclass
class Stack:
    base: str
    db: Database
    data_dir: Path


@pytest.fixture(scope="module")
def stack(imported_sqlite_template, tmp_path_factory) -> Iterator[Stack]:
    from app.services.accounts import create_user

    d = tmp_path_factory.mktemp("accounts")
    shutil.copy(imported_sqlite_template, d / "accounts.db")
    db = Database(f"sqlite:///{d / 'accounts.db'}")
    create_user(db, ADMIN, TEST_PASSWORD, "admin", actor="test")
    create_user(db, EXPERIMENTER, TEST_PASSWORD, "experimenter", actor="test")
    with (
        start_controller(db.url) as ctl,
        start_server(db.url, ctl, d / "var") as base,
    ):
        yield Stack(base, db, d / "var")
    db.dispose()


@pytest.fixture(scope="module")
def browser(stack):
    with chromium() as b:
        yield b


def _page_as(browser, stack: Stack, username: str) -> contextlib.AbstractContextManager[Any]:
    return logged_in_page(browser, stack.base, username, DESKTOP)


@pytest.fixture
def admin_page(browser, stack):
    with _page_as(browser, stack, ADMIN) as pg:
        yield pg


@pytest.fixture
def page(browser, stack):
    with _page_as(browser, stack, EXPERIMENTER) as pg:
        yield pg


def _expect():
    return pytest.importorskip("playwright.sync_api").expect


def _api(
    base: str, username: str = EXPERIMENTER
) -> contextlib.AbstractContextManager[httpx.Client]:
    return api_client(base, username)


def _shot(page, name: str) -> None:
    """For a reviewer's eye: test-artifacts/ (git-ignored), as the other lab-day tests."""
    (ROOT / "test-artifacts").mkdir(exist_ok=True)
    page.screenshot(path=str(ROOT / "test-artifacts" / f"accounts-{name}.png"), full_page=True)


def _new_study(c: httpx.Client, name: str, **config: Any) -> int:
    r = c.post(
        "/api/studies",
        json={"name": name, "kind": "rbf_interpretation", "config": {"master_seed": 7, **config}},
    )
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def _new_session(c: httpx.Client, study: int) -> int:
    r = c.post(f"/api/studies/{study}/participants", json={})
    assert r.status_code == 201, r.text
    return int(r.json()["session_id"])


def _wait_step(c: httpx.Client, sid: int, kinds: tuple[str, ...], timeout: float = 40) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        v = c.get(f"/api/sessions/{sid}").json()
        if v["step"]["kind"] in kinds:
            return v
        assert time.monotonic() < deadline, f"step still {v['step']}"
        time.sleep(0.2)


def _wait_controller_idle(c: httpx.Client, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while c.get("/api/controller/state").json().get("status") not in ("idle", None):
        assert time.monotonic() < deadline, "controller still busy"
        time.sleep(0.2)


# -- 1. the account menu and logout ---------------------------------------------------------------


@browser_test
def test_nav_names_the_user_and_logout_ends_the_session(page, stack):
    expect = _expect()
    nav = page.locator("header")
    expect(page.locator("#whoami")).to_have_text(EXPERIMENTER)
    for link in ("Now running", "Import", "Account"):
        expect(nav.get_by_role("link", name=link)).to_be_visible()
    # Admin pages are not offered to an experimenter.
    expect(nav.get_by_role("link", name="Users")).to_have_count(0)
    expect(nav.get_by_role("link", name="Audit log")).to_have_count(0)
    _shot(page, "nav")
    page.get_by_role("button", name="Log out").click()
    expect(page).to_have_url(re.compile(r"/login"))
    page.goto(stack.base + "/running")
    expect(page).to_have_url(re.compile(r"/login\?next=/running"))
    expect(page.get_by_role("button", name="Log in")).to_be_visible()


@browser_test
def test_admin_nav_offers_users_and_audit_log(admin_page):
    expect = _expect()
    nav = admin_page.locator("header")
    expect(admin_page.locator("#whoami")).to_have_text(f"{ADMIN} (admin)")
    for link in ("Users", "Audit log", "Import", "Now running", "Account"):
        expect(nav.get_by_role("link", name=link)).to_be_visible()


@browser_test
def test_admin_pages_refuse_an_experimenter_in_words(page, stack):
    expect = _expect()
    for path in ("/admin/users", "/admin/audit"):
        page.goto(stack.base + path)
        expect(page.locator("#error-page h1")).to_have_text("You may not do that here.")
        expect(page.locator(".error-detail")).to_contain_text("admin role required")
        expect(page.locator("#back")).to_be_visible()


# -- 2. password change ---------------------------------------------------------------------------


@browser_test
def test_password_change_with_field_errors_then_success(browser, stack):
    from app.services.accounts import create_user

    expect = _expect()
    name = "acc-changer"
    create_user(stack.db, name, TEST_PASSWORD, "experimenter", actor="test")
    new_password = "Quiet-meadow-42"
    with _api(stack.base, name) as other:  # a second login of the same account
        assert other.get("/api/studies").status_code == 200
        with _page_as(browser, stack, name) as pg:
            pg.get_by_role("link", name="Account").click()
            expect(pg.get_by_role("heading", name="Change your password")).to_be_visible()
            pg.locator("input[name=current]").fill("not my password")
            pg.locator("input[name=new]").fill("short")
            pg.locator("input[name=confirm]").fill("different")
            pg.get_by_role("button", name="Change password").click()
            expect(pg.locator("#error-current")).to_have_text("This is not your current password.")
            expect(pg.locator("#error-new")).to_contain_text("At least 10 characters")
            expect(pg.locator("#error-confirm")).to_have_text("The two new passwords differ.")
            pg.locator("input[name=current]").fill(TEST_PASSWORD)
            pg.locator("input[name=new]").fill(f"{name}-secret9")
            pg.locator("input[name=confirm]").fill(f"{name}-secret9")
            pg.get_by_role("button", name="Change password").click()
            expect(pg.locator("#error-new")).to_have_text("Must not contain the username.")
            pg.locator("input[name=current]").fill(TEST_PASSWORD)
            pg.locator("input[name=new]").fill(new_password)
            pg.locator("input[name=confirm]").fill(new_password)
            pg.get_by_role("button", name="Change password").click()
            expect(pg.locator("#password-changed")).to_contain_text("this browser stays logged in")
            _shot(pg, "password")
            # This browser goes on with its new session; the other login was ended.
            pg.goto(stack.base + "/")
            expect(pg.get_by_role("heading", name="Studies")).to_be_visible()
            assert other.get("/api/studies").status_code == 401
    with _page_as(browser, stack, ADMIN) as pg:
        pg.goto(stack.base + "/admin/audit?action=password_changed")
        expect(pg.locator("#audit tbody tr").first).to_contain_text(name)
    ctx = browser.new_context(viewport=DESKTOP)
    pg = ctx.new_page()
    log_in(pg, stack.base, name, TEST_PASSWORD)
    expect(pg.get_by_text("wrong username or password")).to_be_visible()
    log_in(pg, stack.base, name, new_password)
    expect(pg).to_have_url(stack.base + "/")
    ctx.close()


# -- 3. users ------------------------------------------------------------------------------------


@browser_test
def test_users_page_creates_changes_disables_and_logs_out(admin_page, browser, stack):
    expect = _expect()
    pg = admin_page
    pg.get_by_role("link", name="Users").click()
    table = pg.locator("#users")
    expect(table.locator(f'tr[data-user="{ADMIN}"]')).to_contain_text("(you)")
    form = pg.locator("#new-user")
    form.get_by_label("Username").fill("acc-newcomer")
    form.get_by_label("Initial password").fill("password123")
    form.get_by_role("button", name="Create user").click()
    expect(pg.locator("#error-password")).to_contain_text("most common passwords")
    expect(form.get_by_label("Username")).to_have_value("acc-newcomer")  # kept
    form.get_by_label("Username").fill("bad name!")
    form.get_by_label("Initial password").fill("Harbour-lights-77")
    form.get_by_role("button", name="Create user").click()
    expect(pg.locator("#error-username")).to_contain_text("ASCII letters, digits")
    form.get_by_label("Username").fill("acc-newcomer")
    form.get_by_label("Initial password").fill("Harbour-lights-77")
    form.get_by_role("button", name="Create user").click()
    expect(pg.locator("#done")).to_have_text("User acc-newcomer created (experimenter).")
    row = table.locator('tr[data-user="acc-newcomer"]')
    expect(row).to_contain_text("experimenter")
    expect(row).to_contain_text("never")

    # The newcomer logs in twice: the page counts both sessions.
    def login_newcomer() -> httpx.Client:
        c = httpx.Client(base_url=stack.base)
        token = c.get("/login").text.split('name="login_csrf" value="')[1].split('"')[0]
        data = {"username": "acc-newcomer", "password": "Harbour-lights-77", "login_csrf": token}
        c.post("/login", data=data)
        return c

    a, b = login_newcomer(), login_newcomer()
    pg.reload()
    expect(row.locator("td.num")).to_have_text("2")
    expect(row).not_to_contain_text("never")
    row.get_by_role("button", name="End sessions").click()
    expect(pg.locator("#done")).to_contain_text("ended: 2")
    expect(row.locator("td.num")).to_have_text("0")
    assert a.get("/api/studies").status_code == 401 and b.get("/api/studies").status_code == 401
    row.get_by_label("role").select_option("admin")
    row.get_by_role("button", name="Set role").click()
    expect(row.locator("td").nth(1)).to_have_text("admin")
    row.get_by_role("button", name="Disable").click()
    expect(row.locator("td").nth(2)).to_have_text("disabled")
    expect(row.get_by_role("button", name="Enable")).to_be_visible()
    c = login_newcomer()
    assert c.get("/api/studies").status_code == 401  # a disabled account cannot log in
    # The last active admin cannot demote themselves.
    me = table.locator(f'tr[data-user="{ADMIN}"]')
    expect(me.get_by_role("button", name="Disable")).to_have_count(0)
    me.get_by_label("role").select_option("experimenter")
    me.get_by_role("button", name="Set role").click()
    expect(pg.locator("#error-table")).to_contain_text("only active admin")
    _shot(pg, "users")
    for cl in (a, b, c):
        cl.close()
    with stack.db.read() as s:
        actions = set(s.scalars(select(AuditEvent.action).where(AuditEvent.actor == ADMIN)))
    assert {"user_created", "sessions_revoked", "user_role_changed", "user_disabled"} <= actions


# -- 4. audit log ---------------------------------------------------------------------------------


@browser_test
def test_audit_log_pages_filters_and_verifies_the_chain(admin_page, stack):
    expect = _expect()
    pg = admin_page
    pg.get_by_role("link", name="Audit log").click()
    expect(pg.locator("#chain-status")).to_contain_text("Hash chain verified")
    with stack.db.read() as s:
        newest = s.scalar(select(AuditEvent.id).order_by(AuditEvent.id.desc()).limit(1))
    expect(pg.locator("#chain-head")).to_be_visible()
    first_id = int(pg.locator("#audit tbody tr").first.locator("td").first.inner_text())
    assert first_id >= newest  # newest first (the page's own visit may add a login)
    pg.locator("#audit-filters").get_by_label("action").select_option("user_created")
    pg.locator("#audit-filters").get_by_role("button", name="Filter").click()
    rows = pg.locator("#audit tbody tr")
    expect(rows.first).to_be_visible()
    for i in range(rows.count()):
        expect(rows.nth(i).locator("td").nth(3)).to_have_text("user_created")
    expect(pg.locator("#audit-count")).to_contain_text("match the filter")
    pg.locator("#audit-filters").get_by_label("action").select_option("")
    pg.locator("#audit-filters").get_by_label("actor").fill(ADMIN)
    pg.locator("#audit-filters").get_by_role("button", name="Filter").click()
    for i in range(min(rows.count(), 10)):
        expect(rows.nth(i).locator("td").nth(2)).to_have_text(ADMIN)
    pg.goto(stack.base + "/admin/audit?page=999")
    expect(pg.locator(".page-note")).to_contain_text("There is no page 999")
    expect(pg.locator(".pager")).to_contain_text(re.compile(r"Page (\d+) of \1"))
    pg.goto(stack.base + "/admin/audit?page=x")
    expect(pg.locator(".page-note")).to_have_text("“x” is not a page number: showing page 1.")
    # Paging keeps the filter.
    pg.goto(stack.base + "/admin/audit?actor=import")
    older = pg.locator(".pager a[rel=next]")
    if older.count():
        assert "actor=import" in (older.get_attribute("href") or "")
    _shot(pg, "audit")


# -- 5. import ------------------------------------------------------------------------------------


def _zip_folder(src: Path) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for f in sorted(src.rglob("*")):
            if f.is_file():
                zf.write(f, f.relative_to(src.parent))
    return buf.getvalue()


@browser_test
def test_import_page_shows_counts_or_the_error_in_words(page, stack, published_dir, tmp_path, db):
    expect = _expect()
    page.get_by_role("link", name="Import").click()
    expect(page.get_by_role("heading", name="Import data")).to_be_visible()
    junk = tmp_path / "notes.zip"
    junk.write_bytes(b"these are not the data you are looking for")
    page.get_by_label("File").set_input_files(str(junk))
    page.get_by_role("button", name="Import").click()
    expect(page.locator("#import-error")).to_contain_text("Nothing was imported. notes.zip:")
    # A csv export re-imports into another database; into its own it clashes, and says so.
    with _api(stack.base) as c:
        sid = _new_study(c, "to be exported")
        _new_session(c, sid)
        blob = c.get(f"/api/studies/{sid}/export", params={"format": "csv"})
        assert blob.status_code == 200, blob.text
    export = tmp_path / "export.zip"
    export.write_bytes(blob.content)
    page.get_by_label("File").set_input_files(str(export))
    page.get_by_role("button", name="Import").click()
    expect(page.locator("#import-error")).to_contain_text(
        re.compile(r"export\.zip: sessions\.csv: participant P-\w+ already exists here")
    )
    # An export from another lab's database comes in as a new, read-only study.
    from app.domain.study import StudyConfig
    from app.services import runner
    from app.services.exporter import export_study

    theirs = runner.create_study(db, "their pilot", "rbf_interpretation", StudyConfig(), "t")
    runner.add_participant(db, theirs, None, "t")
    runner.add_participant(db, theirs, None, "t")
    other = tmp_path / "their-pilot.zip"
    other.write_bytes(b"".join(export_study(db, theirs, "csv")))
    page.get_by_label("File").set_input_files(str(other))
    page.get_by_role("button", name="Import").click()
    result = page.locator("#import-result")
    expect(result).to_contain_text("Imported their-pilot.zip (csv export)")
    expect(result).to_contain_text("2 sessions, 0 episodes (0 steps), 0 ratings")
    result.get_by_role("link").first.click()
    expect(page.locator("h1")).to_have_text("their pilot")
    # The published data set again: nothing new, every episode already there.
    published = tmp_path / "published.zip"
    published.write_bytes(_zip_folder(published_dir))
    page.goto(stack.base + "/import")
    page.get_by_label("File").set_input_files(str(published))
    page.get_by_role("button", name="Import").click()
    expect(result).to_contain_text("Imported published.zip (published data set)", timeout=60_000)
    expect(result).to_contain_text(re.compile(r"0 episodes imported, [1-9]\d* already there"))
    _shot(page, "import")


# -- 6 and 7. now running, the timeline and "Next participant" ------------------------------------


@browser_test
def test_running_board_timeline_and_next_participant(page, stack):
    from app.services.runner import CONSENT_VERSION
    from app.web.lab import RUNNING_REFRESH_S

    expect = _expect()
    with _api(stack.base) as c, httpx.Client(base_url=stack.base) as tablet:
        # 200 steps at 50 ms: a 10 s recording, long enough to be seen on the board.
        study = _new_study(c, "running board", steps=200)
        sid = _new_session(c, study)
        code = c.get(f"/api/sessions/{sid}").json()["participant"]
        page.get_by_role("link", name="Now running").click()
        row = page.locator(f'#running tr[data-session="{sid}"]')
        expect(row).to_contain_text(code)
        expect(row).to_contain_text("planned")
        expect(row.locator("td.tablet")).to_have_text("not paired")
        c.post(
            f"/api/sessions/{sid}/actions",
            json={"kind": "consent", "consent_version": CONSENT_VERSION},
        )
        token = c.post(f"/api/sessions/{sid}/tablet").json()["token"]
        tablet.get(f"/api/tablet/{token}/state")  # the tablet's first poll
        _wait_controller_idle(c)
        assert c.post(f"/api/sessions/{sid}/record").status_code == 200
        # No page.reload(): the board refreshes itself (meta refresh), and a reload racing
        # that refresh is aborted by the browser. Waiting for it is what the experimenter does.
        board_refresh_ms = (RUNNING_REFRESH_S + 10) * 1000
        expect(row.locator("td.recording")).to_contain_text("recording", timeout=board_refresh_ms)
        expect(row.locator("td.tablet")).to_have_text("connected", timeout=board_refresh_ms)
        _shot(page, "running")
        v = _wait_step(c, sid, ("rating",))
        eid = v["step"]["episode_id"]
        c.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": eid})
        body = {"value": 4, "client_request_id": uuid.uuid4().hex, "episode_id": eid}
        assert tablet.post(f"/api/tablet/{token}/ratings", json=body).status_code == 201
        expect(row.locator("td.recording")).to_have_text("—", timeout=board_refresh_ms)
        expect(row.locator("td.last-rating")).to_have_text(
            re.compile(r"\d\d:\d\d:\d\d UTC"), timeout=board_refresh_ms
        )
        c.post(f"/api/sessions/{sid}/actions", json={"kind": "pause"})
        c.post(f"/api/sessions/{sid}/actions", json={"kind": "resume"})
        # The session page: its timeline grows while the runner moves on.
        page.goto(f"{stack.base}/sessions/{sid}")
        tl = page.locator("#timeline-table")
        for what in ("participant added", "consent recorded", "tablet paired", "episode recorded",
                     "rating opened on the tablet", "rating", "paused", "resumed"):  # fmt: skip
            expect(tl.locator("td.what", has_text=re.compile(f"^{what}$")).first).to_be_visible()
        episode = tl.locator("tr", has=page.locator("td.what", has_text="episode recorded"))
        expect(episode.locator("td.duration")).to_have_text(re.compile(r"^\d+\.\d s$"))
        expect(episode).to_contain_text(f"#{eid}")
        expect(tl.locator("tr", has_text="performance 4 of 5")).to_be_visible()
        expect(page.locator("#next-participant")).to_have_count(0)
        # Ended from another console: the open page shows it, and the button, without a reload.
        c.post(f"/api/sessions/{sid}/actions", json={"kind": "end_early", "reason": "fire drill"})
        expect(page.locator("#status")).to_have_text("ended_early", timeout=STEP_TIMEOUT_MS)
        tl = page.locator("#timeline-table")
        expect(tl.locator("td.what", has_text="session ended early")).to_be_visible(
            timeout=STEP_TIMEOUT_MS
        )
        expect(page.locator("#next-participant")).to_be_visible()
    page.reload()
    expect(tl.locator("tr", has_text="session ended early")).to_contain_text("fire drill")
    # In the order things happened (the audit trail's), each once.
    assert tl.locator("td.what").all_inner_texts() == [
        "participant added", "consent recorded", "tablet paired", "episode recorded",
        "rating opened on the tablet", "rating", "paused", "resumed", "session ended early",
    ]  # fmt: skip
    expect(page.locator("#timeline-total")).to_have_text(re.compile(r"\d"))
    _shot(page, "timeline")
    page.get_by_role("button", name="Next participant").click()
    expect(page).to_have_url(re.compile(r"/sessions/\d+$"))
    new_sid = int(page.url.rsplit("/", 1)[1])
    assert new_sid != sid
    expect(page.locator("#status")).to_have_text("planned")
    expect(page.get_by_role("link", name="running board")).to_be_visible()
    page.goto(stack.base + "/running")
    expect(page.locator(f'#running tr[data-session="{sid}"]')).to_have_count(0)
    expect(page.locator(f'#running tr[data-session="{new_sid}"]')).to_be_visible()


# -- 9. the study page's episode filters and pages ------------------------------------------------

PUBLISHED_STUDY = 3  # the published evaluation study


@browser_test
def test_episode_filters_kept_in_the_paging_links(page, stack):
    expect = _expect()
    page.goto(f"{stack.base}/studies/{PUBLISHED_STUDY}")
    filters = page.locator("#episode-filters")
    options = filters.get_by_label("condition").locator("option")
    condition = options.nth(1).inner_text()
    filters.get_by_label("condition").select_option(condition)
    filters.get_by_role("button", name="Filter").click()
    expect(page).to_have_url(re.compile(rf"condition={re.escape(condition)}"))
    count = page.locator("#episode-count")
    expect(count).to_contain_text("episodes match the filter")
    cells = page.locator("#episode-table tbody tr td:nth-child(4)")
    for text in cells.all_inner_texts():
        assert text == condition
    nxt = page.locator("#episode-pager a[rel=next]")
    if nxt.count():
        assert f"condition={condition}" in (nxt.get_attribute("href") or "")
        nxt.click()
        expect(filters.get_by_label("condition")).to_have_value(condition)
        expect(page.locator("#episode-pager")).to_contain_text("Page 2 of")
    # A participant too, then excluded only.
    who = filters.get_by_label("participant").locator("option").nth(1).inner_text()
    filters.get_by_label("participant").select_option(who)
    filters.get_by_role("button", name="Filter").click()
    for text in page.locator("#episode-table tbody tr td:nth-child(2)").all_inner_texts():
        assert text.startswith(who)
    page.get_by_role("link", name="clear").click()
    expect(count).not_to_contain_text("match")
    filters.get_by_label("state").select_option("excluded")
    filters.get_by_role("button", name="Filter").click()
    expect(count).to_contain_text("episodes match the filter")
    for text in page.locator("#episode-table tbody tr td:nth-child(6)").all_inner_texts():
        assert "excluded" in text
    _shot(page, "filters")


@browser_test
def test_page_numbers_out_of_range_are_said_in_words(page, stack):
    expect = _expect()
    base = f"{stack.base}/studies/{PUBLISHED_STUDY}"
    page.goto(base)
    pages = int(re.search(r"of (\d+)", page.locator("#episode-pager").inner_text()).group(1))
    page.goto(base + "?page=999")
    expect(page.locator(".page-note")).to_have_text(
        f"There is no page 999: there {'is' if pages == 1 else 'are'} {pages}. "
        "Showing the last page."
    )
    expect(page.locator("#episode-pager")).to_contain_text(f"Page {pages} of {pages}")
    expect(page.locator("#episode-table tbody tr").first).to_be_visible()
    page.goto(base + "?page=0")
    expect(page.locator(".page-note")).to_contain_text("There is no page 0: pages start at 1.")
    expect(page.locator("#episode-pager")).to_contain_text(f"Page 1 of {pages}")
    page.goto(base + "?page=x")
    expect(page.locator(".page-note")).to_have_text("“x” is not a page number: showing page 1.")


# -- 10. the study list ---------------------------------------------------------------------------


@browser_test
def test_study_list_results_column_and_names(page, stack):
    expect = _expect()
    with stack.db.write() as s:
        legacy = Study(name="   ", kind="evaluation", config={})
        s.add(legacy)
        s.flush()
        legacy_id = legacy.id
    from tests.harness.members import add_member

    add_member(stack.db, legacy_id, EXPERIMENTER, "owner")
    page.goto(stack.base + "/")
    headers = page.locator("table.grid thead th").all_inner_texts()
    assert headers[-2:] == ["Results", "Export"]
    row = page.locator("table.grid tbody tr", has=page.get_by_role("link", name="results")).first
    expect(row.locator("td").nth(5)).to_have_text("results")
    expect(row.locator("td").nth(6)).not_to_contain_text("results")
    page.get_by_role("link", name=f"(unnamed study #{legacy_id})").click()
    expect(page).to_have_url(f"{stack.base}/studies/{legacy_id}")
    # The new-study form: a blank name and a duplicate name come back next to the field.
    page.goto(stack.base + "/studies/new")
    page.get_by_label("Name").fill("   ")
    page.get_by_label("Template").select_option("rbf_interpretation")
    page.get_by_role("button", name="Create study").click()
    expect(page.locator("#error-name")).to_have_text("Give the study a name.")
    with _api(stack.base) as c:
        _new_study(c, "Pilot Week")
    page.get_by_label("Name").fill("  pilot week ")
    page.get_by_label("Template").select_option("rbf_interpretation")
    page.get_by_role("button", name="Create study").click()
    expect(page.locator("#error-name")).to_contain_text("already exists")
    expect(page.get_by_label("Name")).to_have_value("  pilot week ")
    page.get_by_label("Name").fill("  Pilot week two ")
    page.get_by_role("button", name="Create study").click()
    expect(page.locator("h1")).to_have_text("Pilot week two")  # stripped
    _shot(page, "study-list")


# -- functions: the timeline, page bounds, filters, the running board ----------------------------


def test_timeline_orders_events_with_durations(db):
    from app.domain import session_flow as flow
    from app.domain.study import StudyConfig
    from app.services import runner, timeline
    from app.storage.models import Episode, Rating, Section, Trial

    sid_study = runner.create_study(db, "timeline", "rbf_interpretation", StudyConfig(), "t")
    sid = runner.add_participant(db, sid_study, None, "t")["session_id"]
    runner.act(db, sid, flow.Action("consent", consent_version=runner.CONSENT_VERSION), "t")
    t0 = datetime.now(UTC) + timedelta(minutes=1)
    with db.write() as s:
        trial = s.scalar(
            select(Trial.id)
            .join(Section, Section.id == Trial.section_id)
            .where(Section.session_id == sid)
            .order_by(Section.position, Trial.position)
        )
        ep = Episode(
            trial_id=trial, study_id=sid_study, n_steps=60, step_period=0.05,
            created_at=t0, ended_at=t0 + timedelta(seconds=3.5), flags=[],
        )  # fmt: skip
        s.add(ep)
        s.flush()
        s.add(
            Rating(
                session_id=sid, episode_id=ep.id, value=2, client_request_id="tl-1",
                created_at=t0 + timedelta(seconds=10),
            )
        )  # fmt: skip
        s.add(
            Rating(
                session_id=sid, episode_id=None, item="godspeed_likeability_1", value=5,
                client_request_id="tl-2", created_at=t0 + timedelta(seconds=30),
            )
        )  # fmt: skip
        eid = ep.id
    tl = timeline.session_timeline(db, sid)
    whats = [e.what for e in tl.events]
    assert whats[:2] == ["participant added", "consent recorded"]
    assert whats[-3:] == ["episode recorded", "rating", "questionnaire answer"]
    rec = tl.events[-3]
    assert rec.duration_s == pytest.approx(3.5) and f"#{eid}" in rec.detail
    assert tl.events[-2].since_previous_s == pytest.approx(10.0)
    assert tl.events[-2].detail.startswith("performance 2 of 5")
    assert tl.events[-1].detail.startswith("godspeed_likeability_1 5 of 5")
    assert tl.total_s is not None and tl.total_s >= 30.0
    assert tl.status == "running" and tl.study_id == sid_study
    assert [timeline.fmt_duration(x) for x in (None, 4.24, 187, 3725)] == [
        "",
        "4.2 s",
        "3 min 07 s",
        "1 h 02 min",
    ]
    with pytest.raises(Exception, match="session 999 not found"):
        timeline.session_timeline(db, 999)


def test_pause_and_resume_give_the_pause_its_length(db):
    from app.domain import session_flow as flow
    from app.domain.study import StudyConfig
    from app.services import runner, timeline

    study = runner.create_study(db, "pauses", "rbf_interpretation", StudyConfig(), "t")
    sid = runner.add_participant(db, study, None, "t")["session_id"]
    runner.act(db, sid, flow.Action("consent", consent_version=runner.CONSENT_VERSION), "t")
    runner.act(db, sid, flow.Action("pause"), "t")
    runner.act(db, sid, flow.Action("resume"), "t")
    events = {e.what: e for e in timeline.session_timeline(db, sid).events}
    assert events["resumed"].duration_s is not None and events["resumed"].duration_s >= 0
    assert events["paused"].duration_s is None


@pytest.mark.parametrize(
    ("raw", "pages", "want", "says"),
    [
        (None, 3, 1, None),
        ("", 3, 1, None),
        ("2", 3, 2, None),
        ("999", 3, 3, "There is no page 999: there are 3. Showing the last page."),
        ("5", 1, 1, "There is no page 5: there is 1. Showing the last page."),
        ("0", 3, 1, "There is no page 0: pages start at 1. Showing page 1."),
        ("-4", 3, 1, "There is no page -4: pages start at 1. Showing page 1."),
        ("x", 3, 1, "“x” is not a page number: showing page 1."),
    ],
)
def test_bounded_page(raw, pages, want, says):
    from app.web.pages import bounded_page

    assert bounded_page(raw, pages) == (want, says)


def test_filter_episodes(imported_db):
    from app.storage import repo
    from app.web.pages import filter_episodes

    with imported_db.read() as s:
        every, _ = repo.list_episodes(s, PUBLISHED_STUDY)
    cond = every[0].condition
    assert {e.condition for e in filter_episodes(every, {"condition": cond})} == {cond}
    kept = filter_episodes(every, {"state": "included"})
    assert kept and not any(e.excluded or e.incomplete or e.participant_excluded for e in kept)
    excluded = filter_episodes(every, {"state": "excluded"})
    assert len(kept) + len(excluded) + len(
        [e for e in every if e.incomplete and not (e.excluded or e.participant_excluded)]
    ) == len(every)
    assert filter_episodes(every, {}) == every


def test_study_names_are_stripped_and_unique(db):
    from app.domain.study import StudyConfig
    from app.services import runner

    sid = runner.create_study(db, "  Pilot  ", "rbf_interpretation", StudyConfig(), "t")
    with db.read() as s:
        assert s.get(Study, sid).name == "Pilot"
    with pytest.raises(runner.DesignInvalid) as e:
        runner.create_study(db, "PILOT", "rbf_interpretation", StudyConfig(), "t")
    assert e.value.fields == {"name": "A study named “PILOT” already exists: choose another."}
    with pytest.raises(runner.DesignInvalid) as e:
        runner.create_study(db, " \t ", "rbf_interpretation", StudyConfig(), "t")
    assert e.value.fields == {"name": "Give the study a name."}


def test_running_board_leaves_out_finished_and_invisible_sessions(db):
    from app.domain import session_flow as flow
    from app.domain.study import StudyConfig
    from app.services import monitoring, runner

    a = runner.create_study(db, "a", "rbf_interpretation", StudyConfig(), "t")
    b = runner.create_study(db, "b", "rbf_interpretation", StudyConfig(), "t")
    s1 = runner.add_participant(db, a, None, "t")["session_id"]
    s2 = runner.add_participant(db, a, None, "t")["session_id"]
    s3 = runner.add_participant(db, b, None, "t")["session_id"]
    runner.act(db, s2, flow.Action("consent", consent_version=runner.CONSENT_VERSION), "t")
    runner.act(db, s2, flow.Action("end_early", reason="withdrew"), "t")
    rows = monitoring.running_sessions(db, None)
    assert [r.session_id for r in rows] == [s3, s1]
    assert [r.session_id for r in monitoring.running_sessions(db, {a})] == [s1]
    r = rows[1]
    assert (r.step, r.tablet, r.recording_episode, r.last_rating_at) == (
        "consent",
        "not paired",
        None,
        None,
    )


def test_user_admin_keeps_the_last_admin(db):
    from app.services import accounts, user_admin
    from app.services.errors import Conflict

    root = accounts.create_user(db, "root", TEST_PASSWORD, "admin")
    other = accounts.create_user(db, "other", TEST_PASSWORD, "experimenter")
    with pytest.raises(Conflict, match="only active admin"):
        user_admin.set_role(db, root, "experimenter", "root")
    with pytest.raises(Conflict, match="only active admin"):
        user_admin.set_disabled(db, root, True, "root")
    accounts.start_session(db, other)
    rows = {u.username: u for u in user_admin.user_summaries(db, 3600, 3600)}
    assert rows["other"].active_sessions == 1 and rows["other"].last_login is not None
    assert rows["root"].last_login is None
    user_admin.set_disabled(db, other, True, "root")
    rows = {u.username: u for u in user_admin.user_summaries(db, 3600, 3600)}
    assert rows["other"].disabled and rows["other"].active_sessions == 0
    with db.read() as s:
        assert s.scalar(select(User.disabled).where(User.id == other)) is True
