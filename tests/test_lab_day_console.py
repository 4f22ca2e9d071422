"""The experimenter's console on a lab day (issue #15, items 5, 6, 7 and 10), as it is seen:
the robot's state (a red banner while e-stopped, the live panel), errors in words (error pages,
form errors next to their field), one job per Train click, models named, noted and archived,
and a first run whose admin password does not scroll away.

The page tests drive Debian's Chromium (desktop viewport) against the real server and
controller processes; the CLI tests call the commands in-process.
"""

from __future__ import annotations

import contextlib
import logging
import re
import stat
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from sqlalchemy import select

from app.storage.models import BCModel, Job, Study
from tests.conftest import (
    ROOT,
    TEST_PASSWORD,
    start_controller,
    start_server,
)
from tests.harness.browser import api_client, chromium, logged_in_page

USERNAME = "console-experimenter"
STEP_TIMEOUT_MS = 30_000

browser_test = pytest.mark.browser


# -- fixtures -----------------------------------------------------------------------------------


# One server, controller and browser per module (each start costs seconds); the tests share
# the database and so never count rows they did not make themselves.
@pytest.fixture(scope="module")
def stack(module_imported_db, tmp_path_factory) -> Iterator[str]:
    from app.web.auth import create_user

    db = module_imported_db
    create_user(db, USERNAME, TEST_PASSWORD, "experimenter", actor="test")
    with (
        start_controller(db.url) as ctl,
        start_server(db.url, ctl, tmp_path_factory.mktemp("console") / "var") as base,
    ):
        yield base


@pytest.fixture(scope="module")
def browser(stack):
    with chromium() as b:
        yield b


@pytest.fixture
def page(stack, browser):
    with logged_in_page(browser, stack, USERNAME) as pg:
        yield pg


def _expect():
    return pytest.importorskip("playwright.sync_api").expect


def _api_client(base: str) -> contextlib.AbstractContextManager[httpx.Client]:
    return api_client(base, USERNAME)


def _shot(page, name: str) -> None:
    """For a reviewer's eye: test-artifacts/ (git-ignored), as tests/test_e2e_browser.py."""
    (ROOT / "test-artifacts").mkdir(exist_ok=True)
    page.screenshot(path=str(ROOT / "test-artifacts" / f"console-{name}.png"), full_page=True)


def _cookie(page, name: str) -> str:
    return next(c["value"] for c in page.context.cookies() if c["name"] == name)


def _sig_digits(text: str) -> int:
    return len(text.replace(".", "").lstrip("0"))


# -- item 7: the robot's state ------------------------------------------------------------------


