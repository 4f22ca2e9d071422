"""The results pages of the published studies, as a logged-in browser asks for them.

For each published study (HBF collection, RBF interpretation, evaluation) and each form of its
results (the page ``/studies/{id}/results`` and its JSON ``/api/studies/{id}/results``):

* **first request after start**: the first GET in a fresh server process (a new process per
  study and form, so nothing is cached and every lazy import and template compile is paid);
* **uncached**: a GET right after an audited change to the data (the cache is keyed by the
  latest event that can change a result, so this is every first visit after a rating, an
  exclusion, an import), median and worst of ``--repeats``; the episodes' feature values are
  kept across requests by content hash, so this recomputes the statistics, not the features;
* **warm**: GETs of an unchanged database (answered from the results cache), median.

Beside the uncached page the table gives the analysis alone (``study_results`` on an empty
cache, same process): the rest is the page's own rendering. Target: under 1 s each (issue 24).
Runs on a temporary SQLite copy of the published data; prints a table and, with --json,
writes the figures in bench.py's common form.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DEFAULT_DATA = ROOT.parent / "shared" / "datasets" / "process-oriented-framework" / "data"
TARGET_MS = 1000.0
PASSWORD = "lab day passphrase 1"
FORMS = {"page": "/studies/{sid}/results", "JSON": "/api/studies/{sid}/results"}


def _client(url: str) -> Any:
    from fastapi.testclient import TestClient

    from app.config import Settings
    from app.main import create_app
    from app.storage.db import Database

    db = Database(url)
    client = TestClient(create_app(Settings(env="test", database_url=url), db))
    token = re.search(r'name="login_csrf" value="([^"]+)"', client.get("/login").text)
    assert token is not None
    r = client.post(
        "/login",
        data={"username": "bench", "password": PASSWORD, "login_csrf": token.group(1)},
        follow_redirects=False,
    )
    assert r.status_code == 303, r.text
    return client, db


def _get_ms(client: Any, path: str) -> float:
    t = time.perf_counter()
    r = client.get(path)
    ms = (time.perf_counter() - t) * 1e3
    assert r.status_code == 200, (path, r.status_code, r.text[:300])
    return ms


def first_request(url: str, path: str) -> float:
    """One GET of ``path`` in this fresh process, logged in first (the login's own requests are
    not timed, but they do not warm the results)."""
    client, _ = _client(url)
    return _get_ms(client, path)


def _touch(db: Any) -> None:
    """An audited change that counts as an analysis input (as a rating or an exclusion does),
    without changing the results: the cache misses on the next request."""
    from app.storage import audit

    with db.write() as s:
        audit.record(s, "bench", "bench_cache_miss", "study:bench")


def _row(figure: str, value: float, baseline: float | None = None, label: str = "") -> dict:
    return {
        "figure": figure,
        "value": value,
        "unit": "ms",
        "baseline": baseline,
        "baseline_label": label,
        "ratio": value / baseline if baseline else None,
        "target": "< 1 s",
        "met": value < TARGET_MS,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", type=Path)
    # Internal: time one first request in this process (run by main in a fresh process).
    ap.add_argument("--first", nargs=2, metavar=("DB_URL", "PATH"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.first:
        print(json.dumps({"ms": first_request(*args.first)}))
        return 0

    from app.services import analyses
    from app.services.importer import import_published
    from app.storage.db import Database, migrate
    from app.web.auth import create_user

    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/bench.db"
        migrate(url)
        setup = Database(url)
        import_published(setup, args.data)
        create_user(setup, "bench", PASSWORD, "experimenter", actor="bench")
        from sqlalchemy import select

        from app.storage.models import Study

        with setup.read() as s:
            studies = [(st.id, st.kind) for st in s.scalars(select(Study).order_by(Study.id))]
        setup.dispose()

        first: dict[tuple[int, str], float] = {}
        for sid, _kind in studies:
            for form, pattern in FORMS.items():
                out = subprocess.run(
                    [sys.executable, __file__, "--first", url, pattern.format(sid=sid)],
                    cwd=ROOT, capture_output=True, text=True, check=True,
                )  # fmt: skip
                first[(sid, form)] = float(json.loads(out.stdout.splitlines()[-1])["ms"])

        client, db = _client(url)
        for sid, kind in studies:
            analysis = []
            for _ in range(args.repeats):
                _touch(db)
                t = time.perf_counter()
                analyses.study_results(db, sid)
                analysis.append((time.perf_counter() - t) * 1e3)
            a_med = statistics.median(analysis)
            for form, pattern in FORMS.items():
                path = pattern.format(sid=sid)
                name = f"{kind} (study {sid}) results {form}"
                rows.append(_row(f"{name}: first request after start", first[(sid, form)]))
                uncached = []
                for _ in range(args.repeats):
                    _touch(db)
                    uncached.append(_get_ms(client, path))
                rows.append(
                    _row(f"{name}: uncached, median of {args.repeats}",
                         statistics.median(uncached), a_med, "the analysis alone, median")
                )  # fmt: skip
                rows.append(
                    _row(f"{name}: uncached, worst of {args.repeats}", max(uncached),
                         max(analysis), "the analysis alone, worst: its first run, which "
                         "computes every episode's features")
                )  # fmt: skip
                _get_ms(client, path)
                warm = [_get_ms(client, path) for _ in range(args.repeats * 4)]
                rows.append(_row(f"{name}: warm (cached), median", statistics.median(warm)))
        client.close()
        db.dispose()

    print("| figure | ms | baseline (same run) | target | met |")
    print("|---|---|---|---|---|")
    for r in rows:
        base = f"{r['baseline']:.0f} ({r['baseline_label']})" if r["baseline"] else ""
        met = "yes" if r["met"] else "no"
        print(f"| {r['figure']} | {r['value']:.0f} | {base} | {r['target']} | {met} |")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
