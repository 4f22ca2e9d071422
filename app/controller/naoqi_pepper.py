"""A real Pepper through LibQi (``qi``): ALMotion joint control and hand pose.

Connection: ``tcp://IP:9559``. ``qi.Session.connect`` blocks until the TCP connection and
the qi handshake finish; an unreachable robot can hold it for a long time, so the connect
runs as a qi future with a deadline (``connect_timeout_s``) and fails with a RobotError that
names the address and the reason. Every later call also runs as a future with a deadline
(``call_timeout_s``): a robot that stops answering does not hang the control loop.

Version: the NAOqi version is read from ``ALSystem.systemVersion()`` or, on systems without
ALSystem, from ``ALMotion.version()`` (every NAOqi module reports the system version).
Versions outside ``supported`` (major.minor bounds, inclusive) are refused at connect with a
message naming the version found. The default bounds are 2.4-2.9: ALMotion's ``setAngles``
/ ``getAngles`` / ``setStiffnesses`` / ``getPosition`` signatures used here are the same
across that range (the original study ran NAOqi 2.5 on its Pepper robots).

Connection loss: a call that fails because the session dropped raises RobotDisconnected, and
one that misses its deadline raises RobotTimeout (a RobotDisconnected);
``reconnect()`` opens a fresh session to the same address, checks the version again and
fetches the services anew (old proxies never recover).

Hand pose: ``ALMotion.getPosition(hand_name, frame, use_sensors)``, 6-D (x, y, z, wx, wy,
wz). ``frame`` defaults to FRAME_ROBOT (2): origin on the floor under the robot, so z is the
height, as in the simulator's base_footprint frame. The published recordings used the world
(odometry) frame (FRAME_WORLD = 1; DATA-FORMAT.md §3). ``hand_name`` defaults to "RArm", the
arm's effector "inside the hand"; the published hand track fits a point 25 mm along the
forearm from the wrist instead (see app/domain/robots/pepper.py), about 45 mm nearer the wrist, so
comparisons with the published data should use the same point on both sides.
"""

from __future__ import annotations

import contextlib
import re
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from app.controller.robot import (
    Robot,
    RobotDisconnected,
    RobotError,
    RobotNotConnected,
    RobotObservation,
    RobotTimeout,
    check_action,
)
from app.domain.robots import pepper as kin

FRAME_TORSO, FRAME_WORLD, FRAME_ROBOT = 0, 1, 2
DEFAULT_PORT = 9559
SUPPORTED_VERSIONS: tuple[tuple[int, int], tuple[int, int]] = ((2, 4), (2, 9))
_VERSION = re.compile(r"^\s*(\d+)\.(\d+)")
# Text of qi errors that mean the session is gone (rather than a bad call).
_LOST = ("socket is not connected", "session closed", "not connected", "connection reset",
         "broken pipe", "disconnected", "end of file")  # fmt: skip


# ALMemory sensor keys (NAOqi 2.x "Device/SubDeviceList"): battery charge (0..1) and the
# temperature (deg C) of each controlled joint.
HEALTH_KEYS = ("Device/SubDeviceList/Battery/Charge/Sensor/Value",) + tuple(
    f"Device/SubDeviceList/{name}/Temperature/Sensor/Value" for name in kin.JOINT_NAMES
)
# Pepper's joint temperature warning level (NAOqi's diagnosis starts reducing stiffness above it).
HOT_JOINT_C = 70.0


def robot_url(address: str, port: int = DEFAULT_PORT) -> str:
    """``tcp://IP:9559`` from an IP, ``IP:port`` or a full URL."""
    if "://" in address:
        return address
    if address.count(":") == 1:
        return f"tcp://{address}"
    return f"tcp://{address}:{port}"


def parse_version(text: str) -> tuple[int, int]:
    m = _VERSION.match(str(text))
    if not m:
        raise RobotError(f"cannot read the NAOqi version from {text!r}")
    return int(m.group(1)), int(m.group(2))


