"""Pepper kinematic model and simulator, checked against the published recordings.

Oracles: the published performer joints and the hand pose its robot reported
(DATA-FORMAT.md §3), Aldebaran's documented joint limits, scipy's rotations, and the
invariant link lengths of the URDF chain.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from app.controller.robot import FakeClock, RobotNotConnected
from app.controller.sim_pepper import SimulatedPepper
from app.domain.robots import pepper as kin

# Aldebaran Pepper joint documentation (radians, 4 decimals), the brief's table.
DOCUMENTED_LIMITS = {
    "RShoulderPitch": (-2.0857, 2.0857),
    "RShoulderRoll": (-1.5620, -0.0087),
    "RElbowYaw": (-2.0857, 2.0857),
    "RElbowRoll": (0.0087, 1.5620),
    "RWristYaw": (-1.8239, 1.8239),
    "HipRoll": (-0.5149, 0.5149),
}

joint_vectors = st.tuples(
    *[
        st.floats(lo, hi, allow_nan=False)
        for lo, hi in (kin.JOINT_LIMITS[n] for n in kin.JOINT_NAMES)
    ]
)


def test_limits_match_documentation():
    for name, (lo, hi) in DOCUMENTED_LIMITS.items():
        assert kin.JOINT_LIMITS[name] == pytest.approx((lo, hi), abs=1.5e-4)
    assert np.all(kin.LOWER < kin.HOME_POSE) and np.all(kin.HOME_POSE < kin.UPPER)


def test_clamp():
    q = kin.clamp([9, 9, 9, 9, 9, 9])
    assert np.array_equal(q, kin.UPPER)
    assert np.array_equal(kin.clamp([-9] * 6), kin.LOWER)
    with pytest.raises(ValueError):
        kin.clamp([0.0] * 5)
    with pytest.raises(ValueError):
        kin.clamp([np.nan] + [0.0] * 5)


@settings(max_examples=60, deadline=None)
@given(joint_vectors)
def test_link_lengths_are_invariant(q):
    """Upper arm and forearm lengths do not depend on the pose (URDF 0.1812/-0.015/0.00013, 0.15).

    RWristYaw turns about the forearm axis, so the point 0.15 m back along the wrist frame's
    x is the elbow; the shoulder is computed here independently from the hip chain.
    """
    q = np.array(q)
    wrist, rot = kin.forward_kinematics(q, np.zeros(3))
    elbow, _ = kin.forward_kinematics(q, np.array([-0.15, 0.0, 0.0]))
    shoulder = _shoulder(q)
    assert np.linalg.norm(elbow - shoulder) == pytest.approx(
        np.linalg.norm([0.1812, -0.015, 0.00013])
    )
    assert np.linalg.norm(wrist - elbow) == pytest.approx(0.15)
    assert np.allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    # Arm joints do not move the shoulder; HipRoll swings it sideways about the hip.
    hand_hanging = kin.forward_kinematics(np.r_[q[:5], 0.0], np.zeros(3))[0]
    assert np.linalg.norm(hand_hanging - _shoulder(np.r_[q[:5], 0.0])) == pytest.approx(
        np.linalg.norm(wrist - shoulder)
    )


def _shoulder(q: np.ndarray) -> np.ndarray:
    """RShoulderPitch joint position: hip chain only (-0.057, -0.14974, 0.22582 in torso)."""
    hip = q[5]
    torso_origin = np.array([-2e-05, 0.0, 0.334 + 0.268 + 0.079])
    rot = Rotation.from_rotvec([-hip, 0.0, 0.0]).as_matrix()  # HipRoll axis is -x
    return torso_origin + rot @ np.array([-0.057, -0.14974, 0.22582])


@settings(max_examples=60, deadline=None)
@given(joint_vectors)
def test_orientation_convention_matches_scipy(q):
    _, rot = kin.forward_kinematics(np.array(q))
    wx, wy, wz = kin.rotation_to_wxyz(rot)
    oracle = Rotation.from_euler("ZYX", [wz, wy, wx]).as_matrix()
    assert np.allclose(oracle, rot, atol=1e-9)
    assert np.allclose(kin.wxyz_to_rotation(np.array([wx, wy, wz])), rot, atol=1e-9)


def test_home_pose_matches_published_home(published):
    """FK of each episode's first joints vs its first recorded hand height (home pose ~0.59 m)."""
    first_q = np.array([e.arrays["joints"][0] for e in published.episodes])
    first_z = np.array([e.arrays["robot_hand"][0, 2] for e in published.episodes])
    pos, _ = kin.forward_kinematics(first_q)
    assert np.median(np.abs(pos[:, 2] - first_z)) < 0.005
    # The simulator's rest pose is the recordings' typical first pose.
    assert np.allclose(kin.HOME_POSE, np.median(first_q, axis=0), atol=0.01)


