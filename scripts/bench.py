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
}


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
        rc = subprocess.run([sys.executable, str(script), "--json", str(out)], cwd=ROOT).returncode
        if rc != 0:
            print(f"{name}: exit code {rc}")
            status = 1
            continue
        results["parts"][name] = json.loads(out.read_text())
        out.unlink()
        print()
    args.out.write_text(json.dumps(results, indent=2))
    print(f"figures written to {args.out}")
    return status


if __name__ == "__main__":
    sys.exit(main())
