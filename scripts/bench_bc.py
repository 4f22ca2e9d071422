"""Benchmark of the BC evaluation study on the published data: training speed against its floor,
serving latency, imitation error.

natural BC: the 60 natural ("random_collect") human-feature episodes; guided BC: the 75 guided
episodes, randomly subsampled to the natural count with ``--subsample-seed`` (FRAMEWORK.md: the
same number of demonstrations for a fair comparison). Timed, each with the full recipe
(app.bc.train.train_policies):

* both models, one seed (``--seed``): the paper's run, target ≤ 15 s;
* the three-seed reproduction (``--seeds``, 6 models, as ``python -m app reproduce --seeds
  0,1,2``), target ≤ 40 s.

Each time is printed beside its floor, measured in the same run: the run's matmul FLOP count
(forward, weight gradient and input gradient of every layer, every sample of every epoch)
divided by the matmul rate this machine reaches on exactly those shapes (batch 60, one model's
layers) with one intra-op thread per worker, all worker threads busy at once, as in training.
The rate on one thread alone is printed too: the gap between the two is what running both
cores costs the matmuls themselves. A second floor, the kernel floor, runs nothing but each
model step's matmuls and its fused Adam update (the two kernels no step can go without), all
worker threads at once: the run's model steps times that step time is what a trainer with no
other kernel and no time between kernels would take. A profile of a few epochs says where the
time above the floors goes (matmuls, Adam, elementwise head and ReLU kernels, interpreter and
data selection).

The single-model textbook loop (app.bc.train.train_reference) is timed on a shorter schedule and
extrapolated linearly per epoch (per-epoch cost is constant). Latency is LoadedPolicy.act at
batch 1 on the WoZ test states. e_imit is computed on the evaluation study's 16 WoZ episodes,
per participant, with and without the subject whose pose track is frozen.

Other processes on the machine slow every figure here, floors included; the load average is
printed with them.

    .venv/bin/python scripts/bench_bc.py [--data DIR] [--json OUT] [--seeds 0,1,2]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.bc import (  # noqa: E402
    BCDataset,
    build_dataset,
    compare_models,
    imitation_errors,
    per_participant,
    train_policies,
    train_reference,
)
from app.bc.train import TrainConfig, _StackedGroup, configure_thread  # noqa: E402
from app.services.published_reader import read_published  # noqa: E402

DEFAULT_DATA = Path("../shared/datasets/process-oriented-framework/data")


def _episode_id(ep: Any) -> str:
    return f"{ep.folder}#{ep.index_in_file + 1}"


def _step_work(
    h: list[torch.Tensor],
    w: list[torch.Tensor],
    ht: list[torch.Tensor],
    wt: list[torch.Tensor],
    g: list[torch.Tensor],
    z: list[torch.Tensor],
    gw: list[torch.Tensor],
    dh: list[torch.Tensor],
    avg: list[torch.Tensor],
    sq: list[torch.Tensor],
    steps: list[torch.Tensor],
    n: int,
    adam: bool,
) -> None:
    """n training steps' kernels of one model: per layer z = h W, ∂W = hᵀ g and (but the first
    layer) ∂h = g Wᵀ; with ``adam`` also one fused Adam update of every weight (the trainer's
    call, with its weight decay): the two kernels no step can go without. Compiled with
    TorchScript so that it runs without the GIL and without Python between the kernels, like
    the trainer."""
    for _ in range(n):
        for li in range(len(w)):
            torch.mm(h[li], w[li], out=z[li])
            torch.mm(ht[li], g[li], out=gw[li])
            if li > 0:
                torch.mm(g[li], wt[li], out=dh[li])
        if adam:
            torch._fused_adam_(
                w, gw, avg, sq, [], steps, lr=1e-3, beta1=0.9, beta2=0.999, weight_decay=1e-3,
                eps=1e-8, amsgrad=False, maximize=False,
            )  # fmt: skip


with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    _STEP_WORK = torch.jit.script(_step_work)


def step_flop(sizes: list[int], batch: int) -> float:
    """Matmul FLOP of one model's training step: forward, weight gradient, input gradient."""
    pairs = list(zip(sizes[:-1], sizes[1:], strict=True))
    fwd = sum(2 * batch * i * o for i, o in pairs)
    return float(3 * fwd - 2 * batch * pairs[0][0] * pairs[0][1])


