"""Build an offline MediaPipe pose model ``build/pose_landmarker_{lite,full,heavy}.task``.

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

Lite and heavy (``--model lite|heavy``): the detector is the same for all three BlazePose GHUM
variants, but no wheel on the registry carries ``pose_landmark_lite.tflite`` or
``pose_landmark_heavy.tflite``: the 0.10.21 wheel has only ``pose_landmark_full.tflite`` under
``mediapipe/modules/pose_landmark/``, and its own ``solutions/pose.py`` downloads the other two
from MediaPipe's GitHub repository at run time, which cannot happen here. A lab that has the
file (from the MediaPipe repository, Apache-2.0) passes it with ``--landmark-tflite PATH`` and
the bundle is built offline the same way; without it the build stops and says which file is
missing where.

Usage: ``python scripts/build_pose_model.py [--model full|lite|heavy] [--landmark-tflite PATH]
[--out build/pose_landmarker_MODEL.task] [--keep-venv] [--force]``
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
MODELS = ("lite", "full", "heavy")
DEFAULT_OUT = ROOT / "build" / "pose_landmarker_full.task"
MEDIAPIPE_SOURCE = "mediapipe==0.10.21"
# 0.10.21 was built against numpy 1.x and protobuf 4.x; newer ones break its imports.
BUILD_REQUIREMENTS = [MEDIAPIPE_SOURCE, "numpy<2", "protobuf<5"]
DETECTOR_IN_WHEEL = "mediapipe/modules/pose_detection/pose_detection.tflite"
LANDMARKER_IN_WHEEL = "mediapipe/modules/pose_landmark/pose_landmark_full.tflite"


def default_out(model: str) -> Path:
    return ROOT / "build" / f"pose_landmarker_{model}.task"


def landmarker_in_wheel(model: str) -> str:
    return f"mediapipe/modules/pose_landmark/pose_landmark_{model}.tflite"


class MissingModelFile(RuntimeError):
    """A TFLite file the requested model needs is in no registry package and was not given."""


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
    model: str = "full",
    landmark_tflite: Path | None = None,
) -> Path:
    """Build (or keep) the pose bundle of ``model`` at ``out``; returns ``out``.

    The landmark TFLite comes from the 0.10.21 wheel, or from ``landmark_tflite`` when given
    (the only way to lite and heavy, see the module docstring). A lock file beside ``out``
    serialises concurrent builds (two test processes may ask at once); the second one finds
    the finished bundle and returns.
    """
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, not {model!r}")
    if landmark_tflite is not None:
        landmark_tflite = Path(landmark_tflite).resolve()
        if not landmark_tflite.is_file():
            raise MissingModelFile(f"--landmark-tflite {landmark_tflite} is not a file")
    out = Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_name(out.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not force and is_built(out):
            return out
        if landmark_tflite is None and model != "full":
            raise MissingModelFile(
                f"{MEDIAPIPE_SOURCE} wheel lacks {landmarker_in_wheel(model)} (it carries only "
                f"{LANDMARKER_IN_WHEEL}; MediaPipe downloads the {model} model from its GitHub "
                "repository at run time, and no registry package we checked carries it): "
                "pass the file with --landmark-tflite PATH"
            )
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
            lmk = landmark_tflite or Path(site) / LANDMARKER_IN_WHEEL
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
    ap.add_argument("--model", choices=MODELS, default="full")
    ap.add_argument(
        "--landmark-tflite", type=Path, default=None,
        help="pose_landmark_MODEL.tflite to bundle (needed for lite and heavy)",
    )  # fmt: skip
    ap.add_argument(
        "--out", type=Path, default=None, help="default build/pose_landmarker_MODEL.task"
    )
    ap.add_argument("--venv", type=Path, default=None, help="throw-away venv folder")
    ap.add_argument("--keep-venv", action="store_true")
    ap.add_argument("--force", action="store_true", help="rebuild even if cached")
    args = ap.parse_args(argv)
    out = args.out or default_out(args.model)
    cached = not args.force and is_built(out.resolve())
    try:
        path = build_pose_model(
            out, args.venv, args.keep_venv, args.force,
            model=args.model, landmark_tflite=args.landmark_tflite,
        )  # fmt: skip
    except MissingModelFile as e:
        print(f"cannot build the {args.model} pose model: {e}", file=sys.stderr)
        return 2
    print(f"{'cached' if cached else 'built'}: {path} sha256 {sha256_of(path)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
