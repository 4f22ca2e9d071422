"""Pose sources: the human's right wrist and elbow, time-stamped, from a camera or a recording.

Every source yields ``PoseSample``s. The state of the fist-bump policy is built from the
MediaPipe *world* landmarks (metres, origin between the hips, y down; DATA-FORMAT.md §3):
RIGHT_WRIST = 16 and RIGHT_ELBOW = 14. When no person is found (or the landmarks are
judged unusable, see ``min_visibility``) a sample has ``ok=False`` and ``None`` arrays, never
the last good numbers: whoever builds the state decides how to bridge a gap.

Model: MediaPipe 1.x ships no model and nothing is downloaded at run time. The app uses
``build/pose_landmarker_<name>.task`` (``POSE_MODELS``: lite, full, heavy; default full,
setting ``APP_POSE_MODEL``), built offline by ``scripts/build_pose_model.py --model NAME``.
The detector and the full landmark model come from the MediaPipe 0.10.21 wheel, lite and heavy
from the legacy Pose solution's web package on the npm registry (whose full model is the
wheel's, byte for byte); ``make setup`` builds full, ``make setup-dev`` all three.
``check_pose_model`` is the start-up check; its error says how to build the model.

Sources:

* ``PoseEstimator``: one PoseLandmarker, in VIDEO mode by default (tracking between frames,
  so timestamps must increase; the detector runs only when the track is lost, which makes it
  about twice as fast as IMAGE mode, which detects on every frame). ``estimate(rgb, timestamp_ms)`` for decoded frames and
  ``estimate_jpeg(data, timestamp_ms)`` for frames a browser sends.
* ``MediaPipePoseSource``: an OpenCV ``VideoCapture`` (camera index or video file) feeding a
  PoseEstimator. Video files are time-stamped by their own frame times, cameras by the
  monotonic clock.
* ``ReplayPoseSource``: a recorded episode's (T, 6) observation array, one sample per step
  period (nominally 0.05 s, DATA-FORMAT.md §2).

``visibility`` of a sample is the smaller of the wrist's and the elbow's landmark
visibility: the state is only as trustworthy as its weaker point. ``min_visibility``
defaults to 0 (every detected pose is used), as in the recordings, whose tracker had no
threshold [DATA-FORMAT.md §3 gives none]; raise it to drop poorly seen arms.
"""

from __future__ import annotations

import abc
import hashlib
import time
import weakref
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.domain.tasks import FISTBUMP

ROOT = Path(__file__).resolve().parents[2]
POSE_MODELS = ("lite", "full", "heavy")
DEFAULT_POSE_MODEL = "full"
BUILD_COMMAND = "python scripts/build_pose_model.py"
RUNNING_MODES = ("video", "image")


def model_path_for(name: str = DEFAULT_POSE_MODEL) -> Path:
    """Where the bundle of pose model ``name`` (lite | full | heavy) is built."""
    if name not in POSE_MODELS:
        raise ValueError(f"pose model must be one of {POSE_MODELS}, not {name!r}")
    return ROOT / "build" / f"pose_landmarker_{name}.task"


DEFAULT_MODEL_PATH = model_path_for(DEFAULT_POSE_MODEL)
BUNDLE_MEMBERS = ("pose_detector.tflite", "pose_landmarks_detector.tflite")
RIGHT_WRIST = 16
RIGHT_ELBOW = 14


class PoseModelError(RuntimeError):
    """The pose model is missing or damaged; the message says how to build it."""


class PoseSourceError(RuntimeError):
    """A camera or video that cannot be opened or read."""


@dataclass(frozen=True)
class PoseSample:
    t: float  # seconds (source clock)
    wrist: np.ndarray | None  # (3,) world landmark, metres
    elbow: np.ndarray | None  # (3,)
    visibility: float | None
    ok: bool

    @classmethod
    def missing(cls, t: float, visibility: float | None = None) -> PoseSample:
        return cls(float(t), None, None, visibility, False)

    def observation(self) -> np.ndarray:
        """The 6 numbers of one pose row (wrist xyz, elbow xyz), as in the published data."""
        if not self.ok or self.wrist is None or self.elbow is None:
            raise ValueError(f"no pose at t={self.t:.3f} s (ok=False)")
        return np.concatenate([self.wrist, self.elbow])