def matmul_rate(sizes: list[int], batch: int, threads: int, reps: int = 5) -> float:
    """Aggregate GFLOP/s of ``threads`` threads (one intra-op thread each) all running the
    training step's matmuls at once; the best of ``reps`` rounds."""
    n = 300
    return (
        step_flop(sizes, batch)
        * n
        * threads
        / _parallel_best(sizes, batch, threads, reps, n, with_adam=False)
        / 1e9
    )


def kernel_step_seconds(sizes: list[int], batch: int, threads: int, reps: int = 5) -> float:
    """Seconds per model step of matmuls + fused Adam alone (:func:`_step_work`), with
    ``threads`` threads all doing it at once: the best of ``reps`` rounds, per thread's step."""
    n = 300
    return _parallel_best(sizes, batch, threads, reps, n, with_adam=True) / n


def _parallel_best(
    sizes: list[int], batch: int, threads: int, reps: int, n: int, with_adam: bool
) -> float:
    """The shortest wall time of ``reps`` rounds in which ``threads`` threads each run n
    steps of one model's kernels."""
    barrier = threading.Barrier(threads)
    spans: list[tuple[float, float]] = [(0.0, 0.0)] * threads

    def work(slot: int) -> None:
        configure_thread()
        gen = torch.Generator().manual_seed(slot)
        pairs = list(zip(sizes[:-1], sizes[1:], strict=True))
        h = [torch.randn(batch, i, generator=gen) for i, _ in pairs]
        w = [torch.randn(i, o, generator=gen) * 0.05 for i, o in pairs]
        g = [torch.randn(batch, o, generator=gen) for _, o in pairs]
        args = (
            h,
            w,
            [x.t() for x in h],
            [x.t() for x in w],
            g,
            [torch.empty(batch, o) for _, o in pairs],
            [torch.empty(i, o) for i, o in pairs],
            [torch.empty(batch, i) for i, _ in pairs],
        )
        adam: tuple[list[torch.Tensor], ...] = ([], [], [])
        if with_adam:
            adam = (
                [torch.zeros_like(x) for x in w],
                [torch.zeros_like(x) for x in w],
                [torch.tensor(0.0) for _ in w],
            )

        def go(k: int) -> None:
            _STEP_WORK(*args, *adam, k, with_adam)

        go(30)
        for _ in range(reps):
            barrier.wait()
            t0 = time.perf_counter()
            go(n)
            spans[slot] = (t0, time.perf_counter())
            barrier.wait()
            if slot == 0:
                walls.append(max(s[1] for s in spans) - min(s[0] for s in spans))

    walls: list[float] = []
    pool = [threading.Thread(target=work, args=(i,)) for i in range(threads)]
    for t in pool:
        t.start()
    for t in pool:
        t.join()
    return min(walls)


