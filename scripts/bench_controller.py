"""Benchmark of the control loop: per-stage timing (p50, p99) in real time.

(a) replayed published poses + simulated performer (moved by hand from the recorded joints) +
    simulated puppet, mode wizard_of_oz;
(b) a video file (written here from skimage.data.astronaut() frames with cv2.VideoWriter) +
    MediaPipe (build/pose_landmarker_full.task) + simulated puppet + a BC policy trained for a
    couple of epochs on the published natural episodes (its latency does not depend on training);
(c) as (a), in mode diversion:RBF-3, the heaviest transform (a small inverse-kinematics solve
    per step while the arm is away from home; "policy" is the transform's time).

Targets: p99 frame→command (capture + pose + policy + send) ≤ 33 ms; period jitter (start of a
step minus its deadline) p99 ≤ 5 ms. Other processes on the machine slow every figure here; the
load average is printed with them.

    .venv/bin/python scripts/bench_controller.py [--steps 200] [--data DIR] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.controller.loop import (  # noqa: E402
    ControlLoop,
    LoopConfig,
    ReplayPoseInput,
    ReplayWizard,
    VideoPoseInput,
)
from app.controller.modes import DiversionMode, FollowMode, PolicyMode  # noqa: E402
from app.controller.robot import MonotonicClock  # noqa: E402
from app.controller.sim_pepper import SimulatedPepper  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "datasets" / "process-oriented-framework" / "data"
TARGET_FRAME_TO_COMMAND_MS = 33.0
TARGET_JITTER_MS = 5.0


def write_video(path: Path, frames: int = 60, fps: float = 20.0) -> Path:
    import cv2
    from skimage.data import astronaut

    img = cv2.cvtColor(astronaut(), cv2.COLOR_RGB2BGR)
    img = cv2.resize(img, (640, 480))
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (640, 480))
    for k in range(frames):
        # A slow pan, so the tracker sees motion rather than one frozen frame.
        shift = int(10 * np.sin(k / 6))
        out.write(np.roll(img, shift, axis=1))
    out.release()
    return path


def tiny_policy(data_dir: Path, epochs: int):
    from app.bc import build_dataset, train_policies
    from app.bc.train import TrainConfig
    from app.services.published_reader import read_published

    d = read_published(data_dir)
    natural = [e.arrays for e in d.episodes if e.condition == "natural"]
    ds = build_dataset(natural, name="natural")
    return train_policies([ds], [0], TrainConfig(epochs=epochs))[0].policy


def summarise(timings: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    rows = {k: [t[k] for t in timings] for k in ("capture", "pose", "policy", "send", "total")}
    rows["frame_to_command"] = [t["capture"] + t["pose"] + t["policy"] + t["send"] for t in timings]
    rows["jitter"] = [abs(t["late"]) for t in timings]
    return {
        k: {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "max": float(np.max(v))}
        for k, v in rows.items()
    }  # fmt: skip


def run(loop: ControlLoop, mode, steps: int) -> tuple[dict, int]:
    loop.go_home()
    res = loop.run_episode(mode, None, steps=steps)
    # Drop the first step: it pays one-off costs (first inference, first frame decode).
    return summarise(res.timings[1:]), res.late_steps


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--data", type=Path, default=DATA)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)

    from app.services.published_reader import read_published

    d = read_published(args.data)
    woz = next(e for e in d.episodes if e.condition == "wizard_of_oz" and e.subject == 2)
    reps = int(np.ceil(args.steps / 60)) + 1
    clock = MonotonicClock()
    cfg = LoopConfig(steps=args.steps)
    results: dict[str, dict] = {}

    puppet, performer = SimulatedPepper(clock=clock), SimulatedPepper(clock=clock)
    puppet.connect()
    performer.connect()
    loop = ControlLoop(
        puppet, ReplayPoseInput(np.tile(woz.arrays["observation"], (reps, 1))),
        ReplayWizard(performer, np.tile(woz.arrays["joints"], (reps, 1))), clock, cfg,
    )  # fmt: skip
    results["a_replay_sim_woz"], late_a = run(loop, FollowMode(), args.steps)
    loop.pose = ReplayPoseInput(np.tile(woz.arrays["observation"], (reps, 1)))
    loop.performer = ReplayWizard(performer, np.tile(woz.arrays["joints"], (reps, 1)))
    results["c_replay_sim_diversion_rbf3"], late_c = run(loop, DiversionMode("RBF-3"), args.steps)

    policy = tiny_policy(args.data, args.epochs)
    with tempfile.TemporaryDirectory() as tmp:
        video = write_video(Path(tmp) / "astronaut.avi")
        pose = VideoPoseInput(str(video))
        puppet_b = SimulatedPepper(clock=clock)
        puppet_b.connect()
        loop_b = ControlLoop(puppet_b, pose, None, clock, cfg)
        try:
            results["b_video_mediapipe_sim_bc"], late_b = run(
                loop_b, PolicyMode(policy, None), args.steps
            )
        finally:
            pose.close()

    load = os.getloadavg()
    print(f"steps per run {args.steps}, period {cfg.step_period * 1e3:.0f} ms, "
          f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")  # fmt: skip
    header = f"{'run':28s} {'stage':17s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s}"
    print(header)
    print("-" * len(header))
    for run_name, stages in results.items():
        for stage, v in stages.items():
            print(f"{run_name:28s} {stage:17s} {v['p50']:8.2f} {v['p99']:8.2f} {v['max']:8.2f}")
    print()
    verdict = {}
    for run_name, stages, late in (
        ("a_replay_sim_woz", results["a_replay_sim_woz"], late_a),
        ("b_video_mediapipe_sim_bc", results["b_video_mediapipe_sim_bc"], late_b),
        ("c_replay_sim_diversion_rbf3", results["c_replay_sim_diversion_rbf3"], late_c),
    ):
        f2c, jit = stages["frame_to_command"]["p99"], stages["jitter"]["p99"]
        ok = f2c <= TARGET_FRAME_TO_COMMAND_MS and jit <= TARGET_JITTER_MS
        verdict[run_name] = {"frame_to_command_p99_ms": f2c, "jitter_p99_ms": jit,
                             "late_steps": late, "meets_targets": ok}  # fmt: skip
        print(f"{run_name}: frame→command p99 {f2c:.2f} ms (target ≤ {TARGET_FRAME_TO_COMMAND_MS}),"
              f" jitter p99 {jit:.2f} ms (target ≤ {TARGET_JITTER_MS}), late steps {late}: "
              f"{'MET' if ok else 'NOT MET'}")  # fmt: skip
    if args.json:
        args.json.write_text(
            json.dumps(
                {"results": results, "verdict": verdict, "load_average": load, "steps": args.steps},
                indent=1,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
