"""Benchmark of the control loop and the camera-to-robot path, each figure beside its floor.

(a) replayed published poses + simulated performer (moved by hand from the recorded joints) +
    simulated puppet, mode wizard_of_oz: the loop without a pose model (jitter baseline);
(b0) a video file (written here from skimage.data.astronaut() frames with cv2.VideoWriter) +
    MediaPipe in the loop's own step (``VideoPoseInput``, the path before issue 17) + simulated
    puppet + a BC policy trained for a couple of epochs (its latency does not depend on training);
(b) the same with capture and pose in their own thread (``ThreadedVideoPoseInput``): the step
    takes the newest pose; frame→command runs from that pose's frame capture to the command;
(c) as (a), in mode diversion:RBF-3, the heaviest transform (a small inverse-kinematics solve
    per step while the arm is away from home; "policy" is the transform's time);
(d) the pose models and MediaPipe options on the same frames, interleaved frame by frame so
    that the machine's load falls on all alike: latency of each, and the distance of its
    right wrist / elbow world positions from the Full model's (VIDEO mode, 640x480) in cm;
    the models' distances also on a second photo (skimage's cameraman, arm in full view).
    Lite and Heavy are measured when their bundles are built (build_pose_model.py --model).
    MediaPipe 1.2.3 exposes no thread setting (BaseOptions holds only the model and the
    delegate), so the options measured are the running mode and the input size; the process
    CPU time per estimate is printed beside its wall time, which shows how many cores it uses.
    The pose-thread settings (lead quantile, niceness, CPU pinning) are measured in (b)
    (--thread-variants).

Targets (issue 17): frame→command p99 ≤ 25 ms with the Full model, the floor being the pose
latency alone in the same run; period jitter (start of a step minus its deadline) p99 ≤ 5 ms.
Other processes on the machine slow every figure here; the load average is printed with them.

    .venv/bin/python scripts/bench_controller.py [--steps 200] [--frames 150] [--data DIR]
        [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.controller.loop import (  # noqa: E402
    ControlLoop,
    LoopConfig,
    ReplayPoseInput,
    ReplayWizard,
    ThreadedVideoPoseInput,
    VideoPoseInput,
)
from app.controller.modes import DiversionMode, FollowMode, PolicyMode  # noqa: E402
from app.controller.pose import (  # noqa: E402
    POSE_MODELS,
    PoseEstimator,
    PoseModelError,
    check_pose_model,
    model_path_for,
)
from app.controller.robot import MonotonicClock  # noqa: E402
from app.controller.sim_pepper import SimulatedPepper  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "datasets" / "process-oriented-framework" / "data"
TARGET_FRAME_TO_COMMAND_MS = 25.0
TARGET_JITTER_MS = 5.0


def write_video(path: Path, frames: int = 60, fps: float = 20.0, photo: str = "astronaut") -> Path:
    """A slowly panned photo as an MJPG video: "astronaut" (upper body, right wrist at the
    image edge) or "cameraman" (skimage's grayscale photo, the arm in full view)."""
    import cv2
    from skimage import data

    if photo == "astronaut":
        img = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)
        img = cv2.resize(img, (640, 480))
    elif photo == "cameraman":
        # 480x480: stretched to 640x480, or padded to it, the detector finds no one in it.
        img = cv2.resize(cv2.cvtColor(data.camera(), cv2.COLOR_GRAY2BGR), (480, 480))
    else:
        raise ValueError(f"photo must be astronaut or cameraman, not {photo!r}")
    out = cv2.VideoWriter(
        str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (img.shape[1], img.shape[0])
    )
    for k in range(frames):
        # A slow pan, so the tracker sees motion rather than one frozen frame.
        shift = int(10 * np.sin(k / 6))
        out.write(np.roll(img, shift, axis=1))
    out.release()
    return path


def read_frames(path: Path) -> list[np.ndarray]:
    import cv2

    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    cap.release()
    return frames


def tiny_policy(data_dir: Path, epochs: int):
    from app.bc import build_dataset, train_policies
    from app.bc.train import TrainConfig
    from app.services.published_reader import read_published

    d = read_published(data_dir)
    natural = [e.arrays for e in d.episodes if e.condition == "natural"]
    ds = build_dataset(natural, name="natural")
    return train_policies([ds], [0], TrainConfig(epochs=epochs))[0].policy


