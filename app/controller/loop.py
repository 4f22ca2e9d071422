"""The fixed-rate control loop: pose → performer → mode → safety → puppet → record, every step.

Timing. Step k is due at t0 + k·period on an injected clock (``FakeClock`` in tests, whose sleep
advances it; ``MonotonicClock`` with sleep-until-deadline in production). A step that starts more
than ``late_tolerance_s`` after its deadline is *late*: it is counted and its lateness recorded,
never hidden. The loop does not burst to catch up (that would send the robot a flurry of
targets); when it has fallen more than a period behind it re-anchors the schedule at now.
Each step records per-stage times in ms, LeRobot-style (``capture``, ``pose``, ``policy``,
``send``, ``total``, plus ``late``), measured with ``time.perf_counter`` whatever the clock.

Per step, in order: capture a frame (or a replayed pose) and estimate the pose (no pose gives a
"no pose" step: observation and human_hand None, never the last good numbers); read the
performer's joints; let the mode compute the command; clamp it into the joint limits and to what
the joint speed limits allow in one period from the last command; send it; read the puppet's
joints and hand pose; record. ``human_hand`` is the wrist mapped into the robot base frame as in
the published data (DATA-FORMAT.md §3): X = z + 0.75, Y = −x, Z = −y + 0.9.

Safety.

* Every command is clamped (joint limits, then speed limit per period).
* Emergency stop (``estop()``, any thread): at the start of the next step (within one period)
  the loop sends the puppet its measured joints once, so it stops where it is, and then sends
  nothing more until ``release_estop()``. An episode running at that moment ends (``estopped``).
* Watchdog: when a mode needs poses (BC, and the diversions that compare with the human hand) and
  none has come for ``watchdog_s``, or it needs the performer and the performer stream has
  stopped for as long, the puppet is held at its measured pose until the stream returns. Shorter
  gaps send nothing new (the robot finishes its last target).
* Between episodes the puppet goes back to its rest pose (``go_home``).
"""

from __future__ import annotations

import abc
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.controller.modes import DiversionMode, Mode
from app.controller.pose import PoseSample, ReplayPoseSource
from app.controller.robot import Clock, FakeClock, Robot
from app.domain.robots import pepper as kin
from app.domain.tasks import FISTBUMP

STAGES = ("capture", "pose", "policy", "send", "total")
HUMAN_HAND_OFFSET = np.array([0.75, 0.0, 0.9])  # DATA-FORMAT.md §3


def human_hand_from_wrist(wrist: np.ndarray) -> np.ndarray:
    """MediaPipe world wrist → the assumed robot base frame: (z + 0.75, −x, −y + 0.9)."""
    w = np.asarray(wrist, dtype=np.float64)
    return np.array([w[2], -w[0], -w[1]]) + HUMAN_HAND_OFFSET


def sleep_until(clock: Clock, deadline: float) -> None:
    """Wait until ``clock.now() >= deadline``; a FakeClock is advanced instead of slept on."""
    if isinstance(clock, FakeClock):
        if deadline > clock.now():
            clock.advance(deadline - clock.now())
        return
    custom = getattr(clock, "sleep_until", None)
    if custom is not None:
        custom(deadline)
        return
    while True:
        remaining = deadline - clock.now()
        if remaining <= 0:
            return
        # Sleep most of the way, then spin the last half millisecond: time.sleep overshoots by
        # up to a scheduler tick, which would be period jitter.
        if remaining > 0.002:
            time.sleep(remaining - 0.0015)
        elif remaining > 0.0005:
            time.sleep(0)


# -- inputs --------------------------------------------------------------------------------------


class PoseInput(abc.ABC):
    """Two stages: ``capture`` gets a frame (or a pose), ``estimate`` turns it into a pose."""

    @abc.abstractmethod
    def capture(self, now: float) -> Any: ...

    @abc.abstractmethod
    def estimate(self, frame: Any, now: float) -> PoseSample | None: ...

    def close(self) -> None:  # noqa: B027 - inputs without resources need nothing
        pass


