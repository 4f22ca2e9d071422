"""The control loop's per-step timings leave the controller with the recording: on the episode
page and its JSON twin, in the csv export's steps.csv, and back in from it.

A real episode is recorded by the controller process (uvicorn on loopback, the simulated
robots, poses replayed from a published Wizard-of-Oz episode) into a real SQLite file; every
figure the page and the API show is recomputed here from the stored step rows with numpy.
"""

from __future__ import annotations

import csv
import io
import os
import time
import zipfile

import httpx
import numpy as np
import pytest
from sqlalchemy import select

from app.domain.timing import STEP_TIMINGS
from app.services.controller_client import ControllerClient
from app.services.csv_import import import_csv_export
from app.services.export_schema import timing_column
from app.services.exporter import export_study
from app.storage.models import Episode, Step
from tests.conftest import replay_and_trial, start_controller

EVALUATION = 3


@pytest.fixture(scope="module")
def recorded(module_imported_db) -> tuple[int, int]:
    """(recorded episode id, the published episode it replayed)."""
    db = module_imported_db
    src, trial = replay_and_trial(db, "wizard_of_oz", study_id=EVALUATION)
    with start_controller(db.url) as base:
        client = ControllerClient(base, os.environ["APP_SECRET_KEY"])
        body = {
            "trial_id": trial,
            "mode": "wizard_of_oz",
            "study_id": EVALUATION,
            "replay_episode_id": src.id,
        }
        r = client.post("/episodes", body)
        assert r.status_code == 200, r.text
        eid = r.json()["episode_id"]
        deadline = time.monotonic() + 30
        while httpx.get(base + "/state").json()["running"]:
            assert time.monotonic() < deadline, "the episode did not end"
            time.sleep(0.1)
    return eid, src.id


def stored(db, eid: int) -> list[dict | None]:
    with db.read() as s:
        return list(s.scalars(select(Step.timings).where(Step.episode_id == eid).order_by(Step.t)))


def test_every_recorded_step_has_its_timings(module_imported_db, recorded):
    eid, _ = recorded
    rows = stored(module_imported_db, eid)
    assert len(rows) == 60 and all(rows)
    for key in ("capture", "pose", "policy", "send", "total", "late"):
        assert all(key in r and r[key] >= 0 for r in rows), key


def test_the_episode_page_and_its_json_show_them(module_imported_db, recorded, client_for):
    eid, src = recorded
    rows = stored(module_imported_db, eid)
    c = client_for(module_imported_db)
    api = c.get(f"/api/episodes/{eid}").json()
    assert api["timings"] == rows
    page = c.get(f"/episodes/{eid}").text
    assert 'id="timings"' in page and "Control loop per step" in page
    for key in STEP_TIMINGS:
        v = np.array([r[key] for r in rows if key in r])
        if not len(v):
            assert key not in api["timing_summary"] and f'data-timing="{key}"' not in page
            continue
        got = api["timing_summary"][key]
        assert got["n"] == len(v)
        assert got["p50"] == pytest.approx(np.percentile(v, 50))
        assert got["p99"] == pytest.approx(np.percentile(v, 99))
        assert got["max"] == pytest.approx(v.max())
        assert f'<tr data-timing="{key}"><td>{key}</td>' in page
    # A published episode was not recorded by this controller: the page says so.
    other = c.get(f"/episodes/{src}").text
    assert 'id="no-timings"' in other and 'id="timings"' not in other
    assert c.get(f"/api/episodes/{src}").json()["timing_summary"] == {}


def test_the_csv_export_carries_them_and_an_import_keeps_them(
    module_imported_db, recorded, db, tmp_path
):
    eid, src = recorded
    rows = stored(module_imported_db, eid)
    blob = b"".join(export_study(module_imported_db, EVALUATION, "csv"))
    text = zipfile.ZipFile(io.BytesIO(blob)).read("steps.csv").decode()
    table = list(csv.DictReader(io.StringIO(text)))
    mine = sorted((r for r in table if int(r["episode_id"]) == eid), key=lambda r: int(r["t"]))
    assert len(mine) == 60
    for got, want in zip(mine, rows, strict=True):
        for key in STEP_TIMINGS:
            cell = got[timing_column(key)]
            assert (cell == "") if key not in want else float(cell) == want[key], key
    published = [r for r in table if int(r["episode_id"]) == src]
    assert published and all(r[timing_column("total")] == "" for r in published)

    path = tmp_path / "export.zip"
    path.write_bytes(blob)
    import_csv_export(db, path, actor="test")
    with db.read() as s:
        # The recorded episode is the one whose steps carry timings.
        (new_id,) = {
            e for e, t in s.execute(select(Step.episode_id, Step.timings)) if t is not None
        }
        assert s.get(Episode, new_id).n_steps == 60
    assert stored(db, new_id) == rows


@pytest.mark.browser
def test_an_experimenter_reads_the_loop_of_an_episode_in_chromium(
    module_imported_db, recorded, tmp_path
):
    """The episode page in Chromium: the Control loop table with one row per timing the
    controller recorded, the per-step chart, and no sideways scrolling at 1280 px."""
    expect = pytest.importorskip("playwright.sync_api").expect
    from app.config import ROOT
    from app.web.auth import create_user
    from tests.conftest import TEST_PASSWORD, start_server
    from tests.harness.browser import chromium, logged_in_page

    eid, _ = recorded
    create_user(module_imported_db, "timing-experimenter", TEST_PASSWORD, "experimenter", "test")
    desktop = {"width": 1280, "height": 900}
    with (
        start_controller(module_imported_db.url) as ctl,
        start_server(module_imported_db.url, ctl, tmp_path / "var") as base,
        chromium() as browser,
        logged_in_page(browser, base, "timing-experimenter", desktop, 30_000) as page,
    ):
        page.goto(f"{base}/episodes/{eid}")
        table = page.locator("#timings")
        expect(table).to_be_visible()
        keys = {k for row in stored(module_imported_db, eid) for k in row}
        expect(table.locator("tbody tr")).to_have_count(len(keys))
        expect(table.locator('tr[data-timing="total"] td').nth(2)).to_have_text("60")
        expect(
            page.locator("#timing + p + table + figure svg, #timing ~ figure svg")
        ).to_be_visible()
        (ROOT / "test-artifacts").mkdir(exist_ok=True)
        page.screenshot(path=str(ROOT / "test-artifacts" / "episode-timings.png"), full_page=True)
        assert page.evaluate("document.documentElement.scrollWidth") <= desktop["width"]
