"""HBF/RBF extraction, normalisation and the manipulation check, on synthetic and published data."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from app.domain.features import (
    compute_hbfs,
    compute_rbfs,
    diversion_pairs,
    manipulation_check,
    normalise,
)
from app.domain.tasks.fistbump import FistBumpParams
from tests.test_segmentation import HOLD, REST, T, fist_bump

DT = 0.05


def synthetic_episode(human: np.ndarray, robot_delay: int = 2, wrist: float = 0.3) -> dict:
    """Arrays of one episode: the robot mirrors the human's phases ``robot_delay`` steps later."""
    home = np.array([0.016, -0.156, 0.59])
    robot = fist_bump(5 + robot_delay, 5, 10, 6, rest=home, hold=np.array([0.25, -0.05, 0.95]))
    joints = np.zeros((T, 6))
    joints[:, 4] = wrist
    joints[:, 5] = 0.05 * np.sin(np.arange(T) / 3)
    ori = np.tile([1.25, 0.92, 0.0], (T, 1))
    return {"human_hand": human, "robot_hand": robot, "robot_ori": ori, "joints": joints,
            "observation": np.zeros((T, 6))}  # fmt: skip


def test_hbfs_match_the_known_trajectory() -> None:
    human = fist_bump(5, 5, 10, 6)
    hbf = compute_hbfs("fistbump", synthetic_episode(human))
    dist = np.linalg.norm(HOLD - REST)
    seg_dur = {"reach": 5, "hold": 10, "withdraw": 6}
    # The segmentation may place a boundary one step off where the profile is almost flat.
    assert hbf["HBF-1"].value == pytest.approx(dist / (seg_dur["reach"] * DT), rel=0.3)
    assert hbf["HBF-2"].value == pytest.approx(seg_dur["hold"] * DT, abs=2 * DT)
    assert hbf["HBF-3"].value == pytest.approx(HOLD[2], abs=1e-9)
    assert hbf["HBF-4"].value == pytest.approx(dist / (seg_dur["withdraw"] * DT), rel=0.3)
    assert all(v.reason is None and v.bound is None for v in hbf.values())
    assert hbf["HBF-1"].unit.startswith("m/s") and "nominal" in hbf["HBF-2"].unit


def test_faster_reach_gives_larger_hbf1() -> None:
    slow = compute_hbfs("fistbump", synthetic_episode(fist_bump(5, 8, 10, 6)))["HBF-1"].value
    fast = compute_hbfs("fistbump", synthetic_episode(fist_bump(5, 4, 10, 6)))["HBF-1"].value
    assert fast > 1.5 * slow


def test_a_hand_that_stays_out_gives_bounds_and_no_withdrawal() -> None:
    human = fist_bump(5, 5, 10, 6)
    human[16:] = HOLD
    hbf = compute_hbfs("fistbump", synthetic_episode(human), FistBumpParams())
    # The preferred (end) rest is out toward the robot, so the start becomes rest.
    assert hbf["HBF-1"].status == "ok" and hbf["HBF-3"].status == "ok"
    # The hold lasts past the end: its duration is a lower bound; no withdrawal was recorded.
    assert hbf["HBF-2"].status == "bound" and hbf["HBF-2"].bound == "lower"
    assert hbf["HBF-2"].value == pytest.approx((T - 10) * DT, abs=2 * DT)
    assert hbf["HBF-4"].value is None and "no withdrawal in the recording" in hbf["HBF-4"].reason
    strict = compute_hbfs(
        "fistbump", synthetic_episode(human), FistBumpParams(censored="undefined")
    )
    assert strict["HBF-2"].value is None and "never_withdraws" in strict["HBF-2"].reason


def test_rbfs_on_a_synthetic_episode() -> None:
    rbf = compute_rbfs("fistbump", synthetic_episode(fist_bump(5, 5, 10, 6), robot_delay=4))
    assert rbf["RBF-1"].value == pytest.approx(4 * DT, abs=DT)
    assert rbf["RBF-6"].value == pytest.approx(4 * DT, abs=DT)
    assert rbf["RBF-5"].value == pytest.approx(0.3)
    hip = 0.05 * np.sin(np.arange(T) / 3)
    assert rbf["RBF-4"].value == pytest.approx(np.mean(np.abs(hip - hip.mean())))
    # Human hold (0.35, 0, 0.95) vs robot hold (0.25, -0.05, 0.95) in the base frame.
    assert rbf["RBF-3"].value == pytest.approx(np.hypot(0.1, 0.05), abs=1e-9)
    assert rbf["RBF-2"].value > 0