class ReplayPoseInput(PoseInput):
    """A recorded (T, 6) observation array shown one row per step period from ``start()``."""

    def __init__(self, observation: np.ndarray, step_period: float = FISTBUMP.step_period) -> None:
        self.source = ReplayPoseSource(observation, step_period)

    def start(self, t0: float) -> None:
        self.source.t0 = float(t0)

    def capture(self, now: float) -> PoseSample | None:
        return self.source.sample_at(now)

    def estimate(self, frame: PoseSample | None, now: float) -> PoseSample | None:
        return frame


class VideoPoseInput(PoseInput):
    """Frames from an OpenCV capture (camera index or video file) through MediaPipe."""

    def __init__(self, source: int | str, model_path: Any = None, **options: float) -> None:
        import cv2

        from app.controller.pose import DEFAULT_MODEL_PATH, PoseEstimator, PoseSourceError

        self._cv2 = cv2
        self.is_camera = isinstance(source, int)
        self.cap = cv2.VideoCapture(source if self.is_camera else str(source))
        if not self.cap.isOpened():
            self.cap.release()
            raise PoseSourceError(
                f"cannot open {'camera' if self.is_camera else 'video'} {source!r}"
            )
        self.path = source
        self.estimator = PoseEstimator(model_path or DEFAULT_MODEL_PATH, **options)
        self._ms = 0

    def capture(self, now: float) -> np.ndarray | None:
        ok, bgr = self.cap.read()
        if not ok and not self.is_camera:
            # A video file loops, so a benchmark or a demo can run longer than the file.
            self.cap.set(self._cv2.CAP_PROP_POS_FRAMES, 0)
            ok, bgr = self.cap.read()
        return bgr if ok else None

    def estimate(self, frame: np.ndarray | None, now: float) -> PoseSample | None:
        if frame is None:
            return None
        self._ms += 1 + int(round(1000 * (now - getattr(self, "_last_now", now))))
        self._last_now = now
        rgb = self._cv2.cvtColor(frame, self._cv2.COLOR_BGR2RGB)
        return self.estimator.estimate(rgb, self._ms)

    def close(self) -> None:
        self.cap.release()
        self.estimator.close()


class LatestPoseInput(PoseInput):
    """The latest pose pushed from elsewhere (the browser camera), if younger than ``max_age_s``."""

    def __init__(self, clock: Clock, max_age_s: float = 0.2) -> None:
        self.clock = clock
        self.max_age_s = max_age_s
        self._lock = threading.Lock()
        self._latest: tuple[PoseSample, float] | None = None

    def push(self, sample: PoseSample) -> None:
        with self._lock:
            self._latest = (sample, self.clock.now())

    def capture(self, now: float) -> tuple[PoseSample, float] | None:
        with self._lock:
            return self._latest

    def estimate(self, frame: tuple[PoseSample, float] | None, now: float) -> PoseSample | None:
        if frame is None or now - frame[1] > self.max_age_s:
            return None
        return frame[0]


class PerformerInput(abc.ABC):
    @abc.abstractmethod
    def read(self, now: float) -> np.ndarray | None:
        """The performer's measured joints now, or None when the stream has stopped."""

    def start(self, t0: float) -> None:  # noqa: B027 - live performers need no start
        pass


class RobotPerformer(PerformerInput):
    """A real (or simulated) performer robot with stiffness 0, moved by the wizard."""

    def __init__(self, robot: Robot) -> None:
        self.robot = robot

    def read(self, now: float) -> np.ndarray | None:
        return self.robot.observe().joints


class ReplayWizard(PerformerInput):
    """A simulated performer moved by hand along a recorded joint stream (one row per period).

    After the last row the stream has ended (None), which is what the watchdog sees when a wizard
    lets go of the robot.
    """

    def __init__(
        self, robot: Any, joints: np.ndarray, step_period: float = FISTBUMP.step_period
    ) -> None:
        self.robot = robot
        self.joints = np.asarray(joints, dtype=np.float64)
        self.step_period = step_period
        self.t0 = 0.0
        if robot.stiffness > 0:
            robot.set_stiffness(0.0)

    def start(self, t0: float) -> None:
        self.t0 = float(t0)

    def read(self, now: float) -> np.ndarray | None:
        i = int(np.floor((now - self.t0) / self.step_period + 1e-9))
        if i < 0 or i >= len(self.joints):
            return None
        self.robot.move_by_hand(self.joints[i])
        return self.robot.observe().joints


