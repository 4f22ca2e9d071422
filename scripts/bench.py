"""`make bench`: every benchmark of the project, one table, and bench-results.json.

Each part runs in its own process (so one part's threads and allocations do not colour
another's figures) and writes its figures as JSON, each beside the floor or baseline it
measured in the same run; this script prints one table (figure, floor or baseline, ratio,
target, met, and the previous run's value from the bench-results.json it replaces, with that
run's commit) and writes bench-results.json. ``--only PART`` reruns one part and keeps the
others' figures.

Each part records the commit and the CPU it ran on (model and vector units: the matmul rates
and the pose model's latency depend on them far more than on anything else), and the table
names both; a previous figure from another CPU is marked as such, since a timing is compared
only with one from the same machine.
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
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PARTS = {
    "app": ["scripts/bench_app.py"],
    "results": ["scripts/bench_results.py"],
    "bc": ["scripts/bench_bc.py"],
    "controller": ["scripts/bench_controller.py"],
    "ratings": ["scripts/bench_ratings.py"],
    "screening": ["scripts/bench_screening.py"],
    "load": ["scripts/load_test.py", "--seconds", "20"],
}

Row = dict[str, Any]


def _row(
    figure: str,
    value: float | None,
    unit: str,
    target: str = "",
    baseline: float | None = None,
    baseline_label: str = "",
    met: bool | None = None,
) -> Row:
    ratio = value / baseline if value is not None and baseline else None
    return {"figure": figure, "value": value, "unit": unit, "baseline": baseline,
            "baseline_label": baseline_label, "ratio": ratio, "target": target, "met": met}  # fmt: skip


def rows_of(name: str, part: dict) -> list[Row]:
    """A part's figures in the common form: its own ``rows`` when it writes them (the figure
    beside its floor or baseline from the same run), else read from its older JSON."""
    rows = part.get("rows") or []
    if rows and "figure" in rows[0]:
        return [dict(r) for r in rows]
    out: list[Row] = []
    if name == "app":
        for r in rows:
            out.append(_row(f"{r['name']} (p99; median {r['median']:.3g})", r["p99"],
                            r.get("unit", "ms"), r.get("target", "")))  # fmt: skip
    elif name == "screening":
        n = f"{part['streams']} streams, {part['steps']} steps"
        r, w = part["replay_seconds"], part["screen_seconds"]
        out.append(_row(f"screening one model: whole screen ({n}), p99", w["p99"], "s", "< 5 s",
                        r["p99"], "its replay through the loop", w["p99"] < 5))  # fmt: skip
        for method, v in part.get("refine", {}).items():
            label = f"refinement {method} ({part['refine_epochs']} epochs), whole run"
            out.append(_row(label, v["seconds"], "s", "< 60 s", met=v["seconds"] < 60))
    elif name == "load":
        f = part["figures"]
        out.append(_row(f"load {f['seconds']:.0f} s, closed loop: failed requests of "
                        f"{f['requests']}", f["failed_requests"], "", "0",
                        met=f["failed_requests"] == 0))  # fmt: skip
        j = f["jitter_under_load"]
        out.append(_row("load: controller period deviation p99 under saturation",
                        j["period_dev_ms_p99"], "ms"))  # fmt: skip
    return out


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def _commit() -> str | None:
    r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                       text=True)  # fmt: skip
    if r.returncode != 0:
        return None
    # The results file itself is not a change to what was measured.
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".",
                            ":!bench-results.json"], cwd=ROOT,
                           capture_output=True, text=True).stdout.strip()  # fmt: skip
    return r.stdout.strip() + ("+changes" if dirty else "")


def cpu_tag(cpuinfo: str | None = None) -> str:
    """A short name for this machine's CPU: model, core count and the widest vector unit the
    kernels can use (AMX, AVX-512, AVX2), e.g. ``AMD EPYC, 2 cores, AVX2``."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    model, flags = platform.processor() or "unknown CPU", set()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and value.strip():
            model = " ".join(value.split())
        elif key.strip() == "flags":
            flags = set(value.split())
    units = [
        u for f, u in (("amx_bf16", "AMX"), ("avx512f", "AVX-512"), ("avx2", "AVX2")) if f in flags
    ]
    cores = cpuinfo.count("processor\t:") or os.cpu_count() or 0
    return ", ".join([model, f"{cores} cores", *(units[:1] or ["no AVX2"])])


