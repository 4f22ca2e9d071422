"""A second task needs no edit outside its own module: a high-five with Pepper, declared here.

The task below is everything another lab would write (FRAMEWORK.md: "add a task ... without
touching the core"): its layout, timing, joints and its own HBFs and RBF, registered at run time.
Its episode length, step period and window differ from the fist-bump's on purpose, so anything
that still leaned on the fist-bump's numbers would show. A planted interaction is then run
through the control loop with the simulated Pepper (performer and puppet), the recording is
segmented and its features extracted, and they must come out as planted; a BC policy is laid out
from the task and trained on the recording.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from app.bc import PolicyConfig, TrainConfig, build_dataset, task_joint_limits, train_policies
from app.controller.loop import ControlLoop, LoopConfig, ReplayPoseInput, ReplayWizard
from app.controller.modes import FollowMode
from app.controller.robot import FakeClock
from app.controller.sim_pepper import SimulatedPepper
from app.domain.features import compute_hbfs, compute_rbfs
from app.domain.robots import pepper
from app.domain.segmentation import Segmentation, SegmentationParams, path_speed, segment
from app.domain.tasks import (
    FeatureDef,
    FeatureValue,
    JointSpec,
    Task,
    get_task,
    list_tasks,
    register_task,
    unregister_task,
)
from app.domain.tasks.base import Arrays

# -- the task module another lab would write ------------------------------------------------

STEPS, STEP_PERIOD, WINDOW = 40, 0.1, 5
UP = (0.0, 0.0, 1.0)  # a high five is offered upwards


@dataclass(frozen=True)
class HighFiveParams:
    human: SegmentationParams = field(
        default_factory=lambda: SegmentationParams(
            still_measure="radial", min_hold_steps=1, hold_near_peak=0.08,
            rest_from="start", approach_direction=UP,
        )
    )  # fmt: skip
    robot: SegmentationParams = field(
        default_factory=lambda: SegmentationParams(
            smooth_method="none", still_measure="radial", still_speed=0.01, jitter_floor=0.0025,
            away_threshold=0.15, min_hold_steps=1, hold_near_peak=0.02, rest_from="start",
            rest_steps=1, approach_direction=UP,
        )
    )  # fmt: skip
    step_period: float = STEP_PERIOD

    def to_dict(self) -> dict[str, Any]:
        return {"human": self.human.to_dict(), "robot": self.robot.to_dict(),
                "step_period": self.step_period}  # fmt: skip


def _human(arrays: Arrays, p: HighFiveParams) -> Segmentation:
    return segment(arrays["human_hand"], p.human)


def palm_height(arrays: Arrays, p: HighFiveParams) -> FeatureValue:
    s = _human(arrays, p)
    steps = s.hold_steps()
    if len(steps) == 0:
        return FeatureValue(None, "m", f"human hand: {s.status}")
    return FeatureValue(float(s.smoothed[steps, 2].mean()), "m")


def reach_velocity(arrays: Arrays, p: HighFiveParams) -> FeatureValue:
    s = _human(arrays, p)
    if s.reach_start is None or s.hold_start is None:
        return FeatureValue(None, "m/s", f"human hand: {s.status}")
    v = path_speed(s.smoothed, s.reach_start, s.hold_start, p.step_period, p.human.jitter_floor)
    return FeatureValue(v, "m/s")


def robot_contact_height(arrays: Arrays, p: HighFiveParams) -> FeatureValue:
    s = segment(arrays["robot_hand"], p.robot)
    steps = s.hold_steps()
    if len(steps) == 0:
        return FeatureValue(None, "m", f"robot hand: {s.status}")
    return FeatureValue(float(np.asarray(arrays["robot_hand"])[steps, 2].mean()), "m")


# Pepper's arm and hip from the one robot model; the task keeps the torso nearly still, so its
# policy's HipRoll range is narrower than the robot's.
HIGHFIVE_JOINTS = tuple(
    JointSpec(n, *((-0.1, 0.1) if n == "HipRoll" else pepper.JOINT_LIMITS[n]), pepper.MAX_SPEED[n])
    for n in pepper.JOINT_NAMES
)

HIGHFIVE = Task(
    name="highfive",
    title="High five with Pepper (test only)",
    observation_columns=("wrist_x", "wrist_y", "wrist_z", "elbow_x", "elbow_y", "elbow_z"),
    window=WINDOW,
    joints=HIGHFIVE_JOINTS,
    steps=STEPS,
    step_period=STEP_PERIOD,
    hbfs=(
        FeatureDef("HBF-1", "HBF", "palm raise height", "mean palm height over the hold", "m",
                   palm_height, guidance="raise your palm higher or lower"),
        FeatureDef("HBF-2", "HBF", "reach velocity", "mean speed from reach start to hold", "m/s",
                   reach_velocity, guidance="reach up faster or slower"),
    ),
    rbfs=(
        FeatureDef("RBF-1", "RBF", "robot hand height at contact",
                   "mean robot hand height over the robot's hold", "m", robot_contact_height,
                   expected_direction=-1),
    ),
    default_params=HighFiveParams(),
)  # fmt: skip


@pytest.fixture
def highfive() -> Iterator[Task]:
    register_task(HIGHFIVE)
    try:
        yield get_task("highfive")
    finally:
        unregister_task("highfive")
    assert "highfive" not in list_tasks()


# -- a planted interaction ------------------------------------------------------------------

REST = np.array([0.45, -0.15, 0.85])  # human hand, robot base frame
PEAK = np.array([0.30, -0.15, 1.40])
REACH, HOLD, WITHDRAW = (6, 14), (14, 26), (26, 32)  # [start, end) steps
RAISED = np.array([-0.9, -0.25, 1.2, 0.3, -0.04, 0.0])  # the robot's palm up


def planted_human_hand() -> np.ndarray:
    s = np.zeros(STEPS)
    (r0, r1), (w0, w1) = REACH, WITHDRAW
    s[r0 : r1 + 1] = np.linspace(0.0, 1.0, r1 - r0 + 1)
    s[r1:w0] = 1.0
    s[w0 : w1 + 1] = np.linspace(1.0, 0.0, w1 - w0 + 1)
    hand: np.ndarray = REST + s[:, None] * (PEAK - REST)
    return hand


def observation_of(hand: np.ndarray) -> np.ndarray:
    """MediaPipe world rows whose wrist the loop maps back to ``hand`` (DATA-FORMAT.md §3)."""
    wrist = np.stack([-hand[:, 1], 0.9 - hand[:, 2], hand[:, 0] - 0.75], axis=1)
    return np.concatenate([wrist, wrist + np.array([0.05, 0.25, 0.05])], axis=1)


def planted_performer() -> np.ndarray:
    s = np.zeros(STEPS)
    s[10:19] = np.linspace(0.0, 1.0, 9)
    s[18:30] = 1.0
    s[29:36] = np.linspace(1.0, 0.0, 7)
    joints: np.ndarray = pepper.HOME_POSE + s[:, None] * (RAISED - pepper.HOME_POSE)
    return joints


def run_planted(task: Task) -> dict[str, np.ndarray]:
    clock = FakeClock()
    puppet, performer = SimulatedPepper(clock), SimulatedPepper(clock)
    puppet.connect()
    performer.connect()
    loop = ControlLoop(
        puppet,
        ReplayPoseInput(observation_of(planted_human_hand()), task.step_period),
        ReplayWizard(performer, planted_performer(), task.step_period),
        clock,
        LoopConfig(steps=task.steps, step_period=task.step_period),
    )
    rows: list[dict[str, Any]] = []
    result = loop.run_episode(FollowMode("wizard_of_oz"), rows.append)
    assert result.steps == task.steps and result.late_steps == 0 and result.no_pose_steps == 0
    assert clock.now() == pytest.approx((task.steps - 1) * task.step_period)
    keys = ("observation", "human_hand", "joints", "robot_hand", "robot_ori")
    return {k: np.array([r[k] for r in rows], dtype=np.float64) for k in keys}


def test_the_task_registers_and_declares_its_own_layout(highfive: Task) -> None:
    assert highfive is HIGHFIVE and "fistbump" in list_tasks()
    assert highfive.state_dim == WINDOW * 6 and highfive.action_dim == pepper.N_JOINTS
    d = highfive.describe()
    assert d["steps"] == STEPS and d["step_period"] == STEP_PERIOD
    assert [f["id"] for f in d["hbfs"]] == ["HBF-1", "HBF-2"]


def test_a_planted_high_five_comes_out_as_planted(highfive: Task) -> None:
    arrays = run_planted(highfive)
    assert arrays["observation"].shape == (STEPS, 6)
    np.testing.assert_allclose(arrays["human_hand"], planted_human_hand(), atol=1e-12)

    human = segment(arrays["human_hand"], HighFiveParams().human)
    assert human.status == "ok"
    # Boundaries within one step: the speed at a corner is a central difference.
    found = (human.reach_start, human.hold_start, human.hold_end, human.withdraw_end)
    planted = (REACH[0], HOLD[0], HOLD[1], WITHDRAW[1])
    assert all(b is not None and abs(b - p) <= 1 for b, p in zip(found, planted, strict=True))

    hbfs = compute_hbfs("highfive", arrays)
    assert hbfs["HBF-1"].status == "ok" and hbfs["HBF-1"].value == pytest.approx(PEAK[2])
    planted_speed = np.linalg.norm(PEAK - REST) / (REACH[1] - REACH[0]) / STEP_PERIOD
    assert hbfs["HBF-2"].value == pytest.approx(planted_speed, rel=1e-9)

    # The puppet follows the performer within the joint speed limits and holds the raised pose.
    raised_hand, _ = pepper.forward_kinematics(RAISED)
    robot = segment(arrays["robot_hand"], HighFiveParams().robot)
    assert robot.status == "ok" and len(robot.hold_steps()) >= 8
    held = arrays["joints"][robot.hold_steps()]
    np.testing.assert_allclose(held, np.tile(RAISED, (len(held), 1)), atol=1e-12)
    rbfs = compute_rbfs("highfive", arrays)
    assert rbfs["RBF-1"].value == pytest.approx(raised_hand[2], abs=1e-9)


def test_a_policy_is_laid_out_from_the_task(highfive: Task) -> None:
    arrays = run_planted(highfive)
    config = PolicyConfig.for_task(highfive, hidden=(16,))
    assert config.obs_dim == WINDOW * 6 and config.joint_limits == task_joint_limits(highfive)
    assert config.joint_limits[pepper.HIP_ROLL] == (-0.1, 0.1)
    ds = build_dataset([arrays], window=highfive.window)
    (trained,) = train_policies([ds], [0], TrainConfig(epochs=2, policy=config))
    window = trained.policy.state_window()
    assert window.window == WINDOW and window.pose_dim == 6
    state = None
    for row in arrays["observation"]:
        state = window.push(row)
    assert state is not None
    action = trained.policy.act(state)
    lo, hi = np.array(config.joint_limits).T
    assert action.shape == (pepper.N_JOINTS,) and np.all((action >= lo) & (action <= hi))
