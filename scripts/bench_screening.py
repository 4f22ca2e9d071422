"""Screening speed (issue #16, item 5): one model screened on the 16 participants' Wizard-of-Oz
streams of the published evaluation study, target < 5 s.

The published data is imported into a temporary database and one natural BC model of the
recipe's size (3 × 256) is trained for a few epochs (the screening's cost does not depend on how
long the model trained). Timed: the replay alone (the live loop over every stream) and the whole
``screen`` (checks, model load, replay, storing the simulated runs, RBFs and profile), each
``--repeat`` times.

Refinement (issue #16, item 3, target < 60 s for one run): a guided BC model trained at the
paper's schedule (``--refine-epochs``, 500) is refined toward the Wizard-of-Oz robot's RBF-2 once
by each method, timed whole (checks, calibration or retraining, storing, the screening of parent
and refined model); ``--no-refine`` skips it.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DATA = ROOT.parent / "shared" / "datasets" / "process-oriented-framework" / "data"


def _stats(xs: list[float]) -> dict[str, float]:
    import numpy as np

    return {
        "p50": float(np.percentile(xs, 50)),
        "p99": float(np.percentile(xs, 99)),
        "max": float(max(xs)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--refine-epochs", type=int, default=500)
    ap.add_argument("--no-refine", action="store_true")
    args = ap.parse_args(argv)

    from sqlalchemy import select

    from app.services import bc_jobs, screening
    from app.services.importer import import_published
    from app.storage.db import Database, migrate
    from app.storage.models import Study

    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{Path(tmp) / 'bench.db'}"
        migrate(url)
        db = Database(url)
        import_published(db, args.data)
        with db.read() as s:
            ids = {st.kind: st.id for st in s.scalars(select(Study))}
        (Path(tmp) / "models").mkdir()
        [model] = bc_jobs.train_and_store(
            db, ids["hbf_collection"], ["natural"], [0], 5, out_dir=Path(tmp) / "models"
        )
        _, _, streams = screening.human_streams(db, ids["evaluation"])
        policies = screening.check_models(db, [model], "fistbump")
        replay, whole = [], []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            screening.replay_all(policies, [model], streams)
            replay.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            screening.screen(db, [model], ids["evaluation"], actor="bench")
            whole.append(time.perf_counter() - t0)
        steps = sum(len(e.arrays["observation"]) for e in streams)
        refine: dict[str, dict[str, float]] = {}
        if not args.no_refine:
            from app.services import refinement

            [guided] = bc_jobs.train_and_store(
                db, ids["hbf_collection"], ["guided"], [0], args.refine_epochs,
                out_dir=Path(tmp) / "models",
            )  # fmt: skip
            for method in refinement.METHODS:
                t0 = time.perf_counter()
                r = refinement.refine(db, guided, ids["evaluation"], method, ["RBF-2"], "bench")
                refine[method] = {
                    "seconds": time.perf_counter() - t0,
                    "train_seconds": r["train_seconds"],
                }
        db.dispose()
    out = {
        "streams": len(streams),
        "steps": steps,
        "replay_seconds": _stats(replay),
        "screen_seconds": _stats(whole),
        "target": "< 5 s for one model on 16 participants' streams",
        "refine": refine,
        "refine_epochs": args.refine_epochs,
        "refine_target": "< 60 s for one refinement run",
    }
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.write_text(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
