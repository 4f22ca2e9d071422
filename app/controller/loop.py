"""The fixed-rate control loop: pose → performer → mode → safety → puppet → record, every step.

Timing. Step k is due at t0 + k·period on an injected clock (``FakeClock`` in tests, whose sleep
advances it; ``MonotonicClock`` with sleep-until-deadline in production). A step that starts more
than ``late_tolerance_s`` after its deadline is *late*: it is counted and its lateness recorded,
never hidden. The loop does not burst to catch up (that would send the robot a flurry of
targets); when it has fallen more than a period behind it re-anchors the schedule at now.
Each step records per-stage times in ms, LeRobot-style (``capture``, ``pose``, ``policy``,
``send``, ``total``, plus ``late``), measured with ``time.perf_counter`` whatever the clock.
``frame_to_command`` is the time from the capture of the frame whose pose this step used to the
command sent: for an input that estimates in the step (video, replay) that is the step's own
capture-to-send time; for an input that estimates elsewhere (``ThreadedVideoPoseInput``, the
browser camera) it adds ``age``, how old that pose's frame was when the step took it, so the
pose model's latency is always inside the figure.

Pose off the loop. ``ThreadedVideoPoseInput`` captures and estimates in its own thread and keeps
only the newest pose with its frame's capture time; the step takes it under a lock held for a
tuple read, never waiting for an estimate. The thread schedules each capture one measured pose
latency (a high quantile of the recent ones) before the loop's next step, learned from the
times the loop takes poses, so the pose a step takes is as young as the model allows. A pose
older than ``max_age_s`` is refused (a "no pose" step), the rule of ``LatestPoseInput``.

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
import contextlib
import os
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
from app.domain.timing import timing_summary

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

    def frame_time(self, frame: Any) -> float | None:
        """When (loop clock) ``frame`` was captured, for an input that captured it before the
        step; None when the step itself captured it (its age is then part of the step)."""
        return None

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

    def __init__(self, source: int | str, model_path: Any = None, **options: Any) -> None:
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
        if hasattr(self, "estimator"):
            self.estimator.close()


DEFAULT_MAX_AGE_S = 0.2
DEFAULT_POSE_NICE = 5
# A step whose pose is not ready takes the one before, a period older: to keep those under 1 %
# of steps (so the p99 is not one of them) the lead is near the slowest of the recent latencies;
# not the slowest itself, so that one hiccup does not set the lead for a whole window.
DEFAULT_LEAD_QUANTILE = 0.995
# The first estimates of a landmarker pay one-off costs (graph start, first tensors): the
# schedule leaves them out, or one slow start would set the lead for a whole window.
WARMUP_ESTIMATES = 3
MIN_SCHEDULE_SAMPLES = 20


def split_cpus(cpus: Any = None) -> tuple[frozenset[int], frozenset[int]]:
    """(pose CPUs, loop CPUs) for the pose thread and the thread that runs the loop.

    ``None`` (the default): nothing is pinned (two empty sets). "auto": with two or more CPUs
    allowed to this process, the pose model gets the last one to itself and the loop the
    others (with one CPU nothing is pinned). A collection pins the pose to it and the loop to
    the rest. Pinning is a choice, not the default: on the 2-core machine it did not shorten
    the estimate's tail (scripts/bench_controller.py runs both, "pin-auto" and "pin-none").
    """
    if cpus is None or not hasattr(os, "sched_getaffinity"):
        return frozenset(), frozenset()
    allowed = frozenset(os.sched_getaffinity(0))
    if isinstance(cpus, str):
        if cpus != "auto":
            raise ValueError(f"cpus must be 'auto', None or a set of CPU numbers, not {cpus!r}")
        if len(allowed) < 2:
            return frozenset(), frozenset()
        pose = frozenset({max(allowed)})
    else:
        pose = frozenset(int(c) for c in cpus)
        if not pose or not pose <= allowed:
            raise ValueError(
                f"pose CPUs {sorted(pose)} are not among this process's {sorted(allowed)}"
            )
    return pose, (allowed - pose) or allowed


def _thread_ids() -> set[int]:
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:
        return set()


class LatestPoseInput(PoseInput):
    """The latest pose pushed from elsewhere (browser camera, pose thread), if younger than
    ``max_age_s`` measured from its frame's time (``captured_at``, default: when pushed)."""

    def __init__(self, clock: Clock, max_age_s: float = DEFAULT_MAX_AGE_S) -> None:
        self.clock = clock
        self.max_age_s = max_age_s
        self._lock = threading.Lock()
        self._latest: tuple[PoseSample, float] | None = None

    def push(self, sample: PoseSample, captured_at: float | None = None) -> None:
        at = self.clock.now() if captured_at is None else float(captured_at)
        with self._lock:
            self._latest = (sample, at)

    def capture(self, now: float) -> tuple[PoseSample, float] | None:
        with self._lock:
            return self._latest

    def estimate(self, frame: tuple[PoseSample, float] | None, now: float) -> PoseSample | None:
        if frame is None or now - frame[1] > self.max_age_s:
            return None
        return frame[0]

    def frame_time(self, frame: tuple[PoseSample, float] | None) -> float | None:
        return None if frame is None else frame[1]


