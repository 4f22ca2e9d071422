"""A kinematic Pepper simulator (right arm and hip) with ALMotion-like joint control.

Model: each controlled joint is a rate-limited position servo. ``setAngles(names, angles,
speed_fraction)`` is non-blocking, as in ALMotion: it stores the targets, and on an internal
tick (50 Hz by default: finer than the 20 Hz control loop, so a command takes effect within
one loop period) each joint moves towards its target by at most
``speed_fraction × max speed × tick``. Targets are clamped to the joint limits and the speed
fraction to (0, 1]. Speeds and limits are those of ``kinematics`` (pepper.urdf).

Time comes from an injected ``Clock``: every call first integrates whole ticks up to
``clock.now()``. With a ``FakeClock`` a test advances time exactly; with the default
``MonotonicClock`` the simulator runs in real time. Between commands the target is fixed, so
n ticks are applied in closed form (each joint moves ``min(|error|, v·n·tick)``), which is the
same as ticking n times and costs the same for any n.

Stiffness: at 0 the motors are limp, commands are accepted but do not move the joints, and
``move_by_hand`` sets the pose the way a wizard moves a limp puppeteer robot. Any stiffness
above 0 drives the joints at full commanded speed (the real robot tracks more loosely at low
stiffness; that is not modelled).

The hand pose of an observation is the forward kinematics of the joints at the last tick.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from app.controller.robot import (
    Clock,
    MonotonicClock,
    Robot,
    RobotNotConnected,
    RobotObservation,
    check_action,
)
from app.domain.robots import pepper as kin


class SimulatedPepper(Robot):
    def __init__(
        self,
        clock: Clock | None = None,
        tick_s: float = 0.02,
        initial_joints: Sequence[float] | None = None,
        hand_offset: Sequence[float] = tuple(kin.HAND_OFFSET),
        max_speed: Sequence[float] | None = None,
    ) -> None:
        if tick_s <= 0:
            raise ValueError("tick_s must be > 0")
        self.clock = clock or MonotonicClock()
        self.tick_s = float(tick_s)
        self.hand_offset = np.asarray(hand_offset, dtype=np.float64)
        self.max_speed = kin.SPEED.copy() if max_speed is None else np.asarray(max_speed, float)
        start = kin.HOME_POSE if initial_joints is None else initial_joints
        self._q = kin.clamp(start)
        self._target = self._q.copy()
        self._speed = self.max_speed * 0.1
        self._stiffness = 1.0
        self._connected = False
        self._t = self.clock.now()
        self._index = {n: i for i, n in enumerate(kin.JOINT_NAMES)}

    # --- Robot interface -------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        self._t = self.clock.now()
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    def observe(self) -> RobotObservation:
        self._require()
        self._integrate()
        pos, rot = kin.forward_kinematics(self._q, self.hand_offset)
        return RobotObservation(self._t, self._q.copy(), pos, kin.rotation_to_wxyz(rot))

    def send_action(self, targets: Sequence[float], speed_fraction: float) -> np.ndarray:
        clamped, speed = check_action(targets, speed_fraction)
        self.setAngles(list(kin.JOINT_NAMES), clamped.tolist(), speed)
        return clamped

    def set_stiffness(self, value: float) -> None:
        self.setStiffnesses(list(kin.JOINT_NAMES), value)

    # --- ALMotion-like calls ---------------------------------------------------------
    def setAngles(
        self, names: str | Sequence[str], angles: float | Sequence[float], speed_fraction: float
    ) -> None:
        self._require()
        idx, values = self._select(names, angles)
        speed = float(speed_fraction)
        if not math.isfinite(speed) or speed <= 0:
            raise ValueError(f"speed_fraction must be > 0, got {speed_fraction}")
        speed = min(speed, 1.0)
        self._integrate()
        target = self._target.copy()
        target[idx] = values
        self._target = kin.clamp(target)
        self._speed[idx] = speed * self.max_speed[idx]

    def getAngles(self, names: str | Sequence[str], use_sensors: bool = True) -> list[float]:
        """Measured angles (use_sensors) or the current commanded targets."""
        self._require()
        self._integrate()
        idx, _ = self._select(names, None)
        src = self._q if use_sensors else self._target
        return [float(src[i]) for i in idx]

    def setStiffnesses(self, names: str | Sequence[str], value: float) -> None:
        self._require()
        v = float(value)
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"stiffness must be in [0, 1], got {value}")
        self._select(names, None)
        self._integrate()
        self._stiffness = v
        if v == 0.0:
            # A limp joint forgets its target: when stiffness returns it holds where it is.
            self._target = self._q.copy()

    def move_by_hand(self, joints: Sequence[float]) -> np.ndarray:
        """Set the pose from outside (a wizard moving the limp robot); needs stiffness 0."""
        self._require()
        if self._stiffness > 0.0:
            raise RuntimeError("move_by_hand needs stiffness 0 (the motors would resist)")
        self._integrate()
        self._q = kin.clamp(joints)
        self._target = self._q.copy()
        return self._q.copy()

    @property
    def stiffness(self) -> float:
        return self._stiffness

    # --- internals -------------------------------------------------------------------
    def _require(self) -> None:
        if not self._connected:
            raise RobotNotConnected("SimulatedPepper is not connected (call connect())")

    def _select(
        self, names: str | Sequence[str], angles: float | Sequence[float] | None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        name_list = [names] if isinstance(names, str) else list(names)
        unknown = [n for n in name_list if n not in self._index]
        if unknown:
            raise ValueError(f"unknown joint(s) {unknown}; known: {list(kin.JOINT_NAMES)}")
        idx = np.array([self._index[n] for n in name_list], dtype=int)
        if angles is None:
            return idx, None
        values = np.atleast_1d(np.asarray(angles, dtype=np.float64))
        if values.shape != idx.shape:
            raise ValueError(f"{len(name_list)} names but {values.size} angles")
        if not np.all(np.isfinite(values)):
            raise ValueError(f"non-finite angle in {values}")
        return idx, values

    def _integrate(self) -> None:
        now = self.clock.now()
        n = math.floor((now - self._t) / self.tick_s + 1e-9)
        if n <= 0:
            return
        self._t += n * self.tick_s
        if self._stiffness == 0.0:
            return
        err = self._target - self._q
        step = np.minimum(np.abs(err), self._speed * self.tick_s * n)
        self._q = self._q + np.sign(err) * step
