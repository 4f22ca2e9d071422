"""Benchmark of the BC evaluation study on the published data: training speed, serving latency,
imitation error.

natural BC: the 60 natural ("random_collect") human-feature episodes; guided BC: the 75 guided
episodes, randomly subsampled to the natural count with ``--subsample-seed`` (FRAMEWORK.md: the
same number of demonstrations for a fair comparison). Both train with the full recipe, stacked in
one run (app.bc.train.train_policies). The single-model baseline is the plain autograd loop
(app.bc.train.train_reference), timed in the same process on a shorter schedule and extrapolated
linearly per epoch, since per-epoch cost is constant (same batches every epoch). Latency is
LoadedPolicy.act at batch 1 on the WoZ test states. e_imit is computed on the evaluation study's
16 WoZ episodes, per participant, with and without the subject whose pose track is frozen.

Other processes on the machine slow every figure here; the load average is printed with them.

    .venv/bin/python scripts/bench_bc.py [--data DIR] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.bc import (  # noqa: E402
    build_dataset,
    compare_models,
    imitation_errors,
    per_participant,
    train_policies,
    train_reference,
)
from app.bc.train import TrainConfig, configure_thread  # noqa: E402
from app.services.published_reader import read_published  # noqa: E402

DEFAULT_DATA = Path("../shared/datasets/process-oriented-framework/data")


def _episode_id(ep) -> str:
    return f"{ep.folder}#{ep.index_in_file + 1}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--epochs", type=int, default=500)
    ap.add_argument("--baseline-epochs", type=int, default=20, help="at least 2")
    ap.add_argument("--seed", type=int, default=0, help="model seed (init and batch order)")
    ap.add_argument("--subsample-seed", type=int, default=0, help="guided subsampling seed")
    ap.add_argument("--label-offset", type=int, default=1, choices=(0, 1))
    ap.add_argument("--workers", type=int, default=None, help="training threads (default: auto)")
    ap.add_argument("--latency-calls", type=int, default=5000)
    ap.add_argument("--save-dir", type=Path, default=None, help="write the two model files here")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = ap.parse_args(argv)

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
        if epoch == 1 or epoch % 50 == 0 or epoch == args.epochs:
            print(f"  epoch {epoch:4d}  NLL " + "  ".join(f"{x:8.3f}" for x in losses), flush=True)

    print(f"training {len(datasets)} models stacked, {args.epochs} epochs ...", flush=True)
    t0 = time.perf_counter()
    trained = train_policies(datasets, [args.seed], config, progress=progress)
    stacked_seconds = time.perf_counter() - t0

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
        f"(other processes share the {os.cpu_count()} cores)"
    )
    print()
    print("| figure | value |")
    print("|---|---|")
    print(
        f"| stacked training, both models, {args.epochs} epochs, "
        f"{trained[0].metadata['worker_threads']} thread(s) (wall) | {stacked_seconds:.1f} s |"
    )
    print(
        f"| single-model baseline loop, per epoch (mean of epochs 2..{args.baseline_epochs}) | "
        f"{base_per_epoch * 1e3:.1f} ms |"
    )
    print(
        f"| baseline extrapolated to both models × {args.epochs} epochs | "
        f"{base_extrapolated:.1f} s |"
    )
    print(f"| speed-up | {base_extrapolated / stacked_seconds:.2f}× |")
    print(
        f"| inference batch 1, p50 / p99 / max ({args.latency_calls} calls) | "
        f"{np.percentile(lat_ms, 50):.3f} / {np.percentile(lat_ms, 99):.3f} / "
        f"{lat_ms.max():.3f} ms |"
    )
    for name, r in results.items():
        print(
            f"| e_imit {name} BC, mean over 16 WoZ / without frozen subject | "
            f"{r['mean_all']:.4f} / {r['mean_without_frozen']:.4f} rad |"
        )
    for label, c in comps.items():
        t = c.test
        print(
            f"| natural − guided e_imit, {label} (n={t.n}) | diff {t.mean_diff:+.4f} rad, "
            f"t({t.df}) = {t.t:.3f}, p = {t.p:.4f}, d_z = {t.d_z:.3f} |"
        )
    print()
    print("per-participant e_imit (rad):")
    subjects = sorted(results["natural"]["per_participant"])
    print("  subject " + " ".join(f"{s:6d}" for s in subjects))
    for name, r in results.items():
        print(f"  {name:7s} " + " ".join(f"{r['per_participant'][s]:6.3f}" for s in subjects))

    if args.json is not None:
        out = {
            "data": str(args.data),
            "epochs": args.epochs,
            "seed": args.seed,
            "subsample_seed": args.subsample_seed,
            "guided_episode_ids": datasets[1].episode_ids,
            "label_offset": args.label_offset,
            "worker_threads": trained[0].metadata["worker_threads"],
            "load_average_start": load_start[0],
            "load_average_end": load_end[0],
            "stacked_train_seconds": stacked_seconds,
            "baseline_epochs_measured": args.baseline_epochs,
            "baseline_seconds_per_epoch": base_per_epoch,
            "baseline_extrapolated_seconds": base_extrapolated,
            "inference_ms": {
                "p50": float(np.percentile(lat_ms, 50)),
                "p99": float(np.percentile(lat_ms, 99)),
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
