"""Planted trajectories: synthetic hand paths with known boundaries and speeds, including
recordings that start mid-reach or end mid-withdrawal, tracking noise and single-frame outliers.
The extractors must recover every boundary within one step, every velocity within 5 %, and set
the censored flags right."""

from __future__ import annotations

from dataclasses import dataclass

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

DT = 0.05
REST = np.array([0.55, 0.15, 0.85])
TOWARD = np.array([-1.0, 0.0, 0.35]) / np.linalg.norm([-1.0, 0.0, 0.35])  # out and up
HOLD_DIST = 0.3


@dataclass
class Planted:
    traj: np.ndarray
    reach: tuple[int, int]  # [start, end) in recording steps (may start < 0 / end > T)
    hold: tuple[int, int]
    withdraw: tuple[int, int]
    reach_speed: float  # m/step over the observed part
    withdraw_speed: float


def planted(
    reach_start: int, reach_len: int, hold_len: int, withdraw_len: int, T: int = 60,
    rest: np.ndarray = REST, dist: float = HOLD_DIST, offset: int = 0,
) -> Planted:  # fmt: skip
    """Constant-speed reach and withdrawal along one line, a still hold, rest elsewhere.

    ``offset`` shifts the recording window: the recording shows steps offset..offset+T of the
    true movement, so a positive offset starts the recording mid-reach.
    """
    total = max(T + offset, reach_start + reach_len + hold_len + withdraw_len + 10)
    s = np.zeros(total)
    r0, r1 = reach_start, reach_start + reach_len
    h1 = r1 + hold_len
    w1 = h1 + withdraw_len
    s[r0 : r1 + 1] = np.linspace(0, dist, reach_len + 1)
    s[r1 : h1 + 1] = dist
    s[h1 : w1 + 1] = np.linspace(dist, 0, withdraw_len + 1)
    traj = rest + s[:, None] * TOWARD
    window = traj[offset : offset + T]

    def obs(a: int, b: int) -> tuple[int, int]:
        return a - offset, b - offset

    return Planted(
        window, obs(r0, r1), obs(r1, h1), obs(h1, w1),
        dist / reach_len, dist / withdraw_len,
    )  # fmt: skip


def _arrays(human: np.ndarray) -> dict:
    T = len(human)
    return {"human_hand": human, "robot_hand": np.tile([0.0, -0.15, 0.6], (T, 1)),
            "robot_ori": np.zeros((T, 3)), "joints": np.zeros((T, 6))}  # fmt: skip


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
    arrays = _arrays(p.traj)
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
        v = hbf1_reach_velocity(_arrays(noisy))
        speed_err.append(abs(v.value - p.reach_speed / DT) / (p.reach_speed / DT))
    errs = np.abs(np.array(errs))
    assert np.median(errs, axis=0).max() <= 1
    assert np.mean(errs <= 1) >= 0.9
    assert np.median(speed_err) <= 0.05


def test_a_recording_that_starts_in_the_hold_has_no_reach():
    """The reach happened before the recording: its velocity is undefined, not invented."""
    p = planted(reach_start=0, reach_len=5, hold_len=15, withdraw_len=6, offset=8)
    v = hbf1_reach_velocity(_arrays(p.traj))
    assert v.value is None and "no reach in the recording" in v.reason
    assert segment(p.traj).boundaries()["hold_start"]["state"] == CENSORED_START
    d = hbf2_hold_duration(_arrays(p.traj))
    assert d.status == "bound" and d.bound == "lower"


def test_dropping_censored_values_is_a_setting():
    p = planted(**CASES["starts mid-reach"])
    v = hbf1_reach_velocity(_arrays(p.traj), FistBumpParams(censored="undefined"))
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
