"""Segmentation of hand trajectories: synthetic trajectories with known phases, properties, data."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.domain.segmentation import (
    HUMAN_HAND_PARAMS,
    NEVER_WITHDRAWS,
    NO_HOLD,
    NO_REACH,
    OK,
    ROBOT_HAND_PARAMS,
    STARTS_AWAY,
    SegmentationParams,
    robot_hand_in_base_frame,
    segment,
)

T = 60
REST = np.array([0.5, 0.2, 0.85])
HOLD = np.array([0.35, 0.0, 0.95])  # 0.27 m from rest, toward the robot (-X)


def ramp(n: int) -> np.ndarray:
    """Minimum-jerk profile 0 -> 1 over n steps (n + 1 samples)."""
    s = np.linspace(0.0, 1.0, n + 1)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def fist_bump(
    reach_start: int, reach_len: int, hold_len: int, withdraw_len: int,
    rest: np.ndarray = REST, hold: np.ndarray = HOLD,
) -> np.ndarray:  # fmt: skip
    """rest until reach_start, reach over reach_len steps, hold, withdraw, rest."""
    traj = np.tile(rest, (T, 1)).astype(np.float64)
    t = reach_start
    up = ramp(reach_len)
    for i, s in enumerate(up):
        if t + i < T:
            traj[t + i] = rest + s * (hold - rest)
    t += reach_len
    traj[t : t + hold_len + 1] = hold
    t += hold_len
    for i, s in enumerate(up[::-1] if withdraw_len == reach_len else ramp(withdraw_len)[::-1]):
        if t + i < T:
            traj[t + i] = rest + s * (hold - rest)
    return traj


def test_known_boundaries_without_noise() -> None:
    traj = fist_bump(5, 5, 10, 6)
    seg = segment(traj, HUMAN_HAND_PARAMS)
    assert seg.status == OK
    # Truth: moving over steps 5..10, still 10..20, moving 20..26.
    assert abs(seg.reach_start - 5) <= 1
    assert abs(seg.hold_start - 10) <= 1
    assert abs(seg.hold_end - 20) <= 1
    assert abs(seg.withdraw_end - 26) <= 1
    assert set(seg.labels[seg.hold_start : seg.hold_end]) == {"hold"}
    assert seg.labels[0] == "rest" and seg.labels[-1] == "rest"


def test_known_boundaries_with_tracking_noise() -> None:
    rng = np.random.default_rng(7)
    truth = fist_bump(8, 5, 12, 5)
    errors = []
    for _ in range(30):
        seg = segment(truth + rng.normal(0.0, 0.004, truth.shape), HUMAN_HAND_PARAMS)
        assert seg.status == OK
        errors.append([seg.reach_start - 8, seg.hold_start - 13, seg.hold_end - 25,
                       seg.withdraw_end - 30])  # fmt: skip
    errors = np.abs(np.array(errors))
    assert np.median(errors, axis=0).max() <= 1
    assert errors.max() <= 3


def test_single_frame_outliers_do_not_break_the_phases() -> None:
    traj = fist_bump(8, 5, 12, 5)
    clean = segment(traj)
    spiky = traj.copy()
    spiky[[0, 15, 40]] += np.array([0.0, 0.15, 0.3])  # MediaPipe-style glitches
    seg = segment(spiky)
    assert seg.status == OK
    assert (seg.reach_start, seg.hold_start, seg.hold_end, seg.withdraw_end) == (
        clean.reach_start, clean.hold_start, clean.hold_end, clean.withdraw_end,
    )  # fmt: skip


def test_never_leaves_rest_is_no_reach() -> None:
    rng = np.random.default_rng(1)
    seg = segment(REST + rng.normal(0, 0.003, (T, 3)))
    assert seg.status == NO_REACH
    assert seg.reach_start is None and seg.hold_start is None
    assert set(seg.labels) == {"rest"}


def test_moving_without_stopping_is_no_hold() -> None:
    # A hand that drifts away at 3 cm/step and never waits for the bump.
    t = np.arange(T)[:, None]
    traj = REST + 0.03 * np.maximum(t - 5, 0) * np.array([[-0.8, 0.0, 0.6]])
    seg = segment(traj)
    assert seg.status == NO_HOLD
    assert seg.hold_start is None and "away" in set(seg.labels)


def test_hand_already_holding_at_step_0() -> None:
    traj = fist_bump(0, 1, 15, 6)
    traj[:3] = HOLD
    seg = segment(traj)
    assert seg.status == STARTS_AWAY
    assert seg.reach_start is None and seg.hold_start is None
    assert seg.hold_end is not None and seg.withdraw_end is not None
    assert seg.rest_end == "end"


def test_rest_falls_back_to_the_other_end_when_preferred_end_is_raised() -> None:
    # Robot arm that starts raised (evaluation subject 3, guided_collect, in the data).
    traj = fist_bump(
        10, 5, 10, 6, rest=np.array([0.0, -0.15, 0.59]), hold=np.array([0.2, -0.1, 1.0])
    )
    traj[:10] = traj[:10] + np.array([0.0, 0.0, 0.25])
    seg = segment(traj, ROBOT_HAND_PARAMS)
    assert seg.rest_end == "end"
    np.testing.assert_allclose(seg.rest_pose, [0.0, -0.15, 0.59])


def test_to_dict_carries_the_parameters() -> None:
    seg = segment(fist_bump(5, 5, 10, 6))
    d = seg.to_dict()
    assert d["params"] == HUMAN_HAND_PARAMS.to_dict()
    assert d["params"]["still_speed"] == 0.02 and d["params"]["smooth_method"] == "median"
    assert len(d["labels"]) == T and d["withdraw_start"] == d["hold_end"]


@pytest.mark.parametrize(
    "bad",
    [
        {"smooth_window": 4},
        {"smooth_method": "gauss"},
        {"rest_from": "middle"},
        {"still_speed": 0.0},
        {"min_hold_steps": 0},
        {"approach_direction": (0.0, 0.0, 0.0)},
    ],
)
def test_bad_params_are_refused(bad: dict) -> None:
    with pytest.raises(ValueError):
        SegmentationParams(**bad)


# -- properties -----------------------------------------------------------------------------

episodes = st.tuples(
    st.integers(2, 15),  # reach start
    st.integers(3, 8),  # reach length
    st.integers(4, 15),  # hold length
    st.integers(3, 8),  # withdraw length
    st.floats(0.15, 0.4),  # reach distance
    st.floats(-np.pi, np.pi),  # reach direction in the horizontal plane (around -X)
    st.integers(0, 2**31 - 1),  # noise seed
)


def make(ep: tuple) -> np.ndarray:
    a, r, h, w, dist, ang, seed = ep
    direction = np.array([-np.cos(ang / 3), np.sin(ang / 3), 0.3])
    hold = REST + dist * direction / np.linalg.norm(direction)
    traj = fist_bump(a, r, h, w, hold=hold)
    return traj + np.random.default_rng(seed).normal(0, 0.002, traj.shape)


def bounds(seg) -> tuple:
    return (seg.reach_start, seg.hold_start, seg.hold_end, seg.withdraw_end)


@settings(max_examples=60, deadline=None)
@given(episodes)
def test_boundaries_are_ordered(ep: tuple) -> None:
    seg = segment(make(ep))
    assert seg.status == OK
    assert 0 <= seg.reach_start < seg.hold_start < seg.hold_end < seg.withdraw_end <= T


@settings(max_examples=60, deadline=None)
@given(episodes, st.tuples(*[st.floats(-3.0, 3.0)] * 3))
def test_constant_offset_does_not_change_phases(ep: tuple, offset: tuple) -> None:
    traj = make(ep)
    a, b = segment(traj), segment(traj + np.array(offset))
    assert bounds(a) == bounds(b) and a.status == b.status
    assert list(a.labels) == list(b.labels)


@settings(max_examples=60, deadline=None)
@given(episodes)
def test_time_reversal_swaps_reach_and_withdraw(ep: tuple) -> None:
    traj = make(ep)
    fwd = segment(traj, HUMAN_HAND_PARAMS)
    rev = segment(traj[::-1], replace(HUMAN_HAND_PARAMS, rest_from="start"))
    assert fwd.status == rev.status == OK
    assert rev.reach_start == T - fwd.withdraw_end
    assert rev.hold_start == T - fwd.hold_end
    assert rev.hold_end == T - fwd.hold_start
    assert rev.withdraw_end == T - fwd.reach_start
    swap = {"reach": "withdraw", "withdraw": "reach"}
    assert [swap.get(x, x) for x in rev.labels[::-1]] == list(fwd.labels)


@settings(max_examples=40, deadline=None)
@given(episodes)
def test_hand_that_never_returns_never_withdraws(ep: tuple) -> None:
    traj = make(ep)
    seg = segment(traj)
    cut = traj.copy()
    cut[seg.hold_end :] = cut[seg.hold_end - 1]  # stays out: frozen at the hold pose
    stuck = segment(cut, replace(HUMAN_HAND_PARAMS, rest_from="start"))
    assert stuck.status == NEVER_WITHDRAWS
    assert stuck.withdraw_end is None and stuck.hold_end is None
    assert stuck.reach_start == seg.reach_start


# -- the heading correction and the published data ---------------------------------------------


def test_heading_correction_rotates_displacement() -> None:
    wz = 0.6
    disp = np.array([0.18, 0.05, 0.4])
    c, s = np.cos(wz), np.sin(wz)
    world_disp = np.array([c * disp[0] - s * disp[1], s * disp[0] + c * disp[1], disp[2]])
    home = np.array([-2.78, 5.63, 0.59])
    hand = np.stack([home, home + world_disp])
    ori = np.array([[1.25, 0.92, wz], [0.3, 0.1, 1.5]])
    base = robot_hand_in_base_frame(hand, ori, anchor=(0.016, -0.156, 0.59))
    np.testing.assert_allclose(base[0], [0.016, -0.156, 0.59], atol=1e-12)
    np.testing.assert_allclose(base[1] - base[0], disp, atol=1e-12)


def _hold_displacement(arrays, corrected: bool) -> np.ndarray | None:
    seg = segment(arrays["robot_hand"], ROBOT_HAND_PARAMS)
    if seg.status != OK or seg.rest_end != "start":
        return None
    pos = (
        robot_hand_in_base_frame(arrays["robot_hand"], arrays["robot_ori"])
        if corrected
        else arrays["robot_hand"]
    )
    return pos[seg.hold_steps()].mean(axis=0) - pos[0]


def test_heading_correction_aligns_reach_direction_across_sessions(published) -> None:
    """Sessions far from the origin reach in the same base-frame direction as near ones."""
    near = {True: [], False: []}
    far = {True: [], False: []}
    for ep in published.episodes:
        wz0 = ep.arrays["robot_ori"][0, 2]
        for corrected in (True, False):
            d = _hold_displacement(ep.arrays, corrected)
            if d is not None:
                (far if abs(wz0) > 0.3 else near)[corrected].append(d)
    assert len(far[True]) >= 10 and len(near[True]) >= 100

    def spread(corrected: bool) -> float:
        ref = np.median(near[corrected], axis=0)
        return float(np.median(np.linalg.norm(np.array(far[corrected]) - ref, axis=1)))

    assert spread(True) < 0.08 < spread(False)
    # DATA-FORMAT.md §3: the corrected reach is forward (+x) and up (+z).
    med = np.median(near[True] + far[True], axis=0)
    assert med[0] > 0.05 and med[2] > 0.25


def test_published_robot_arm_that_starts_raised(published) -> None:
    ep = next(
        e for e in published.episodes
        if e.experiment == "evaluation_experiment" and e.subject == 3 and e.condition == "guided_bc"
    )  # fmt: skip
    seg = segment(ep.arrays["robot_hand"], ROBOT_HAND_PARAMS)
    # It starts 4 cm above home, inside the rest zone: the reach is still found.
    assert seg.status == OK and seg.reach_start > 0
    assert abs(seg.rest_pose[2] - 0.59) < ROBOT_HAND_PARAMS.away_threshold


def test_published_segmentation_statuses_are_explained(published) -> None:
    allowed = {OK, NO_REACH, NO_HOLD, STARTS_AWAY, NEVER_WITHDRAWS}
    ok = 0
    for ep in published.episodes:
        for key, params in (("human_hand", HUMAN_HAND_PARAMS), ("robot_hand", ROBOT_HAND_PARAMS)):
            seg = segment(ep.arrays[key], params)
            assert seg.status in allowed
            b = [x for x in bounds(seg) if x is not None]
            assert b == sorted(b)
            ok += seg.status == OK
    assert ok > len(published.episodes)  # most hands segment cleanly