class NaoqiPepper(Robot):
    def __init__(
        self,
        address: str,
        port: int = DEFAULT_PORT,
        connect_timeout_s: float = 5.0,
        call_timeout_s: float = 2.0,
        frame: int = FRAME_ROBOT,
        hand_name: str = "RArm",
        use_sensors: bool = True,
        supported: tuple[tuple[int, int], tuple[int, int]] = SUPPORTED_VERSIONS,
        session_factory: Callable[[], Any] | None = None,
    ) -> None:
        self.url = robot_url(address, port)
        self.connect_timeout_s = float(connect_timeout_s)
        self.call_timeout_s = float(call_timeout_s)
        self.frame = int(frame)
        self.hand_name = hand_name
        self.use_sensors = bool(use_sensors)
        self.supported = supported
        self._session_factory = session_factory
        self._session: Any = None
        self._motion: Any = None
        self._memory: Any = None
        self.version: str | None = None
        self._lost = False

    # --- connection ------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._session is not None and not self._lost and bool(self._session.isConnected())

    def connect(self) -> None:
        import qi  # imported here so the rest of the app runs where LibQi is missing

        session = self._session_factory() if self._session_factory else qi.Session()
        fut = session.connect(self.url, _async=True)
        state = fut.wait(int(self.connect_timeout_s * 1000))
        if state != qi.FutureState.FinishedWithValue:
            if state == qi.FutureState.FinishedWithError:
                reason = fut.error()
            else:
                fut.cancel()
                reason = f"no answer within {self.connect_timeout_s:g} s"
            _close_quietly(session)
            raise RobotError(
                f"cannot connect to Pepper at {self.url}: {reason} "
                "(is the robot on, NAOqi running and the address right?)"
            )
        try:
            motion = self._call(session, "service", "ALMotion")
            self.version = self._read_version(session, motion)
        except RobotError:
            _close_quietly(session)
            raise
        major_minor = parse_version(self.version)
        (lo, hi) = self.supported
        if not (lo <= major_minor <= hi):
            _close_quietly(session)
            raise RobotError(
                f"NAOqi {self.version} at {self.url} is not supported: this controller needs "
                f"NAOqi {lo[0]}.{lo[1]} to {hi[0]}.{hi[1]}"
            )
        self._session, self._motion, self._lost = session, motion, False

    def reconnect(self) -> None:
        """Drop the old session (if any) and connect again to the same address."""
        self.disconnect()
        self.connect()

    def disconnect(self) -> None:
        if self._session is not None:
            _close_quietly(self._session)
        self._session = self._motion = self._memory = None
        self._lost = False

    # --- Robot interface -------------------------------------------------------------
    def observe(self) -> RobotObservation:
        motion = self._require()
        joints = self._call(motion, "getAngles", list(kin.JOINT_NAMES), self.use_sensors)
        pose = self._call(motion, "getPosition", self.hand_name, self.frame, self.use_sensors)
        t = time.monotonic()
        q = np.asarray(joints, dtype=np.float64)
        p = np.asarray(pose, dtype=np.float64)
        if q.shape != (kin.N_JOINTS,) or p.shape != (6,):
            raise RobotError(f"unexpected ALMotion answer: joints {q.shape}, position {p.shape}")
        return RobotObservation(t, q, p[:3], p[3:])

    def send_action(self, targets: Sequence[float], speed_fraction: float) -> np.ndarray:
        clamped, speed = check_action(targets, speed_fraction)
        motion = self._require()
        self._call(motion, "setAngles", list(kin.JOINT_NAMES), clamped.tolist(), speed)
        return clamped

    def set_stiffness(self, value: float) -> None:
        v = float(value)
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"stiffness must be in [0, 1], got {value}")
        motion = self._require()
        self._call(motion, "setStiffnesses", list(kin.JOINT_NAMES), v)

    def health(self) -> dict[str, Any]:
        """Battery charge and the six joints' temperatures, from ALMemory's sensor keys.

        A hot joint is a safety matter: NAOqi lowers its stiffness to protect the motor, so the
        puppet would stop following. Read on demand (the live view), never in the control loop.
        Without ALMemory, or if it fails to answer, says why instead of raising.
        """
        self._require()
        try:
            if self._memory is None:
                self._memory = self._call(self._session, "service", "ALMemory")
            values = self._call(self._memory, "getListData", list(HEALTH_KEYS))
        except RobotDisconnected:
            raise
        except (RobotError, AttributeError) as exc:
            return {"available": False, "reason": f"ALMemory: {exc}"}
        vals = [None if v is None else float(v) for v in values]
        temps = dict(zip(kin.JOINT_NAMES, vals[1:], strict=True))
        hot = [n for n, t in temps.items() if t is not None and t >= HOT_JOINT_C]
        return {"available": True, "battery": vals[0], "temperatures_c": temps, "hot_joints": hot}

    # --- internals -------------------------------------------------------------------
    def _require(self) -> Any:
        if self._session is None or self._motion is None:
            raise RobotNotConnected(f"not connected to Pepper at {self.url} (call connect())")
        if self._lost:
            raise RobotDisconnected(f"connection to Pepper at {self.url} was lost; reconnect()")
        return self._motion

    def _read_version(self, session: Any, motion: Any) -> str:
        try:
            system = self._call(session, "service", "ALSystem")
            return str(self._call(system, "systemVersion"))
        except RobotDisconnected:
            raise
        except (RobotError, AttributeError):
            pass  # no ALSystem (or no systemVersion): every NAOqi module reports it too
        try:
            return str(self._call(motion, "version"))
        except AttributeError:
            raise RobotError(
                f"cannot read the NAOqi version at {self.url}: neither ALSystem.systemVersion "
                "nor ALMotion.version answers"
            ) from None

    def _call(self, target: Any, name: str, *args: Any) -> Any:
        """Run ``target.name(*args)`` as a qi future with the call deadline.

        Failures become RobotErrors; a missing method raises AttributeError.
        """
        fn = getattr(target, name)
        try:
            return fn(*args, _async=True).value(int(self.call_timeout_s * 1000))
        except RuntimeError as e:
            text = str(e)
            low = text.lower()
            if any(marker in low for marker in _LOST):
                self._lost = True
                raise RobotDisconnected(
                    f"connection to Pepper at {self.url} lost during {name}: {text}; "
                    "call reconnect() when the robot is back"
                ) from e
            if "timeout" in low:
                # After a missed deadline the session's state is unknown: treat it as lost.
                self._lost = True
                raise RobotTimeout(
                    f"Pepper at {self.url} did not answer {name} within "
                    f"{self.call_timeout_s:g} s; call reconnect()"
                ) from e
            raise RobotError(f"{name} failed on Pepper at {self.url}: {text}") from e


def _close_quietly(session: Any) -> None:
    # A session that never connected, or whose peer is gone, is closed anyway.
    with contextlib.suppress(RuntimeError):
        session.close()
