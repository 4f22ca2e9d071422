"""Diversion transforms on the published WoZ streams: realised r_div = |φ_nor − φ_div| / |φ_nor|.

Each transform runs step by step (causally) over the recorded performer joints of the evaluation
``wizard_of_oz`` runs and the robot-factor ``normal`` runs. The normal stream is those joints
clamped into the joint limits, as normal mode commands them. Both streams get their robot hand from
the same forward kinematics, and the RBF is computed by the task's own feature code on both.
Episodes where the RBF is undefined on either stream, or φ_nor = 0 (the ratio has no value), are
skipped and counted; the realised ratios' median and spread are printed (``-s``).

Tolerances, from what each transform guarantees (module docstring of app.domain.diversion):
RBF-4 is exact (an affine map of HipRoll); RBF-5 is exact where RWristYaw keeps one sign over the
hold; RBF-3 is exact per step, so only the set of hold steps the segmentation finds may differ
(median within 0.02); RBF-2 replays at rate 1 − r exactly, but the slowed tail of the reach falls
under the robot's still speed and is counted as hold, which drops the slowest steps (median within
0.1); RBF-1 and RBF-6 delay by whole steps, so where the online φ̂ equals the offline φ_nor the
realised delay is within 1.5 steps of r·|φ_nor| (0.5 rounding + 1 for the central-difference onset
at the edge of a hold), which for delays of 1-4 steps is a large ratio error: reported, and the
median asserted only loosely.
"""

from __future__ import annotations

import numpy as np
import pytest

from app.controller.kinematics import clamp, hand_pose
from app.domain.diversion import DiversionParams, divert_episode, make_diversion
from app.domain.features import compute_features
from app.domain.tasks.fistbump import STEP_PERIOD

R = 0.5


def _arrays(ep, joints):
    pos, ori = hand_pose(joints)
    return {"human_hand": ep.arrays["human_hand"], "joints": joints, "robot_hand": pos,
            "robot_ori": ori}  # fmt: skip


def _woz_streams(published):
    return [
        e for e in published.episodes
        if (e.condition == "wizard_of_oz" or e.condition.startswith("normal:"))
        and "frozen_pose" not in e.flags
    ]  # fmt: skip


def realised(published, rbf, episodes=None):
    out, skipped = [], []
    for ep in episodes or _woz_streams(published):
        # Normal mode commands the performer's joints clamped into the limits (the loop clamps
        # every command); some recorded joints lie just outside them (DATA-FORMAT.md §3).
        nor = compute_features("fistbump", _arrays(ep, clamp(ep.arrays["joints"])), [rbf])[rbf]
        div_j, info = divert_episode(
            rbf, ep.arrays["joints"], ep.arrays["human_hand"], hand_pose, DiversionParams(r_div=R)
        )
        div = compute_features("fistbump", _arrays(ep, div_j), [rbf])[rbf]
        if nor.value is None or div.value is None:
            skipped.append((ep.folder, nor.reason or div.reason))
        elif abs(nor.value) < 1e-12:
            skipped.append((ep.folder, "phi_nor = 0: the ratio is undefined"))
        else:
            out.append(
                (ep, nor.value, div.value, abs(nor.value - div.value) / abs(nor.value), info)
            )
    return out, skipped


def _report(rbf, rows, skipped):
    r = np.array([x[3] for x in rows])
    q = np.percentile(r, [10, 25, 50, 75, 90])
    print(f"\n{rbf}: n={len(r)} skipped={len(skipped)} median={q[2]:.3f} "
          f"IQR=[{q[1]:.3f}, {q[3]:.3f}] 10-90%=[{q[0]:.3f}, {q[4]:.3f}]")  # fmt: skip
    return r


@pytest.mark.slow
@pytest.mark.parametrize("rbf", ["RBF-1", "RBF-2", "RBF-3", "RBF-4", "RBF-5", "RBF-6"])
def test_realised_ratio_on_published_woz(published, rbf):
    rows, skipped = realised(published, rbf)
    r = _report(rbf, rows, skipped)
    assert len(rows) >= 30
    if rbf == "RBF-4":
        np.testing.assert_allclose(r, R, atol=1e-9)
    elif rbf == "RBF-5":
        same_sign = []
        for ep, *_ in rows:
            yaw = ep.arrays["joints"][:, 4]
            same_sign.append(bool(np.all(yaw < 0) or np.all(yaw > 0)))
        np.testing.assert_allclose(r[np.array(same_sign)], R, atol=1e-9)
        assert abs(np.median(r) - R) < 1e-6
    elif rbf == "RBF-3":
        assert abs(np.median(r) - R) <= 0.02
        assert np.mean(np.abs(r - R) <= 0.1) >= 0.75
    elif rbf == "RBF-2":
        assert abs(np.median(r) - R) <= 0.1
        assert np.all(r < R + 0.05)  # never faster than asked: slowing only removes slow steps
    else:
        exact = [
            (nor, div, info) for _, nor, div, _, info in rows
            if info.get("overshoot_steps") == 0
            and round(info["phi_nor_estimate_steps"] * STEP_PERIOD, 9) == round(nor, 9)
        ]  # fmt: skip
        print(f"{rbf}: {len(exact)} episodes with the online estimate equal to the offline one")
        assert exact, "no episode where the online onset estimate matched"
        for nor, div, _ in exact:
            steps = abs(div - nor) / STEP_PERIOD
            assert abs(steps - R * abs(nor) / STEP_PERIOD) <= 1.5 + 1e-9
        assert np.median(r) > 0


def test_transforms_are_causal(published):
    """Changing the future of the streams never changes a past command."""
    ep = _woz_streams(published)[3]
    joints, hand = ep.arrays["joints"], ep.arrays["human_hand"]
    rng = np.random.default_rng(0)
    for rbf in ("RBF-1", "RBF-2", "RBF-3", "RBF-4", "RBF-5", "RBF-6"):
        a, _ = divert_episode(rbf, joints, hand, hand_pose)
        cut = 25
        j2 = joints.copy()
        j2[cut:] += rng.normal(0, 0.2, j2[cut:].shape)
        h2 = hand.copy()
        h2[cut:] += rng.normal(0, 0.1, h2[cut:].shape)
        b, _ = divert_episode(rbf, j2, h2, hand_pose)
        np.testing.assert_array_equal(a[:cut], b[:cut])


def test_torso_scaling_is_exact_and_direction_selectable():
    t = np.linspace(0, 1, 60)
    joints = np.tile([1.5, -0.2, 1.2, 0.5, -0.1, 0.0], (60, 1))
    joints[:, 5] = 0.2 * np.sin(6 * t)
    for direction, k in ((-1, 0.5), (1, 1.5)):
        out, info = divert_episode(
            "RBF-4", joints, None, hand_pose, DiversionParams(r_div=0.5, direction=direction)
        )
        np.testing.assert_allclose(out[:, 5], k * joints[:, 5], atol=1e-12)
        np.testing.assert_array_equal(out[:, :5], joints[:, :5])


def test_unknown_rbf_and_bad_parameters():
    with pytest.raises(ValueError, match="no diversion"):
        make_diversion("RBF-9", hand_pose)
    with pytest.raises(ValueError, match="only slow"):
        make_diversion("RBF-2", hand_pose, DiversionParams(direction=1))
    with pytest.raises(ValueError):
        DiversionParams(r_div=0)