def _sidecar(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


def check_pose_model(path: str | Path = DEFAULT_MODEL_PATH) -> None:
    """Raise PoseModelError unless ``path`` is a finished, intact pose bundle."""
    path = Path(path)
    variant = next((n for n in POSE_MODELS if path.name == f"pose_landmarker_{n}.task"), None)
    if variant in (None, DEFAULT_POSE_MODEL):
        how = f"build it with `{BUILD_COMMAND}` (offline from the registry, about a minute)"
    else:
        how = (
            f"build it with `{BUILD_COMMAND} --model {variant}` (its landmark model comes from "
            "the @mediapipe/pose package on the npm registry; or pass a file you have with "
            "--landmark-tflite PATH)"
        )
    if not path.is_file():
        raise PoseModelError(f"pose model not found at {path}: {how}")
    side = _sidecar(path)
    if not side.is_file():
        raise PoseModelError(f"pose model {path} has no {side.name} (unfinished build?): {how}")
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    recorded = side.read_text().split()
    if not recorded or recorded[0] != h.hexdigest():
        raise PoseModelError(f"pose model {path} does not match {side.name} (damaged?): {how}")
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
    except zipfile.BadZipFile:
        raise PoseModelError(f"pose model {path} is not a model bundle: {how}") from None
    missing = [m for m in BUNDLE_MEMBERS if m not in names]
    if missing:
        raise PoseModelError(f"pose model {path} lacks {missing}: {how}")


class PoseSource(abc.ABC):
    """A stream of PoseSamples; ``read()`` returns None when the stream has ended."""

    @abc.abstractmethod
    def read(self) -> PoseSample | None: ...

    def close(self) -> None:  # noqa: B027 - sources without resources need nothing
        """Release the camera/model; safe to call twice."""

    def __iter__(self) -> Iterator[PoseSample]:
        while (sample := self.read()) is not None:
            yield sample

    def __enter__(self) -> PoseSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PoseEstimator:
    """MediaPipe PoseLandmarker on single frames with increasing timestamps.

    ``running_mode`` "video" (default) tracks between frames; "image" detects afresh on every
    frame (no tracking state, slower). Timestamps must increase in both, so that one estimator
    can be switched between them in a benchmark without changing its callers.
    """

    def __init__(
        self,
        model_path: str | Path = DEFAULT_MODEL_PATH,
        min_detection_confidence: float = 0.5,
        min_presence_confidence: float = 0.5,
        min_tracking_confidence: float = 0.5,
        min_visibility: float = 0.0,
        running_mode: str = "video",
    ) -> None:
        if running_mode not in RUNNING_MODES:
            raise ValueError(f"running_mode must be one of {RUNNING_MODES}, not {running_mode!r}")
        check_pose_model(model_path)
        # Imported here: mediapipe is heavy and only the pose path needs it.
        import mediapipe as mp
        from mediapipe.tasks.python import BaseOptions, vision

        self._mp = mp
        self.model_path = Path(model_path)
        self.running_mode = running_mode
        options = vision.PoseLandmarkerOptions(
            base_options=BaseOptions(model_asset_path=str(model_path)),
            running_mode=(
                vision.RunningMode.VIDEO if running_mode == "video" else vision.RunningMode.IMAGE
            ),
            num_poses=1,
            min_pose_detection_confidence=min_detection_confidence,
            min_pose_presence_confidence=min_presence_confidence,
            min_tracking_confidence=min_tracking_confidence,
        )
        self._landmarker = vision.PoseLandmarker.create_from_options(options)
        # MediaPipe raises at interpreter exit if a landmarker is left open.
        self._finalizer = weakref.finalize(self, self._landmarker.close)
        self.min_visibility = float(min_visibility)
        self._last_ts: int | None = None

    def estimate(self, rgb: np.ndarray, timestamp_ms: int) -> PoseSample:
        """Pose in an RGB uint8 image (H, W, 3); timestamps must strictly increase."""
        ts = int(timestamp_ms)
        if self._last_ts is not None and ts <= self._last_ts:
            raise ValueError(
                f"timestamp {ts} ms is not after the previous one ({self._last_ts} ms)"
            )
        img = np.asarray(rgb)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 image (H, W, 3), got {img.shape} {img.dtype}")
        if not self._finalizer.alive:
            raise RuntimeError("PoseEstimator is closed")
        image = self._mp.Image(
            image_format=self._mp.ImageFormat.SRGB, data=np.ascontiguousarray(img)
        )
        if self.running_mode == "video":
            result = self._landmarker.detect_for_video(image, ts)
        else:
            result = self._landmarker.detect(image)
        self._last_ts = ts
        t = ts / 1000.0
        if not result.pose_world_landmarks:
            return PoseSample.missing(t)
        world = result.pose_world_landmarks[0]
        wrist, elbow = world[RIGHT_WRIST], world[RIGHT_ELBOW]
        vis = min(_visibility(wrist), _visibility(elbow))
        w = np.array([wrist.x, wrist.y, wrist.z], dtype=np.float64)
        e = np.array([elbow.x, elbow.y, elbow.z], dtype=np.float64)
        if vis < self.min_visibility or not (np.all(np.isfinite(w)) and np.all(np.isfinite(e))):
            return PoseSample.missing(t, vis)
        return PoseSample(t, w, e, vis, True)

    def estimate_jpeg(self, data: bytes, timestamp_ms: int) -> PoseSample:
        """Pose in a JPEG (or PNG) frame, e.g. one sent by a browser."""
        import cv2

        bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"not a decodable image ({len(data)} bytes)")
        return self.estimate(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), timestamp_ms)

    def close(self) -> None:
        self._finalizer()

    def __enter__(self) -> PoseEstimator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _visibility(landmark: object) -> float:
    v = getattr(landmark, "visibility", None)
    return float(v) if v is not None else 1.0