@browser_test
def test_estop_banner_and_the_live_panel(stack, page):
    expect = _expect()
    with _api_client(stack) as c:
        study = c.post("/api/studies", json={"name": "console", "kind": "rbf_interpretation"})
        assert study.status_code == 201, study.text
        sid = c.post(f"/api/studies/{study.json()['id']}/participants", json={}).json()[
            "session_id"
        ]
    page.goto(f"{stack}/sessions/{sid}")
    panel = page.locator("#live")
    expect(panel.locator("[data-live=status]")).to_have_text(re.compile(r"^(idle|homing)"))
    expect(page.locator("#estop-banner")).to_be_hidden()
    page.locator('[data-act="consent"]').click()
    expect(page.locator("#step-kind")).to_have_text("instructions", timeout=STEP_TIMEOUT_MS)

    # E-stop: a red banner across the top; a recording asked for now is refused in words.
    page.locator("#estop").click()
    banner = page.locator("#estop-banner")
    expect(banner).to_be_visible()
    expect(banner).to_contain_text("EMERGENCY STOP")
    assert banner.evaluate("e => getComputedStyle(e).backgroundColor") == "rgb(204, 0, 0)"
    expect(banner).to_be_in_viewport()
    _shot(page, "estop-banner")
    page.locator('[data-act="record"]').click()
    expect(page.locator("#error")).to_contain_text("emergency stop")
    # Release (confirmed for this session): the banner goes, and so does the refusal it caused.
    page.locator("#estop-release").click()
    page.locator("#release-confirm").click()
    expect(banner).to_be_hidden()
    expect(page.locator("#error")).to_be_hidden()
    expect(panel.locator("[data-live=status]")).not_to_contain_text("E-STOP")

    # A recording: step n / 60, a loop rate rounded to 3 significant digits, no raw JSON.
    page.locator('[data-act="record"]').click()
    expect(panel.locator("[data-live=step]")).to_have_text(
        re.compile(r"^step [1-9]\d* / 60$"), timeout=STEP_TIMEOUT_MS
    )
    rate = panel.locator("[data-live=rate]")
    expect(rate).to_have_text(re.compile(r"^\d+(\.\d+)? Hz$"), timeout=STEP_TIMEOUT_MS)
    hz = rate.inner_text().removesuffix(" Hz")
    assert _sig_digits(hz) <= 3 and 5 < float(hz) < 40, hz
    for key in ("late", "pose", "timing"):
        text = panel.locator(f"[data-live={key}]").inner_text()
        assert "{" not in text and not re.search(r"\d\.\d{4,}", text), (key, text)
    expect(panel.locator("[data-live=late]")).to_contain_text("this episode")
    expect(panel.locator("[data-live=pose]")).to_contain_text("replay")
    _shot(page, "live-panel")
    # The stick figure is drawn (the canvas is no longer blank).
    assert page.evaluate(
        "() => { const c = document.querySelector('#live canvas');"
        " const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;"
        " return d.some((v, i) => i % 4 === 3 && v > 0); }"
    )
    expect(page.locator("#step-kind")).to_have_text("rating", timeout=STEP_TIMEOUT_MS)
    expect(panel.locator("[data-live=step]")).to_have_text("step 60 / 60")


@browser_test
def test_the_controller_live_page_rounds_its_numbers(stack, page):
    expect = _expect()
    page.goto(stack + "/controller")  # a one-minute ticket, then the controller's own page
    state = page.locator("#state")
    expect(state).to_contain_text("joints (rad):", timeout=STEP_TIMEOUT_MS)
    text = state.inner_text()
    assert "{" not in text and not re.search(r"\d\.\d{4,}", text), text
    page.locator("#estop").click()
    expect(page.locator("#status")).to_contain_text("E-STOP ENGAGED")
    expect(page.locator("#status")).to_have_class("estopped")
    # The release asks first (the robot moves again): accepted, it releases.
    asked: list[str] = []
    page.once("dialog", lambda d: (asked.append(d.message), d.accept()))
    page.locator("#release").click()
    expect(page.locator("#status")).not_to_contain_text("E-STOP")
    assert asked and "Release the emergency stop?" in asked[0], asked


# -- item 6: errors in words --------------------------------------------------------------------


@browser_test
def test_error_pages_speak_in_sentences(stack, page):
    expect = _expect()
    page.goto(stack + "/studies/abc")
    body = page.locator("main")
    expect(body.locator("h1")).to_have_text("There is nothing at this address.")
    expect(body).to_contain_text("“abc” is not a whole number")
    text = body.inner_text()
    assert "int_parsing" not in text and '"detail"' not in text and "{" not in text
    _shot(page, "error-page")
    back = page.get_by_role("link", name="Back to the studies")
    expect(back).to_be_visible()
    back.click()
    expect(page).to_have_url(stack + "/")

    page.goto(stack + "/studies/999999")
    expect(page.locator("main h1")).to_have_text("There is nothing at this address.")
    expect(page.locator("main")).to_contain_text("study 999999 not found")

    # The API keeps its JSON detail.
    r = page.request.get(stack + "/api/studies/abc")
    assert r.status == 422 and "int_parsing" in r.text() and r.json()["detail"]