def profile_breakdown(ds: BCDataset, seed: int, config: TrainConfig, epochs: int = 3) -> dict:
    """Where one model's training step spends its time (one thread, profiled epochs). Runs in
    the calling thread: the profiler's CPU tracer must start in the thread it records."""
    from torch.profiler import ProfilerActivity, profile

    result: dict[str, Any] = {}

    def run() -> None:
        configure_thread(config.flush_denormal)
        grp = _StackedGroup([ds], [(0, seed)], config)
        for _ in range(2):
            grp.run_epoch()
        t0, c0 = time.perf_counter(), time.thread_time()
        for _ in range(epochs):
            grp.run_epoch()
        steps = epochs * grp.steps_per_epoch
        result["step_ms_wall"] = (time.perf_counter() - t0) / steps * 1e3
        result["step_ms_cpu"] = (time.thread_time() - c0) / steps * 1e3
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(epochs):
                grp.run_epoch()
        cats = {"matmul": 0.0, "adam": 0.0, "interpreter": 0.0, "other kernels": 0.0}
        for ev in prof.key_averages():
            t = ev.self_cpu_time_total
            if ev.key in ("aten::bmm", "aten::mm", "aten::baddbmm"):
                cats["matmul"] += t
            elif ev.key in ("aten::_fused_adam_", "aten::item", "aten::_local_scalar_dense"):
                cats["adam"] += t
            elif ev.key == "_epoch_steps":
                cats["interpreter"] += t
            else:
                cats["other kernels"] += t
        total = sum(cats.values())
        # The profiler's own cost inflates every op; shares are scaled to the unprofiled step.
        result["shares"] = {k: v / total for k, v in cats.items()}
        result["step_us"] = {k: v / total * result["step_ms_cpu"] * 1e3 for k, v in cats.items()}

    run()
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--epochs", type=int, default=500)
    ap.add_argument("--baseline-epochs", type=int, default=20, help="at least 2")
    ap.add_argument("--seed", type=int, default=0, help="model seed (init and batch order)")
    ap.add_argument("--seeds", default="0,1,2", help="seeds of the reproduction run ('' skips it)")
    ap.add_argument("--subsample-seed", type=int, default=0, help="guided subsampling seed")
    ap.add_argument("--label-offset", type=int, default=1, choices=(0, 1))
    ap.add_argument("--workers", type=int, default=None, help="training threads (default: auto)")
    ap.add_argument("--latency-calls", type=int, default=5000)
    ap.add_argument("--save-dir", type=Path, default=None, help="write the two model files here")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = ap.parse_args(argv)
    seeds = [int(x) for x in args.seeds.split(",") if x.strip()]

    load_start = os.getloadavg()
    pub = read_published(args.data)
    hf = [e for e in pub.episodes if e.experiment == "human_feature_experiment"]
    natural = [e for e in hf if e.condition == "natural"]
    guided_all = [e for e in hf if e.condition == "guided"]
    rng = np.random.default_rng(args.subsample_seed)
    pick = sorted(rng.choice(len(guided_all), size=len(natural), replace=False).tolist())
    guided = [guided_all[i] for i in pick]
    woz = [
        e
        for e in pub.episodes
        if e.experiment == "evaluation_experiment" and e.condition == "wizard_of_oz"
    ]
    datasets = [
        build_dataset(
            [e.arrays for e in eps],
            label_offset=args.label_offset,
            name=name,
            episode_ids=[_episode_id(e) for e in eps],
        )
        for name, eps in (("natural", natural), ("guided", guided))
    ]
    config = TrainConfig(epochs=args.epochs, workers=args.workers)
    sizes, batch = config.policy.layer_sizes, config.batch_size
    cores = os.cpu_count() or 1

    # The floor: matmul rate on the training shapes, one thread alone and all workers at once.
    rates = {t: matmul_rate(sizes, batch, t) for t in sorted({1, cores})}
    sample_flop = step_flop(sizes, batch) / batch

    def floor(n_seeds: int) -> tuple[float, int]:
        """(seconds, worker threads) of a run of every dataset with n_seeds seeds."""
        threads = min(len(datasets) * n_seeds, config.workers or cores, cores)
        flop = sample_flop * args.epochs * sum(len(ds) for ds in datasets) * n_seeds
        if threads not in rates:
            rates[threads] = matmul_rate(sizes, batch, threads)
        return flop / (rates[threads] * 1e9), threads

    # The kernel floor: every model step's matmuls and its fused Adam update and nothing else,
    # all worker threads at once; a trainer that launched no other kernel and spent no time
    # between them would take this long.
    kernel_step: dict[int, float] = {}

    def kernel_floor(n_seeds: int) -> float:
        threads = min(len(datasets) * n_seeds, config.workers or cores, cores)
        if threads not in kernel_step:
            kernel_step[threads] = kernel_step_seconds(sizes, batch, threads)
        model_steps = args.epochs * n_seeds * sum(-(-len(ds) // batch) for ds in datasets)
        return model_steps / threads * kernel_step[threads]

    prof = profile_breakdown(datasets[0], args.seed, config)

    # Single-model baseline, same process, shorter schedule.
    # Epoch 1 carries one-time warm-up costs, so the per-epoch figure is the mean of the others.
    base_cfg = TrainConfig(epochs=args.baseline_epochs)
    stamps = [time.perf_counter()]
    train_reference(
        datasets[0], args.seed, base_cfg, progress=lambda e, _: stamps.append(time.perf_counter())
    )
    epoch_times = np.diff(stamps)
    base_per_epoch = float(np.mean(epoch_times[1:] if len(epoch_times) > 1 else epoch_times))
    base_extrapolated = base_per_epoch * args.epochs * len(datasets)

    def progress(epoch: int, losses: list[float]) -> None:
        if epoch == 1 or epoch % 100 == 0 or epoch == args.epochs:
            print(f"  epoch {epoch:4d}  NLL " + "  ".join(f"{x:8.3f}" for x in losses), flush=True)

    print(f"training {len(datasets)} models stacked, {args.epochs} epochs ...", flush=True)
    t0 = time.perf_counter()
    trained = train_policies(datasets, [args.seed], config, progress=progress)
    stacked_seconds = time.perf_counter() - t0

    repro_seconds = None
    if seeds:
        n = len(datasets) * len(seeds)
        print(f"training {n} models (seeds {seeds}), {args.epochs} epochs ...", flush=True)
        t0 = time.perf_counter()
        train_policies(datasets, seeds, config, progress=progress)
        repro_seconds = time.perf_counter() - t0
    # Measured again after training; the floor takes the better of the two (load from other
    # processes only ever lowers the rate).
    for threads in list(rates):
        rates[threads] = max(rates[threads], matmul_rate(sizes, batch, threads))
    floor_two, threads_two = floor(1)
    floor_repro, threads_repro = floor(len(seeds)) if seeds else (None, 0)
    kernel_two = kernel_floor(1)
    kernel_repro = kernel_floor(len(seeds)) if seeds else None

    # Serving latency at batch 1, one thread (as in the control loop).
    configure_thread()
    states = np.concatenate(
        [np.asarray(build_dataset([e.arrays], label_offset=args.label_offset).states) for e in woz]
    )
    pol = trained[0].policy
    for s in states[:200]:
        pol.act(s)
    lat = np.empty(args.latency_calls)
    for i in range(args.latency_calls):
        s = states[i % len(states)]
        t = time.perf_counter()
        pol.act(s)
        lat[i] = time.perf_counter() - t
    lat_ms = lat * 1e3

    # Imitation error on the WoZ test demonstrations.
    results: dict[str, dict] = {}
    for tp in trained:
        errs = imitation_errors(tp.policy, woz)
        results[tp.dataset_name] = {
            "per_participant": per_participant(errs),
            "mean_all": float(np.mean([e.error for e in errs])),
            "mean_without_frozen": float(
                np.mean([e.error for e in errs if "frozen_pose" not in e.flags])
            ),
            "final_train_nll": tp.loss_curve[-1],
        }
    comps = {
        label: compare_models(trained[0].policy, trained[1].policy, woz, exclude_flags=flags)
        for label, flags in (("all", ()), ("without_frozen_pose", ("frozen_pose",)))
    }
    if args.save_dir is not None:
        args.save_dir.mkdir(parents=True, exist_ok=True)
        for tp in trained:
            tp.save(args.save_dir / f"{tp.dataset_name}_bc_seed{args.seed}.pt")
    load_end = os.getloadavg()

    def row(
        figure: str,
        value: float,
        unit: str,
        baseline: float | None,
        label: str,
        target: str,
        limit: float | None,
    ) -> dict[str, Any]:
        return {
            "figure": figure,
            "value": value,
            "unit": unit,
            "baseline": baseline,
            "baseline_label": label,
            "ratio": value / baseline if baseline else None,
            "target": target,
            "met": None if limit is None else bool(value <= limit),
        }

    p99 = float(np.percentile(lat_ms, 99))
    # The time targets are for the paper's schedule; a shorter run is a smoke test.
    paper = args.epochs == 500
    rows = [
        row(
            f"BC training, both models, {args.epochs} epochs, {threads_two} thread(s) (wall)",
            stacked_seconds,
            "s",
            floor_two,
            f"floor: matmul FLOP / measured rate, {threads_two} thread(s) busy",
            "≤ 15 s" if paper else "≤ 15 s at 500 epochs",
            15.0 if paper else None,
        ),
        row(
            f"BC kernel floor, both models: matmuls + fused Adam alone, {threads_two} "
            "thread(s) busy",
            kernel_two,
            "s",
            stacked_seconds,
            "the stacked trainer's run above",
            "≤ 15 s" if paper else "",
            15.0 if paper else None,
        ),
    ]
    if repro_seconds is not None and floor_repro is not None:
        rows.append(
            row(
                f"BC training, {len(seeds)} seeds × both models, {args.epochs} epochs, "
                f"{threads_repro} thread(s) (wall)",
                repro_seconds,
                "s",
                floor_repro,
                f"floor: matmul FLOP / measured rate, {threads_repro} thread(s) busy",
                "≤ 40 s" if paper else "≤ 40 s at 500 epochs",
                40.0 if paper else None,
            )
        )
    if repro_seconds is not None and kernel_repro is not None:
        rows.append(
            row(
                f"BC kernel floor, {len(seeds)} seeds × both models: matmuls + fused Adam "
                f"alone, {threads_repro} thread(s) busy",
                kernel_repro,
                "s",
                repro_seconds,
                "the stacked trainer's run above",
                "≤ 40 s" if paper else "",
                40.0 if paper else None,
            )
        )
    rows.append(
        row(
            f"BC textbook loop, both models, {args.epochs} epochs, one after the other "
            f"(extrapolated from {args.baseline_epochs} epochs)",
            base_extrapolated,
            "s",
            floor_two,
            f"floor: matmul FLOP / measured rate, {threads_two} thread(s) busy",
            "",
            None,
        )
    )
    rows.append(row("BC inference batch 1, p99", p99, "ms", None, "", "p99 < 1 ms", 1.0))

    frozen = [e.subject for e in woz if "frozen_pose" in e.flags]
    print()
    print(
        f"data: {args.data}  natural {len(natural)} episodes ({len(datasets[0])} samples), "
        f"guided {len(guided)} of {len(guided_all)} (subsample seed {args.subsample_seed}, "
        f"{len(datasets[1])} samples), WoZ test {len(woz)} (frozen_pose: subject {frozen})"
    )
    print(
        f"recipe: {args.epochs} epochs, batch {config.batch_size}, Adam lr {config.lr}, "
        f"L2 {config.weight_decay}, hidden {list(config.policy.hidden)}, "
        f"label_offset {args.label_offset}, seed {args.seed}"
    )
    print(
        f"load average at start {load_start[0]:.2f}, at end {load_end[0]:.2f} "
        f"(other processes share the {cores} cores)"
    )
    print(
        f"matmul FLOP per model: {sample_flop / 1e6:.3f} MFLOP per sample, "
        f"{sample_flop * len(datasets[0]) * args.epochs / 1e12:.2f} TFLOP per {args.epochs} "
        f"epochs; rate on the training shapes: "
        + ", ".join(f"{t} thread(s) {r:.0f} GFLOP/s" for t, r in sorted(rates.items()))
    )
    us = prof["step_us"]
    one_step_floor = step_flop(sizes, batch) / (rates[1] * 1e9) * 1e6
    print(
        "kernel floor per model step (matmuls + fused Adam alone): "
        + ", ".join(f"{t} thread(s) busy {v * 1e6:.0f} µs" for t, v in sorted(kernel_step.items()))
    )
    print(
        f"one model's step, one thread: {prof['step_ms_wall'] * 1e3:.0f} µs wall, "
        f"{prof['step_ms_cpu'] * 1e3:.0f} µs CPU (matmul floor {one_step_floor:.0f} µs): "
        + ", ".join(f"{k} {v:.0f} µs" for k, v in us.items())
    )
    print()
    print("| figure | value | floor / baseline | ratio | target |")
    print("|---|---|---|---|---|")
    for r in rows:
        base = "" if r["baseline"] is None else f"{r['baseline']:.3g} {r['unit']}"
        ratio = "" if r["ratio"] is None else f"{r['ratio']:.2f}×"
        print(
            f"| {r['figure']} | {r['value']:.3g} {r['unit']} | {base} | {ratio} | {r['target']} |"
        )
    print(
        f"| inference batch 1, p50 / p99 / max ({args.latency_calls} calls) | "
        f"{np.percentile(lat_ms, 50):.3f} / {p99:.3f} / {lat_ms.max():.3f} ms | | | |"
    )
    for name, r in results.items():
        print(
            f"| e_imit {name} BC, mean over 16 WoZ / without frozen subject | "
            f"{r['mean_all']:.4f} / {r['mean_without_frozen']:.4f} rad | | | |"
        )
    for label, c in comps.items():
        test = c.test
        print(
            f"| natural − guided e_imit, {label} (n={test.n}) | diff {test.mean_diff:+.4f} rad, "
            f"t({test.df}) = {test.t:.3f}, p = {test.p:.4f}, d_z = {test.d_z:.3f} | | | |"
        )
    print()
    print("per-participant e_imit (rad):")
    subjects = sorted(results["natural"]["per_participant"])
    print("  subject " + " ".join(f"{s:6d}" for s in subjects))
    for name, r in results.items():
        print(f"  {name:7s} " + " ".join(f"{r['per_participant'][s]:6.3f}" for s in subjects))

    if args.json is not None:
        out = {
            "rows": rows,
            "data": str(args.data),
            "epochs": args.epochs,
            "seed": args.seed,
            "seeds": seeds,
            "subsample_seed": args.subsample_seed,
            "guided_episode_ids": datasets[1].episode_ids,
            "label_offset": args.label_offset,
            "worker_threads": trained[0].metadata["worker_threads"],
            "load_average_start": load_start[0],
            "load_average_end": load_end[0],
            "stacked_train_seconds": stacked_seconds,
            "floor_seconds": floor_two,
            "reproduction_train_seconds": repro_seconds,
            "reproduction_floor_seconds": floor_repro,
            "kernel_floor_seconds": kernel_two,
            "reproduction_kernel_floor_seconds": kernel_repro,
            "kernel_step_us": {str(t): v * 1e6 for t, v in kernel_step.items()},
            "matmul_gflops": {str(t): r for t, r in rates.items()},
            "matmul_mflop_per_sample": sample_flop / 1e6,
            "step_profile": prof,
            "baseline_epochs_measured": args.baseline_epochs,
            "baseline_seconds_per_epoch": base_per_epoch,
            "baseline_extrapolated_seconds": base_extrapolated,
            "inference_ms": {
                "p50": float(np.percentile(lat_ms, 50)),
                "p99": p99,
                "max": float(lat_ms.max()),
                "calls": args.latency_calls,
            },
            "imitation_error": {
                name: {**r, "per_participant": {str(k): v for k, v in r["per_participant"].items()}}
                for name, r in results.items()
            },
            "comparison": {
                label: {
                    "subjects": c.subjects,
                    "natural": c.errors_a.tolist(),
                    "guided": c.errors_b.tolist(),
                    **c.test.__dict__,
                }
                for label, c in comps.items()
            },
            "loss_curves": {tp.dataset_name: tp.loss_curve for tp in trained},
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
