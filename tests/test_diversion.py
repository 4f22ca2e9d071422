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
(median within 0.02); RBF-2 replays at rate 1 − r until the performer's reach is complete, then
times the rest so that the simulated measurement gives r, which later steps rarely change (median
within 0.02, the simulated ratio met exactly in nine episodes of ten). RBF-1 and RBF-6 shift the
robot's event by whole steps, sized from the episode's own φ̂ when the human's event is seen in
time and otherwise from the prior of the other episodes (leave-one-out, as a study has it from its
earlier normal runs). Where φ̂ equals the offline φ_nor the realised shift is within one step of
the one the transform expected: it simulates the measurement on the streams seen so far, and only
a performer step it has not seen yet can change the central-difference speed at the end of the
hold. One step is 1/|φ_nor| of ratio, so the median ratio is asserted within one step at the
median |φ_nor|.
"""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.diversion import (
    DiversionParams,
    divert_episode,
    make_diversion,
    phi_prior_steps,
    reference_phi,
)
from app.domain.features import compute_features
from app.domain.robots.pepper import clamp, hand_pose
from app.domain.segmentation import segment
from app.domain.tasks.fistbump import STEP_PERIOD, FistBumpParams
from tests.harness.episodes import make_episode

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


def _priors(episodes, rbf):
    """Per episode, the prior a study would have from all the other episodes."""
    if rbf not in ("RBF-1", "RBF-6"):
        return [None] * len(episodes)
    ref = [reference_phi(rbf, e.arrays["joints"], e.arrays["human_hand"], hand_pose)
           for e in episodes]  # fmt: skip
    return [phi_prior_steps(ref[:i] + ref[i + 1 :]) for i in range(len(episodes))]


def realised(published, rbf, episodes=None):
    out, skipped = [], []
    episodes = episodes or _woz_streams(published)
    for ep, prior in zip(episodes, _priors(episodes, rbf), strict=True):
        # Normal mode commands the performer's joints clamped into the limits (the loop clamps
        # every command); some recorded joints lie just outside them (DATA-FORMAT.md §3).
        nor = compute_features("fistbump", _arrays(ep, clamp(ep.arrays["joints"])), [rbf])[rbf]
        params = DiversionParams(r_div=R, phi_prior_steps=prior)
        div_j, info = divert_episode(
            rbf, ep.arrays["joints"], ep.arrays["human_hand"], hand_pose, params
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
        assert abs(np.median(r) - R) <= 0.02
        assert np.mean(np.abs(r - R) <= 0.1) >= 0.75
        # The replanned remainder was chosen by simulating the measurement; later performer steps
        # (the hold the puppet then shows) can only rarely change it.
        expected = np.array([info["expected_ratio"] for *_, info in rows])
        assert np.mean(np.abs(r - expected) < 1e-9) >= 0.9
    else:
        nor_steps = np.array([nor for _, nor, *_ in rows]) / STEP_PERIOD
        exact = 0
        matched = [
            (nor, div, info) for _, nor, div, _, info in rows
            if info.get("sized_from") == "episode" and info.get("overshoot_steps") == 0
            and round(info["phi_nor_estimate_steps"] * STEP_PERIOD, 9) == round(nor, 9)
        ]  # fmt: skip
        assert len(matched) >= len(rows) // 3, "the online φ̂ rarely matches the offline φ_nor"
        for nor, div, info in matched:
            # The shift the transform expected from simulating the measurement on the streams
            # seen so far (0 when it chose no hold).
            chosen = info.get("shift_expected_steps", 0)
            shift = (div - nor) / STEP_PERIOD
            assert abs(shift - chosen) <= 1 + 1e-9, (nor, div, info)
            exact += abs(shift - chosen) < 1e-9
        one_step = 1.0 / np.median(np.abs(nor_steps))
        print(f"{rbf}: φ̂ = φ_nor in {len(matched)}, shift exact in {exact}; "
              f"median |φ_nor| {np.median(np.abs(nor_steps)):.1f} steps")  # fmt: skip
        assert abs(np.median(r) - R) <= one_step + 1e-9


def test_transforms_are_causal():
    """Changing the future of the streams never changes a past command."""
    ep = make_episode(noise=0.002, seed=3)
    joints, hand = ep["joints"], ep["human_hand"]
    rng = np.random.default_rng(0)
    for rbf in ("RBF-1", "RBF-2", "RBF-3", "RBF-4", "RBF-5", "RBF-6"):
        a, _ = divert_episode(rbf, joints, hand, hand_pose)
        assert np.abs(a[:25] - joints[:25]).max() > 1e-3, rbf  # the transform acts before the cut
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


def _first_online_event(rbf, ep):
    """(step seen, event step) of the transform's online human event, or None."""
    div = make_diversion(rbf, hand_pose, DiversionParams(max_pending_steps=10**6))
    for t in range(len(ep.arrays["joints"])):
        div.step(ep.arrays["joints"][t], ep.arrays["human_hand"][t])
        event = div._human_event()
        if event is not None:
            return t, event
    return None


