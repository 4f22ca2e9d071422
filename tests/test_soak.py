"""The lab-day soak's short form: 4 participants through each template (HBF collection, RBF
interpretation, evaluation) with the irregular events of a real day spread over them, on the
real server and controller processes, SQLite, then every export, ``verify`` and each study's
results (the full form: ``make soak``, 16 participants on SQLite and PostgreSQL). What is
asserted is that nothing failed and nothing was lost or doubled; the memory curve is printed
(a day this short says little about a leak) and checked only against a loose bound.
"""

from __future__ import annotations

import shutil

import pytest

from tests.harness import soak

pytestmark = [pytest.mark.load, pytest.mark.slow]


def test_soak_short_form_on_sqlite(imported_sqlite_template, tmp_path):
    path = tmp_path / "soak.db"
    shutil.copy(imported_sqlite_template, path)
    url = f"sqlite:///{path}"
    soak.prepare_database(url, tmp_path, None, migrate=False, import_data=False)
    # One guided HBF and one RBF block: 2 + 2 + 3 trials a participant, so the day stays within
    # a few minutes on 2 cores; the participants think 0.1-0.4 s before each answer.
    cfg = soak.SoakConfig(
        participants=4, think_min_s=0.1, think_max_s=0.4, hbfs=1, rbfs=1, rss_growth_mib=40
    )
    report = soak.run_soak(url, tmp_path / "run", cfg)
    soak.print_report(report)
    f = report.figures
    assert report.ok, "\n".join(report.problems)
    # Every event of the plan happened in every template it applies to.
    for kind in soak.KINDS:
        for ev in (*soak.EVENTS, *soak.ENDINGS, "questionnaire"):
            if not (ev == "changed answer" and kind == "hbf_collection"):
                assert f["events"][kind][ev] >= 1, (kind, ev)
        assert f["sessions"][kind] == {"completed": 2, "ended early": 1, "excluded participant": 1}
    a = f["answers"]
    assert a["acknowledged"] > 0 and a["lost"] == a["doubled"] == a["stored_unacknowledged"] == 0
    assert a["changed"] >= 2  # the RBF and evaluation studies' changed answers
    e = f["episodes"]
    assert e["incomplete"] == e["e_stopped_or_killed"] >= 6 and not e["bad"]
    assert f["controller_restarts"] >= 3
    for row in f["studies"].values():
        assert row["results_status"] == row["csv_status"] == row["published_status"] == 200
    assert (
        f["verify"].startswith("audit chain intact") and "6 export manifest(s) match" in f["verify"]
    )
    assert f["integrity"] == "ok"
    assert f["memory"]["samples"] > 30