def stats(v: list[float] | np.ndarray) -> dict[str, float]:
    a = np.asarray(v, dtype=np.float64)
    if not len(a):
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "n": len(a)}  # fmt: skip


def summarise(timings: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Per-stage p50/p99/max; frame_to_command over the steps whose command used a pose."""
    rows = {k: [t[k] for t in timings] for k in ("capture", "pose", "policy", "send", "total")}
    rows["frame_to_command"] = [t["frame_to_command"] for t in timings if "frame_to_command" in t]
    rows["age"] = [t["age"] for t in timings if "age" in t]
    rows["jitter"] = [abs(t["late"]) for t in timings]
    return {k: stats(v) for k, v in rows.items() if v}


def run(loop: ControlLoop, mode, steps: int) -> tuple[dict, int, int]:
    loop.go_home()
    res = loop.run_episode(mode, None, steps=steps)
    # Drop the first steps: they pay one-off costs (first inference, first frame decode) and,
    # for the pose thread, the schedule learning the loop's phase.
    return summarise(res.timings[5:]), res.late_steps, res.no_pose_steps


def compare_models(
    frames: list[np.ndarray], variants: dict[str, dict[str, Any]], step_ms: int = 50
) -> dict[str, dict[str, Any]]:
    """Each variant over the same frames, interleaved; latency and distance from "full"."""
    import cv2

    ests = {name: PoseEstimator(v["path"], running_mode=v.get("mode", "video"))
            for name, v in variants.items()}  # fmt: skip
    lat: dict[str, list[float]] = {n: [] for n in variants}
    # Process CPU time per estimate: nothing else of this process runs meanwhile, so it is the
    # model's compute (all its threads), which other processes' load does not inflate as much.
    cpu: dict[str, list[float]] = {n: [] for n in variants}
    pts: dict[str, list[np.ndarray | None]] = {n: [] for n in variants}
    try:
        for k, rgb in enumerate(frames):
            for name, v in variants.items():
                img = rgb
                if v.get("size"):
                    img = cv2.resize(rgb, v["size"], interpolation=cv2.INTER_AREA)
                t, c = time.perf_counter(), time.process_time()
                s = ests[name].estimate(img, (k + 1) * step_ms)
                lat[name].append((time.perf_counter() - t) * 1e3)
                cpu[name].append((time.process_time() - c) * 1e3)
                pts[name].append(np.r_[s.wrist, s.elbow] if s.ok else None)
    finally:
        for est in ests.values():
            est.close()
    out: dict[str, dict[str, Any]] = {}
    ref = pts["full"]
    for name in variants:
        wrist, elbow = [], []
        for a, b in zip(pts[name][5:], ref[5:], strict=True):
            if a is not None and b is not None:
                wrist.append(float(np.linalg.norm(a[:3] - b[:3])) * 100)
                elbow.append(float(np.linalg.norm(a[3:] - b[3:])) * 100)
        found = sum(p is not None for p in pts[name][5:])

        def q(v: list[float], p: float) -> float:
            return float(np.percentile(v, p)) if v else float("nan")

        out[name] = {
            "latency_ms": stats(lat[name][5:]),
            "cpu_ms": stats(cpu[name][5:]),
            "frames": len(frames) - 5, "found": found, "compared": len(wrist),
            "wrist_cm": {"median": q(wrist, 50), "p95": q(wrist, 95)},
            "elbow_cm": {"median": q(elbow, 50), "p95": q(elbow, 95)},
        }  # fmt: skip
    return out


def row(figure: str, value: float, unit: str, baseline: float | None, label: str,
        target: str = "", met: bool | None = None) -> dict[str, Any]:  # fmt: skip
    ratio = value / baseline if baseline not in (None, 0) and np.isfinite(baseline) else None
    return {"figure": figure, "value": value, "unit": unit, "baseline": baseline,
            "baseline_label": label, "ratio": ratio, "target": target, "met": met}  # fmt: skip


def parse_variants(text: str) -> list[tuple[float, int, str]]:
    """LEAD_QUANTILE:NICE[:PIN],... with PIN "none" (the default) or "auto" (the pose thread and
    MediaPipe's threads on one core, the loop on the others: ``split_cpus``)."""
    out = []
    for part in text.split(","):
        q, nice, pin = (part.split(":") + ["", ""])[:3]
        if (pin or "none") not in ("auto", "none"):
            raise argparse.ArgumentTypeError(f"pin must be auto or none, not {pin!r}")
        out.append((float(q), int(nice or 0), pin or "none"))
    return out


def thread_count() -> int:
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return -1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--frames", type=int, default=150, help="frames per variant in (d)")
    p.add_argument("--epochs", type=int, default=2)
    # 10 s: the pose thread's schedule window (200 estimates at 20 Hz) is full, as it is in a
    # controller that has been up that long; with 2 s it holds ~40, whose 99.5 % quantile is
    # their maximum, and more steps miss their pose (seen: 4 of 8 runs after 2 s had a
    # frame→command p99 one period higher, 0 of 6 after 8 s).
    p.add_argument("--warmup-s", type=float, default=10.0, help="pose thread runs before (b)")
    p.add_argument(
        "--thread-variants", type=parse_variants, default=parse_variants("0.995:5:none,0.995:5:auto,0.99:5:none,0.995:0:none"),
        help="pose-thread runs (b) as LEAD_QUANTILE:NICE:PIN,...; the first is the default",
    )  # fmt: skip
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
    late: dict[str, int] = {}
    no_pose: dict[str, int] = {}

    puppet, performer = SimulatedPepper(clock=clock), SimulatedPepper(clock=clock)
    puppet.connect()
    performer.connect()
    loop = ControlLoop(
        puppet, ReplayPoseInput(np.tile(woz.arrays["observation"], (reps, 1))),
        ReplayWizard(performer, np.tile(woz.arrays["joints"], (reps, 1))), clock, cfg,
    )  # fmt: skip
    a = "a_replay_sim_woz"
    results[a], late[a], no_pose[a] = run(loop, FollowMode(), args.steps)
    loop.pose = ReplayPoseInput(np.tile(woz.arrays["observation"], (reps, 1)))
    loop.performer = ReplayWizard(performer, np.tile(woz.arrays["joints"], (reps, 1)))
    c = "c_replay_sim_diversion_rbf3"
    results[c], late[c], no_pose[c] = run(loop, DiversionMode("RBF-3"), args.steps)

    policy = tiny_policy(args.data, args.epochs)
    pose_latency: dict[str, float] = {}
    threads: dict[str, int] = {"before_pose": thread_count()}
    with tempfile.TemporaryDirectory() as tmp:
        video = write_video(Path(tmp) / "astronaut.avi")
        b0 = "b0_video_mediapipe_in_step_sim_bc"
        sync = VideoPoseInput(str(video))
        threads["one_landmarker"] = thread_count()
        puppet_b = SimulatedPepper(clock=clock)
        puppet_b.connect()
        try:
            results[b0], late[b0], no_pose[b0] = run(
                ControlLoop(puppet_b, sync, None, clock, cfg), PolicyMode(policy, None), args.steps
            )
        finally:
            sync.close()
        b = "b_video_mediapipe_thread_sim_bc"
        leads: dict[str, float] = {}
        main_cpus = os.sched_getaffinity(0)

        def threaded_run(name: str, path: Path, quantile: float, nice: int, pin: str) -> None:
            # Each run starts from the whole machine: a pinned run's loop thread (this one)
            # is pinned by its start().
            os.sched_setaffinity(0, main_cpus)
            threaded = ThreadedVideoPoseInput(
                str(video), path, clock=clock, window=args.steps + 100, lead_quantile=quantile,
                nice=nice, cpus="auto" if pin == "auto" else None,
            )  # fmt: skip
            threads["pose_thread"] = thread_count()
            # The controller starts its pose thread at start-up, long before an episode: let
            # this one learn the latencies it schedules by first, as there.
            time.sleep(args.warmup_s)
            try:
                results[name], late[name], no_pose[name] = run(
                    ControlLoop(puppet_b, threaded, None, clock, cfg),
                    PolicyMode(policy, None),
                    args.steps,
                )
                # The floor: capture→pose latency of the same thread in the same run.
                results[name]["pose_latency"] = stats(list(threaded.latencies_ms)[5:])
                leads[name] = threaded.lead_s() * 1e3
            finally:
                threaded.close()

        for i, (quantile, nice, pin) in enumerate(args.thread_variants):
            name = b if i == 0 else f"{b}_q{quantile:g}_nice{nice}_pin-{pin}"
            threaded_run(name, model_path_for("full"), quantile, nice, pin)
        # The other models, built, with the default thread settings: what a lab gives up or
        # gains in the whole path by choosing one.
        others: dict[str, Path] = {}
        missing: dict[str, str] = {}
        for model in POSE_MODELS:
            if model != "full":
                try:
                    check_pose_model(model_path_for(model))
                    others[model] = model_path_for(model)
                except PoseModelError as e:
                    missing[model] = str(e)
        quantile, nice, pin = args.thread_variants[0]
        other_runs = {model: f"b_video_{model}_thread_sim_bc" for model in others}
        for model, path in others.items():
            threaded_run(other_runs[model], path, quantile, nice, pin)
        os.sched_setaffinity(0, main_cpus)
        pose_latency = results[b]["pose_latency"]

        frames = read_frames(video)
        frames = [frames[k % len(frames)] for k in range(args.frames)]
        full = model_path_for("full")
        variants: dict[str, dict[str, Any]] = {"full": {"path": full}}
        variants.update({name: {"path": path} for name, path in others.items()})
        variants["full_image_mode"] = {"path": full, "mode": "image"}
        variants["full_320x240"] = {"path": full, "size": (320, 240)}
        models = compare_models(frames, variants)
        # The models' agreement on a second person, whose arm is in full view (the
        # astronaut's right wrist is at the image edge, where models disagree most).
        cam = read_frames(write_video(Path(tmp) / "cameraman.avi", photo="cameraman"))
        cam = [cam[k % len(cam)] for k in range(args.frames)]
        cameraman = compare_models(cam, {"full": variants["full"],
                                         **{n: variants[n] for n in others}})  # fmt: skip

    load = os.getloadavg()
    print(f"steps per run {args.steps}, period {cfg.step_period * 1e3:.0f} ms, "
          f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")  # fmt: skip
    header = f"{'run':34s} {'stage':17s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s}"
    print(header)
    print("-" * len(header))
    for run_name, stages in results.items():
        for stage, v in stages.items():
            print(f"{run_name:34s} {stage:17s} {v['p50']:8.2f} {v['p99']:8.2f} {v['max']:8.2f}")
    print(f"\npose thread lead at the end (ms) {leads}; threads {threads}")
    print(f"\n{'pose variant':16s} {'p50 ms':>7s} {'p99 ms':>7s} {'cpu p50':>7s} {'found':>6s} "
          f"{'wrist cm med/p95':>17s} {'elbow cm med/p95':>17s}   (vs full, same frames)")  # fmt: skip
    for name, m in models.items():
        w, el = m["wrist_cm"], m["elbow_cm"]
        print(f"{name:16s} {m['latency_ms']['p50']:7.2f} {m['latency_ms']['p99']:7.2f} "
              f"{m['cpu_ms']['p50']:7.2f} "
              f"{m['found']:3d}/{m['frames']:<3d} {w['median']:8.2f}/{w['p95']:<8.2f} "
              f"{el['median']:8.2f}/{el['p95']:<8.2f}")  # fmt: skip
    for name, m in cameraman.items():
        if name != "full":
            w, el = m["wrist_cm"], m["elbow_cm"]
            print(f"{name + ' (cameraman)':28s} found {m['found']:3d}/{m['frames']:<3d} wrist cm "
                  f"{w['median']:.2f}/{w['p95']:.2f}, elbow cm {el['median']:.2f}/{el['p95']:.2f}")  # fmt: skip
    for name, why in missing.items():
        print(f"{name:16s} not measured: {why}")
    print()

    verdict = {}
    for run_name in results:
        f2c = results[run_name].get("frame_to_command", {}).get("p99", float("nan"))
        jit = results[run_name]["jitter"]["p99"]
        ok = bool(f2c <= TARGET_FRAME_TO_COMMAND_MS and jit <= TARGET_JITTER_MS)
        verdict[run_name] = {"frame_to_command_p99_ms": f2c, "jitter_p99_ms": jit,
                             "late_steps": late[run_name], "no_pose_steps": no_pose[run_name],
                             "meets_targets": ok}  # fmt: skip
        print(f"{run_name}: frame→command p99 {f2c:.2f} ms (target ≤ {TARGET_FRAME_TO_COMMAND_MS}),"
              f" jitter p99 {jit:.2f} ms (target ≤ {TARGET_JITTER_MS}), late steps "
              f"{late[run_name]}, no-pose steps {no_pose[run_name]}: "
              f"{'MET' if ok else 'NOT MET'}")  # fmt: skip

    rb, rb0, ra = results[b], results[b0], results[a]
    f2c = rb["frame_to_command"]
    rows = [
        row("camera→robot frame→command p99 (Full, pose thread)", f2c["p99"], "ms",
            pose_latency["p99"], "pose latency p99 alone (floor), same run",
            f"p99 ≤ {TARGET_FRAME_TO_COMMAND_MS:g} ms", f2c["p99"] <= TARGET_FRAME_TO_COMMAND_MS),
        row("camera→robot frame→command p50 (Full, pose thread)", f2c["p50"], "ms",
            pose_latency["p50"], "pose latency p50 alone (floor), same run"),
        row("camera→robot loop jitter p99 (Full, pose thread)", rb["jitter"]["p99"], "ms",
            ra["jitter"]["p99"], "jitter p99 of the loop without a pose model, same run",
            f"p99 ≤ {TARGET_JITTER_MS:g} ms", rb["jitter"]["p99"] <= TARGET_JITTER_MS),
        row("camera→robot loop step time p99 (pose thread)", rb["total"]["p99"], "ms",
            rb0["total"]["p99"], "step time p99 with the pose in the step (before), same run"),
        row("camera→robot frame→command p99 (pose in the step, before)",
            rb0["frame_to_command"]["p99"], "ms", rb0["pose"]["p99"],
            "pose p99 in that step, same run"),
    ]  # fmt: skip
    for model, name in other_runs.items():
        fm = results[name]["frame_to_command"]
        rows.append(row(f"camera→robot frame→command p99 ({model.capitalize()}, pose thread)",
                        fm["p99"], "ms", results[name]["pose_latency"]["p99"],
                        f"{model.capitalize()} pose latency p99 alone (floor), same run",
                        f"p99 ≤ {TARGET_FRAME_TO_COMMAND_MS:g} ms (the issue's is for Full)",
                        fm["p99"] <= TARGET_FRAME_TO_COMMAND_MS))  # fmt: skip
    ref = models["full"]["latency_ms"]
    rows.append(row("pose compute per frame p50, full (process CPU)", models["full"]["cpu_ms"]["p50"],
                    "ms", ref["p50"], "Full latency p50 on the same frames"))  # fmt: skip
    for name, m in models.items():
        rows.append(row(f"pose latency p99, {name}", m["latency_ms"]["p99"], "ms", ref["p99"],
                        "Full (VIDEO, 640x480) p99 on the same frames, interleaved"))  # fmt: skip
        if name != "full":
            for part in ("wrist", "elbow"):
                rows.append(row(f"{part} distance from Full p95, {name}", m[f"{part}_cm"]["p95"],
                                "cm", None, "Full's own positions on the same frames"))  # fmt: skip
    for name, m in cameraman.items():
        if name != "full":
            for part in ("wrist", "elbow"):
                rows.append(row(f"{part} distance from Full p95, {name} (cameraman photo)",
                                m[f"{part}_cm"]["p95"], "cm", None,
                                "Full's own positions on the same frames"))  # fmt: skip
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "results": results,
                    "verdict": verdict,
                    "models": models,
                    "models_cameraman": cameraman,
                    "models_not_built": missing,
                    "lead_ms": leads,
                    "threads": threads,
                    "load_average": load,
                    "steps": args.steps,
                    "rows": rows,
                },
                indent=1,
            )  # fmt: skip
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
