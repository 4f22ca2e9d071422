"""Kinematic model of Pepper's right arm and hip: joint limits, speeds, forward kinematics.

Geometry source: ``qibullet/robot_data/pepper.urdf`` in the qibullet 1.4.6 wheel (PyPI,
Apache-2.0, by SoftBank Robotics), SoftBank's own model of Pepper. The joint origins
(xyz, rpy), axes, limits and velocity limits below are copied from it; qibullet is not a
run-time dependency. The chain, in the ``base_footprint`` frame (floor level under the
robot, x forward, y to the robot's left, z up), is::

    base_footprint -> Tibia (fixed, z 0.334) -> KneePitch -> Pelvis -> HipPitch -> Hip
    -> HipRoll -> torso -> RShoulderPitch -> RShoulderRoll -> RElbowYaw -> RElbowRoll
    -> RWristYaw -> r_wrist -> hand point

KneePitch and HipPitch are held at 0 (the fist-bump task does not drive them).

Hand point: the published ``robot_hand`` track is best explained by the origin of the URDF
``r_hand`` link, 0.025 m along the forearm from the RWristYaw frame (the ``RHand`` joint
origin). A free least-squares fit of the hand point to the published heights gives
(0.0234, -0.0009, -0.0011) m, and among the URDF's documented points r_hand gives a median
height error of 1.5 mm, against 19 mm for ``r_wrist`` and 36 mm for ``r_gripper``
(0.07, 0, -0.018), NAOqi's "inside the hand" ``RArm`` effector. So r_hand is the default and
the point is a parameter. The orientation is that of the RWristYaw frame (x along the
forearm, as ``ALMotion.getPosition`` reports it), written as NAOqi's (wx, wy, wz) with
R = Rz(wz) Ry(wy) Rx(wx). With this convention the published hand orientations are
reproduced to 18 mrad (median angle between frames; wx 4 mrad, wy 15 mrad), which answers
the Euler-convention part of DATA-FORMAT.md open question 4.

Joint limits (radians) are the URDF's, which agree to 1e-4 rad with the Aldebaran Pepper
joint documentation (RShoulderPitch ±2.0857, RShoulderRoll [-1.5620, -0.0087], RElbowYaw
±2.0857, RElbowRoll [0.0087, 1.5620], RWristYaw ±1.8239, HipRoll ±0.5149). Max speeds
(rad/s) are the URDF ``velocity`` limits: 7.33998 (shoulder pitch, elbow yaw), 9.22756
(shoulder roll, elbow roll), 17.3835 (wrist yaw), 2.27032 (HipRoll).

``fk_check`` compares this model with the published recordings (DATA-FORMAT.md §3): the
performer's measured joints against the hand position that its robot reported.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "RShoulderPitch",
    "RShoulderRoll",
    "RElbowYaw",
    "RElbowRoll",
    "RWristYaw",
    "HipRoll",
)
N_JOINTS = len(JOINT_NAMES)
JOINT_INDEX: dict[str, int] = {name: i for i, name in enumerate(JOINT_NAMES)}
# Columns of a joint vector that tasks and diversions address by role, so that no other module
# restates a joint's position in JOINT_NAMES.
R_SHOULDER_PITCH = JOINT_INDEX["RShoulderPitch"]
R_ELBOW_ROLL = JOINT_INDEX["RElbowRoll"]
R_WRIST_YAW = JOINT_INDEX["RWristYaw"]
HIP_ROLL = JOINT_INDEX["HipRoll"]

# (lower, upper) radians, pepper.urdf (qibullet 1.4.6).
JOINT_LIMITS: dict[str, tuple[float, float]] = {
    "RShoulderPitch": (-2.08567, 2.08567),
    "RShoulderRoll": (-1.56207, -0.00872665),
    "RElbowYaw": (-2.08567, 2.08567),
    "RElbowRoll": (0.00872665, 1.56207),
    "RWristYaw": (-1.82387, 1.82387),
    "HipRoll": (-0.514872, 0.514872),
}
# rad/s, pepper.urdf <limit velocity=...>.
MAX_SPEED: dict[str, float] = {
    "RShoulderPitch": 7.33998,
    "RShoulderRoll": 9.22756,
    "RElbowYaw": 7.33998,
    "RElbowRoll": 9.22756,
    "RWristYaw": 17.3835,
    "HipRoll": 2.27032,
}
LOWER = np.array([JOINT_LIMITS[n][0] for n in JOINT_NAMES])
UPPER = np.array([JOINT_LIMITS[n][1] for n in JOINT_NAMES])
SPEED = np.array([MAX_SPEED[n] for n in JOINT_NAMES])

# Rest pose, arm hanging with the elbow slightly bent: the median first-step joints of the
# published recordings (363 episodes), rounded to 0.01 rad, HipRoll upright.
HOME_POSE = np.array([1.56, -0.14, 1.23, 0.53, -0.04, 0.0])

# Hand points in the RWristYaw frame, from pepper.urdf (see module docstring).
HAND_POINT_R_HAND = np.array([0.025, 0.0, 0.0])  # RHand joint origin; fits the published data
HAND_POINT_R_WRIST = np.zeros(3)
HAND_POINT_R_GRIPPER = np.array([0.07, 0.0, -0.01802319018])  # ~ NAOqi's RArm effector
HAND_OFFSET = HAND_POINT_R_HAND


@dataclass(frozen=True)
class _Joint:
    xyz: tuple[float, float, float]  # origin relative to the parent joint frame
    rpy: tuple[float, float, float]
    axis: str  # "x" | "y" | "z"
    sign: float  # URDF axes are unit vectors along ±x, ±y, ±z


# Kinematic chain from base_footprint; None = held at 0 (not controlled here).
_CHAIN: tuple[tuple[str, _Joint], ...] = (
    ("KneePitch", _Joint((0.0, 0.0, 0.334), (0.0, 0.0, 0.0), "y", -1.0)),  # incl. Tibia
    ("HipPitch", _Joint((0.0, 0.0, 0.268), (0.0, 0.0, 0.0), "y", -1.0)),
    ("HipRoll", _Joint((-2e-05, 0.0, 0.079), (0.0, 0.0, 0.0), "x", -1.0)),
    ("RShoulderPitch", _Joint((-0.057, -0.14974, 0.22582), (0.0, 0.0, 0.0), "y", 1.0)),
    ("RShoulderRoll", _Joint((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "z", 1.0)),
    ("RElbowYaw", _Joint((0.1812, -0.015, 0.00013), (0.0, -0.157079, 0.0), "x", 1.0)),
    ("RElbowRoll", _Joint((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "z", 1.0)),
    ("RWristYaw", _Joint((0.15, 0.0, 0.0), (0.0, 0.0, 0.0), "x", 1.0)),
)


def clamp(q: Sequence[float] | np.ndarray) -> np.ndarray:
    """Joint vector (order JOINT_NAMES) clipped into the joint limits."""
    arr = np.asarray(q, dtype=np.float64)
    if arr.shape[-1] != N_JOINTS:
        raise ValueError(f"expected {N_JOINTS} joint values, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"non-finite joint value in {arr}")
    return np.clip(arr, LOWER, UPPER)


def _rot(axis: str, angle: np.ndarray) -> np.ndarray:
    """Batch of rotation matrices (..., 3, 3) about a principal axis."""
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(c), np.zeros_like(c)
    if axis == "x":
        rows = [[one, zero, zero], [zero, c, -s], [zero, s, c]]
    elif axis == "y":
        rows = [[c, zero, s], [zero, one, zero], [-s, zero, c]]
    else:
        rows = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def _rpy(rpy: tuple[float, float, float]) -> np.ndarray:
    r, p, y = (np.asarray(v, dtype=np.float64) for v in rpy)
    rot: np.ndarray = _rot("z", y) @ _rot("y", p) @ _rot("x", r)
    return rot


def forward_kinematics(
    q: Sequence[float] | np.ndarray, hand_offset: Sequence[float] | np.ndarray = HAND_OFFSET
) -> tuple[np.ndarray, np.ndarray]:
    """Hand position (..., 3) and hand-frame rotation (..., 3, 3) in base_footprint.

    ``q`` is (..., 6) in JOINT_NAMES order (not clamped: recorded joints are checked as they
    are). ``hand_offset`` is the hand point in the RWristYaw frame.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != N_JOINTS:
        raise ValueError(f"expected {N_JOINTS} joint values, got shape {q.shape}")
    batch = q.shape[:-1]
    rot = np.broadcast_to(np.eye(3), (*batch, 3, 3)).copy()
    pos = np.zeros((*batch, 3))
    for name, j in _CHAIN:
        pos = pos + rot @ np.asarray(j.xyz)
        if any(j.rpy):
            rot = rot @ _rpy(j.rpy)
        angle = q[..., JOINT_INDEX[name]] * j.sign if name in JOINT_INDEX else np.zeros(batch)
        rot = rot @ _rot(j.axis, angle)
    pos = pos + rot @ np.asarray(hand_offset, dtype=np.float64)
    return pos, rot


