"""Fitting the speed at which a study's robot followed its commands (``fit-tracking``), for
screening in that robot's arm: the recorded commands replayed through the simulated arm at each
tracking speed, against the joints the robot measured.

The episode is recorded by the real controller process with the simulated robot (which tracks
at full speed), so the fit must find 1; a planted recording made by an arm tracking at 0.4 must
give 0.4 exactly.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from sqlalchemy import select

from app.controller.screening import track_commands
from app.services import screening
from app.services.errors import Invalid, NotFound
from app.storage import repo
from app.storage.models import Step
from tests.test_step_timings import recorded  # noqa: F401 - the recorded-episode fixture

EVALUATION = 3
HBF = 1


def test_the_controllers_simulated_arm_tracks_at_full_speed(module_imported_db, recorded):  # noqa: F811
    eid, _ = recorded
    out = screening.fit_tracking_to_commands(module_imported_db, EVALUATION)
    # The published episodes carry no commands: only the recorded one is used.
    assert out["episodes"] == 1
    # The loop's clamp keeps every command within what the arm covers in a period, so the
    # simulated robot's recording is reproduced exactly from 0.95 up (on an idle machine) and
    # the fastest of the equal fits is taken. On a busy machine the live loop read the arm a
    # little after each step's timestamp, which a slower replay cannot explain either.
    tried = {t["tracking_speed"]: t["calibration"] for t in out["tried"]}
    assert out["tracking_speed"] >= 0.9
    assert tried[0.1] > tried[0.5] > out["rmse_fitted"]["calibration"]
    assert {t["tracking_speed"] for t in out["tried"]} >= {0.1, 0.5, 1.0}


def test_a_planted_tracking_speed_is_found(module_imported_db, recorded):  # noqa: F811
    """The recording's joints replaced by an arm tracking its commands at 0.4: fitted 0.4 with
    no residual, and every slower or faster speed fits worse."""
    eid, _ = recorded
    db = module_imported_db
    with db.read() as s:
        a = repo.episode_arrays(s, eid, ("command", "joints"))
    cmd, joints = a["command"], a["joints"]
    planted = track_commands(cmd, joints[0], 0.05, 0.4, a["timestamp"])
    assert np.abs(planted - track_commands(cmd, joints[0], 0.05, 1.0, a["timestamp"])).max() > 0.05
    with db.write() as s:
        steps = list(s.scalars(select(Step).where(Step.episode_id == eid).order_by(Step.t)))
        original = [st.joints for st in steps]
        for st, q in zip(steps, planted, strict=True):
            st.joints = q.tolist()
    try:
        out = screening.fit_tracking_to_commands(db, EVALUATION)
        assert out["tracking_speed"] == 0.4
        assert out["rmse_fitted"]["calibration"] == pytest.approx(0.0, abs=1e-12)
        others = [t["calibration"] for t in out["tried"] if t["tracking_speed"] != 0.4]
        assert min(others) > 1e-4
    finally:
        with db.write() as s:
            for st, q in zip(
                s.scalars(select(Step).where(Step.episode_id == eid).order_by(Step.t)),
                original,
                strict=True,
            ):
                st.joints = q


def test_the_cli_prints_the_fit_and_refuses_what_it_cannot_fit(
    module_imported_db,
    recorded,  # noqa: F811
    capsys,
    monkeypatch,
    tmp_path,
):
    from app import cli
    from app.config import get_settings

    monkeypatch.setenv("APP_DATABASE_URL", module_imported_db.url)
    get_settings.cache_clear()
    try:
        path = tmp_path / "fit.json"
        assert cli.main(["fit-tracking", "--study", str(EVALUATION), "--json", str(path)]) == 0
        out = capsys.readouterr().out
        assert "fitted tracking speed 1" in out and "--tracking-speed 1" in out
        assert json.loads(path.read_text())["tracking_speed"] == 1.0
        for argv, message in (
            (["--study", str(HBF)], "no episode recorded with its commands"),
            (["--study", "999999"], "study 999999 not found"),
            (["--study", "x"], "is an id"),
        ):
            assert cli.main(["fit-tracking", *argv]) == 2
            err = capsys.readouterr().err.strip()
            assert message in err and err.startswith("error:") and "\n" not in err, err
    finally:
        get_settings.cache_clear()
    with pytest.raises(NotFound):
        screening.fit_tracking_to_commands(module_imported_db, 999999)
    with pytest.raises(Invalid):
        screening.fit_tracking_to_commands(module_imported_db, HBF)


def test_track_commands_refuses_a_bad_speed():
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="tracking_speed"):
            track_commands(np.zeros((3, 6)), np.zeros(6), tracking_speed=bad)
