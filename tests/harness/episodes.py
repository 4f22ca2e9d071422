"""Synthetic episodes in the published array layout, with known phase boundaries and speeds.

For unit tests that need an episode (or a planted hand path) but not the published data set in
../shared. The arrays are those of ``PublishedEpisode.arrays`` (app/services/published_reader.py,
DATA-FORMAT.md §1 and §3), 60 steps of 0.05 s by default:

* ``human_hand`` (T, 3): the human wrist in the robot base frame, at rest at ``REST``, reaching
  along ``TOWARD`` (out toward the robot and up) at a constant speed, holding still, and
  withdrawing back to rest at a constant speed;
* ``observation`` (T, 6): wrist then elbow in MediaPipe's world frame. The wrist is the inverse
  of the published mapping ``X = wrist_z + 0.75, Y = -wrist_x, Z = -wrist_y + 0.9``, so
  ``human_hand`` is exactly what the mapping gives; the elbow trails the wrist;
* ``joints`` (T, 6): the performer's joints, from ``pepper.HOME_POSE`` toward ``REACH_POSE`` and
  back along the same phase profile as the human, ``robot_delay`` steps later;
* ``robot_hand``, ``robot_ori`` (T, 3): the forward kinematics of ``joints``
  (``pepper.hand_pose``), in the robot's own frame (heading 0, as the near-origin sessions).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.domain.robots import pepper as kin

DT = 0.05  # s per step (DATA-FORMAT.md §2)
STEPS = 60
REST = np.array([0.55, 0.15, 0.85])  # human wrist at rest, robot base frame (m)
TOWARD = np.array([-1.0, 0.0, 0.35]) / np.linalg.norm([-1.0, 0.0, 0.35])  # out and up
HOLD_DIST = 0.3  # m from rest to the hold
# The performer's arm raised to the fist bump: its hand ~0.19 m forward and ~0.38 m up from home,
# like the published reach displacement (DATA-FORMAT.md §3), leaning 0.1 rad on HipRoll.
REACH_POSE = np.array([0.35, -0.25, 1.23, 0.9, -0.04, 0.1])
ELBOW_FROM_WRIST = np.array([0.02, -0.25, 0.05])  # MediaPipe frame, y down: the elbow above
ELBOW_FOLLOWS = 0.5  # the elbow moves half as far as the wrist


@dataclass
class Planted:
    """A hand path and the truth it was built from (steps of the recording)."""

    traj: np.ndarray  # (T, 3)
    reach: tuple[int, int]  # [start, end) in recording steps (may start < 0 / end > T)
    hold: tuple[int, int]
    withdraw: tuple[int, int]
    reach_speed: float  # m/step over the observed part
    withdraw_speed: float


def phase_profile(
    reach_start: int, reach_len: int, hold_len: int, withdraw_len: int, total: int
) -> np.ndarray:
    """Fraction (0..1) of the way from rest to the hold at each of ``total`` steps."""
    s = np.zeros(total)
    r0, r1 = reach_start, reach_start + reach_len
    h1 = r1 + hold_len
    w1 = h1 + withdraw_len
    s[r0 : r1 + 1] = np.linspace(0, 1, reach_len + 1)
    s[r1 : h1 + 1] = 1
    s[h1 : w1 + 1] = np.linspace(1, 0, withdraw_len + 1)
    return s


def planted(
    reach_start: int, reach_len: int, hold_len: int, withdraw_len: int, T: int = STEPS,
    rest: np.ndarray = REST, dist: float = HOLD_DIST, offset: int = 0,
) -> Planted:  # fmt: skip
    """Constant-speed reach and withdrawal along one line, a still hold, rest elsewhere.

    ``offset`` shifts the recording window: the recording shows steps offset..offset+T of the
    true movement, so a positive offset starts the recording mid-reach.
    """
    total = max(T + offset, reach_start + reach_len + hold_len + withdraw_len + 10)
    s = dist * phase_profile(reach_start, reach_len, hold_len, withdraw_len, total)
    traj = rest + s[:, None] * TOWARD
    window = traj[offset : offset + T]
    r1 = reach_start + reach_len
    h1 = r1 + hold_len

    def obs(a: int, b: int) -> tuple[int, int]:
        return a - offset, b - offset

    return Planted(
        window, obs(reach_start, r1), obs(r1, h1), obs(h1, h1 + withdraw_len),
        dist / reach_len, dist / withdraw_len,
    )  # fmt: skip


def observation_of(human_hand: np.ndarray) -> np.ndarray:
    """MediaPipe wrist and elbow (T, 6) whose published mapping is ``human_hand``."""
    h = np.asarray(human_hand, dtype=np.float64)
    wrist = np.stack([-h[:, 1], 0.9 - h[:, 2], h[:, 0] - 0.75], axis=1)
    elbow = ELBOW_FOLLOWS * wrist + (1 - ELBOW_FOLLOWS) * wrist[0] + ELBOW_FROM_WRIST
    return np.concatenate([wrist, elbow], axis=1)


def episode_arrays(
    human_hand: np.ndarray, joints: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """The five arrays of an episode with this human hand path and performer joints (default:
    the robot stays at home)."""
    h = np.asarray(human_hand, dtype=np.float64)
    q = np.tile(kin.HOME_POSE, (len(h), 1)) if joints is None else np.asarray(joints, float)
    pos, ori = kin.hand_pose(q)
    return {"observation": observation_of(h), "human_hand": h, "joints": q,
            "robot_hand": pos, "robot_ori": ori}  # fmt: skip


def make_episode(
    reach_steps: int = 6,
    hold_steps: int = 8,
    withdraw_steps: int | None = None,
    *,
    speed: float | None = None,
    reach_start: int = 6,
    robot_delay: int = 2,
    start_mid_reach: bool = False,
    noise: float = 0.0,
    seed: int = 0,
    steps: int = STEPS,
) -> dict[str, np.ndarray]:
    """One synthetic fist bump: ``observation``, ``human_hand``, ``joints``, ``robot_hand``,
    ``robot_ori``, each (steps, n) float64.

    The human reaches from step ``reach_start`` for ``reach_steps`` steps at ``speed`` m/s
    (default: whatever covers ``HOLD_DIST`` in that time), holds ``hold_steps`` steps and
    withdraws in ``withdraw_steps`` (default ``reach_steps``). The performer follows the same
    profile ``robot_delay`` steps later. ``start_mid_reach`` starts the recording half-way
    through the human reach (its onset is before step 0). ``noise`` is the standard deviation
    (m) of Gaussian tracking noise on the human wrist (and so on the observation), drawn from
    ``seed``; the robot's measured joints carry none.
    """
    withdraw_steps = reach_steps if withdraw_steps is None else withdraw_steps
    dist = HOLD_DIST if speed is None else speed * DT * reach_steps
    offset = reach_start + reach_steps // 2 if start_mid_reach else 0
    human = planted(reach_start, reach_steps, hold_steps, withdraw_steps, steps, REST, dist, offset)
    total = offset + steps + robot_delay + reach_steps + hold_steps + withdraw_steps
    s = phase_profile(reach_start + robot_delay, reach_steps, hold_steps, withdraw_steps, total)
    s = s[offset : offset + steps]
    joints = kin.HOME_POSE + s[:, None] * (REACH_POSE - kin.HOME_POSE)
    hand = human.traj.copy()
    if noise > 0:
        hand += np.random.default_rng(seed).normal(0.0, noise, hand.shape)
    return episode_arrays(hand, joints)
