"""The full fuzzing run: the importer/upload fuzzers and schemathesis with many more examples.

    .venv/bin/python scripts/fuzz.py [--importer N] [--api N]

The test suite runs the same tests with few examples (tests/test_fuzz_importer.py: 25 per
property, tests/test_schemathesis.py: 8 per operation) so that it stays fast; this script
raises the counts and prints one line per file with the outcome and the time it took.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--importer", type=int, default=500, help="examples per importer property")
    ap.add_argument("--api", type=int, default=200, help="examples per API operation")
    args = ap.parse_args(argv)
    env = {
        **os.environ,
        "APP_FUZZ_IMPORTER_EXAMPLES": str(args.importer),
        "APP_FUZZ_API_EXAMPLES": str(args.api),
    }
    rc = 0
    print(f"{'file':34s} {'examples':>8s} {'result':>7s} {'seconds':>8s}")
    for test, n in (
        ("tests/test_fuzz_importer.py", args.importer),
        ("tests/test_schemathesis.py", args.api),
    ):
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", test],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
        )
        dt = time.perf_counter() - t0
        ok = proc.returncode == 0
        print(f"{test:34s} {n:8d} {'ok' if ok else 'FAILED':>7s} {dt:8.1f}")
        if not ok:
            print(proc.stdout[-20000:], proc.stderr[-5000:], sep="\n")
            rc = 1
    return rc


if __name__ == "__main__":
    sys.exit(main())