def rotation_to_wxyz(rot: np.ndarray) -> np.ndarray:
    """NAOqi (wx, wy, wz) of rotation matrices (..., 3, 3), R = Rz(wz) Ry(wy) Rx(wx)."""
    wx = np.arctan2(rot[..., 2, 1], rot[..., 2, 2])
    wy = np.arcsin(np.clip(-rot[..., 2, 0], -1.0, 1.0))
    wz = np.arctan2(rot[..., 1, 0], rot[..., 0, 0])
    return np.stack([wx, wy, wz], axis=-1)


def wxyz_to_rotation(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of NAOqi (wx, wy, wz) angles (..., 3)."""
    w = np.asarray(w, dtype=np.float64)
    rot: np.ndarray = _rot("z", w[..., 2]) @ _rot("y", w[..., 1]) @ _rot("x", w[..., 0])
    return rot


def hand_pose(
    q: Sequence[float] | np.ndarray, hand_offset: Sequence[float] | np.ndarray = HAND_OFFSET
) -> tuple[np.ndarray, np.ndarray]:
    """(position (...,3), orientation (wx, wy, wz) (...,3)) of the hand for joints q."""
    pos, rot = forward_kinematics(q, hand_offset)
    return pos, rotation_to_wxyz(rot)


@dataclass(frozen=True)
class FkErrors:
    """Per-step errors (metres) of FK against a recorded hand track."""

    height: np.ndarray  # |FK z - recorded z|
    horizontal: np.ndarray  # |FK xy displacement - recorded xy displacement (heading-corrected)|
    orientation: np.ndarray  # radians between FK and recorded hand frames (heading-corrected)


def episode_fk_errors(
    joints: np.ndarray,
    robot_hand: np.ndarray,
    robot_ori: np.ndarray,
    lag: int = 0,
    hand_offset: Sequence[float] | np.ndarray = HAND_OFFSET,
    heading: str = "fk",
) -> FkErrors:
    """Compare FK of a recorded joint track with the recorded hand track of one episode.

    Heights are compared directly (both are above the floor). The recorded x, y lie in a
    session-dependent odometry frame (DATA-FORMAT.md §3), so horizontal displacements from
    t=0 are compared after rotating the recorded ones by minus the session heading.
    ``heading="hand_yaw"`` takes the heading as the recorded hand yaw wz(t=0), as
    DATA-FORMAT.md §3 does. ``heading="fk"`` (default) subtracts the hand's own yaw in the
    robot frame at t=0, from FK: the recorded wz is heading + that yaw (about 0.1 rad at the
    home pose), so this is the exact correction when the model is right. ``lag`` pairs
    joints[t] with hand[t + lag] (the hand file may be read a step after the joints).
    """
    joints = np.asarray(joints, dtype=np.float64)
    hand = np.asarray(robot_hand, dtype=np.float64)
    if lag < 0:
        raise ValueError("lag must be >= 0")
    n = len(joints) - lag
    q, h = joints[:n], hand[lag : lag + n]
    pos, rot = forward_kinematics(q, hand_offset)
    ori = np.asarray(robot_ori, dtype=np.float64)[lag : lag + n]
    if heading == "hand_yaw":
        heading_angle = float(ori[0, 2])
    elif heading == "fk":
        heading_angle = float(ori[0, 2] - rotation_to_wxyz(rot[0])[2])
    else:
        raise ValueError(f"heading must be 'fk' or 'hand_yaw', not {heading!r}")
    c, s = np.cos(-heading_angle), np.sin(-heading_angle)
    d = h[:, :2] - h[0, :2]
    d_rec = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], axis=-1)
    d_fk = pos[:, :2] - pos[0, :2]
    # The FK frame has heading 0, so the recorded rotation is brought to it by Rz(-heading).
    rec = _rot("z", np.full(n, -heading_angle)) @ wxyz_to_rotation(ori)
    cos_angle = (np.einsum("nij,nij->n", rot, rec) - 1.0) / 2.0
    return FkErrors(
        height=np.abs(pos[:, 2] - h[:, 2]),
        horizontal=np.linalg.norm(d_fk - d_rec, axis=-1),
        orientation=np.arccos(np.clip(cos_angle, -1.0, 1.0)),
    )


def fk_check(
    dataset: Any,  # duck-typed: see below (the domain does not import app.services)
    lag: int = 0,
    exclude_flags: Iterable[str] = (),
    hand_offset: Sequence[float] | np.ndarray = HAND_OFFSET,
    heading: str = "fk",
) -> dict[str, Any]:
    """FK-vs-recording error statistics over every episode of a PublishedDataset.

    Returns a dict with the episode and step counts and, for ``height`` and
    ``horizontal`` errors (metres) and ``orientation`` errors (radians), the median, 95th
    and 99th percentile and maximum over all steps.
    Episodes carrying one of ``exclude_flags`` are skipped. ``dataset`` is anything with
    ``.episodes`` whose items have ``.arrays`` holding "joints", "robot_hand", "robot_ori".
    """
    skip = set(exclude_flags)
    parts: dict[str, list[np.ndarray]] = {"height": [], "horizontal": [], "orientation": []}
    episodes = [e for e in dataset.episodes if not skip.intersection(e.flags)]
    for ep in episodes:
        a = ep.arrays
        err = episode_fk_errors(
            a["joints"], a["robot_hand"], a["robot_ori"], lag, hand_offset, heading
        )
        for key, values in parts.items():
            values.append(getattr(err, key))
    if not episodes:
        raise ValueError("fk_check: no episodes to check")
    out: dict[str, Any] = {"episodes": len(episodes), "lag": lag, "heading": heading}
    for key, values in parts.items():
        v = np.concatenate(values)
        out[key] = {
            "median": float(np.median(v)),
            "p95": float(np.percentile(v, 95)),
            "p99": float(np.percentile(v, 99)),
            "max": float(v.max()),
        }
    out["steps"] = int(sum(len(h) for h in parts["height"]))
    return out