def _previous(path: Path) -> dict | None:
    """The last run's figures (bench-results.json is kept to compare across commits)."""
    try:
        return dict(json.loads(path.read_text()))
    except (OSError, ValueError):
        return None


def print_table(results: dict, previous: dict | None = None) -> None:
    before: dict[tuple[str, str], Any] = {}
    before_cpu: dict[str, str | None] = {}
    for name, part in (previous or {}).get("parts", {}).items():
        before_cpu[name] = (part.get("measured_at") or {}).get("cpu")
        for r in part.get("table") or []:
            before[(name, r["figure"])] = r.get("value")
    was = f"previous run ({(previous or {}).get('commit') or 'unknown commit'})"
    print(f"| part (commit it ran at) | figure | value | unit | floor or baseline (same run) "
          f"| ratio | target | met | {was} |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for name, part in results["parts"].items():
        measured = part.get("measured_at") or {}
        at = measured.get("commit") or results.get("commit")
        cpu = measured.get("cpu")
        label = f"{name} ({', '.join(x for x in (at, cpu) if x)})" if at or cpu else name
        other_cpu = name in before_cpu and before_cpu[name] != cpu
        try:
            rows = part.get("table") or rows_of(name, part)
        except (KeyError, TypeError, ZeroDivisionError) as e:
            print(f"| {label} | figures not in the expected form ({e}) | | | | | | |")
            continue
        for r in rows:
            base = ""
            if r.get("baseline") is not None:
                base = f"{_fmt(r['baseline'])} ({r.get('baseline_label', '')})"
            ratio = "" if r.get("ratio") is None else f"{r['ratio']:.2f}×"
            prev = _fmt(before.get((name, r["figure"])))
            if prev and other_cpu:
                prev += f" (other CPU: {before_cpu[name] or 'not recorded'})"
            print(f"| {label} | {r['figure']} | {_fmt(r['value'])} | {r.get('unit', '')} | {base} "
                  f"| {ratio} | {r.get('target', '')} | {_fmt(r.get('met'))} | {prev} |")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--only", action="append", choices=sorted(PARTS))
    ap.add_argument("--out", type=Path, default=ROOT / "bench-results.json")
    ap.add_argument(
        "--table", type=Path, nargs="?", const=Path("-"), default=None, metavar="PREVIOUS",
        help="run nothing: print the table of --out (beside PREVIOUS, a bench-results.json)",
    )  # fmt: skip
    args = ap.parse_args(argv)
    if args.table is not None:
        current = _previous(args.out)
        if current is None:
            print(f"no figures in {args.out}", file=sys.stderr)
            return 2
        print_table(current, None if str(args.table) == "-" else _previous(args.table))
        return 0
    previous = _previous(args.out)
    results: dict[str, Any] = {
        "when": datetime.now(UTC).isoformat(),
        "commit": _commit(),
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpu": cpu_tag(),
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
        results["parts"][name] = part = json.loads(out.read_text())
        part["table"] = rows_of(name, part)
        # A partial run keeps other parts' figures: each part says when and where it ran.
        part["measured_at"] = {
            "commit": results["commit"],
            "when": results["when"],
            "cpu": results["machine"]["cpu"],
        }
        out.unlink()
        print()
    if previous is not None and args.only:  # a partial run keeps the other parts' figures
        for name, part in previous.get("parts", {}).items():
            part.setdefault(
                "measured_at", {"commit": previous.get("commit"), "when": previous.get("when")}
            )
            results["parts"].setdefault(name, part)
    results["parts"] = {n: results["parts"][n] for n in PARTS if n in results["parts"]}
    args.out.write_text(json.dumps(results, indent=2))
    print("## all benchmarks")
    print_table(results, previous)
    print(f"\nfigures written to {args.out}")
    return status


if __name__ == "__main__":
    sys.exit(main())
