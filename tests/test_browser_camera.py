"""The browser camera over the real wire: the controller process with ``--pose browser``, a real
WebSocket client (the ``websockets`` library) sending real JPEG frames of a photo of a person
(``skimage.data.astronaut``) and blank frames, the real pose model, and the study's SQLite file.
One test drives the real page in Debian's Chromium with a fake camera fed by the same photo."""

from __future__ import annotations

import itertools
import json
import os
import statistics
import threading
import time

import cv2
import httpx
import numpy as np
import pytest
from sqlalchemy import select
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from app import signing
from app.controller.browser_camera import TAKEN_OVER, BrowserCamera
from app.controller.pose import PoseEstimator, PoseSample
from app.controller.robot import FakeClock
from app.controller.service import LOGIN_COOKIE
from app.services.controller_client import ControllerClient
from app.storage.models import Step
from tests.conftest import CHROMIUM, CHROMIUM_ARGS, replay_and_trial, start_controller
from tests.test_pose import _frame_640x480, astronaut, pose_model  # noqa: F401 - fixtures

# Longer than the controller's default (0.25 s): on a loaded 2-core machine a frame's
# receive → estimate → ack can take a few hundred ms, and a pose that is stale before the test
# looks at it says nothing about the rule being tested. The rule is the same at any age.
MAX_AGE_S = 1.0


def _jpeg(rgb: np.ndarray, quality: int = 80) -> bytes:
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def person_jpeg(astronaut) -> bytes:  # noqa: F811 - the imported fixture
    return _jpeg(_frame_640x480(astronaut))


@pytest.fixture(scope="module")
def blank_jpeg() -> bytes:
    return _jpeg(np.zeros((480, 640, 3), np.uint8))


@pytest.fixture
def browser_controller(imported_db, pose_model):  # noqa: F811 - the imported fixture
    with start_controller(
        imported_db.url, "--pose", "browser", "--browser-max-age", str(MAX_AGE_S)
    ) as base:
        yield base


def _login() -> dict[str, str]:
    """The cookie the controller gives a logged-in experimenter (from a web app ticket)."""
    who = {"uid": 1, "user": "test-experimenter", "role": "experimenter"}
    value = signing.cookie_value(os.environ["APP_SECRET_KEY"], who)
    return {"Cookie": f"{LOGIN_COOKIE}={value}"}


def _ticket() -> str:
    return signing.issue_ticket(
        os.environ["APP_SECRET_KEY"], 1, "test-experimenter", "experimenter"
    )


def _ws(base: str) -> str:
    return base.replace("http://", "ws://") + "/camera/ws"


def _send(ws, frame: bytes) -> tuple[dict, float]:
    t0 = time.perf_counter()
    ws.send(frame)
    reply = json.loads(ws.recv(timeout=10))
    return reply, (time.perf_counter() - t0) * 1e3


def _plausible_arm(wrist, elbow) -> None:
    # As in test_pose: world landmarks are metres around the hips; a forearm is ~0.2-0.3 m.
    w, e = np.asarray(wrist), np.asarray(elbow)
    assert w.shape == e.shape == (3,)
    assert np.all(np.abs(np.r_[w, e]) < 1.0)
    assert 0.12 < np.linalg.norm(w - e) < 0.40


