"""Planted trajectories: synthetic hand paths with known boundaries and speeds, including
recordings that start mid-reach or end mid-withdrawal, tracking noise and single-frame outliers.
The extractors must recover every boundary within one step, every velocity within 5 %, and set
the censored flags right."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.segmentation import (
    CENSORED_END,
    CENSORED_START,
    HUMAN_HAND_PARAMS,
    OBSERVED,
    ROBOT_HAND_PARAMS,
    segment,
)
from app.domain.tasks.fistbump import (
    FistBumpParams,
    hbf1_reach_velocity,
    hbf2_hold_duration,
    hbf4_withdraw_velocity,
    rbf2_reach_velocity,
)
from tests.harness.episodes import (
    DT,
    HOLD_DIST,
    REST,
    TOWARD,
    episode_arrays,
    make_episode,
    planted,
)

CASES = {
    "whole": dict(reach_start=6, reach_len=6, hold_len=8, withdraw_len=7),
    "slow reach": dict(reach_start=4, reach_len=12, hold_len=6, withdraw_len=5),
    "brief hold": dict(reach_start=8, reach_len=5, hold_len=2, withdraw_len=6),
    "starts mid-reach": dict(reach_start=2, reach_len=10, hold_len=8, withdraw_len=6, offset=6),
    # 0.025 m/step: above the still speed (0.02), so still a withdrawal, ending after step 60.
    "ends mid-withdrawal": dict(reach_start=38, reach_len=6, hold_len=8, withdraw_len=12),
}


@pytest.mark.parametrize("name", list(CASES))
def test_boundaries_and_velocities_are_recovered(name):
    p = planted(**CASES[name])
    T = len(p.traj)
    seg = segment(p.traj, HUMAN_HAND_PARAMS)
    b = seg.boundaries()
    params = FistBumpParams()
    arrays = episode_arrays(p.traj)
    # Hold boundaries, always inside the recording here.
    assert abs(seg.hold_start - p.hold[0]) <= 1, (seg.hold_start, p.hold)
    assert abs(seg.hold_end - p.hold[1]) <= 1, (seg.hold_end, p.hold)
    # The reach: observed, or censored at the start when it began before the recording.
    if p.reach[0] < 0:
        assert b["reach_start"]["state"] == CENSORED_START
        v = hbf1_reach_velocity(arrays, params)
        assert v.status == "censored" and v.censored == "start"
    else:
        assert b["reach_start"]["state"] == OBSERVED
        assert abs(seg.reach_start - p.reach[0]) <= 1
        v = hbf1_reach_velocity(arrays, params)
        assert v.status == "ok" and v.censored is None
    assert v.value == pytest.approx(p.reach_speed / DT, rel=0.05)
    # The withdrawal: observed, or censored at the end.
    w = hbf4_withdraw_velocity(arrays, params)
    if p.withdraw[1] > T:
        assert b["withdraw_end"]["state"] == CENSORED_END
        assert w.status == "censored" and w.censored == "end"
    else:
        assert b["withdraw_end"]["state"] == OBSERVED
        assert abs(seg.withdraw_end - p.withdraw[1]) <= 1
        assert w.status == "ok"
    assert w.value == pytest.approx(p.withdraw_speed / DT, rel=0.05)
    d = hbf2_hold_duration(arrays, params)
    assert d.status == "ok" and abs(d.value / DT - (p.hold[1] - p.hold[0])) <= 2


def test_tracking_noise_and_single_frame_outliers():
    rng = np.random.default_rng(11)
    p = planted(**CASES["whole"])
    errs, speed_err = [], []
    for _ in range(40):
        noisy = p.traj + rng.normal(0, 0.003, p.traj.shape)
        for i in rng.choice(np.arange(1, 59), size=2, replace=False):
            noisy[i] += rng.choice([-1, 1]) * rng.uniform(0.1, 0.3) * rng.normal(size=3)
        seg = segment(noisy, HUMAN_HAND_PARAMS)
        errs.append([seg.reach_start - p.reach[0], seg.hold_start - p.hold[0],
                     seg.hold_end - p.hold[1], seg.withdraw_end - p.withdraw[1]])  # fmt: skip
        v = hbf1_reach_velocity(episode_arrays(noisy))
        speed_err.append(abs(v.value - p.reach_speed / DT) / (p.reach_speed / DT))
    errs = np.abs(np.array(errs))
    assert np.median(errs, axis=0).max() <= 1
    assert np.mean(errs <= 1) >= 0.9
    assert np.median(speed_err) <= 0.05


def test_a_recording_that_starts_in_the_hold_has_no_reach():
    """The reach happened before the recording: its velocity is undefined, not invented."""
    p = planted(reach_start=0, reach_len=5, hold_len=15, withdraw_len=6, offset=8)
    v = hbf1_reach_velocity(episode_arrays(p.traj))
    assert v.value is None and "no reach in the recording" in v.reason
    assert segment(p.traj).boundaries()["hold_start"]["state"] == CENSORED_START
    d = hbf2_hold_duration(episode_arrays(p.traj))
    assert d.status == "bound" and d.bound == "lower"


def test_dropping_censored_values_is_a_setting():
    p = planted(**CASES["starts mid-reach"])
    v = hbf1_reach_velocity(episode_arrays(p.traj), FistBumpParams(censored="undefined"))
    assert v.value is None and "censored" in v.reason


def test_the_robot_reach_from_home_is_observed_and_measured():
    """The robot's home is its first row: a reach starting at step 1 is observed, and a slowed
    (diverted) reach at 0.02 m/step is a reach, not a hold."""
    home = np.array([0.0, -0.15, 0.6])
    for reach_len in (6, 20):
        p = planted(1, reach_len, 6, 6, rest=home, dist=0.4)
        seg = segment(p.traj, ROBOT_HAND_PARAMS)
        assert seg.boundaries()["reach_start"]["state"] == OBSERVED
        assert abs(seg.hold_start - p.hold[0]) <= 1
        arrays = {"robot_hand": p.traj, "human_hand": p.traj, "robot_ori": np.zeros_like(p.traj),
                  "joints": np.zeros((len(p.traj), 6))}  # fmt: skip
        v = rbf2_reach_velocity(arrays)
        assert v.status == "ok" and v.value == pytest.approx(p.reach_speed / DT, rel=0.05)


def test_the_episode_factory_plants_consistent_arrays():
    """make_episode: the published layout, the mapping observation -> human_hand of the
    published data, the robot hand its joints' forward kinematics, and the planted truth."""
    from app.domain.features import compute_hbfs, compute_rbfs
    from app.domain.published import RECORDING_FILES
    from app.domain.robots import pepper as kin

    a = make_episode(reach_steps=6, hold_steps=8, robot_delay=3)
    assert {f: (60, n) for n, f in RECORDING_FILES.values()} == {k: v.shape for k, v in a.items()}
    w = a["observation"][:, :3]
    np.testing.assert_allclose(a["human_hand"], np.c_[w[:, 2] + 0.75, -w[:, 0], 0.9 - w[:, 1]])
    pos, ori = kin.hand_pose(a["joints"])
    np.testing.assert_allclose(a["robot_hand"], pos)
    np.testing.assert_allclose(a["robot_ori"], ori)
    hbf, rbf = compute_hbfs("fistbump", a), compute_rbfs("fistbump", a)
    assert hbf["HBF-1"].value == pytest.approx(HOLD_DIST / (6 * DT), rel=0.05)
    assert hbf["HBF-2"].value == pytest.approx(8 * DT, abs=DT)
    assert rbf["RBF-1"].value == pytest.approx(3 * DT, abs=DT)
    assert make_episode(speed=0.5)["human_hand"][12] == pytest.approx(REST + 0.15 * TOWARD)
    late = make_episode(start_mid_reach=True)
    assert compute_hbfs("fistbump", late)["HBF-1"].censored == "start"
    noisy = make_episode(noise=0.003, seed=1)
    assert 0.001 < np.std(noisy["human_hand"] - a["human_hand"]) < 0.005
    np.testing.assert_array_equal(noisy["joints"], make_episode(noise=0.003, seed=2)["joints"])