@browser_test
def test_form_errors_next_to_their_field_with_the_values_kept(stack, page):
    expect = _expect()
    page.goto(stack + "/studies/new")
    page.get_by_label("Name").fill("Seed check")
    page.get_by_label("Template").select_option("rbf_interpretation")
    page.get_by_label("Counterbalancing").select_option("latin")
    page.get_by_label("Master seed").fill("-3")
    # An old browser (or one told not to check) sends what was typed: the server checks too.
    page.locator("form.stack").evaluate("f => { f.noValidate = true; }")
    page.get_by_role("button", name="Create study").click()
    expect(page).to_have_url(stack + "/studies/new")
    error = page.locator("#error-master_seed")
    expect(error).to_be_visible()
    expect(error).to_have_text("The seed must be 0 or more.")
    # Next to its field: in the same label as the seed input.
    label = page.locator("label", has=page.locator("input[name=master_seed]"))
    expect(label.locator(".field-error")).to_have_count(1)
    expect(page.get_by_label("Name")).to_have_value("Seed check")
    expect(page.get_by_label("Template")).to_have_value("rbf_interpretation")
    expect(page.get_by_label("Counterbalancing")).to_have_value("latin")
    expect(page.get_by_label("Master seed")).to_have_value("-3")
    assert "greater_than" not in page.content()
    _shot(page, "form-error")
    page.get_by_label("Master seed").fill("4")
    page.get_by_role("button", name="Create study").click()
    expect(page).to_have_url(re.compile(r"/studies/\d+$"))

    # The BC form: seeds "abc" is said next to the seeds field, the other values stay.
    page.goto(stack + "/bc")
    form = page.locator("#train")
    form.get_by_label("epochs").fill("7")
    form.get_by_label("seeds").fill("abc")
    form.get_by_role("button", name="Train (background job)").click()
    seeds_error = page.locator("#error-seeds")
    expect(seeds_error).to_be_visible()
    expect(seeds_error).to_contain_text("“abc” is not a whole number")
    expect(form.get_by_label("epochs")).to_have_value("7")
    expect(form.get_by_label("seeds")).to_have_value("abc")
    assert "List should have at least 1 item" not in page.content()


# -- item 5: one job per Train, models named and archived ---------------------------------------


def _hbf(db) -> int:
    with db.read() as s:
        sid = s.scalar(select(Study.id).where(Study.kind == "hbf_collection"))
    assert sid is not None
    return int(sid)


@browser_test
def test_a_double_click_on_train_makes_one_job(stack, page, module_imported_db):
    imported_db = module_imported_db
    expect = _expect()
    page.goto(stack + "/bc")
    form = page.locator("#train")
    form.get_by_label("guided").uncheck()
    form.get_by_label("epochs").fill("1")
    request_id = form.get_attribute("data-request-id")
    assert request_id
    with page.expect_navigation():
        form.get_by_role("button", name="Train (background job)").dblclick()
    expect(page.locator("#jobs tbody tr")).to_have_count(1)

    def jobs_of_this_form() -> list[Job]:
        with imported_db.read() as s:
            return [
                j for j in s.scalars(select(Job))
                if (j.params or {}).get("client_request_id") == request_id
            ]  # fmt: skip

    jobs = jobs_of_this_form()
    assert len(jobs) == 1
    # The same form posted again (a resend after a lost reply) answers with that job.
    again = page.request.post(
        stack + "/api/bc/jobs",
        data={
            "study_id": _hbf(imported_db),
            "datasets": ["natural"],
            "seeds": [0],
            "epochs": 1,
            "client_request_id": request_id,
        },
        headers={"X-CSRF-Token": _cookie(page, "csrf_token")},
    )
    assert again.ok and again.json()["id"] == jobs[0].id
    assert [j.id for j in jobs_of_this_form()] == [jobs[0].id]
    # The new render has a new key: the next Train is a new job.
    assert page.locator("#train").get_attribute("data-request-id") != request_id