@pytest.mark.slow
@pytest.mark.parametrize("rbf", ["RBF-1", "RBF-6"])
def test_online_human_event_agrees_with_the_segmentation(published, rbf):
    """The online human event is the offline one (within a step) in most episodes, and seen soon.

    Soon enough matters: φ_nor is 1-4 steps, so a detector that needs the whole reach (the
    segmentation needs a hold before it places a reach) would always be too late.
    """
    params = FistBumpParams().human
    agree, lags, n = 0, [], 0
    for ep in _woz_streams(published):
        seg = segment(ep.arrays["human_hand"], params)
        offline = seg.reach_start if rbf == "RBF-1" else seg.hold_end
        if offline is None:
            continue
        n += 1
        found = _first_online_event(rbf, ep)
        if found is not None and abs(found[1] - offline) <= 1:
            agree += 1
            lags.append(found[0] - offline)
    print(f"\n{rbf}: online = offline ±1 in {agree}/{n}, median lag {np.median(lags)} steps")
    assert agree >= n / 2
    assert np.median(lags) <= 3


@pytest.mark.slow
def test_reach_delay_leaves_the_withdrawal_alone(published):
    """RBF-1's puppet catches up inside the hold, so RBF-6 stays as it was (within a step)."""
    same, total, off = 0, 0, []
    for ep in _woz_streams(published):
        joints = clamp(ep.arrays["joints"])
        nor = compute_features("fistbump", _arrays(ep, joints), ["RBF-6"])["RBF-6"].value
        div_j, info = divert_episode(
            "RBF-1", joints, ep.arrays["human_hand"], hand_pose, DiversionParams(phi_prior_steps=2)
        )
        if nor is None or info.get("withdraw_lag_steps") != 0 or not info.get("delay_steps"):
            continue
        total += 1
        div = compute_features("fistbump", _arrays(ep, div_j), ["RBF-6"])["RBF-6"].value
        assert div is not None
        same += abs(div - nor) < 1e-9
        off.append(abs(div - nor) / STEP_PERIOD)
    # The catch-up is a jump to the live performer; when the performer's hold ends at that very
    # step, the central-difference speed there changes and the measured onset can move a step.
    assert total >= 10
    assert same >= 0.9 * total
    assert max(off) <= 1 + 1e-9


def _leading_robot(human_onset: int, T: int = 40):
    """The performer reaches from step 3; the human from ``human_onset`` (robot leads)."""
    joints = np.tile([1.5, -0.2, 1.2, 0.5, -0.1, 0.0], (T, 1))
    s = np.clip((np.arange(T) - 3) / 6.0, 0, 1)
    joints[:, 0] = 1.5 - 1.2 * s  # RShoulderPitch raises the arm
    human = np.zeros((T, 3))
    human[:, 0] = -0.4 * np.clip((np.arange(T) - human_onset) / 6.0, 0, 1)
    return joints, human


def test_leading_robot_waits_the_prior_then_follows_the_human():
    joints, human = _leading_robot(human_onset=30)
    _, info = divert_episode("RBF-1", joints, human, hand_pose, DiversionParams(phi_prior_steps=6))
    assert info["sized_from"] == "prior"
    assert info["delay_steps"] + info["pre_steps"] == 3  # round(0.5 * 6)
    # Without a prior the hold ends at the safety bound.
    _, info = divert_episode("RBF-1", joints, human, hand_pose, DiversionParams())
    assert info["delay_steps"] == DiversionParams().max_pending_steps
    assert "no prior" in info["released"]


def test_phi_prior_uses_only_the_episodes_that_waited():
    ref = [(True, -2.0), (True, 4.0), (False, 30.0), (None, 1.0), (True, None), (True, -3.0)]
    assert phi_prior_steps(ref) == 3.0
    assert phi_prior_steps([(False, 2.0)]) is None
    with pytest.raises(ValueError):
        DiversionParams(phi_prior_steps=-1)


def test_reference_phi_on_a_published_stream(published):
    ep = _woz_streams(published)[3]
    pending, phi = reference_phi("RBF-1", ep.arrays["joints"], ep.arrays["human_hand"], hand_pose)
    want = compute_features("fistbump", _arrays(ep, clamp(ep.arrays["joints"])), ["RBF-1"])
    value = want["RBF-1"].value
    assert phi == (None if value is None else pytest.approx(value / STEP_PERIOD))
    assert pending in (True, False, None)
