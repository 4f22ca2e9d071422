"""Benchmarks of the app itself on the published data: analyses, exports, pages, ratings.

Prints a table and, with --json, writes the figures. Runs on a temporary SQLite copy.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DEFAULT_DATA = ROOT.parent / "shared" / "datasets" / "process-oriented-framework" / "data"


def _times(fn, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return out


def _row(name: str, ms: list[float], target: str = "", unit: str = "ms") -> dict:
    return {
        "name": name,
        "median": float(np.median(ms)),
        "p99": float(np.percentile(ms, 99)),
        "n": len(ms),
        "unit": unit,
        "target": target,
    }


def _login(client, db) -> None:
    import re

    from app.web.auth import create_user

    create_user(db, "bench", "lab day passphrase 1", "experimenter", actor="bench")
    token = re.search(r'name="login_csrf" value="([^"]+)"', client.get("/login").text).group(1)
    r = client.post(
        "/login",
        data={"username": "bench", "password": "lab day passphrase 1", "login_csrf": token},
        follow_redirects=False,
    )
    assert r.status_code == 303, r.text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    from fastapi.testclient import TestClient

    from app.config import Settings
    from app.main import create_app
    from app.services.analyses import AnalysisSettings, evaluation, hbf_selection, rbf_interpreter
    from app.services.exporter import export_study
    from app.services.importer import import_published
    from app.services.ratings import submit_rating
    from app.storage import repo
    from app.storage.db import Database, migrate

    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/bench.db"
        migrate(url)
        db = Database(url)
        t = time.perf_counter()
        import_published(db, args.data)
        rows.append(
            _row(
                "import of the published data set (363 episodes)",
                [(time.perf_counter() - t) * 1e3],
                "one command",
            )
        )
        st = AnalysisSettings()
        rows.append(
            _row(
                "HBF selection (60 natural demos)",
                _times(lambda: hbf_selection(db, 1, st), args.repeats),
                "reproduce --no-bc < 60 s in all",
            )
        )
        rows.append(
            _row(
                "RBF interpreter + manipulation check (180 runs)",
                _times(lambda: rbf_interpreter(db, 2, st), args.repeats),
            )
        )
        rows.append(
            _row(
                "evaluation analysis (48 episodes)",
                _times(lambda: evaluation(db, 3, st), args.repeats),
            )
        )

        # Each analysis above includes its sensitivity grid; this row times the three
        # together, the figure issue #12 sets a target for.
        def all_three() -> None:
            hbf_selection(db, 1, st)
            rbf_interpreter(db, 2, st)
            evaluation(db, 3, st)

        rows.append(
            _row(
                "all three analyses with their sensitivity grids (180 + 18 + 18 settings)",
                _times(all_three, max(1, args.repeats // 2)),
                "< 10 s",
            )
        )
        for fmt_ in ("published", "csv"):
            sizes = []

            def run(fmt_=fmt_, sizes=sizes):
                total = 0
                for sid in (1, 2, 3):
                    for chunk in export_study(db, sid, fmt_):
                        total += len(chunk)
                sizes.append(total)

            ms = _times(run, max(2, args.repeats // 2))
            r = _row(f"export of all 3 studies, {fmt_} zip", ms)
            r["throughput_mb_s"] = sizes[-1] / 1e6 / (statistics.median(ms) / 1e3)
            rows.append(r)
        client = TestClient(create_app(Settings(env="test", database_url=url), db))
        _login(client, db)
        with db.read() as s:
            infos, _ = repo.list_episodes(s, 3)
        for path in (
            "/",
            "/studies/2",
            f"/episodes/{infos[0].id}",
            "/studies/1/results",
            "/studies/2/results",
            "/studies/3/results",
        ):
            assert client.get(path, follow_redirects=False).status_code == 200, path
            rows.append(
                _row(
                    f"page GET {path}",
                    _times(lambda p=path: client.get(p), args.repeats * 4),
                    "< 200 ms",
                )
            )
        sid, eid = infos[0].session_id, infos[0].id
        seq = _times(
            lambda: submit_rating(db, sid, 3, uuid.uuid4().hex, eid, item=uuid.uuid4().hex), 200
        )
        rows.append(_row("rating submit, one client (service)", seq))
        lat: list[float] = []
        lock = threading.Lock()

        def tablet() -> None:
            mine = _times(
                lambda: submit_rating(db, sid, 4, uuid.uuid4().hex, eid, item=uuid.uuid4().hex), 25
            )
            with lock:
                lat.extend(mine)

        threads = [threading.Thread(target=tablet) for _ in range(16)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        rows.append(_row("rating submit, 16 concurrent clients (service)", lat))
        client.close()
        db.dispose()

    print("| benchmark | median | p99 | n | target |")
    print("|---|---|---|---|---|")
    for r in rows:
        extra = f" ({r['throughput_mb_s']:.1f} MB/s)" if "throughput_mb_s" in r else ""
        print(
            f"| {r['name']} | {r['median']:.1f} ms{extra} | {r['p99']:.1f} ms | {r['n']} | {r['target']} |"
        )
    if args.json:
        args.json.write_text(json.dumps({"rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