def test_acks_state_and_stale_frames(browser_controller, person_jpeg, blank_jpeg, pose_model):  # noqa: F811
    base = browser_controller
    # Oracle: the same JPEG through a PoseEstimator of this process (compared with the first
    # frame: a fresh detection, no tracking history on either side).
    with PoseEstimator(pose_model) as est:
        local = est.estimate_jpeg(person_jpeg, 0)
    st = httpx.get(base + "/state").json()
    assert st["pose_source"] == "browser" and st["pose_ok"] is False
    assert st["browser_camera"]["connected"] is False and st["browser_camera"]["frames"] == 0
    assert httpx.get(base + "/camera").status_code == 401  # a login first
    with httpx.Client() as c:
        assert (
            c.get(base + "/camera", params={"ticket": _ticket()}, follow_redirects=True).status_code
            == 200
        )
    # Without the login cookie no frame reaches the pose model.
    with pytest.raises(InvalidStatus):
        connect(_ws(base))

    with connect(_ws(base), additional_headers=_login()) as ws:
        hello = json.loads(ws.recv(timeout=10))["hello"]
        assert hello["max_age_s"] == MAX_AGE_S and (hello["width"], hello["height"]) == (640, 480)
        assert hello["period_s"] > 0 and 0 < hello["jpeg_quality"] <= 1

        first, _ = _send(ws, person_jpeg)
        acks = [first] + [_send(ws, person_jpeg)[0] for _ in range(9)]
        for a in acks:
            assert a["ok"] is True, a
            _plausible_arm(a["wrist"], a["elbow"])
        assert [a["frame"] for a in acks] == list(range(1, 11))
        assert all(b["t"] > a["t"] for a, b in zip(acks, acks[1:], strict=False))
        assert np.allclose(first["wrist"], local.wrist, atol=1e-3)
        assert np.allclose(first["elbow"], local.elbow, atol=1e-3)

        st = httpx.get(base + "/state").json()
        assert st["pose_ok"] is True and st["browser_camera"]["connected"] is True
        assert st["browser_camera"]["frames"] == 10 == st["browser_camera"]["pose_frames"]
        assert st["skeleton"]["wrist"] == acks[-1]["wrist"]
        assert st["browser_camera"]["latency_ms"]["n"] == 10

        # A frame without a person: no pose at once, not the last good numbers.
        blank, _ = _send(ws, blank_jpeg)
        assert blank["ok"] is False and blank["wrist"] is None and blank["elbow"] is None
        st = httpx.get(base + "/state").json()
        assert st["pose_ok"] is False and st["skeleton"] is None
        # Frames that are no image, and text messages, are answered, not fatal.
        bad, _ = _send(ws, b"not a jpeg")
        assert bad["ok"] is False and "decodable" in bad["error"]
        ws.send("hello")
        assert "binary" in json.loads(ws.recv(timeout=10))["error"]

        again, _ = _send(ws, person_jpeg)
        assert again["ok"] is True
        assert httpx.get(base + "/state").json()["pose_ok"] is True
        # Frames stop (the connection stays open): after max_age_s the pose is gone (waited
        # for, not slept for: how long the controller takes to notice depends on the load).
        stopped = time.monotonic()
        while (st := httpx.get(base + "/state").json())["pose_ok"]:
            assert time.monotonic() - stopped < MAX_AGE_S + 10, "the pose never went stale"
            time.sleep(0.05)
        assert st["pose_ok"] is False and st["skeleton"] is None
        assert st["browser_camera"]["last_frame_age_s"] > MAX_AGE_S
        assert st["browser_camera"]["bad_frames"] == 1

        # A second page takes over; the first is closed when it sends its next frame.
        with connect(_ws(base), additional_headers=_login()) as ws2:
            json.loads(ws2.recv(timeout=10))
            ws.send(person_jpeg)
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
            assert closed.value.rcvd.code == TAKEN_OVER
            assert _send(ws2, person_jpeg)[0]["ok"] is True
    deadline = time.monotonic() + 5
    while httpx.get(base + "/state").json()["browser_camera"]["connected"]:
        assert time.monotonic() < deadline, "the closed page still counts as connected"
        time.sleep(0.05)

    # Another web site open in the same browser cannot feed poses.
    with pytest.raises(InvalidStatus) as refused:
        connect(_ws(base), origin="http://elsewhere.example", additional_headers=_login())
    assert refused.value.response.status_code == 403


