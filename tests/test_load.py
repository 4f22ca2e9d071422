"""The load test's short form (~10 s of load): 16 tablets rating in a closed loop, 2 dashboards
polling and listening to the live stream, the controller recording at 20 Hz the whole time, on
the real server and controller processes (the full form: ``python scripts/load_test.py
--seconds 60``). Latency and jitter are printed, not asserted: targets belong to the benchmark
scripts; what is asserted is that nothing failed and nothing was lost.
"""

from __future__ import annotations

import shutil

import pytest

from tests.harness import load as lt

pytestmark = [pytest.mark.load, pytest.mark.slow]


def test_load_short_form_on_sqlite(imported_sqlite_template, tmp_path):
    path = tmp_path / "load.db"
    shutil.copy(imported_sqlite_template, path)
    url = f"sqlite:///{path}"
    lt.prepare_database(url, tmp_path, None, migrate=False, import_data=False)
    # 20 s: the recording chain needs a whole episode (3 s) and its rating inside the load window
    # while 16 tablets queue on SQLite's one write lock; 10 s left no episode on a busy machine.
    cfg = lt.LoadConfig(seconds=20, tablets=16, dashboards=2, baseline=False)
    report = lt.run_load_test(url, tmp_path / "run", cfg)
    lt.print_report(report)
    f = report.figures
    assert report.ok, "\n".join(report.problems)
    assert f["failed_requests"] == 0 and f["ratings_lost"] == 0
    # Every tablet got ratings through, and every one acknowledged is stored once.
    assert f["ratings_acknowledged"] >= cfg.tablets
    assert f["ratings_stored_unacknowledged"] == 0
    assert f["rating_submit_ms"]["n"] == f["ratings_acknowledged"]
    assert all(f["dashboard_ms"][route]["n"] > 0 for route in lt.DASHBOARD)
    assert all(g["n"] > 0 for g in f["sse_gap_ms"])
    # The controller recorded under load, every step stored, contiguous, once.
    assert f["chain_episodes_under_load"] >= 1 and not f["episodes_bad"]
    assert f["episodes_incomplete"] == 0
    assert f["jitter_under_load"]["steps"] >= cfg.steps
    assert not any(f["database_is_locked_in_logs"].values())
    assert f["integrity"] == "ok"
    assert f["verify"].startswith("audit chain intact")
