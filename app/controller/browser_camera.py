"""The browser camera: a page takes the camera, the controller estimates the pose.

In many labs the camera is the experimenter's laptop webcam, not a device of the controller
machine. The page at ``GET /camera`` (``templates/camera.html``, ``static/camera.js``) takes it
with ``getUserMedia``, draws each frame into a canvas, encodes it as JPEG and sends it as one
binary WebSocket message to ``/camera/ws``. The controller estimates the pose of every frame with
MediaPipe (``PoseEstimator.estimate_jpeg``) and answers with a small JSON ack. The control loop
reads the newest pose through ``BrowserCamera``, a ``LatestPoseInput``.

Protocol on ``/camera/ws``:

* on connect the server sends ``{"hello": {period_s, width, height, jpeg_quality, max_age_s}}``,
  what the page should send and how long a pose stays usable;
* the page sends a frame (binary, JPEG) and waits for its ack before sending the next, so at most
  one frame is in flight: a slow estimate slows the page down instead of queueing old frames;
* every frame gets ``{"t", "ok", "wrist", "elbow", "visibility", "frame", "latency_ms"}``
  (``t`` in seconds on the estimator's time line, ``wrist``/``elbow`` MediaPipe world landmarks
  in metres, ``null`` when ``ok`` is false; ``latency_ms`` from the frame's arrival to the ack);
  a frame that cannot be used (not decodable, too large, a text message) gets ``ok: false`` and
  an ``error`` string.

Choices (all parameters of ``BrowserCamera`` and of ``python -m app controller``):

* Stale data. A pose counts for ``max_age_s`` (0.25 s) after *its frame arrived*, not after its
  estimate ended, so estimation time is part of its age. The page sends every ``period_s``
  (0.05 s, the published step period, DATA-FORMAT.md §2) and one frame is in flight at a time, so
  a healthy stream renews the pose every ~0.05-0.1 s; 0.25 s lets a few frames go missing (a
  network hiccup, a slow estimate) before the loop sees "no pose", and stays under the loop's
  watchdog (0.5 s), which then holds the robot. Older poses, frames without a person and unusable
  frames all give ``ok=False`` samples, never the last good numbers.
* Time stamps. MediaPipe's VIDEO mode tracks between frames and needs strictly increasing
  timestamps. They are the arrival times on the controller's clock in ms from the camera's start,
  raised to one past the previous one when two frames arrive within a millisecond. The browser's
  own capture times are not used: its clock is not the controller's.
* One camera. Frames of two cameras would make the tracker jump between two people. The newest
  connection is the camera; an older one is closed (code 4001) when its next frame comes, so a
  reloaded page or a second laptop takes over at once instead of being locked out until a dead
  connection times out. Both feed one estimator, so time stamps keep increasing across them.
* Origin. A browser connection must come from the controller's own page (its ``Origin`` must
  name the host it connects to), so another web site open in the same browser cannot feed poses;
  clients without an ``Origin`` (not a browser, e.g. the tests) are let in.

``getUserMedia`` only works in a secure context: open the page as ``http://127.0.0.1:PORT``
or ``http://localhost:PORT`` on the machine running the controller (or through an SSH port
forward to it), or serve it over HTTPS.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
from starlette.websockets import WebSocket, WebSocketDisconnect, WebSocketState

from app.controller.loop import LatestPoseInput
from app.controller.pose import DEFAULT_MODEL_PATH, PoseEstimator, PoseSample
from app.controller.robot import Clock
from app.domain.tasks import FISTBUMP

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_MAX_AGE_S = 0.25
DEFAULT_PERIOD_S = FISTBUMP.step_period
FRAME_WIDTH, FRAME_HEIGHT = 640, 480
JPEG_QUALITY = 0.8
# A 640x480 JPEG at quality 0.8 is ~30-80 kB; 4 MB leaves room for large cameras while
# bounding what one message can make the controller decode.
DEFAULT_MAX_FRAME_BYTES = 4_000_000
TAKEN_OVER = 4001  # WebSocket close code (4000-4999: application codes)


class BrowserCamera(LatestPoseInput):
    """Pose from JPEG frames a browser sends; the loop reads the newest one (``LatestPoseInput``).

    ``process`` is thread-safe and blocking (one estimate at a time); the WebSocket handler
    ``serve_websocket`` calls it off the event loop.
    """

    def __init__(
        self,
        clock: Clock,
        max_age_s: float = DEFAULT_MAX_AGE_S,
        period_s: float = DEFAULT_PERIOD_S,
        model_path: str | Path = DEFAULT_MODEL_PATH,
        max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES,
        latency_window: int = 600,
        width: int = FRAME_WIDTH,
        height: int = FRAME_HEIGHT,
        jpeg_quality: float = JPEG_QUALITY,
        **estimator_options: float,
    ) -> None:
        if max_age_s <= 0 or period_s <= 0 or max_frame_bytes <= 0:
            raise ValueError("max_age_s, period_s and max_frame_bytes must be > 0")
        if not 0 < jpeg_quality <= 1:
            raise ValueError("jpeg_quality must be in (0, 1]")
        super().__init__(clock, max_age_s)
        self.period_s = float(period_s)
        self.max_frame_bytes = int(max_frame_bytes)
        self.width, self.height, self.jpeg_quality = int(width), int(height), float(jpeg_quality)
        self.estimator = PoseEstimator(model_path, **estimator_options)
        self._estimate_lock = threading.Lock()
        self._t0 = clock.now()
        self._last_ms = -1
        self._conn_lock = threading.Lock()
        self._current: int | None = None
        self._next_conn = 0
        self.frames = self.pose_frames = self.bad_frames = 0
        self._latency_ms: deque[float] = deque(maxlen=latency_window)

    # -- what the loop reads -------------------------------------------------------------------
    def push(self, sample: PoseSample, received_at: float | None = None) -> None:
        """Make ``sample`` the newest pose, aged from ``received_at`` (default: now)."""
        at = self.clock.now() if received_at is None else float(received_at)
        with self._lock:
            # A slow estimate must not replace the pose of a frame that arrived after it.
            if self._latest is None or at >= self._latest[1]:
                self._latest = (sample, at)

    def current(self, now: float | None = None) -> PoseSample | None:
        """The newest pose if its frame is younger than ``max_age_s``, else None."""
        now = self.clock.now() if now is None else now
        return self.estimate(self.capture(now), now)

    # -- frames --------------------------------------------------------------------------------
    def hello(self) -> dict[str, Any]:
        """What the page is told on connect."""
        return {"period_s": self.period_s, "width": self.width, "height": self.height,
                "jpeg_quality": self.jpeg_quality, "max_age_s": self.max_age_s}  # fmt: skip

    def process(self, data: bytes, received_at: float) -> dict[str, Any]:
        """Estimate the pose in one JPEG frame that arrived at ``received_at``; the ack (no
        ``latency_ms``). The pose, or ``ok=False``, becomes the newest for the loop."""
        with self._estimate_lock:
            ms = max(int(round(1000 * (received_at - self._t0))), self._last_ms + 1)
            error = None
            if len(data) > self.max_frame_bytes:
                error = f"frame of {len(data)} bytes is over {self.max_frame_bytes}"
                sample = PoseSample.missing(ms / 1000)
            else:
                try:
                    sample = self.estimator.estimate_jpeg(data, ms)
                except ValueError as exc:  # not an image
                    error = str(exc)
                    sample = PoseSample.missing(ms / 1000)
            self._last_ms = ms
            self.frames += 1
            self.pose_frames += int(sample.ok)
            self.bad_frames += int(error is not None)
        self.push(sample, received_at)
        return ack(sample, self.frames, error)

    def record_latency(self, ms: float) -> None:
        with self._lock:
            self._latency_ms.append(float(ms))

    # -- connections ---------------------------------------------------------------------------
    def open_connection(self) -> int:
        """A new page connected: it becomes the camera. Returns its token."""
        with self._conn_lock:
            self._next_conn += 1
            self._current = self._next_conn
            return self._current

    def is_current(self, token: int) -> bool:
        with self._conn_lock:
            return self._current == token

    def close_connection(self, token: int) -> None:
        with self._conn_lock:
            if self._current == token:
                self._current = None

    def status(self, now: float | None = None) -> dict[str, Any]:
        """For ``/state``: connection, counts, age of the newest frame, fresh pose, latency."""
        now = self.clock.now() if now is None else now
        with self._lock:
            latest = self._latest
            lat = np.array(self._latency_ms, dtype=np.float64)
        with self._conn_lock:
            connected = self._current is not None
        sample = self.estimate(latest, now)
        latency = (
            {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
             "max": float(lat.max()), "n": int(lat.size)}
            if lat.size else None
        )  # fmt: skip
        return {
            "connected": connected,
            "frames": self.frames,
            "pose_frames": self.pose_frames,
            "bad_frames": self.bad_frames,
            "last_frame_age_s": None if latest is None else now - latest[1],
            "max_age_s": self.max_age_s,
            "pose_ok": sample is not None and sample.ok,
            "latency_ms": latency,
        }

    def close(self) -> None:
        with self._estimate_lock:
            self.estimator.close()


def ack(sample: PoseSample, frame: int, error: str | None = None) -> dict[str, Any]:
    """The JSON answer to one frame."""
    out: dict[str, Any] = {
        "t": sample.t,
        "ok": sample.ok,
        "wrist": None if sample.wrist is None else sample.wrist.tolist(),
        "elbow": None if sample.elbow is None else sample.elbow.tolist(),
        "visibility": sample.visibility,
        "frame": frame,
    }
    if error is not None:
        out["error"] = error
    return out


def same_origin(websocket: WebSocket) -> bool:
    """True without an ``Origin`` header (not a browser) or when it names the host connected to."""
    origin = websocket.headers.get("origin")
    if origin is None:
        return True
    return urlsplit(origin).netloc.lower() == websocket.headers.get("host", "").lower()


async def serve_websocket(websocket: WebSocket, camera: BrowserCamera | None) -> None:
    """One camera page's connection: hello, then a frame and its ack until either side closes."""
    if not same_origin(websocket):
        await websocket.close(code=1008, reason="cross-origin camera connections are refused")
        return
    await websocket.accept()
    if camera is None:
        await websocket.close(code=1008, reason="the controller's pose source is not 'browser'")
        return
    token = camera.open_connection()
    try:
        await websocket.send_text(json.dumps({"hello": camera.hello()}))
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            r0 = time.perf_counter()
            received_at = camera.clock.now()
            if not camera.is_current(token):
                await websocket.close(code=TAKEN_OVER, reason="another camera page took over")
                return
            data = message.get("bytes")
            if data is None:
                reply = ack(PoseSample.missing(0.0), camera.frames, "send frames as binary")
                reply["t"] = None
            else:
                reply = await asyncio.to_thread(camera.process, data, received_at)
                reply["latency_ms"] = (time.perf_counter() - r0) * 1e3
                camera.record_latency(reply["latency_ms"])
            await websocket.send_text(json.dumps(reply))
    except WebSocketDisconnect:
        return
    finally:
        camera.close_connection(token)
        if websocket.application_state == WebSocketState.CONNECTED:
            with contextlib.suppress(RuntimeError):  # the client closed first
                await websocket.close()


def camera_page() -> str:
    """The camera page with its script inlined (one request, nothing to cache)."""
    html = (ROOT / "templates" / "camera.html").read_text()
    js = (ROOT / "static" / "camera.js").read_text()
    return html.replace("/*CAMERA_JS*/", js)