# -- the loop ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LoopConfig:
    steps: int = FISTBUMP.steps
    step_period: float = FISTBUMP.step_period
    late_tolerance_s: float = 0.005
    watchdog_s: float = 0.5
    speed_fraction: float = 1.0  # passed to send_action
    speed_limit_fraction: float = 1.0  # of the joint max speeds, per period, for the clamp
    rest_speed_fraction: float = 0.3
    rest_tolerance: float = 0.01  # rad
    rest_timeout_s: float = 5.0
    timing_window: int = 600  # steps kept for the p50/p99 of the live view

    def __post_init__(self) -> None:
        if self.steps < 1 or self.step_period <= 0 or self.watchdog_s <= 0:
            raise ValueError("steps >= 1, step_period > 0 and watchdog_s > 0 are required")
        if not (0 < self.speed_fraction <= 1 and 0 < self.speed_limit_fraction <= 1):
            raise ValueError("speed fractions must be in (0, 1]")


@dataclass
class EpisodeResult:
    steps: int
    late_steps: int
    estopped: bool
    watchdog_steps: int
    no_pose_steps: int
    timings: list[dict[str, float]] = field(default_factory=list)
    mode_info: dict[str, Any] = field(default_factory=dict)

    def timing_summary(self) -> dict[str, dict[str, float]]:
        return timing_summary(self.timings)