@pytest.mark.slow
def test_fk_against_published_recordings(published):
    """Tolerances, and why.

    The performer's joints and its reported hand pose were read within the same loop step,
    but not at the same instant: while the hand moves fast (it moves up to 0.35 m per step),
    a skew of a fraction of a step shows up as centimetres. When the arm is still the only
    sources are encoder resolution and calibration (Pepper's magnetic encoders resolve about
    0.1°, ~1 mm at arm's length), so still steps must agree to 1 cm. Overall the median must
    stay under 5 mm (the URDF's other hand points are 19 mm and 36 mm off, so this pins the
    geometry) and the 95th percentile under 5 cm (a 1 m/s hand over a quarter step).
    Observed: height median 1.5 mm / p95 22 mm, horizontal 3.9 mm / 19 mm.
    """
    stats = kin.fk_check(published)
    assert stats["episodes"] == len(published.episodes)
    assert stats["height"]["median"] < 0.005
    assert stats["height"]["p95"] < 0.05
    assert stats["horizontal"]["median"] < 0.01
    assert stats["horizontal"]["p95"] < 0.05
    # The hand frame and the (wx, wy, wz) convention: a few degrees at most, typically.
    assert stats["orientation"]["median"] < 0.05

    still = []
    for ep in published.episodes:
        err = kin.episode_fk_errors(
            ep.arrays["joints"], ep.arrays["robot_hand"], ep.arrays["robot_ori"]
        )
        moved = np.r_[np.inf, np.linalg.norm(np.diff(ep.arrays["robot_hand"], axis=0), axis=1)]
        prev = np.r_[np.inf, moved[:-1]]
        still.append(err.height[(moved < 1e-3) & (prev < 1e-3)])
    assert np.percentile(np.concatenate(still), 95) < 0.01


@pytest.mark.slow
def test_fk_lag_and_hand_point_choice(published):
    """The joints and hand files line up at lag 0, and r_hand is the best URDF hand point."""
    lag0 = kin.fk_check(published, lag=0)
    lag1 = kin.fk_check(published, lag=1)
    assert lag0["height"]["p95"] < lag1["height"]["p95"] / 2
    for other in (kin.HAND_POINT_R_WRIST, kin.HAND_POINT_R_GRIPPER):
        alt = kin.fk_check(published, hand_offset=other)
        assert lag0["height"]["median"] < alt["height"]["median"] / 3
    # The heading that accounts for the hand's own yaw beats the raw hand yaw (DATA-FORMAT §3).
    raw = kin.fk_check(published, heading="hand_yaw")
    assert lag0["horizontal"]["median"] < raw["horizontal"]["median"]
    assert lag0["orientation"]["median"] < raw["orientation"]["median"]


# --- SimulatedPepper -------------------------------------------------------------------


def _sim(**kw) -> tuple[SimulatedPepper, FakeClock]:
    clock = FakeClock()
    sim = SimulatedPepper(clock=clock, **kw)
    sim.connect()
    return sim, clock


