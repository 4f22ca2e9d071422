"""The robot interface the control loop talks to (LeRobot-style: connect, observe, act).

A robot is driven through the six joints of the fist-bump action, in the order of
``kinematics.JOINT_NAMES`` (RShoulderPitch, RShoulderRoll, RElbowYaw, RElbowRoll,
RWristYaw, HipRoll). ``send_action`` is non-blocking, like ALMotion ``setAngles``: the
joints move towards the targets at ``speed_fraction`` of their maximum speed while the
caller carries on. Every target is clamped into the joint limits before it is sent, so a
policy output outside the limits never reaches a motor.
"""

from __future__ import annotations

import abc
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.domain.robots.pepper import JOINT_NAMES, N_JOINTS, clamp


class RobotError(RuntimeError):
    """A robot call that cannot be carried out; the message says why."""


class RobotNotConnected(RobotError):
    """A call on a robot that is not connected (connect() first)."""


class RobotDisconnected(RobotError):
    """The connection to the robot was lost during a call; call reconnect()."""


class RobotTimeout(RobotDisconnected):
    """The robot did not answer a call in time; its connection is treated as lost."""


@dataclass(frozen=True)
class RobotObservation:
    t: float  # seconds on the robot's clock
    joints: np.ndarray  # (6,) radians, JOINT_NAMES order, measured
    hand_position: np.ndarray  # (3,) metres; z = height above the floor
    hand_orientation: np.ndarray  # (3,) NAOqi (wx, wy, wz) radians


class Clock(abc.ABC):
    """Time source; the simulator integrates up to ``now()``."""

    @abc.abstractmethod
    def now(self) -> float: ...


class MonotonicClock(Clock):
    def now(self) -> float:
        return time.monotonic()


class FakeClock(Clock):
    """A clock that only moves when told to, for deterministic tests."""

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)

    def now(self) -> float:
        return self._t

    def advance(self, dt: float) -> float:
        if dt < 0:
            raise ValueError("a clock cannot go back")
        self._t += float(dt)
        return self._t


def check_action(targets: Sequence[float], speed_fraction: float) -> tuple[np.ndarray, float]:
    """Validate an action; returns (targets clamped to the joint limits, speed fraction).

    ``speed_fraction`` must lie in (0, 1], as for ALMotion ``setAngles``.
    """
    arr = np.asarray(targets, dtype=np.float64).reshape(-1)
    if arr.shape != (N_JOINTS,):
        raise ValueError(f"expected {N_JOINTS} targets ({', '.join(JOINT_NAMES)}), got {arr.shape}")
    speed = float(speed_fraction)
    if not (0.0 < speed <= 1.0):
        raise ValueError(f"speed_fraction must be in (0, 1], got {speed_fraction}")
    return clamp(arr), speed


class Robot(abc.ABC):
    """A Pepper (real or simulated) seen through the six fist-bump joints."""

    joint_names: tuple[str, ...] = JOINT_NAMES

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the connection; raises RobotError with the reason if it cannot."""

    @abc.abstractmethod
    def observe(self) -> RobotObservation:
        """Measured joints and hand pose now."""

    @abc.abstractmethod
    def send_action(self, targets: Sequence[float], speed_fraction: float) -> np.ndarray:
        """Start moving to ``targets`` (clamped); returns the clamped targets sent."""

    @abc.abstractmethod
    def set_stiffness(self, value: float) -> None:
        """Stiffness 0..1 of the controlled joints (0 = limp, moved by hand)."""

    @abc.abstractmethod
    def disconnect(self) -> None:
        """Close the connection; safe to call twice."""

    def health(self) -> dict[str, Any]:
        """Battery and joint temperatures where the robot reports them; {} where it does not."""
        return {}

    @property
    @abc.abstractmethod
    def connected(self) -> bool: ...

    def __enter__(self) -> Robot:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()
