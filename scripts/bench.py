"""`make bench`: every benchmark of the project, one table, and bench-results.json.

Each part runs in its own process (so one part's threads and allocations do not colour
another's figures) and writes its figures as JSON; this script prints them side by side with
the targets from the issues.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PARTS = {
    "app": ["scripts/bench_app.py"],
    "bc": ["scripts/bench_bc.py"],
    "controller": ["scripts/bench_controller.py"],
    "load": ["scripts/load_test.py", "--seconds", "20"],
    "screening": ["scripts/bench_screening.py"],
}


def rows_of(name: str, part: dict) -> list[tuple[str, float | None, float | None, str, str]]:
    """(figure, median, p99, unit, target [; ratio to the in-process baseline])."""
    out = []
    if name == "app":
        for r in part["rows"]:
            out.append((r["name"], r["median"], r["p99"], "ms", r.get("target", "")))
    elif name == "bc":
        t = part["stacked_train_seconds"]
        base = part["baseline_extrapolated_seconds"]
        out.append(("BC training, both models, 500 epochs (wall)", t, None, "s",
                    f"< 30 s; {base / t:.1f}× faster than the single-model loop"))  # fmt: skip
        inf = part["inference_ms"]
        out.append(("BC inference, batch 1", inf["p50"], inf["p99"], "ms", "p99 < 1 ms"))
    elif name == "controller":
        for run, stages in part["results"].items():
            for stage, v in stages.items():
                if isinstance(v, dict) and "p50" in v:
                    target = {"frame_to_command": "p99 ≤ 33 ms", "jitter": "p99 ≤ 5 ms"}.get(
                        stage, ""
                    )
                    out.append((f"control loop {run}: {stage}", v["p50"], v["p99"], "ms", target))
    elif name == "screening":
        n = f"{part['streams']} streams, {part['steps']} steps"
        r, w = part["replay_seconds"], part["screen_seconds"]
        out.append((f"screening one model: replay ({n})", r["p50"], r["p99"], "s", ""))
        out.append((f"screening one model: whole screen ({n})", w["p50"], w["p99"], "s", "< 5 s"))
        for method, v in part.get("refine", {}).items():
            label = f"refinement {method} ({part['refine_epochs']} epochs), whole run"
            out.append((label, v["seconds"], None, "s", "< 60 s"))
    elif name == "load":
        f = part["figures"]
        out.append(
            (
                f"load {f['seconds']:.0f} s: failed requests of {f['requests']}",
                f["failed_requests"],
                None,
                "",
                "0",
            )
        )
        for key, label in (
            ("rating_submit_ms", "rating submit"),
            ("open_rating_ms", "open rating"),
            ("tablet_state_ms", "tablet state"),
        ):
            out.append((f"load: {label}", f[key]["p50"], f[key]["p99"], "ms", ""))
        for path, v in f["dashboard_ms"].items():
            out.append((f"load: dashboard {path}", v["p50"], v["p99"], "ms", ""))
        j = f["jitter_under_load"]
        out.append(
            (
                "load: controller period deviation under load",
                j["period_dev_ms_p50"],
                j["period_dev_ms_p99"],
                "ms",
                "p99 ≤ 5 ms (idle target)",
            )
        )
    return out


def print_table(results: dict) -> None:
    print("| figure | median | p99 | unit | target |")
    print("|---|---|---|---|---|")
    for name, part in results["parts"].items():
        try:
            rows = rows_of(name, part)
        except (KeyError, TypeError, ZeroDivisionError) as e:
            print(f"| {name}: figures not in the expected form ({e}) | | | | |")
            continue
        for fig, med, p99, unit, target in rows:
            f = lambda v: "" if v is None else f"{v:.3g}"  # noqa: E731
            print(f"| {fig} | {f(med)} | {f(p99)} | {unit} | {target} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--only", action="append", choices=sorted(PARTS))
    ap.add_argument("--out", type=Path, default=ROOT / "bench-results.json")
    args = ap.parse_args(argv)
    results: dict[str, object] = {
        "when": datetime.now(UTC).isoformat(),
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
        },
        "parts": {},
    }
    status = 0
    for name in args.only or list(PARTS):
        script = ROOT / PARTS[name][0]
        if not script.exists():
            print(f"## {name}: {script.name} not present, skipped")
            continue
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
            out = Path(f.name)
        print(f"## {name} ({script.name})", flush=True)
        cmd = [sys.executable, str(script), *PARTS[name][1:], "--json", str(out)]
        rc = subprocess.run(cmd, cwd=ROOT).returncode
        if rc != 0:
            print(f"{name}: exit code {rc}")
            status = 1
            continue
        results["parts"][name] = json.loads(out.read_text())
        out.unlink()
        print()
    args.out.write_text(json.dumps(results, indent=2))
    print("## all benchmarks")
    print_table(results)
    print(f"\nfigures written to {args.out}")
    return status


if __name__ == "__main__":
    sys.exit(main())