class ThreadedVideoPoseInput(LatestPoseInput):
    """Capture and pose estimation in their own thread; the loop takes the newest pose.

    ``source``: a camera index or a video file (which loops, and is read on demand, like a
    camera that exposes when asked). The thread captures one frame per loop step, ``lead_s``
    before the step is due; ``lead_s`` is the ``lead_quantile`` of the last ``window`` times
    from a capture time to its pose (grab, decode, estimate) plus ``margin_s`` (``fixed_lead_s``
    overrides it). The step times come
    from the loop: every ``capture`` call is a step, so phase and period are learned; before
    the first one the thread uses ``period_s`` from its start. A live camera delivers frames
    at its own rate: the thread grabs (without decoding) every one, so no stale frame waits in
    the driver's queue, and decodes and estimates the last one grabbed before the capture time.

    ``nice``: the pose thread, and the MediaPipe threads it starts (they inherit it), run at
    this niceness above the loop's, so that on two cores a step due now is not queued behind
    the model; 0 keeps them equal. The landmarker is created in the thread for that reason.
    ``cpus`` (:func:`split_cpus`): the pose thread and every thread MediaPipe starts for it run
    on ``pose_cpus``; :meth:`start`, which the loop calls in its own thread, keeps that thread
    on ``loop_cpus``.

    ``latencies_ms`` (capture → pose published) and ``estimates`` are for benchmarks and the
    live view; ``error`` holds the last exception of the thread (which keeps going).
    """

    def __init__(
        self,
        source: int | str,
        model_path: Any = None,
        clock: Clock | None = None,
        max_age_s: float = DEFAULT_MAX_AGE_S,
        period_s: float = FISTBUMP.step_period,
        lead_quantile: float = DEFAULT_LEAD_QUANTILE,
        margin_s: float = 0.001,
        fixed_lead_s: float | None = None,
        window: int = 200,
        capture: Any = None,
        nice: int = DEFAULT_POSE_NICE,
        cpus: Any = None,
        **options: Any,
    ) -> None:
        import cv2

        from app.controller.pose import DEFAULT_MODEL_PATH, PoseSourceError, check_pose_model
        from app.controller.robot import MonotonicClock

        super().__init__(clock or MonotonicClock(), max_age_s)
        model_path = model_path or DEFAULT_MODEL_PATH
        check_pose_model(model_path)
        if period_s <= 0 or not 0 < lead_quantile <= 1:
            raise ValueError("period_s > 0 and lead_quantile in (0, 1] are required")
        self._cv2 = cv2
        self.is_camera = isinstance(source, int)
        # ``capture``: an object with VideoCapture's grab/retrieve/set/release, for a source
        # that OpenCV opens some other way (e.g. a gated file in tests).
        self.cap = capture or cv2.VideoCapture(source if self.is_camera else str(source))
        if not self.cap.isOpened():
            self.cap.release()
            raise PoseSourceError(
                f"cannot open {'camera' if self.is_camera else 'video'} {source!r}"
            )
        self.path = source
        self.nice = int(nice)
        self.pose_cpus, self.loop_cpus = split_cpus(cpus)
        self.period_s = float(period_s)
        self.lead_quantile = float(lead_quantile)
        self.margin_s = float(margin_s)
        self.fixed_lead_s = fixed_lead_s
        self.latencies_ms: deque[float] = deque(maxlen=window)
        self._schedule_ms: deque[float] = deque(maxlen=window)
        self.estimates = 0
        self.error: BaseException | None = None
        self._ticks: deque[float] = deque(maxlen=11)
        self._anchor = self.clock.now()
        self._t0 = self._anchor
        self._last_ms = -1
        self._frame_interval = 1 / 30.0
        self._stop_event = threading.Event()
        ready = threading.Event()
        self._thread = threading.Thread(
            target=self._run, args=(model_path, options, ready), name="pose", daemon=True
        )
        self._thread.start()
        ready.wait()
        if self.error is not None:
            self._thread.join(timeout=5)
            self.cap.release()
            raise self.error

    # -- what the loop calls (never blocks on the thread) ------------------------------------
    def start(self, t0: float) -> None:
        # Called by the loop in its own thread: that thread keeps off the pose model's core.
        if self.loop_cpus:
            os.sched_setaffinity(0, self.loop_cpus)
        with self._lock:
            self._ticks.clear()
            self._anchor = float(t0)

    def capture(self, now: float) -> tuple[PoseSample, float] | None:
        with self._lock:
            if not self._ticks or now > self._ticks[-1]:
                self._ticks.append(now)
            return self._latest

    def newest(self) -> PoseSample | None:
        """The newest pose if younger than ``max_age_s``, for callers other than the loop
        (which must use ``capture``: its calls are the step times the thread learns)."""
        now = self.clock.now()
        with self._lock:
            latest = self._latest
        return self.estimate(latest, now)

    def status(self) -> dict[str, Any]:
        """For the live view: the model, estimates so far, latency p50/p99 (ms), lead (ms)."""
        lat = list(self.latencies_ms)
        return {
            "model": self.estimator.model_path.name,
            "estimates": self.estimates,
            "latency_p50_ms": float(np.percentile(lat, 50)) if lat else None,
            "latency_p99_ms": float(np.percentile(lat, 99)) if lat else None,
            "lead_ms": self.lead_s() * 1e3,
            "max_age_s": self.max_age_s,
            "error": None if self.error is None else repr(self.error),
        }

    # -- the schedule ------------------------------------------------------------------------
    def lead_s(self) -> float:
        """How long before a step the frame for it is captured."""
        if self.fixed_lead_s is not None:
            return float(self.fixed_lead_s)
        if len(self._schedule_ms) < MIN_SCHEDULE_SAMPLES:
            # Too few latencies for a high quantile: a period early, which few estimates miss.
            return min(self.period_s, self.max_age_s)
        q = float(np.quantile(list(self._schedule_ms), self.lead_quantile))
        # Beyond max_age_s the pose would be refused anyway; above a period it still pays to
        # capture early (the thread then serves every other step, each as young as it can be).
        return min(q / 1e3 + self.margin_s, self.max_age_s)

    def next_capture_time(self, now: float) -> float:
        """The capture time, at or after ``now``, for the next step the loop will take."""
        with self._lock:
            ticks = list(self._ticks)
            anchor = self._anchor
        period = self.period_s
        if len(ticks) >= 2:
            diffs = np.diff(ticks)
            period = float(np.median(diffs))
        if ticks:
            anchor = ticks[-1]
        lead = self.lead_s()
        k = np.ceil((now + lead - anchor) / period - 1e-9)
        return anchor + max(k, 0) * period - lead

    # -- the thread --------------------------------------------------------------------------
    def _wait_until(self, t: float) -> bool:
        """Sleep until the clock reads ``t`` (False when stopped first)."""
        while not self._stop_event.is_set():
            remaining = t - self.clock.now()
            if remaining <= 0:
                return True
            # Short sleeps: a FakeClock only moves when the loop advances it.
            self._stop_event.wait(min(remaining, 0.002) if remaining > 0.002 else 0.0002)
        return False

    def _pin_new_threads(self, before: set[int]) -> None:
        """Pin the threads started since ``before`` (MediaPipe's graph and its Python call
        dispatcher) to the pose CPUs: threads that another thread started inherit that one's
        CPUs, not the pose thread's."""
        if not self.pose_cpus:
            return
        for tid in _thread_ids() - before:
            with contextlib.suppress(OSError):  # a thread that has ended since
                os.sched_setaffinity(tid, self.pose_cpus)

    def _grab(self) -> bool:
        ok = self.cap.grab()
        if not ok and not self.is_camera:
            self.cap.set(self._cv2.CAP_PROP_POS_FRAMES, 0)
            ok = self.cap.grab()
        return bool(ok)

    def _run(self, model_path: Any, options: dict[str, Any], ready: threading.Event) -> None:
        from app.controller.pose import PoseEstimator

        try:
            if self.nice and hasattr(os, "setpriority"):
                # Linux: 0 is the calling thread, and threads started from it inherit this.
                os.setpriority(os.PRIO_PROCESS, 0, os.getpriority(os.PRIO_PROCESS, 0) + self.nice)
            before = _thread_ids()
            if self.pose_cpus:
                os.sched_setaffinity(0, self.pose_cpus)
            self.estimator = PoseEstimator(model_path, **options)
            self._pin_new_threads(before)
        except Exception as e:  # noqa: BLE001 - raised again in __init__
            self.error = e
            if hasattr(self, "estimator"):
                self.estimator.close()
            return
        finally:
            ready.set()
        try:
            while not self._stop_event.is_set():
                try:
                    self._one()
                except Exception as e:  # noqa: BLE001 - the thread must outlive a bad frame
                    self.error = e
                    self._stop_event.wait(self.period_s)
        finally:
            # The thread that estimates closes the model: closing it from close() while an
            # estimate still ran (a grab that outlasted close's wait) crashed the process.
            self.estimator.close()

    def _one(self) -> None:
        target = self.next_capture_time(self.clock.now())
        if self.is_camera:
            # Drain the driver's queue up to the capture time: the frame used is the newest.
            t_prev: float | None = None
            while True:
                if not self._grab():
                    self._stop_event.wait(self._frame_interval)
                    return
                t_grab = self.clock.now()
                s0, overshoot = time.perf_counter(), 0.0
                if t_prev is not None and 0 < t_grab - t_prev < 1.0:
                    self._frame_interval += 0.1 * (t_grab - t_prev - self._frame_interval)
                t_prev = t_grab
                # The next frame would come after the capture time: this one is the newest.
                if t_grab + self._frame_interval > target:
                    break
        else:
            if not self._wait_until(target):
                return
            # The schedule's latency runs from the capture time, so it holds the grab (the
            # file read) and a late wake-up too, not only the estimate.
            s0, overshoot = time.perf_counter(), max(self.clock.now() - target, 0.0)
            if not self._grab():
                return
            t_grab = self.clock.now()
        if self._stop_event.is_set():
            return  # closing: no estimate after a grab that outlasted the wait
        c0 = time.perf_counter()
        ok, bgr = self.cap.retrieve()
        if not ok or bgr is None:
            return
        ms = max(int((t_grab - self._t0) * 1000), self._last_ms + 1)
        self._last_ms = ms
        rgb = self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB)
        sample = self.estimator.estimate(rgb, ms)
        # Measured on perf_counter: a FakeClock does not move while the thread works.
        done = time.perf_counter()
        self.latencies_ms.append((done - c0) * 1e3)
        if self.estimates >= WARMUP_ESTIMATES:
            self._schedule_ms.append((done - s0 + overshoot) * 1e3)
        self.estimates += 1
        with self._lock:
            if self._latest is None or t_grab >= self._latest[1]:
                self._latest = (sample, t_grab)

    def close(self) -> None:
        self._stop_event.set()
        self._thread.join(timeout=5)
        # A thread still waiting in a grab (a camera that stopped sending) is released from it
        # here; it then stops and closes the model itself.
        self.cap.release()
        self._thread.join(timeout=5)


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
            if sample is not None and sample.ok and command is not None:
                # From the used pose's frame to this step's command.
                taken = self.pose.frame_time(frame) if self.pose is not None else None
                age = 0.0 if taken is None else max(now - taken, 0.0) * 1e3
                if taken is not None:
                    timings["age"] = age
                timings["frame_to_command"] = age + (c4 - c0) * 1e3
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
