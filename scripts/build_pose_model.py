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
variants, but the 0.10.21 wheel has only ``pose_landmark_full.tflite`` (its ``solutions/pose.py``
downloads the other two at run time). The web package of the same legacy Pose solution,
``@mediapipe/pose`` 0.5.1675469404 on the npm registry (Apache-2.0), carries all three landmark
models; its full one is byte for byte the wheel's (same sha256), so its lite and heavy are the
matching variants. The script fetches that package's tarball over HTTPS from the registry
(``--npm-registry``), checks the tarball's and the landmark file's pinned sha256, caches the
tarball in ``build/`` and bundles the file as for full. ``--landmark-tflite PATH`` bundles a
file a lab brings instead. Several ``--model`` options build in one throw-away venv.

Usage: ``python scripts/build_pose_model.py [--model full|lite|heavy ...] [--landmark-tflite PATH]
[--out build/pose_landmarker_MODEL.task] [--npm-registry URL] [--keep-venv] [--force]``
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODELS = ("lite", "full", "heavy")
DEFAULT_OUT = ROOT / "build" / "pose_landmarker_full.task"
MEDIAPIPE_SOURCE = "mediapipe==0.10.21"
# 0.10.21 was built against numpy 1.x and protobuf 4.x; newer ones break its imports.
BUILD_REQUIREMENTS = [MEDIAPIPE_SOURCE, "numpy<2", "protobuf<5"]
DETECTOR_IN_WHEEL = "mediapipe/modules/pose_detection/pose_detection.tflite"
LANDMARKER_IN_WHEEL = "mediapipe/modules/pose_landmark/pose_landmark_full.tflite"


# The legacy Pose solution's web package (see the module docstring), pinned by content.
NPM_PACKAGE = "@mediapipe/pose"
NPM_VERSION = "0.5.1675469404"
NPM_REGISTRY = "https://registry.npmjs.org"
NPM_TARBALL_SHA256 = "8bb349a7b3a3ba699df23be804ddd3b3eab810b50b15406894be257859388a84"
NPM_LANDMARK_SHA256 = {
    "lite": "f17bfbecadb61c3be1baa8b8d851cc6619c870a87167b32848ad20db306b9d61",
    "full": "e9a5c5cb17f736fafd4c2ec1da3b3d331d6edbe8a0d32395855aeb2cdfd64b9f",
    "heavy": "59e42d71bcd44cbdbabc419f0ff76686595fd265419566bd4009ef703ea8e1fe",
}


def default_out(model: str) -> Path:
    return ROOT / "build" / f"pose_landmarker_{model}.task"


class MissingModelFile(RuntimeError):
    """A TFLite file the requested model needs could not be had (not fetched, not given)."""


def npm_tarball_url(registry: str = NPM_REGISTRY) -> str:
    return f"{registry.rstrip('/')}/{NPM_PACKAGE}/-/pose-{NPM_VERSION}.tgz"


