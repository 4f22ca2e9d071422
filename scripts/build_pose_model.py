"""Build the offline MediaPipe pose model ``build/pose_landmarker_full.task``.

MediaPipe 1.x ships no model and nothing may be downloaded at run time, but the MediaPipe
0.10.21 wheel (on the package registry) carries the BlazePose GHUM "full" detector and
landmark models as plain TFLite files. The 1.x ``PoseLandmarker`` accepts them once they
are bundled into a ``.task`` model-asset bundle with image-input metadata added
(see ../shared/notes/dependencies.md, "A pose model that works offline"):

* ``pose_detector.tflite`` = ``mediapipe/modules/pose_detection/pose_detection.tflite``,
  input normalised with mean 127.5 / std 127.5 (pixels to [-1, 1]);
* ``pose_landmarks_detector.tflite`` = ``mediapipe/modules/pose_landmark/pose_landmark_full.tflite``,
  input normalised with mean 0 / std 255 (pixels to [0, 1]).

0.10.21 needs numpy < 2 and protobuf < 5, so it cannot live in the app's venv: the script
makes a throw-away venv, installs it there from the registry, runs the metadata writer and
bundler that ship in that wheel, writes the bundle plus a ``.sha256`` sidecar, and deletes
the venv. It is idempotent: when the bundle exists and its sidecar matches, it does nothing.
The models are Apache-2.0 (MediaPipe).

Usage: ``python scripts/build_pose_model.py [--out build/pose_landmarker_full.task]
[--keep-venv] [--force]``
"""

from __future__ import annotations

import argparse
import fcntl
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "build" / "pose_landmarker_full.task"
MEDIAPIPE_SOURCE = "mediapipe==0.10.21"
# 0.10.21 was built against numpy 1.x and protobuf 4.x; newer ones break its imports.
BUILD_REQUIREMENTS = [MEDIAPIPE_SOURCE, "numpy<2", "protobuf<5"]
DETECTOR_IN_WHEEL = "mediapipe/modules/pose_detection/pose_detection.tflite"
LANDMARKER_IN_WHEEL = "mediapipe/modules/pose_landmark/pose_landmark_full.tflite"

# Runs inside the throw-away venv; argv: detector, landmarker, output bundle.
_BUNDLE_PROGRAM = r"""
import os, sys
from mediapipe.tasks.python.metadata.metadata_writers import (
    metadata_writer as mw, model_asset_bundle_utils as mab, writer_utils as wu)

def with_metadata(path, mean, std):
    buf = bytearray(open(path, "rb").read())
    w = (mw.MetadataWriter.create(buf).add_general_info(os.path.basename(path))
         .add_image_input(norm_mean=[mean], norm_std=[std]))
    for name in wu.get_output_tensor_names(bytes(buf)):
        w.add_feature_output(name=name)
    return bytes(w.populate()[0])

det, lmk, out = sys.argv[1:4]
mab.create_model_asset_bundle({
    "pose_detector.tflite": with_metadata(det, 127.5, 127.5),
    "pose_landmarks_detector.tflite": with_metadata(lmk, 0.0, 255.0),
}, out)
"""


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def sidecar_path(model: Path) -> Path:
    return model.with_name(model.name + ".sha256")


def is_built(model: Path) -> bool:
    """True when the bundle exists and its sha256 sidecar names its current content."""
    side = sidecar_path(model)
    if not (model.is_file() and side.is_file()):
        return False
    recorded = side.read_text().split()
    return bool(recorded) and recorded[0] == sha256_of(model)


def _run(cmd: list[str], log: list[str]) -> None:
    log.append("$ " + " ".join(cmd))
    proc = subprocess.run(cmd, capture_output=True, text=True)
    log.append(proc.stdout[-4000:] + proc.stderr[-4000:])
    if proc.returncode != 0:
        raise RuntimeError(
            f"command failed ({proc.returncode}): {' '.join(cmd)}\n{proc.stderr[-4000:]}"
        )


def build_pose_model(
    out: Path = DEFAULT_OUT,
    venv_dir: Path | None = None,
    keep_venv: bool = False,
    force: bool = False,
    python: str = sys.executable,
) -> Path:
    """Build (or keep) the pose bundle at ``out``; returns ``out``.

    A lock file beside ``out`` serialises concurrent builds (two test processes may ask at
    once); the second one finds the finished bundle and returns.
    """
    out = Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_name(out.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not force and is_built(out):
            return out
        venv = Path(venv_dir) if venv_dir else out.parent / "mediapipe-0.10.21-venv"
        log: list[str] = []
        if venv.exists():
            shutil.rmtree(venv)
        try:
            _run([python, "-m", "venv", str(venv)], log)
            vpy = str(venv / "bin" / "python")
            _run([vpy, "-m", "pip", "install", "-q", "--disable-pip-version-check",
                  *BUILD_REQUIREMENTS], log)  # fmt: skip
            site = subprocess.run(
                [vpy, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                capture_output=True, text=True, check=True,
            ).stdout.strip()  # fmt: skip
            det = Path(site) / DETECTOR_IN_WHEEL
            lmk = Path(site) / LANDMARKER_IN_WHEEL
            for f in (det, lmk):
                if not f.is_file():
                    raise RuntimeError(f"{MEDIAPIPE_SOURCE} wheel lacks {f}")
            # Write next to the target and rename, so a killed build never leaves a bundle
            # that looks finished.
            fd, tmp = tempfile.mkstemp(dir=out.parent, suffix=".task.tmp")
            os.close(fd)
            try:
                _run([vpy, "-c", _BUNDLE_PROGRAM, str(det), str(lmk), tmp], log)
                digest = sha256_of(Path(tmp))
                os.chmod(tmp, 0o644)  # mkstemp makes it owner-only
                os.replace(tmp, out)
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
            sidecar_path(out).write_text(f"{digest}  {out.name}\n")
        finally:
            if not keep_venv and venv.exists():
                shutil.rmtree(venv, ignore_errors=True)
        return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--venv", type=Path, default=None, help="throw-away venv folder")
    ap.add_argument("--keep-venv", action="store_true")
    ap.add_argument("--force", action="store_true", help="rebuild even if cached")
    args = ap.parse_args(argv)
    cached = not args.force and is_built(args.out.resolve())
    path = build_pose_model(args.out, args.venv, args.keep_venv, args.force)
    print(f"{'cached' if cached else 'built'}: {path} sha256 {sha256_of(path)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