def test_sim_moves_at_speed_fraction_on_ticks():
    sim, clock = _sim()
    q0 = sim.observe().joints
    target = q0.copy()
    target[0] -= 1.0  # RShoulderPitch, max 7.33998 rad/s
    sim.send_action(target, 0.5)
    clock.advance(0.1)
    q = sim.observe().joints
    assert q[0] == pytest.approx(q0[0] - 0.5 * 7.33998 * 0.1, abs=1e-12)
    assert np.allclose(q[1:], q0[1:])
    clock.advance(0.019)  # less than a tick: nothing happens
    assert sim.observe().joints[0] == pytest.approx(q[0], abs=1e-12)
    clock.advance(1.0)
    obs = sim.observe()
    assert obs.joints[0] == pytest.approx(target[0], abs=1e-12)
    assert obs.t == pytest.approx(1.1, abs=1e-9)  # the last whole tick before 1.119


def test_sim_clamps_targets_and_speed():
    sim, clock = _sim()
    sent = sim.send_action([5, 5, 5, 5, 5, 5], 1.0)
    assert np.array_equal(sent, kin.UPPER)
    clock.advance(5.0)
    assert np.allclose(sim.observe().joints, kin.UPPER)
    # HipRoll is the slowest joint: 2.27 rad/s at full speed, whatever is asked.
    sim.setAngles("HipRoll", -5.0, 3.0)
    clock.advance(0.1)
    assert sim.getAngles("HipRoll")[0] == pytest.approx(kin.UPPER[5] - 2.27032 * 0.1, abs=1e-9)
    with pytest.raises(ValueError):
        sim.send_action([0.0] * 6, 0.0)
    with pytest.raises(ValueError):
        sim.send_action([0.0] * 6, 1.5)
    with pytest.raises(ValueError):
        sim.setAngles(["LShoulderPitch"], [0.0], 0.5)


def test_sim_hand_pose_is_fk_of_joints():
    sim, clock = _sim()
    sim.send_action([0.2, -0.3, 1.0, 1.0, 0.5, 0.1], 0.3)
    clock.advance(0.26)
    obs = sim.observe()
    pos, ori = kin.hand_pose(obs.joints)
    assert np.allclose(obs.hand_position, pos) and np.allclose(obs.hand_orientation, ori)
    # Raising the arm forward lifts the hand well above the home height.
    clock.advance(3.0)
    assert sim.observe().hand_position[2] > kin.hand_pose(kin.HOME_POSE)[0][2] + 0.3


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(joint_vectors, st.floats(0.01, 1.0), st.integers(1, 30)), min_size=1, max_size=6
    )
)
@pytest.mark.slow
def test_sim_closed_form_equals_tick_by_tick(commands):
    a, ca = _sim()
    b, cb = _sim()
    for target, speed, ticks in commands:
        a.send_action(target, speed)
        b.send_action(target, speed)
        ca.advance(ticks * 0.02)
        for _ in range(ticks):
            cb.advance(0.02)
            b.observe()
        assert np.allclose(a.observe().joints, b.observe().joints, atol=1e-9)


def test_sim_stiffness_and_move_by_hand():
    sim, clock = _sim()
    sim.set_stiffness(0.0)
    q0 = sim.observe().joints
    sim.send_action(q0 + 0.3, 1.0)
    clock.advance(1.0)
    assert np.allclose(sim.observe().joints, q0)  # limp motors do not follow commands
    moved = sim.move_by_hand([0.1, -0.5, 1.0, 1.2, 0.0, 0.0])
    assert np.allclose(sim.observe().joints, moved)
    sim.set_stiffness(1.0)
    clock.advance(1.0)
    assert np.allclose(sim.observe().joints, moved)  # holds where it was left
    with pytest.raises(RuntimeError):
        sim.move_by_hand(kin.HOME_POSE)


def test_sim_needs_connect():
    sim = SimulatedPepper(clock=FakeClock())
    with pytest.raises(RobotNotConnected):
        sim.observe()
    with sim:
        assert sim.connected
        sim.observe()
    assert not sim.connected