def fetch_npm_landmark(
    model: str, cache_dir: Path, registry: str = NPM_REGISTRY, timeout_s: float = 120.0
) -> Path:
    """``pose_landmark_<model>.tflite`` from the npm package, checked against its pinned
    sha256; the tarball is kept in ``cache_dir`` (and checked again when reused)."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    tarball = cache_dir / f"mediapipe-pose-{NPM_VERSION}.tgz"
    url = npm_tarball_url(registry)
    if not (tarball.is_file() and sha256_of(tarball) == NPM_TARBALL_SHA256):
        fd, tmp = tempfile.mkstemp(dir=cache_dir, suffix=".tgz.tmp")
        try:
            with os.fdopen(fd, "wb") as f, urllib.request.urlopen(url, timeout=timeout_s) as r:
                shutil.copyfileobj(r, f, 1 << 20)
            got = sha256_of(Path(tmp))
            if got != NPM_TARBALL_SHA256:
                raise MissingModelFile(
                    f"{url} has sha256 {got}, not the pinned {NPM_TARBALL_SHA256}: refused"
                )
            os.replace(tmp, tarball)
        except (urllib.error.URLError, OSError, ValueError) as e:
            raise MissingModelFile(
                f"cannot fetch {NPM_PACKAGE}@{NPM_VERSION} (which carries "
                f"pose_landmark_{model}.tflite) from {url}: {e}; pass the file with "
                "--landmark-tflite PATH"
            ) from None
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    member = f"package/pose_landmark_{model}.tflite"
    out = cache_dir / f"pose_landmark_{model}.tflite"
    with tarfile.open(tarball) as tf:
        src = tf.extractfile(member)
        if src is None:
            raise MissingModelFile(f"{tarball} holds no {member}")
        with src, out.open("wb") as f:
            shutil.copyfileobj(src, f, 1 << 20)
    got = sha256_of(out)
    if got != NPM_LANDMARK_SHA256[model]:
        out.unlink()
        raise MissingModelFile(f"{member} has sha256 {got}, not the pinned one: refused")
    return out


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


@contextlib.contextmanager
def _builder_venv(
    venv: Path, python: str, keep: bool, log: list[str]
) -> Iterator[tuple[str, Path]]:
    """A fresh venv with the 0.10.21 wheel: (its python, its site-packages)."""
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
        yield vpy, Path(site)
    finally:
        if not keep and venv.exists():
            shutil.rmtree(venv, ignore_errors=True)


def _bundle(vpy: str, det: Path, lmk: Path, out: Path, log: list[str]) -> None:
    for f in (det, lmk):
        if not f.is_file():
            raise RuntimeError(f"{f} is missing")
    # Written next to the target and renamed, so a killed build never leaves a bundle that
    # looks finished.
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


def build_pose_models(
    targets: dict[str, Path],
    venv_dir: Path | None = None,
    keep_venv: bool = False,
    force: bool = False,
    python: str = sys.executable,
    landmark_tflite: Path | None = None,
    npm_registry: str = NPM_REGISTRY,
) -> dict[str, Path]:
    """Build (or keep) each model's bundle, ``{model: out}``; one venv for all of them.

    The full landmark TFLite comes from the 0.10.21 wheel, lite and heavy from the npm package
    (module docstring); ``landmark_tflite`` replaces the file of the one model asked for. A
    lock file beside each bundle serialises concurrent builds (two test processes may ask at
    once); the second one finds the finished bundle and returns.
    """
    for model in targets:
        if model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, not {model!r}")
    if landmark_tflite is not None:
        if len(targets) != 1:
            raise ValueError("--landmark-tflite goes with exactly one --model")
        landmark_tflite = Path(landmark_tflite).resolve()
        if not landmark_tflite.is_file():
            raise MissingModelFile(f"--landmark-tflite {landmark_tflite} is not a file")
    outs = {m: Path(o).resolve() for m, o in targets.items()}
    with contextlib.ExitStack() as stack:
        todo: dict[str, Path] = {}
        for model, out in outs.items():
            out.parent.mkdir(parents=True, exist_ok=True)
            lock = stack.enter_context(open(out.with_name(out.name + ".lock"), "w"))
            fcntl.flock(lock, fcntl.LOCK_EX)
            if force or not is_built(out):
                todo[model] = out
        if not todo:
            return outs
        # Fetched before the venv is made: a registry that cannot be reached fails fast.
        lmk: dict[str, Path] = {}
        for model, out in todo.items():
            if landmark_tflite is not None:
                lmk[model] = landmark_tflite
            elif model != "full":
                lmk[model] = fetch_npm_landmark(model, out.parent / "npm", npm_registry)
        first = next(iter(todo.values()))
        venv = Path(venv_dir) if venv_dir else first.parent / "mediapipe-0.10.21-venv"
        log: list[str] = []
        with _builder_venv(venv, python, keep_venv, log) as (vpy, site):
            for model, out in todo.items():
                _bundle(vpy, site / DETECTOR_IN_WHEEL, lmk.get(model, site / LANDMARKER_IN_WHEEL),
                        out, log)  # fmt: skip
    return outs


def build_pose_model(
    out: Path = DEFAULT_OUT,
    venv_dir: Path | None = None,
    keep_venv: bool = False,
    force: bool = False,
    python: str = sys.executable,
    model: str = "full",
    landmark_tflite: Path | None = None,
    npm_registry: str = NPM_REGISTRY,
) -> Path:
    """One model's bundle at ``out`` (:func:`build_pose_models`)."""
    return build_pose_models(
        {model: out}, venv_dir, keep_venv, force, python, landmark_tflite, npm_registry
    )[model]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--model", choices=MODELS, action="append", default=None,
        help="full (default), lite or heavy; repeat it to build several in one venv",
    )  # fmt: skip
    ap.add_argument(
        "--landmark-tflite", type=Path, default=None,
        help="pose_landmark_MODEL.tflite to bundle instead of the fetched one (one --model)",
    )  # fmt: skip
    ap.add_argument(
        "--out", type=Path, default=None,
        help="default build/pose_landmarker_MODEL.task (one --model)",
    )  # fmt: skip
    ap.add_argument("--npm-registry", default=NPM_REGISTRY, help="where lite and heavy come from")
    ap.add_argument("--venv", type=Path, default=None, help="throw-away venv folder")
    ap.add_argument("--keep-venv", action="store_true")
    ap.add_argument("--force", action="store_true", help="rebuild even if cached")
    args = ap.parse_args(argv)
    models = list(dict.fromkeys(args.model or ["full"]))
    if args.out is not None and len(models) != 1:
        print("--out goes with exactly one --model", file=sys.stderr)
        return 2
    targets = {m: (args.out if args.out is not None else default_out(m)) for m in models}
    cached = {m: not args.force and is_built(Path(o).resolve()) for m, o in targets.items()}
    try:
        paths = build_pose_models(
            targets, args.venv, args.keep_venv, args.force,
            landmark_tflite=args.landmark_tflite, npm_registry=args.npm_registry,
        )  # fmt: skip
    except (MissingModelFile, ValueError) as e:
        print(f"cannot build the {'/'.join(models)} pose model: {e}", file=sys.stderr)
        return 2
    for m, path in paths.items():
        print(f"{'cached' if cached[m] else 'built'}: {path} sha256 {sha256_of(path)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