def test_age_is_counted_from_arrival(pose_model, person_jpeg, blank_jpeg):  # noqa: F811
    """In-process, on a clock that only moves when told: the stale rule at its boundary."""
    clock = FakeClock(100.0)
    cam = BrowserCamera(clock, max_age_s=MAX_AGE_S, model_path=pose_model, max_frame_bytes=10**5)
    try:
        first = cam.process(person_jpeg, received_at=clock.now())
        assert first["ok"] is True
        clock.advance(MAX_AGE_S)
        assert cam.current().ok  # exactly max_age_s old: still used
        clock.advance(0.001)
        assert cam.current() is None and cam.status()["pose_ok"] is False
        # Two frames arriving in the same millisecond still get increasing timestamps.
        a = cam.process(person_jpeg, received_at=clock.now())
        b = cam.process(person_jpeg, received_at=clock.now())
        assert b["t"] > a["t"] > first["t"] and b["ok"]
        # An estimate finishing late cannot replace the pose of a frame that arrived after it.
        newer = cam.current()
        cam.push(PoseSample.missing(0.0), received_at=clock.now() - 0.01)
        assert cam.current() is newer
        # A frame over the size limit is refused and leaves "no pose", not the previous one.
        big = cam.process(person_jpeg + bytes(10**5), received_at=clock.now())
        assert big["ok"] is False and "over" in big["error"]
        assert cam.current().ok is False
        assert cam.process(blank_jpeg, received_at=clock.now())["ok"] is False
        assert cam.status()["frames"] == 5 and cam.status()["bad_frames"] == 1
    finally:
        cam.close()


def test_replay_controller_takes_no_browser_frames(imported_db):
    with (
        start_controller(imported_db.url) as base,
        connect(_ws(base), additional_headers=_login()) as ws,
    ):
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=10)
        assert closed.value.rcvd.code == 1008 and "browser" in closed.value.rcvd.reason


def _state_when(base: str, ok, timeout_s: float = 30.0) -> dict:
    """The controller's /state once ``ok`` holds for it (the last one read if it never does)."""
    deadline = time.monotonic() + timeout_s
    while True:
        st = httpx.get(base + "/state").json()
        if ok(st) or time.monotonic() > deadline:
            return st
        time.sleep(0.05)


def _new_trial(db) -> tuple[int, int]:
    """A replayed WoZ episode (its performer joints move the simulated wizard) and a new trial."""
    src, trial = replay_and_trial(db, "wizard_of_oz", study_id=3)
    return src.id, trial