@browser_test
def test_models_are_renamed_noted_and_archived(stack, page, module_imported_db):
    imported_db = module_imported_db
    from app.services.job_queue import OWNER_KEY

    expect = _expect()
    study = _hbf(imported_db)
    with imported_db.write() as s:
        job = Job(kind="train_bc", status="done", params={"study_id": study, OWNER_KEY: USERNAME})
        s.add(job)
        s.flush()
        model = BCModel(
            study_id=study, job_id=job.id, name="natural seed 0", dataset="natural", seed=0,
            path="models/none.pt", file_sha256="0" * 64,
        )  # fmt: skip
        s.add(model)
        s.flush()
        mid = model.id
    page.goto(stack + "/bc")
    card = page.locator(f"#model-{mid}")
    expect(card.locator(".model-name")).to_have_text(f"#{mid} natural seed 0")
    card.get_by_label("name").fill("pilot natural")
    card.get_by_label("note").fill("trained before the camera was moved")
    with page.expect_navigation():
        card.get_by_role("button", name="Save").click()
    card = page.locator(f"#model-{mid}")
    expect(card.locator(".model-name")).to_have_text(f"#{mid} pilot natural")
    expect(card.locator(".model-note")).to_have_text("Note: trained before the camera was moved")

    with page.expect_navigation():
        card.get_by_role("button", name="Archive").click()
    expect(page.locator(f"#model-{mid}")).to_have_count(0)
    expect(page.locator("#show-archived")).to_be_visible()
    page.locator("#show-archived").click()
    card = page.locator(f"#model-{mid}")
    expect(card.locator(".archived-tag")).to_have_text("(archived)")
    expect(card).to_have_class(re.compile("model-archived"))
    _shot(page, "models")
    # Archived models are not offered to a new study.
    page.goto(stack + "/studies/new")
    expect(page.locator(f"select[name=natural_model] option[value='{mid}']")).to_have_count(0)
    with imported_db.read() as s:
        row = s.get(BCModel, mid)
        assert row is not None
        assert (row.name, row.note, row.archived) == (
            "pilot natural",
            "trained before the camera was moved",
            True,
        )


# -- item 10: the first run ---------------------------------------------------------------------


@pytest.fixture
def settings_in(tmp_path, monkeypatch):
    from app.config import get_settings

    monkeypatch.setenv("APP_DATA_DIR", str(tmp_path / "var"))
    monkeypatch.setenv("APP_DATABASE_URL", f"sqlite:///{tmp_path / 'first.db'}")
    get_settings.cache_clear()
    yield tmp_path / "var"
    get_settings.cache_clear()


def test_load_demo_prints_the_admin_password_last_in_a_box(settings_in, monkeypatch, capsys):
    from app import cli
    from app.services import importer
    from app.storage.db import migrate

    migrate(f"sqlite:///{settings_in.parent / 'first.db'}")

    class Summary:
        def lines(self) -> list[str]:
            return ["imported 3 studies (stand-in)"]

    monkeypatch.setattr(cli, "_safe_extract", lambda archive, dest: dest)
    monkeypatch.setattr(importer, "import_published", lambda *a, **k: Summary())
    archive = settings_in.parent / "demo.tar.xz"
    archive.write_bytes(b"")
    monkeypatch.setenv("APP_DEMO_ARCHIVE", str(archive))
    cli.get_settings.cache_clear()
    assert cli.main(["load-demo"]) == 0
    out = capsys.readouterr().out.rstrip("\n").splitlines()
    password = re.search(r"password: (\S+)", "\n".join(out))
    assert password, out
    box_top = max(i for i, line in enumerate(out) if line.startswith("+-"))
    assert out[-1].startswith("+-") and out[-1].endswith("-+"), out  # the last thing printed
    first = next(i for i, line in enumerate(out) if line.startswith("+-"))
    assert first < box_top and all(line.startswith("| ") for line in out[first + 1 : -1])
    assert any(password.group(1) in line for line in out[first:])

    path = settings_in / "first-run.txt"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert password.group(1) in path.read_text()
    # Written once: a second run (the admin exists) leaves the file and prints no password.
    before = path.read_text()
    assert cli.main(["load-demo", "--force"]) == 0
    assert "password:" not in capsys.readouterr().out
    assert path.read_text() == before