def test_reach_delay_is_censored_when_the_human_starts_out() -> None:
    human = fist_bump(5, 5, 10, 6)
    human[:8] = HOLD
    arrays = synthetic_episode(human)
    strict = compute_rbfs("fistbump", arrays, FistBumpParams(censored="undefined"))["RBF-1"]
    assert strict.value is None and "starts_away_from_rest" in strict.reason
    bound = compute_rbfs("fistbump", arrays)["RBF-1"]  # the default keeps it, as a bound
    assert bound.bound == "lower" and bound.value == pytest.approx(7 * DT, abs=DT)
    assert bound.status == "bound"


def test_normalise_matches_scipy() -> None:
    vals = [0.3, None, 1.2, 0.7, 2.0]
    defined = np.array([v for v in vals if v is not None])
    z = normalise(vals, "zscore")
    assert z["method"] == "zscore" and z["values"][1] is None
    np.testing.assert_allclose(
        [v for v in z["values"] if v is not None], stats.zscore(defined, ddof=1)
    )
    mm = normalise(vals, "minmax")
    np.testing.assert_allclose(
        [v for v in mm["values"] if v is not None],
        (defined - defined.min()) / np.ptp(defined),
    )
    assert normalise(vals, "none")["values"] == vals
    flat = normalise([1.0, 1.0], "minmax")
    assert flat["values"] == [0.0, 0.0] and flat["note"]
    with pytest.raises(ValueError):
        normalise(vals, "rank")


# -- the published data ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pairs(published):
    return diversion_pairs(published.episodes)


def test_pairs_cover_every_subject_and_rbf(pairs) -> None:
    assert len(pairs) == 90
    assert {p.rbf for p in pairs} == {f"RBF-{k}" for k in range(1, 7)}


@pytest.fixture(scope="module")
def check(pairs):
    return manipulation_check(pairs, "fistbump", FistBumpParams(censored="bound"))


@pytest.mark.parametrize("rbf", ["RBF-1", "RBF-2", "RBF-5", "RBF-6"])
def test_manipulation_check_finds_the_published_diversions(check, rbf) -> None:
    """DATA-FORMAT.md §4 saw these diversions in 80-100 % of subjects (independent notes)."""
    r = check[rbf]
    assert r["n"] >= 10
    assert r["fraction_expected"] >= 0.7
    assert np.sign(r["median_change"]) == r["expected_direction"]
    assert r["n"] + len(r["undefined"]) == 15
    assert all(u["reason"] for u in r["undefined"])


def test_manipulation_check_rbf3_and_rbf4(check) -> None:
    # RBF-3: the offset diversion raised the robot's hold (notes: 12/15 higher): larger offset.
    assert check["RBF-3"]["median_change"] > 0
    # RBF-4: the design does not fix a direction; the notes saw less hip motion in 12/15.
    assert check["RBF-4"]["fraction_expected"] is None
    assert check["RBF-4"]["n"] == 15 and check["RBF-4"]["fraction_lower"] >= 0.7
    assert check["params"]["censored"] == "bound"


def test_dropping_censored_values_leaves_reach_delays_undefined(pairs) -> None:
    strict = manipulation_check(pairs, params=FistBumpParams(censored="undefined"))
    bound = manipulation_check(pairs)
    assert strict["RBF-1"]["n"] < bound["RBF-1"]["n"]
    assert any("starts_away_from_rest" in u["reason"] for u in strict["RBF-1"]["undefined"])
    assert strict["RBF-5"]["n"] == bound["RBF-5"]["n"]


def test_published_hbfs_are_defined_or_explained(published) -> None:
    counts = {}
    for cond in ("natural", "guided"):
        eps = [e for e in published.episodes if e.condition == cond]
        full = 0
        for ep in eps:
            hbf = compute_hbfs("fistbump", ep.arrays)
            for v in hbf.values():
                # A value's reason says why it is missing, or what kind of value it is.
                assert v.value is not None or v.reason
                assert (v.reason is None) == (v.status == "ok")
            if hbf["HBF-3"].value is not None:
                # A fist height in metres: from hip height to raised above the head (natural
                # subject 12's last trial is held at 1.56 m, the wrist 1.66 m at its highest).
                assert 0.5 < hbf["HBF-3"].value < 2.0
            full += all(v.value is not None for v in hbf.values())
        counts[cond] = (full, len(eps))
    assert all(full > 0 for full, _ in counts.values()), counts
