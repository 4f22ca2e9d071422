"""The crash loop's short form: ``kill -9`` of the real server and controller processes in the
middle of a session, with the checks of tests/harness/crash_loop.py after every round (the full
form: ``python scripts/crash_loop.py --rounds 20 [--db postgres]``).

Kills are aimed in part (a rating submit in flight, an episode half recorded) so that the cases
that matter are met in every run, not only when the random moment happens to fall on them.
"""

from __future__ import annotations

import shutil

import pytest

from tests.conftest import new_pg_database
from tests.harness import crash_loop as cl

pytestmark = [pytest.mark.crash, pytest.mark.slow]


def _assert_held(report, rounds: int, kills: dict[str, int]) -> None:
    lines = [
        f"round {r.round} {r.target} ({r.phase}): " + "; ".join(r.problems)
        for r in report.rounds
        if not r.ok
    ] + report.summary["final_problems"]
    assert not lines, "\n".join(lines)
    s = report.summary
    assert s["rounds"] == rounds and s["kills"] == kills
    assert s["ratings_acknowledged"] >= 1
    assert not s["ratings_lost"] and not s["ratings_doubled"] and not s["episodes_bad"]
    # An aimed controller kill always leaves a half-recorded episode behind, kept incomplete.
    assert s["episodes_incomplete"] >= 1
    assert s["episodes_complete"] >= s["ratings_acknowledged"]
    assert s["integrity"] in ("ok", "n/a")
    assert not s["server_5xx_not_502"]
    assert not any(s["database_is_locked_in_logs"].values())
    assert s["verify"].startswith("audit chain intact")


def test_crash_loop_on_sqlite(imported_sqlite_template, tmp_path):
    path = tmp_path / "crash.db"
    shutil.copy(imported_sqlite_template, path)
    url = f"sqlite:///{path}"
    cl.prepare_database(url, tmp_path, None, migrate=False, import_data=False)
    cfg = cl.CrashConfig(
        rounds=4, seed=1, kill_max_s=3.0, down_s=0.2, aim_submit_every=2, aim_recording_every=2
    )
    report = cl.run_crash_loop(url, tmp_path / "run", cfg)
    cl.print_summary(report)
    _assert_held(report, 4, {"server": 2, "controller": 2})
    assert report.summary["integrity"] == "ok"


@pytest.mark.postgres
def test_crash_loop_on_postgresql(pg_server, published_dir, tmp_path):
    url = new_pg_database(pg_server)
    cl.prepare_database(url, tmp_path, published_dir)
    cfg = cl.CrashConfig(
        rounds=2, seed=2, kill_max_s=3.0, down_s=0.2, aim_submit_every=1, aim_recording_every=1
    )
    report = cl.run_crash_loop(url, tmp_path / "run", cfg)
    cl.print_summary(report)
    _assert_held(report, 2, {"server": 1, "controller": 1})
