"""The fist-bump greeting with Pepper: the framework's built-in task (FRAMEWORK.md).

Layout. The state pose P_t is the subject's right wrist then right elbow (MediaPipe world
landmarks, ``observation``); w = 10 poses give the 60-D state. The action is Pepper's six joints
in the published column order. Joint limits and velocity limits are those of the Pepper URDF in
ros-naoqi ``pepper_description`` (``pepper1.0`` generated from Aldebaran's model; they equal the
degree table of the Aldebaran Pepper joint documentation: +-119.5 deg shoulder pitch and elbow yaw,
-89.5..-0.5 deg shoulder roll, 0.5..89.5 deg elbow roll, +-104.5 deg wrist yaw, +-29.5 deg hip roll).
The brief's 1.5620 rad for 89.5 deg is a rounding of 1.56207; the URDF value is kept.

Time. T = 60 steps of a nominal 0.05 s (DATA-FORMAT.md §2: the true period is unknown and probably
longer), so every duration is in nominal seconds (steps x 0.05) and every speed in nominal m/s.

Feature choices (all in :class:`FistBumpParams`):

* Phases come from :mod:`app.domain.segmentation`, the human hand from ``human_hand`` (robot base
  frame, Z = height), the robot hand from ``robot_hand``.
* HBF-1/HBF-4 and RBF-2 are path length / time over the phase, on the smoothed trajectory (raw
  MediaPipe jitter would add path length that the hand never travelled), counting only steps
  that move more than the hand's ``jitter_floor`` (the mean speed while moving). A phase that
  began before the recording (or ends after it) is measured over its observed part and kept,
  flagged ``censored`` ("start" / "end"); a phase not in the recording at all (already holding
  at step 0, still holding at the end) gives None with the reason.
* HBF-2 with a hold censored at either end is the observed hold, a lower bound.
* HBF-3 and RBF-5 average over the hold steps the recording shows, also when the hold began before
  step 0 or lasts past the end: a level, unlike a duration, is not biased by censoring.
* Delays (RBF-1, RBF-6) need both onsets. When the human's reach began before the recording (or
  the robot has not withdrawn by the last step) the delay is a lower bound (``bound="lower"``);
  a robot reach under way at step 0 makes RBF-1 an upper bound.
* ``censored="bound"`` (default) keeps censored and bounded values; ``"undefined"`` drops them.
* RBF-3 is the distance between where the human fist is held (the mean of ``human_hand`` over the
  human's hold; that frame assumes the subject's hip 0.75 m in front of the robot and 0.9 m high,
  never measured) and where the robot fist is held (the mean over the robot's hold, rotated into
  the base frame by the session heading, :func:`robot_hand_in_base_frame`, anchored at the median
  home position of the near-origin sessions). The two holds need not overlap in time: in 4 of the
  16 Wizard-of-Oz runs the human starts to withdraw as the robot's fist arrives, which is a matter
  of timing (RBF-1, RBF-6), not of position. The distance is approximate in absolute terms, with
  errors of several cm common to both runs of a subject; within-subject differences (the
  manipulation check) are what it supports.
* RBF-4 is the mean absolute deviation of HipRoll from its *episode mean* (``hip_reference``):
  the first value is a single reading that depends on where the last episode left the hip, while
  the mean does not depend on the start.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from app.domain.robots import pepper
from app.domain.segmentation import (
    HUMAN_HAND_PARAMS,
    NEVER_WITHDRAWS,
    ROBOT_HAND_PARAMS,
    Segmentation,
    SegmentationParams,
    path_speed,
    robot_hand_in_base_frame,
    segment,
)
from app.domain.tasks.base import Arrays, FeatureDef, FeatureValue, JointSpec, Task

# The one statement of the task's episode length and nominal step period: the controller, the
# study configuration, the importer and the analyses read them as FISTBUMP.steps / .step_period.
STEP_PERIOD = 0.05
STEPS = 60
SPEED_UNIT = f"m/s (nominal, 1 step = {STEP_PERIOD} s)"
TIME_UNIT = f"s (nominal, 1 step = {STEP_PERIOD} s)"
HIPROLL, RWRISTYAW = pepper.HIP_ROLL, pepper.R_WRIST_YAW  # columns of ``joints``


@dataclass(frozen=True)
class FistBumpParams:
    human: SegmentationParams = HUMAN_HAND_PARAMS
    robot: SegmentationParams = ROBOT_HAND_PARAMS
    step_period: float = STEP_PERIOD
    # What a value whose phase the recording only partly shows becomes: "bound" keeps it (a
    # velocity over the observed part, flagged; a duration or delay as a lower or upper bound),
    # "undefined" drops it.
    censored: str = "bound"
    hip_reference: str = "mean"  # "mean" | "first": RBF-4 deviation from what
    anchor: tuple[float, float, float] = (0.016, -0.156, 0.59)  # robot home in the base frame

    def __post_init__(self) -> None:
        if self.censored not in ("undefined", "bound"):
            raise ValueError("censored must be 'undefined' or 'bound'")
        if self.hip_reference not in ("mean", "first"):
            raise ValueError("hip_reference must be 'mean' or 'first'")

    def to_dict(self) -> dict[str, Any]:
        return {
            "human": self.human.to_dict(),
            "robot": self.robot.to_dict(),
            "step_period": self.step_period,
            "censored": self.censored,
            "hip_reference": self.hip_reference,
            "anchor": list(self.anchor),
        }


def _params(params: FistBumpParams | None) -> FistBumpParams:
    return FistBumpParams() if params is None else params


def human_segmentation(arrays: Arrays, params: FistBumpParams | None = None) -> Segmentation:
    return segment(arrays["human_hand"], _params(params).human)


def robot_segmentation(arrays: Arrays, params: FistBumpParams | None = None) -> Segmentation:
    return segment(arrays["robot_hand"], _params(params).robot)


def _why(seg: Segmentation, hand: str, needs: str) -> str:
    return f"{hand} hand: {seg.status} ({needs} not observed)"


def _absent(seg: Segmentation, hand: str, unit: str) -> FeatureValue | None:
    """Undefined when the recording holds no hold phase at all (no excursion, or one that never
    stops): every fist-bump phase is placed around the hold."""
    if not seg.has_hold:
        return FeatureValue(None, unit, f"{hand} hand: {seg.status} (no hold in the recording)")
    return None


def _phase_speed(
    seg: Segmentation,
    start: int,
    end: int,
    hand: str,
    dt: float,
    censored: str | None,
    p: FistBumpParams,
) -> FeatureValue:
    if end <= start:
        # The hand crossed the away threshold without one step above still_speed.
        return FeatureValue(
            None, SPEED_UNIT, f"{hand} hand: phase [{start}, {end}) has no moving step"
        )
    if censored and p.censored == "undefined":
        return FeatureValue(
            None, SPEED_UNIT, f"{hand} hand: phase censored at the {censored} (censored=undefined)"
        )
    reason = (
        f"measured over the observed part only: the phase is censored at the {censored}"
        if censored
        else None
    )
    return FeatureValue(
        path_speed(seg.smoothed, start, end, dt, seg.params.jitter_floor),
        SPEED_UNIT,
        reason,
        None,
        censored,
    )


def _reach_speed(seg: Segmentation, hand: str, p: FistBumpParams) -> FeatureValue:
    absent = _absent(seg, hand, SPEED_UNIT)
    if absent:
        return absent
    if seg.hold_start is None:
        return FeatureValue(
            None, SPEED_UNIT, f"{hand} hand: already holding at step 0 (no reach in the recording)"
        )
    start = seg.reach_start if seg.reach_start is not None else 0
    return _phase_speed(
        seg, start, seg.hold_start, hand, p.step_period,
        "start" if seg.reach_censored else None, p,
    )  # fmt: skip


def _withdraw_speed(seg: Segmentation, hand: str, p: FistBumpParams) -> FeatureValue:
    absent = _absent(seg, hand, SPEED_UNIT)
    if absent:
        return absent
    T = len(seg.labels)
    if seg.hold_end is None:
        return FeatureValue(
            None, SPEED_UNIT,
            f"{hand} hand: still holding at the last step (no withdrawal in the recording)",
        )  # fmt: skip
    end = seg.withdraw_end if seg.withdraw_end is not None else T
    return _phase_speed(
        seg, seg.hold_end, end, hand, p.step_period, "end" if seg.withdraw_censored else None, p
    )


# -- HBFs -------------------------------------------------------------------------------------


def hbf1_reach_velocity(arrays: Arrays, params: FistBumpParams | None = None) -> FeatureValue:
    p = _params(params)
    return _reach_speed(human_segmentation(arrays, p), "human", p)


def hbf2_hold_duration(arrays: Arrays, params: FistBumpParams | None = None) -> FeatureValue:
    p = _params(params)
    s = human_segmentation(arrays, p)
    absent = _absent(s, "human", TIME_UNIT)
    if absent:
        return absent
    if s.hold_start is None or s.hold_end is None:
        if p.censored == "undefined":
            return FeatureValue(None, TIME_UNIT, _why(s, "human", "hold start and end"))
        where = " and ".join(
            w
            for w, missing in (
                ("before step 0", s.hold_start is None),
                ("past the end", s.hold_end is None),
            )
            if missing
        )
        return FeatureValue(
            len(s.hold_steps()) * p.step_period, TIME_UNIT,
            f"the hold goes on {where}: lower bound (the observed hold)", bound="lower",
        )  # fmt: skip
    return FeatureValue((s.hold_end - s.hold_start) * p.step_period, TIME_UNIT)


def hbf3_bump_height(arrays: Arrays, params: FistBumpParams | None = None) -> FeatureValue:
    s = human_segmentation(arrays, _params(params))
    steps = s.hold_steps()
    if len(steps) == 0:
        return FeatureValue(None, "m", _why(s, "human", "hold"))
    return FeatureValue(float(s.smoothed[steps, 2].mean()), "m")


def hbf4_withdraw_velocity(arrays: Arrays, params: FistBumpParams | None = None) -> FeatureValue:
    p = _params(params)
    return _withdraw_speed(human_segmentation(arrays, p), "human", p)


# -- RBFs -------------------------------------------------------------------------------------


def rbf1_reach_delay(arrays: Arrays, params: FistBumpParams | None = None) -> FeatureValue:
    p = _params(params)
    h, r = human_segmentation(arrays, p), robot_segmentation(arrays, p)
    if r.reach_start is None:
        return FeatureValue(None, TIME_UNIT, _why(r, "robot", "reach start"))
    if not h.has_hold:
        return FeatureValue(None, TIME_UNIT, _why(h, "human", "reach"))
    if r.reach_censored and r.reach_start == 0:
        # The robot moved at step 0: its onset is at or before step 0.
        if h.reach_censored:
            return FeatureValue(None, TIME_UNIT, "both reaches began before step 0")
        if p.censored == "undefined":
            return FeatureValue(None, TIME_UNIT, "robot reach began before step 0")
        # The human reach is observed here (not censored, a hold follows): it has a start.
        return FeatureValue(
            -cast(int, h.reach_start) * p.step_period, TIME_UNIT,
            "robot reach began before step 0: upper bound (robot onset taken as step 0)",
            bound="upper",
        )  # fmt: skip
    if h.reach_censored:
        if p.censored == "bound":
            onset = h.reach_start or 0
            return FeatureValue(
                (r.reach_start - onset) * p.step_period, TIME_UNIT,
                "human reach began before step 0: lower bound (human onset taken as step 0)",
                bound="lower",
            )  # fmt: skip
        return FeatureValue(None, TIME_UNIT, _why(h, "human", "reach start"))
    return FeatureValue((r.reach_start - cast(int, h.reach_start)) * p.step_period, TIME_UNIT)


def rbf2_reach_velocity(arrays: Arrays, params: FistBumpParams | None = None) -> FeatureValue:
    p = _params(params)
    return _reach_speed(robot_segmentation(arrays, p), "robot", p)


def robot_hand_base(arrays: Arrays, params: FistBumpParams | None = None) -> np.ndarray:
    """The robot hand in the robot base frame, home taken at the end the segmentation used."""
    p = _params(params)
    r = robot_segmentation(arrays, p)
    home = 0 if r.rest_end == "start" else len(arrays["robot_hand"]) - 1
    return robot_hand_in_base_frame(arrays["robot_hand"], arrays["robot_ori"], p.anchor, home)


def rbf3_position_offset(arrays: Arrays, params: FistBumpParams | None = None) -> FeatureValue:
    p = _params(params)
    h, r = human_segmentation(arrays, p), robot_segmentation(arrays, p)
    if not h.has_hold:
        return FeatureValue(None, "m", _why(h, "human", "hold"))
    if not r.has_hold:
        return FeatureValue(None, "m", _why(r, "robot", "hold"))
    # Where each fist was held for the bump: the mean position over its own hold. The two holds
    # need not overlap in time (the human often starts to withdraw as the robot's fist arrives);
    # when they do not meet at the same step, that is a timing matter (RBF-1, RBF-6), not an
    # offset of the positions.
    robot = robot_hand_base(arrays, p)[r.hold_steps()].mean(axis=0)
    human = np.asarray(arrays["human_hand"], dtype=np.float64)[h.hold_steps()].mean(axis=0)
    return FeatureValue(float(np.linalg.norm(human - robot)), "m")


def rbf4_torso_movement(arrays: Arrays, params: FistBumpParams | None = None) -> FeatureValue:
    p = _params(params)
    hip = np.asarray(arrays["joints"], dtype=np.float64)[:, HIPROLL]
    ref = hip.mean() if p.hip_reference == "mean" else hip[0]
    return FeatureValue(float(np.abs(hip - ref).mean()), "rad")


def rbf5_fist_orientation(arrays: Arrays, params: FistBumpParams | None = None) -> FeatureValue:
    r = robot_segmentation(arrays, _params(params))
    steps = r.hold_steps()
    if len(steps) == 0:
        return FeatureValue(None, "rad", _why(r, "robot", "hold"))
    return FeatureValue(float(np.asarray(arrays["joints"])[steps, RWRISTYAW].mean()), "rad")


def rbf6_withdraw_delay(arrays: Arrays, params: FistBumpParams | None = None) -> FeatureValue:
    p = _params(params)
    h, r = human_segmentation(arrays, p), robot_segmentation(arrays, p)
    if h.hold_end is None:
        return FeatureValue(None, TIME_UNIT, _why(h, "human", "withdraw start"))
    if r.hold_end is None:
        if p.censored == "bound" and r.has_hold and NEVER_WITHDRAWS in r.issues:
            steps = len(arrays["robot_hand"]) - h.hold_end
            return FeatureValue(
                steps * p.step_period, TIME_UNIT,
                "robot still holding at the last step: lower bound", bound="lower",
            )  # fmt: skip
        return FeatureValue(None, TIME_UNIT, _why(r, "robot", "withdraw start"))
    return FeatureValue((r.hold_end - h.hold_end) * p.step_period, TIME_UNIT)


HBFS = (
    FeatureDef(
        "HBF-1", "HBF", "average hand-reaching velocity",
        "mean speed of the human hand from the start of the reach until it stops to wait for the "
        "bump (path length of the smoothed wrist over [reach_start, hold_start) / its duration)",
        SPEED_UNIT, hbf1_reach_velocity,
        guidance="This time, reach your fist out toward the robot clearly faster or slower "
        "than you did before.",
    ),
    FeatureDef(
        "HBF-2", "HBF", "fist-holding duration",
        "time from the fist held still for the bump until the withdrawal starts "
        "(hold_end - hold_start)",
        TIME_UNIT, hbf2_hold_duration,
        guidance="This time, hold your fist still in front of the robot clearly longer or "
        "shorter than you did before.",
    ),
    FeatureDef(
        "HBF-3", "HBF", "fist-bumping height",
        "mean height Z of the fist (human_hand, robot base frame) over the hold steps",
        "m", hbf3_bump_height,
        guidance="This time, offer your fist clearly higher or lower than you did before.",
    ),
    FeatureDef(
        "HBF-4", "HBF", "average hand-withdrawing velocity",
        "mean speed of the hand from the start of the withdrawal until it rests at the side of "
        "the body (path length over [hold_end, withdraw_end) / its duration)",
        SPEED_UNIT, hbf4_withdraw_velocity,
        guidance="This time, after the bump, bring your hand back to your side clearly faster "
        "or slower than you did before.",
    ),
)  # fmt: skip

RBFS = (
    FeatureDef(
        "RBF-1", "RBF", "robot hand-reaching delay",
        "time from the human starting to reach to the robot starting to reach "
        "(robot reach_start - human reach_start)",
        TIME_UNIT, rbf1_reach_delay, expected_direction=+1,
        diversion="delay the puppet's reach (performer frozen ~10 steps once its hand moved 2 cm)",
    ),
    FeatureDef(
        "RBF-2", "RBF", "robot hand-reaching velocity",
        "mean speed of the robot hand while it reaches toward the fist "
        "(path length over the robot's [reach_start, hold_start) / its duration)",
        SPEED_UNIT, rbf2_reach_velocity, expected_direction=-1,
        diversion="slow the puppet's reach (speed fraction 0.05 until the withdrawal)",
    ),
    FeatureDef(
        "RBF-3", "RBF", "bumping position offset",
        "mean distance between the human fist and the robot fist (heading-corrected base frame) "
        "over the steps where both hold",
        "m", rbf3_position_offset, expected_direction=+1,
        diversion="offset the puppet's bump position (RShoulderPitch -0.4, RElbowRoll +0.25 rad)",
    ),
    FeatureDef(
        "RBF-4", "RBF", "robot torso movement",
        "mean absolute deviation of HipRoll from its episode mean over the episode",
        "rad", rbf4_torso_movement, expected_direction=0,
        diversion="add or suppress hip motion (the published code does not show which; the "
        "published data show less hip motion in the diverted runs)",
    ),
    FeatureDef(
        "RBF-5", "RBF", "bumping fist orientation",
        "mean RWristYaw (rotation about the forearm axis) over the robot's hold steps",
        "rad", rbf5_fist_orientation, expected_direction=+1,
        diversion="rotate the puppet's wrist (RWristYaw forced to 45 deg while reaching)",
    ),
    FeatureDef(
        "RBF-6", "RBF", "robot hand-withdrawing delay",
        "time from the human starting to withdraw to the robot starting to withdraw "
        "(robot hold_end - human hold_end)",
        TIME_UNIT, rbf6_withdraw_delay, expected_direction=+1,
        diversion="delay the puppet's withdrawal (performer frozen 20 steps after 3 still steps)",
    ),
)  # fmt: skip

# Pepper's right arm and hip, from the one robot model (limits and speeds of its URDF).
JOINTS = tuple(
    JointSpec(n, pepper.JOINT_LIMITS[n][0], pepper.JOINT_LIMITS[n][1], pepper.MAX_SPEED[n])
    for n in pepper.JOINT_NAMES
)

FISTBUMP = Task(
    name="fistbump",
    title="Fist-bump greeting with Pepper",
    observation_columns=("wrist_x", "wrist_y", "wrist_z", "elbow_x", "elbow_y", "elbow_z"),
    window=10,
    joints=JOINTS,
    steps=STEPS,
    step_period=STEP_PERIOD,
    hbfs=HBFS,
    rbfs=RBFS,
    default_params=FistBumpParams(),
    description="The human reaches out a fist first; the robot answers with its right fist, "
    "holds for the bump and both withdraw.",
    sources=(
        "FRAMEWORK.md (features, T, w)",
        "DATA-FORMAT.md §2-§4 (columns, step period, diversions)",
        "ros-naoqi pepper_description URDF / Aldebaran Pepper joint documentation (joint limits)",
    ),
)
