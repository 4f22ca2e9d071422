"""Screening a policy in the simulator: a recorded human pose stream replayed through the live
control loop, with the simulated Pepper as the puppet.

Nothing here re-implements the loop: :func:`replay_policy` builds the same ``ControlLoop``,
``PolicyMode``, clamps and speed limits the controller process runs (``app.controller.service``),
on a ``FakeClock`` whose sleeps advance it, so a stream of T poses costs T loop steps of CPU and
no wall-clock time. A policy's state is the human's pose history alone (FRAMEWORK.md), so the
robot trajectory it would have produced for that person follows from the stream; what a replay
cannot show is how the person would have reacted to that robot.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from app.controller.loop import ControlLoop, EpisodeResult, LoopConfig, ReplayPoseInput
from app.controller.modes import PolicyMode
from app.controller.robot import FakeClock
from app.controller.sim_pepper import SimulatedPepper
from app.domain.robots import pepper as kin
from app.domain.tasks import FISTBUMP

# The arrays of a screened episode, as the recorder stores them (``timings`` are left out: on a
# FakeClock they measure this process's CPU, not a robot's loop).
RUN_ARRAYS = ("observation", "human_hand", "command", "joints", "robot_hand", "robot_ori")


@dataclass
class ScreenedRun:
    """One replayed stream: the step rows (as the live loop's sink gets them) and the result."""

    rows: list[dict[str, Any]]
    result: EpisodeResult

    def arrays(self) -> dict[str, np.ndarray | None]:
        """(T, dim) float64 per step array; None where some step has none (no pose)."""
        out: dict[str, np.ndarray | None] = {}
        for key in RUN_ARRAYS:
            vals = [r[key] for r in self.rows]
            out[key] = None if any(v is None for v in vals) else np.asarray(vals, np.float64)
        out["t"] = np.arange(len(self.rows), dtype=np.float64)
        return out


def replay_policy(
    policy: Any,
    observation: np.ndarray,
    step_period: float = FISTBUMP.step_period,
    model_id: int | None = None,
    config: LoopConfig | None = None,
    tracking_speed: float = 1.0,
) -> ScreenedRun:
    """Run ``policy`` (a LoadedPolicy) over one recorded (T, 6) pose stream, one pose per period.

    The puppet starts at the rest pose, as a live episode does after ``go_home``; the loop's
    defaults (watchdog, speed limit fraction 1, speed fraction 1) are the controller's.
    ``tracking_speed``: the fraction of its joint speed limits at which the simulated arm
    follows its commands (1: the controller's own robot; below 1: a robot that tracked more
    slowly, as fitted to recorded runs by :func:`app.services.screening.calibrate_tracking`).
    """
    if not 0.0 < tracking_speed <= 1.0:
        raise ValueError(f"tracking_speed must be in (0, 1], got {tracking_speed}")
    obs = np.asarray(observation, dtype=np.float64)
    clock = FakeClock()
    # At the rest pose, as after go_home.
    puppet = SimulatedPepper(clock=clock, max_speed=kin.SPEED * float(tracking_speed))
    puppet.connect()
    cfg = config or LoopConfig(steps=max(1, len(obs)), step_period=step_period)
    pose = ReplayPoseInput(obs, step_period)
    loop = ControlLoop(puppet, pose, None, clock, cfg)
    rows: list[dict[str, Any]] = []
    try:
        result = loop.run_episode(PolicyMode(policy, model_id), rows.append, steps=len(obs))
    finally:
        puppet.disconnect()
    return ScreenedRun(rows, result)


def track_commands(
    commands: np.ndarray,
    first_joints: np.ndarray,
    step_period: float = FISTBUMP.step_period,
    tracking_speed: float = 1.0,
    timestamps: np.ndarray | None = None,
) -> np.ndarray:
    """The joints the simulated arm would have measured for a recorded command sequence.

    As the live loop records a step: the joints are read right after that step's command was
    sent, so row t shows the arm moved by the commands before it. The arm starts at the
    recorded first joints; time advances by the recorded timestamps' differences (else one
    ``step_period`` per step). Fitting ``tracking_speed`` to a real robot's recording this way
    needs no policy: the commands it was sent are in the recording.
    """
    if not 0.0 < tracking_speed <= 1.0:
        raise ValueError(f"tracking_speed must be in (0, 1], got {tracking_speed}")
    cmd = np.asarray(commands, dtype=np.float64)
    clock = FakeClock()
    arm = SimulatedPepper(
        clock=clock, initial_joints=first_joints, max_speed=kin.SPEED * float(tracking_speed)
    )
    arm.connect()
    dts = (
        np.diff(np.asarray(timestamps, dtype=np.float64))
        if timestamps is not None and len(timestamps) == len(cmd)
        else np.full(max(len(cmd) - 1, 0), float(step_period))
    )
    out = np.empty_like(cmd)
    for t in range(len(cmd)):
        if t > 0:
            clock.advance(max(float(dts[t - 1]), 0.0))
        arm.send_action(cmd[t], 1.0)
        out[t] = arm.observe().joints
    arm.disconnect()
    return out