@pytest.mark.slow
def test_episode_records_browser_poses(browser_controller, imported_db, person_jpeg):
    base = browser_controller
    replay, trial = _new_trial(imported_db)
    steps, period = 60, 0.05
    acked: list[np.ndarray] = []
    latencies: list[float] = []
    failures: list[str] = []
    # (sent, answered) per frame, on this process's clock: a frame's pose is the newest from
    # about when its ack comes until the next frame's ack comes.
    frame_times: list[tuple[float, float]] = []
    stop = threading.Event()

    def stream(ws) -> None:
        """A page at the step rate: a frame, its ack, the rest of the period, until told."""
        while not stop.is_set():
            t0 = time.perf_counter()
            a, _ = _send(ws, person_jpeg)
            frame_times.append((t0, time.perf_counter()))
            if not a["ok"]:
                failures.append(json.dumps(a))
            else:
                acked.append(np.r_[a["wrist"], a["elbow"]])
                latencies.append(a["latency_ms"])
            time.sleep(max(0.0, period - (time.perf_counter() - t0)))

    with connect(_ws(base), additional_headers=_login()) as ws:
        json.loads(ws.recv(timeout=10))
        sender = threading.Thread(target=stream, args=(ws,), daemon=True)
        sender.start()
        while not acked:  # the pose is there before the episode starts
            time.sleep(0.01)
        body = {"trial_id": trial, "mode": "wizard_of_oz", "study_id": 3,
                "replay_episode_id": replay, "steps": steps, "step_period": period}  # fmt: skip
        r = ControllerClient(base, os.environ["APP_SECRET_KEY"]).post("/episodes", body)
        assert r.status_code == 200, r.text
        eid = r.json()["episode_id"]
        # Frames for the first half of the episode, then none.
        while (stopped_at := httpx.get(base + "/state").json()["step"] or 0) < steps // 2:
            time.sleep(0.01)
        stop.set()
        # The step when the last frame was sent is at most this (read after the stop).
        stopped_by = httpx.get(base + "/state").json()["step"] or steps
        sender.join(timeout=10)
        deadline = time.monotonic() + 15
        while httpx.get(base + "/state").json()["running"]:
            assert time.monotonic() < deadline, "episode did not end"
            time.sleep(0.1)
    assert failures == []
    with imported_db.read() as s:
        rows = s.execute(
            select(Step.t, Step.observation).where(Step.episode_id == eid).order_by(Step.t)
        ).all()
    assert [t for t, _ in rows] == list(range(steps))
    recorded = [None if o is None else np.asarray(o) for _, o in rows]
    # While frames arrive a step has no pose only while the newest pose is older than
    # max_age_s, which happens only when the next frame's ack came more than max_age_s after
    # the previous frame was sent (a loaded machine: the estimate took that long). Each such
    # stale interval may cost its length in steps plus one at each edge; on an idle machine
    # there are none, and every step has a pose. A recorded pose is always one the page sent.
    stale = [b[1] - a[0] - MAX_AGE_S for a, b in itertools.pairwise(frame_times)]
    allowed = sum(int(np.ceil(x / period)) + 2 for x in stale if x > 0)
    missing = [k for k in range(stopped_at - 1) if recorded[k] is None]
    assert len(missing) <= allowed, (missing, [round(x, 3) for x in stale if x > 0])
    for k in range(stopped_at - 1):
        if recorded[k] is not None:
            assert min(np.abs(recorded[k] - a).max() for a in acked) < 1e-12
    # After the last frame a pose lasts max_age_s (plus the steps /state took to notice), never
    # to the end of the episode.
    last_pose = max(k for k, o in enumerate(recorded) if o is not None)
    assert last_pose <= stopped_by + int(np.ceil(MAX_AGE_S / period)) + 2
    assert all(o is None for o in recorded[last_pose + 1 :]) and last_pose < steps - 1
    st = httpx.get(base + "/state").json()
    assert st["last_episode"]["no_pose_steps"] == sum(o is None for o in recorded)
    print(f"\nper-frame latency (receive → estimate → ack), {len(latencies)} frames during an "
          f"episode: p50 {statistics.median(latencies):.1f} ms, "
          f"p99 {np.percentile(latencies, 99):.1f} ms")  # fmt: skip


# -- the real page in Chromium --------------------------------------------------------------

CAMERA_ARGS = [
    *CHROMIUM_ARGS,
    "--use-fake-ui-for-media-stream",
    # The file below is the fake camera only when fake devices replace the real ones.
    "--use-fake-device-for-media-stream",
]


@pytest.mark.browser
def test_camera_page_in_chromium(browser_controller, person_jpeg, tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api")
    if not CHROMIUM.exists():
        pytest.skip(f"Chromium not installed at {CHROMIUM} (set APP_TEST_CHROMIUM)")
    # Chromium's fake camera plays an MJPEG file: concatenated JPEG frames.
    video = tmp_path / "astronaut.mjpeg"
    video.write_bytes(person_jpeg * 20)
    args = [*CAMERA_ARGS, f"--use-file-for-fake-video-capture={video}"]
    errors: list[str] = []
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=args)
        try:
            page = browser.new_page()
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(browser_controller + "/camera?ticket=" + _ticket())
            page.wait_for_function(
                "window.cameraStats && window.cameraStats.ok >= 10", timeout=30_000
            )
            stats = page.evaluate("window.cameraStats")
            assert stats["last"]["ok"] is True
            _plausible_arm(stats["last"]["wrist"], stats["last"]["elbow"])
            # One frame in flight: every frame sent so far was answered, or is the one in flight.
            assert stats["sent"] - stats["acks"] in (0, 1)
            # /state's pose_ok says the newest pose is younger than max_age now; on a loaded
            # machine one /state read can fall between two slow estimates, so wait for it.
            st = _state_when(browser_controller, lambda s: s["pose_ok"] is True)
            assert st["browser_camera"]["connected"] is True and st["pose_ok"] is True
            assert "pose" in page.text_content("#pose")
        finally:
            browser.close()
    assert errors == []