def test_write_first_run_never_overwrites(tmp_path):
    from app.cli import _write_first_run

    path = tmp_path / "var" / "first-run.txt"
    assert _write_first_run(path, "one\n")
    assert not _write_first_run(path, "two\n")
    assert path.read_text() == "one\n" and stat.S_IMODE(path.stat().st_mode) == 0o600


def _access_record(method: str, path: str, status: int) -> logging.LogRecord:
    # As uvicorn's access logger makes it: client, method, path, http version, status.
    return logging.LogRecord(
        "uvicorn.access", logging.INFO, __file__, 0, '%s - "%s %s HTTP/%s" %d',
        ("127.0.0.1:5000", method, path, "1.1", status), None,
    )  # fmt: skip


@pytest.mark.parametrize(
    "path",
    [
        "/api/tablet/abc123/state",
        "/api/controller/state",
        "/api/controller/live",
        "/api/sessions/12/state",
        "/api/sessions/12",
        "/api/bc/jobs/3",
    ],
)
def test_the_access_log_drops_polling_lines(path):
    from app.cli import QuietPolling

    assert QuietPolling().filter(_access_record("GET", path, 200)) is False


@pytest.mark.parametrize(
    "method, path, status",
    [
        ("GET", "/login", 200),
        ("POST", "/api/sessions/12/actions", 200),
        ("POST", "/api/controller/estop", 200),
        ("GET", "/api/controller/state", 502),  # a failing poll is worth a line
        ("GET", "/studies/4", 200),
        ("POST", "/api/bc/jobs", 202),
    ],
)
def test_the_access_log_keeps_other_lines(method, path, status):
    from app.cli import QuietPolling

    assert QuietPolling().filter(_access_record(method, path, status)) is True


def test_serve_prints_both_addresses_and_quiets_polling(imported_db, tmp_path):
    """The real server: both addresses at start, the first-run hint last, no polling lines."""
    data = tmp_path / "var"
    data.mkdir()
    (data / "first-run.txt").write_text("admin / secret\n")
    ctl = "http://127.0.0.1:9"  # not used here: only printed
    with (
        start_server(imported_db.url, ctl, data) as base,
        _api_client_for(base, imported_db) as c,
    ):
        study = c.post("/api/studies", json={"name": "log", "kind": "evaluation"}).json()
        sid = c.post(f"/api/studies/{study['id']}/participants", json={}).json()["session_id"]
        for _ in range(3):
            assert c.get(f"/api/sessions/{sid}").status_code == 200
        assert c.get(f"/studies/{study['id']}").status_code == 200
    from tests.harness import logs as test_logs

    log = Path(
        # Under xdist the name ends with the worker: ...-server-gw0.log
        next(p for p in test_logs.logs_of(_current_test()) if "-server" in p.name)
    ).read_text()
    assert f"web app:    {base}" in log and f"controller: {ctl}" in log, log
    assert f"{base}/controller" in log
    # Again after uvicorn's start-up lines, so it is the last thing on screen at start.
    assert log.rindex("first-run.txt") > log.index("Uvicorn running"), log
    assert f"GET /studies/{study['id']} " in log, log
    assert f"GET /api/sessions/{sid} " not in log, log
    assert f"POST /api/studies/{study['id']}/participants " in log, log


def _current_test() -> str:
    import os

    return os.environ["PYTEST_CURRENT_TEST"].rsplit(" (", 1)[0]


def _api_client_for(base: str, db) -> contextlib.AbstractContextManager[httpx.Client]:
    from tests.harness.members import user_id

    user_id(db, USERNAME)
    return _api_client(base)
