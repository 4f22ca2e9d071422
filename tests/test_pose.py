"""Pose sources with the real offline model (built once into build/ if missing)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from skimage import data as skdata

from app.controller.pose import (
    BUILD_COMMAND,
    DEFAULT_MODEL_PATH,
    MediaPipePoseSource,
    PoseEstimator,
    PoseModelError,
    PoseSample,
    PoseSourceError,
    ReplayPoseSource,
    check_pose_model,
)
from tests.harness.episodes import make_episode

ROOT = Path(__file__).resolve().parents[1]
BUILD_SCRIPT = ROOT / "scripts" / "build_pose_model.py"


@pytest.fixture(scope="session")
def pose_model() -> Path:
    try:
        check_pose_model(DEFAULT_MODEL_PATH)
    except PoseModelError:
        # ~1 min once: a throw-away venv with mediapipe 0.10.21 from the registry.
        subprocess.run([sys.executable, str(BUILD_SCRIPT)], check=True, timeout=900)
        check_pose_model(DEFAULT_MODEL_PATH)
    return DEFAULT_MODEL_PATH


@pytest.fixture(scope="session")
def astronaut() -> np.ndarray:
    return np.ascontiguousarray(skdata.astronaut())  # 512x512 RGB, upper body


def _frame_640x480(rgb: np.ndarray) -> np.ndarray:
    """The photo letterboxed into a 640x480 frame, like a webcam image of a person."""
    frame = np.zeros((480, 640, 3), np.uint8)
    small = cv2.resize(rgb, (480, 480), interpolation=cv2.INTER_AREA)
    frame[:, 80:560] = small
    return frame


def test_check_pose_model_messages(pose_model, tmp_path):
    with pytest.raises(PoseModelError, match=f"not found.*{BUILD_COMMAND}"):
        check_pose_model(tmp_path / "nothing.task")
    copy = tmp_path / "m.task"
    shutil.copy(pose_model, copy)
    with pytest.raises(PoseModelError, match="no m.task.sha256"):
        check_pose_model(copy)
    shutil.copy(pose_model.with_name(pose_model.name + ".sha256"), tmp_path / "m.task.sha256")
    check_pose_model(copy)
    with copy.open("r+b") as f:  # one flipped byte
        f.seek(1000)
        b = f.read(1)
        f.seek(1000)
        f.write(bytes([b[0] ^ 0xFF]))
    with pytest.raises(PoseModelError, match="does not match"):
        check_pose_model(copy)


def test_build_script_is_cached(pose_model):
    before = pose_model.stat().st_mtime_ns
    out = subprocess.run(
        [sys.executable, str(BUILD_SCRIPT)], capture_output=True, text=True, timeout=60, check=True
    )
    assert out.stdout.startswith("cached:")
    assert pose_model.stat().st_mtime_ns == before


def test_astronaut_pose_is_found_and_plausible(pose_model, astronaut):
    with PoseEstimator(pose_model) as est:
        s = est.estimate(astronaut, 0)
    assert s.ok and s.wrist is not None and s.elbow is not None
    assert np.all(np.isfinite(s.wrist)) and np.all(np.isfinite(s.elbow))
    # World landmarks are metres around the hips: an upper body lies within a metre of them,
    # and an adult forearm (elbow to wrist) is roughly 0.2-0.3 m.
    assert np.all(np.abs(np.r_[s.wrist, s.elbow]) < 1.0)
    assert 0.12 < np.linalg.norm(s.wrist - s.elbow) < 0.40
    assert 0.0 <= s.visibility <= 1.0
    assert s.observation().shape == (6,)


def test_blank_image_has_no_pose(pose_model):
    with PoseEstimator(pose_model) as est:
        s = est.estimate(np.zeros((480, 640, 3), np.uint8), 0)
    assert not s.ok and s.wrist is None and s.elbow is None
    with pytest.raises(ValueError, match="no pose"):
        s.observation()


def test_jpeg_frames_from_a_browser(pose_model, astronaut):
    frame = _frame_640x480(astronaut)
    ok, jpeg = cv2.imencode(
        ".jpg", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90]
    )
    assert ok
    with PoseEstimator(pose_model) as a, PoseEstimator(pose_model) as b:
        raw = a.estimate(frame, 10)
        via_jpeg = b.estimate_jpeg(jpeg.tobytes(), 10)
        assert raw.ok and via_jpeg.ok
        # The astronaut's right wrist is at the image edge (visibility ~0.1), so its world
        # depth is the loosest coordinate: JPEG at quality 90 moved it by ~8 cm in z here and
        # by < 2 cm in the image plane. Bounds: 3 cm in x, y; 15 cm in 3-D.
        for raw_p, jpeg_p in ((raw.wrist, via_jpeg.wrist), (raw.elbow, via_jpeg.elbow)):
            assert np.all(np.abs(raw_p[:2] - jpeg_p[:2]) < 0.03)
            assert np.linalg.norm(raw_p - jpeg_p) < 0.15
        with pytest.raises(ValueError, match="not after"):
            b.estimate_jpeg(jpeg.tobytes(), 10)
        with pytest.raises(ValueError, match="decodable"):
            b.estimate_jpeg(b"not a jpeg", 20)


def test_video_file_frames_and_person_leaving(pose_model, astronaut, tmp_path):
    path = tmp_path / "greeting.avi"
    fps = 20.0
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (640, 480))
    assert writer.isOpened()
    person = cv2.cvtColor(_frame_640x480(astronaut), cv2.COLOR_RGB2BGR)
    for _ in range(8):
        writer.write(person)
    for _ in range(4):  # the person walks out of view
        writer.write(np.zeros((480, 640, 3), np.uint8))
    writer.release()

    with MediaPipePoseSource(path, pose_model) as src:
        samples = list(src)
    assert len(samples) == 12
    ts = np.array([s.t for s in samples])
    assert np.all(np.diff(ts) > 0)
    assert np.allclose(ts, np.arange(12) / fps, atol=1e-3)
    assert all(s.ok for s in samples[:8])
    # No stale numbers once the person is gone: the tracker must not carry the last pose.
    assert not any(s.ok for s in samples[-3:])
    assert all(s.wrist is None for s in samples[-3:])
    # VIDEO mode crops each frame around the previous landmarks, so even a still image
    # gives a track that wanders. Seen here: <= 4.5 cm in the image plane (x, y) but up
    # to 15 cm in depth (z), which a single camera estimates worst. The track must stay
    # the same arm: x, y within 6 cm, z within 25 cm, a plausible forearm on every frame.
    wrists = np.array([s.wrist for s in samples[:8]])
    elbows = np.array([s.elbow for s in samples[:8]])
    for track in (wrists, elbows):
        spread = np.ptp(track, axis=0)
        assert spread[:2].max() < 0.06 and spread[2] < 0.25
    forearm = np.linalg.norm(wrists - elbows, axis=1)
    assert np.all((forearm > 0.12) & (forearm < 0.40))


def test_video_source_errors(pose_model, tmp_path):
    with pytest.raises(PoseSourceError, match="cannot open video file"):
        MediaPipePoseSource(tmp_path / "missing.avi", pose_model)
    with pytest.raises(PoseModelError):
        PoseEstimator(tmp_path / "missing.task")


def test_replay_source_over_an_episode():
    obs = make_episode()["observation"]
    src = ReplayPoseSource(obs, step_s=0.05, t0=1.0)
    samples = list(src)
    assert len(samples) == len(obs) == len(src)
    assert [s.t for s in samples] == pytest.approx(1.0 + 0.05 * np.arange(len(obs)))
    assert np.array_equal(np.array([s.observation() for s in samples]), obs)
    assert src.read() is None
    assert src.sample_at(1.0 + 0.05 * 7 + 0.01).t == pytest.approx(1.35)
    assert src.sample_at(0.99) is None and src.sample_at(1.0 + 0.05 * 60) is None
    gap = obs.copy()
    gap[3] = np.nan
    s = ReplayPoseSource(gap).sample_at(0.15)
    assert isinstance(s, PoseSample) and not s.ok and s.wrist is None


# -- models and options (issue 17) ---------------------------------------------------------------


def test_model_names_and_running_modes(pose_model, astronaut, tmp_path):
    from app.config import Settings
    from app.controller.pose import POSE_MODELS, model_path_for

    assert POSE_MODELS == ("lite", "full", "heavy")
    assert model_path_for("full") == DEFAULT_MODEL_PATH
    with pytest.raises(ValueError, match="pose model must be one of"):
        model_path_for("medium")
    assert Settings(data_dir=tmp_path).pose_model == "full"
    assert Settings(data_dir=tmp_path, pose_model="lite").pose_model == "lite"
    with pytest.raises(ValueError):
        Settings(data_dir=tmp_path, pose_model="medium")
    # A lite/heavy bundle that is not built says how to build it.
    missing_lite = tmp_path / "pose_landmarker_lite.task"
    with pytest.raises(PoseModelError, match="build_pose_model.py --model lite`"):
        check_pose_model(missing_lite)
    # IMAGE mode detects afresh on every frame; it finds the same arm as VIDEO mode.
    with PoseEstimator(pose_model) as v, PoseEstimator(pose_model, running_mode="image") as i:
        sv, si = v.estimate(astronaut, 0), i.estimate(astronaut, 0)
    assert sv.ok and si.ok
    assert np.linalg.norm(sv.wrist - si.wrist) < 0.05
    with pytest.raises(ValueError, match="running_mode"):
        PoseEstimator(pose_model, running_mode="live")


def _build(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(BUILD_SCRIPT), *args], capture_output=True, text=True, timeout=120
    )


def test_build_script_refuses_what_it_cannot_fetch_or_check(tmp_path):
    import http.server
    import threading

    # A registry that cannot be reached: exit 2, one message naming the package and the way
    # out, and no bundle that looks finished.
    out = _build("--model", "lite", "--out", str(tmp_path / "l.task"),
                 "--npm-registry", "http://127.0.0.1:9")  # fmt: skip
    assert out.returncode == 2, out.stdout
    assert "cannot fetch @mediapipe/pose@0.5.1675469404" in out.stderr
    assert "pose_landmark_lite.tflite" in out.stderr and "--landmark-tflite" in out.stderr
    assert not (tmp_path / "l.task").exists()

    # A registry that answers with other bytes than the pinned tarball: refused by sha256.
    class Wrong(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - http.server's name
            body = b"not the pinned tarball"
            self.send_response(200)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: object) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Wrong)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        out = _build("--model", "heavy", "--out", str(tmp_path / "h.task"),
                     "--npm-registry", f"http://127.0.0.1:{server.server_port}")  # fmt: skip
    finally:
        server.shutdown()
    assert out.returncode == 2
    assert "not the pinned" in out.stderr and "refused" in out.stderr
    assert not (tmp_path / "h.task").exists()
    assert not list((tmp_path / "npm").glob("*.tgz")), "a refused download must not be cached"

    out = _build("--model", "heavy", "--landmark-tflite", str(tmp_path / "none.tflite"),
                 "--out", str(tmp_path / "h.task"))  # fmt: skip
    assert out.returncode == 2 and "is not a file" in out.stderr
    out = _build("--model", "lite", "--model", "heavy", "--out", str(tmp_path / "x.task"))
    assert out.returncode == 2 and "--out goes with exactly one --model" in out.stderr


@pytest.mark.parametrize("name", ["lite", "heavy"])
def test_other_models_find_the_astronaut_when_built(name, pose_model, astronaut):
    from app.controller.pose import model_path_for

    path = model_path_for(name)
    try:
        check_pose_model(path)
    except PoseModelError as e:
        pytest.skip(f"{name} not built (scripts/build_pose_model.py --model {name}): {e}")
    with PoseEstimator(path) as est, PoseEstimator(pose_model) as full:
        s, f = est.estimate(astronaut, 0), full.estimate(astronaut, 0)
    assert s.ok and 0.12 < np.linalg.norm(s.wrist - s.elbow) < 0.40
    # The same person's arm: within 15 cm of the Full model's (the wrist is at the image edge).
    assert np.linalg.norm(s.elbow - f.elbow) < 0.15