class MediaPipePoseSource(PoseSource):
    """Frames from an OpenCV VideoCapture (camera index or file) through a PoseEstimator."""

    def __init__(
        self,
        source: int | str | Path,
        model_path: str | Path = DEFAULT_MODEL_PATH,
        width: int | None = None,
        height: int | None = None,
        clock: Callable[[], float] = time.monotonic,
        **estimator_options: Any,
    ) -> None:
        import cv2

        self._cv2 = cv2
        self.is_camera = isinstance(source, int)
        self._cap = cv2.VideoCapture(source if self.is_camera else str(source))
        if not self._cap.isOpened():
            self._cap.release()
            kind = "camera" if self.is_camera else "video file"
            raise PoseSourceError(f"cannot open {kind} {source!r}")
        if width:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        if height:
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self._clock = clock
        self._t0 = clock()
        self._last_ms = -1
        try:
            self.estimator = PoseEstimator(model_path, **estimator_options)
        except Exception:
            self._cap.release()
            raise

    def read(self) -> PoseSample | None:
        ok, bgr = self._cap.read()
        if not ok or bgr is None:
            return None
        if self.is_camera:
            ms = int((self._clock() - self._t0) * 1000)
        else:
            # POS_MSEC after a read is the time of the next frame in some backends; the
            # frame index over the frame rate is the frame's own time in all of them.
            fps = self._cap.get(self._cv2.CAP_PROP_FPS) or 0.0
            index = self._cap.get(self._cv2.CAP_PROP_POS_FRAMES) - 1
            ms = int(round(index * 1000.0 / fps)) if fps > 0 else self._last_ms + 1
        ms = max(ms, self._last_ms + 1)  # two camera frames within one millisecond
        self._last_ms = ms
        rgb = self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB)
        return self.estimator.estimate(rgb, ms)

    def close(self) -> None:
        self._cap.release()
        if hasattr(self, "estimator"):
            self.estimator.close()


class ReplayPoseSource(PoseSource):
    """A recorded (T, 6) observation array, one sample every ``step_s`` seconds from ``t0``.

    Rows that are not finite give ok=False samples. ``sample_at(t)`` gives the row a camera
    would show at time t (the last step at or before t), for loops driven by a clock.
    """

    def __init__(
        self, observation: np.ndarray, step_s: float = FISTBUMP.step_period, t0: float = 0.0
    ) -> None:
        obs = np.asarray(observation, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] != 6:
            raise ValueError(f"expected a (T, 6) observation array, got {obs.shape}")
        if step_s <= 0:
            raise ValueError("step_s must be > 0")
        self.observation = obs
        self.step_s = float(step_s)
        self.t0 = float(t0)
        self._i = 0

    def __len__(self) -> int:
        return len(self.observation)

    def _sample(self, i: int) -> PoseSample:
        row = self.observation[i]
        t = self.t0 + i * self.step_s
        if not np.all(np.isfinite(row)):
            return PoseSample.missing(t)
        return PoseSample(t, row[:3].copy(), row[3:].copy(), None, True)

    def read(self) -> PoseSample | None:
        if self._i >= len(self.observation):
            return None
        self._i += 1
        return self._sample(self._i - 1)

    def sample_at(self, t: float) -> PoseSample | None:
        """The step shown at time t; None before t0 or after the last step's period."""
        i = int(np.floor((t - self.t0) / self.step_s + 1e-9))
        if i < 0 or i >= len(self.observation):
            return None
        return self._sample(i)

    def rewind(self) -> None:
        self._i = 0