def timing_summary(timings: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for key in (*STAGES, "late"):
        v = np.array([t[key] for t in timings if key in t], dtype=np.float64)
        if len(v):
            out[key] = {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
                        "max": float(v.max())}  # fmt: skip
    return out


StepSink = Callable[[dict[str, Any]], None]


class ControlLoop:
    def __init__(
        self,
        puppet: Robot,
        pose: PoseInput | None,
        performer: PerformerInput | None,
        clock: Clock,
        config: LoopConfig | None = None,
    ) -> None:
        self.puppet = puppet
        self.pose = pose
        self.performer = performer
        self.clock = clock
        self.config = config or LoopConfig()
        self._estop = threading.Event()
        self._stop = threading.Event()
        self._halted = False
        self._lock = threading.Lock()
        self._recent: deque[dict[str, float]] = deque(maxlen=self.config.timing_window)
        self.late_steps_total = 0
        self.state: dict[str, Any] = {"status": "idle", "step": None, "estop": False}

    # -- commands from other threads -----------------------------------------------------------
    def estop(self) -> None:
        self._estop.set()
        self._set_state(estop=True)

    def release_estop(self) -> None:
        self._estop.clear()
        self._halted = False
        self._set_state(estop=False)

    @property
    def estopped(self) -> bool:
        return self._estop.is_set()

    def request_stop(self) -> None:
        """End the running episode after the current step (a normal, early end)."""
        self._stop.set()

    # -- state for the live view ---------------------------------------------------------------
    def _set_state(self, **kw: Any) -> None:
        with self._lock:
            self.state.update(kw)

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            s = dict(self.state)
            recent = list(self._recent)
        s["timing"] = timing_summary(recent)
        s["late_steps_total"] = self.late_steps_total
        return s

    # -- safety --------------------------------------------------------------------------------
    def halt(self) -> np.ndarray:
        """Send the measured pose once, so the puppet stops where it is."""
        q = self.puppet.observe().joints
        self.puppet.send_action(q, 1.0)
        self._halted = True
        return q

    def go_home(self, rest: np.ndarray = kin.HOME_POSE) -> bool:
        """Move the puppet to its rest pose; False if e-stopped or not there in time."""
        cfg = self.config
        if self._estop.is_set():
            return False
        self._set_state(status="homing")
        self.puppet.send_action(rest, cfg.rest_speed_fraction)
        deadline = self.clock.now() + cfg.rest_timeout_s
        while self.clock.now() < deadline:
            if self._estop.is_set():
                self.halt()
                return False
            q = self.puppet.observe().joints
            if np.max(np.abs(q - kin.clamp(rest))) <= cfg.rest_tolerance:
                self._set_state(status="idle", joints=q.tolist())
                return True
            sleep_until(self.clock, self.clock.now() + cfg.step_period)
        return False

    def _limit(self, command: np.ndarray, previous: np.ndarray) -> np.ndarray:
        cmd = kin.clamp(command)
        step = kin.SPEED * self.config.step_period * self.config.speed_limit_fraction
        return np.clip(cmd, previous - step, previous + step)

    # -- one episode ---------------------------------------------------------------------------
    def run_episode(
        self,
        mode: Mode,
        sink: StepSink | None = None,
        steps: int | None = None,
        episode_id: int | None = None,
    ) -> EpisodeResult:
        cfg = self.config
        n_steps = steps or cfg.steps
        period = cfg.step_period
        mode.reset()
        self._stop.clear()
        needs_pose = mode.needs_pose or (isinstance(mode, DiversionMode) and mode.uses_human)
        t0 = self.clock.now()
        for part in (self.pose, self.performer):
            if part is not None and hasattr(part, "start"):
                part.start(t0)
        last_cmd = self.puppet.observe().joints
        last_pose_ok = last_perf_ok = t0
        hold: np.ndarray | None = None
        result = EpisodeResult(0, 0, False, 0, 0)
        deadline = t0
        self._set_state(status="running", episode_id=episode_id, mode=mode.name, step=0)
        for k in range(n_steps):
            sleep_until(self.clock, deadline)
            now = self.clock.now()
            c0 = time.perf_counter()
            lateness = now - deadline
            late = lateness > cfg.late_tolerance_s
            if self._estop.is_set():
                if not self._halted:
                    self.halt()
                result.estopped = True
                break
            if self._stop.is_set():
                break
            # Capture and pose.
            frame = self.pose.capture(now) if self.pose is not None else None
            c1 = time.perf_counter()
            sample = self.pose.estimate(frame, now) if self.pose is not None else None
            c2 = time.perf_counter()
            obs = hand = None
            if sample is not None and sample.ok:
                obs = sample.observation()
                hand = human_hand_from_wrist(sample.wrist)
                last_pose_ok = now
            else:
                result.no_pose_steps += 1
            perf = self.performer.read(now) if self.performer is not None else None
            if perf is not None:
                last_perf_ok = now
            starved = (needs_pose and now - last_pose_ok > cfg.watchdog_s) or (
                mode.needs_performer and now - last_perf_ok > cfg.watchdog_s
            )
            command: np.ndarray | None = None
            if starved:
                result.watchdog_steps += 1
                if hold is None:
                    hold = self.puppet.observe().joints
                command = hold
                c3 = time.perf_counter()
            else:
                hold = None
                raw = mode.command(obs, hand, perf)
                c3 = time.perf_counter()
                if raw is not None:
                    command = self._limit(raw, last_cmd)
            if command is not None:
                self.puppet.send_action(command, cfg.speed_fraction)
                last_cmd = command
            c4 = time.perf_counter()
            ob = self.puppet.observe()
            timings = {
                "capture": (c1 - c0) * 1e3, "pose": (c2 - c1) * 1e3, "policy": (c3 - c2) * 1e3,
                "send": (c4 - c3) * 1e3, "late": lateness * 1e3,
            }  # fmt: skip
            row = {
                "t": k,
                "timestamp": now - t0,
                "observation": None if obs is None else obs.tolist(),
                "human_hand": None if hand is None else hand.tolist(),
                "performer_joints": None if perf is None else np.asarray(perf).tolist(),
                "command": None if command is None else command.tolist(),
                "joints": ob.joints.tolist(),
                "robot_hand": ob.hand_position.tolist(),
                "robot_ori": ob.hand_orientation.tolist(),
                "timings": timings,
            }
            timings["total"] = (time.perf_counter() - c0) * 1e3
            if sink is not None:
                sink(row)
            result.steps += 1
            if late:
                result.late_steps += 1
                self.late_steps_total += 1
            result.timings.append(timings)
            with self._lock:
                self._recent.append(timings)
                self.state.update(
                    step=k + 1, pose_ok=obs is not None, observation=row["observation"],
                    joints=row["joints"], command=row["command"], watchdog=starved,
                    late_steps=result.late_steps,
                )  # fmt: skip
            deadline += period
            if self.clock.now() > deadline + period:
                deadline = self.clock.now()
        result.mode_info = mode.info()
        self._set_state(status="estopped" if result.estopped else "idle")
        return result
