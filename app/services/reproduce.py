"""One-command reproduction: import the published data into a fresh database, run every
analysis, write ``report.html`` and ``results.json``."""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Callable
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from app.config import ROOT
from app.services.analyses import AnalysisSettings, evaluation, hbf_selection, rbf_interpreter
from app.services.importer import import_dataset
from app.services.published_reader import PublishedDataset, read_published
from app.storage.db import Database, migrate

BcHook = Callable[[Database, dict[str, int], dict[str, Any]], dict[str, Any]]


def code_version() -> str:
    try:
        out = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _evaluation_summary(ev: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for rid, v in ev["rbf"].items():
        out[rid] = {
            **{p: v[p] for p in ("wizard_of_oz", "natural_bc", "guided_bc")},
            "tests": v["tests"],
            "name": v["name"],
            "unit": v["unit"],
        }
    return out


def reproduce(
    data_dir: Path,
    out_dir: Path,
    settings: AnalysisSettings | None = None,
    bc: BcHook | None = None,
    log: Callable[[str], None] = print,
    report: Callable[..., None] | None = None,
) -> dict[str, Any]:
    """Import, analyse, write ``results.json``; ``report`` (the web layer's
    ``app.web.report.write_report``, passed in by the CLI) writes ``report.html`` beside it."""
    settings = settings or AnalysisSettings()
    out_dir.mkdir(parents=True, exist_ok=True)
    db_path = out_dir / "reproduce.db"
    for suffix in ("", "-wal", "-shm"):
        Path(f"{db_path}{suffix}").unlink(missing_ok=True)
    url = f"sqlite:///{db_path}"
    started = time.perf_counter()
    migrate(url)
    db = Database(url)
    try:
        data = read_published(data_dir)
        summary = import_dataset(db, data, actor="reproduce")
        ids = summary.study_ids
        log(summary.lines()[-1])
        hbf = {"kind": "hbf_collection", **hbf_selection(db, ids["hbf_collection"], settings)}
        log(f"HBF selection: representative {hbf['representative']}")
        rbf = {
            "kind": "rbf_interpretation",
            **rbf_interpreter(db, ids["rbf_interpretation"], settings),
        }
        log(f"RBF interpreter: influential {rbf['influential'] or 'none (no Likert scores)'}")
        ev = {
            "kind": "evaluation",
            **evaluation(db, ids["evaluation"], settings, influential=rbf["influential"] or None),
        }
        flags = ("frozen_pose",)
        ev_clean = evaluation(
            db,
            ids["evaluation"],
            replace(settings, exclude_flags=flags),
            influential=rbf["influential"] or None,
        )
        bc_results = bc(db, ids, {"hbf": hbf}) if bc else None
        if bc_results:
            ev["imitation_error"] = bc_results
        screening_results = _screening(db, ids, bc_results, settings, log)
        refinement_results = _refinement(db, ids, bc_results, settings, log)
        # The same refinement in the arm the recorded BC runs were tracked at (as fitted by
        # the screening validation): does a policy refinement reach the recorded gap?
        fitted = ((screening_results or {}).get("calibrated") or {}).get("tracking") or {}
        refinement_calibrated = (
            _refinement(db, ids, bc_results, settings, log, fitted["tracking_speed"])
            if fitted.get("tracking_speed") not in (None, 1.0)
            else None
        )
        results: dict[str, Any] = {
            "generated": datetime.now(UTC).isoformat(),
            "code_version": code_version(),
            "data_dir": str(data_dir),
            "import": {
                "episodes": {f"{k}/{c}": n for (k, c), n in sorted(summary.created.items())},
                "warnings": summary.warnings,
            },
            "hbf": {
                "laplacian_scores": hbf["laplacian_scores"],
                "ranking": hbf["ranking"],
                "representative": hbf["representative"],
                "n_demonstrations_scored": hbf["n_demonstrations_scored"],
                "undefined_per_hbf": hbf["undefined_per_hbf"],
                "status_counts": hbf["status_counts"],
                "grid": hbf["grid"],
                "selection": hbf["detail"]["selection"],
                "sensitivity": {
                    k: hbf["sensitivity"][k]
                    for k in ("missing_values", "laplacian_scores", "ranking", "representative")
                },
                "curation": {k: v for k, v in hbf["curation"].items() if k != "episode_ids"}
                | {"n_curated": len(hbf["curation"]["episode_ids"])},
                "settings": {**hbf["settings"], "laplacian": hbf["detail"]["laplacian_settings"]},
            },
            "rbf": {
                "interpreter": {
                    rid: {
                        "n": v["likert"]["n"],
                        "p_holm": v["p_holm"],
                        "influential": v["influential"],
                    }
                    for rid, v in rbf["rbfs"].items()
                },
                "influential": rbf["influential"],
                "n_ratings": rbf["n_ratings"],
                "status_counts": {
                    "rbf_interpretation": rbf["status_counts"],
                    "evaluation": ev["status_counts"],
                },
                "grid": {"rbf_interpretation": rbf["grid"], "evaluation": ev["grid"]},
                "evaluation": _evaluation_summary(ev),
                "evaluation_without_flagged": {
                    "flags": list(flags),
                    "rbf": _evaluation_summary(ev_clean),
                },
                "manipulation_check": {
                    rid: {
                        k: m[k]
                        for k in (
                            "n",
                            "fraction_in_expected_direction",
                            "median_change",
                            "expected_direction",
                            "fraction_higher",
                            "fraction_lower",
                            "median_realised_ratio",
                            "n_lower_bounds",
                        )
                    }
                    | {"n_undefined": len(m["undefined"]), "unit": m["unit"]}
                    for rid, m in rbf["manipulation_check"].items()
                },
                "normalisation": (
                    f"raw values in each RBF's own unit for every test; a "
                    f"{settings.normalisation} rescaling over all episodes compared in a table "
                    "is given beside them in the web results (comparisons across RBFs only)"
                ),
                "settings": rbf["settings"],
            },
            "bc": bc_results,
            "screening": screening_results,
            "refinement": refinement_results,
            "refinement_calibrated_tracking": refinement_calibrated,
            "kinematics": _kinematics(data),
            "seconds": None,
        }
        results["seconds"] = round(time.perf_counter() - started, 2)
        (out_dir / "results.json").write_text(json.dumps(results, indent=2, allow_nan=False))
        if report is not None:
            report(
                out_dir,
                data_dir,
                summary.lines(),
                hbf,
                rbf,
                ev,
                ev_clean,
                flags,
                bc_results,
                results["kinematics"],
                screening=screening_results,
                refinement={
                    "controller's arm": refinement_results,
                    "arm fitted to the recorded runs": refinement_calibrated,
                },
            )
        log(f"wrote {out_dir / 'results.json'}" + (" and report.html" if report else ""))
        return results
    finally:
        db.dispose()


def _screening(
    db: Database,
    ids: dict[str, int],
    bc_results: dict[str, Any] | None,
    settings: AnalysisSettings,
    log: Callable[[str], None],
) -> dict[str, Any] | None:
    """Issue #16: the trained models screened on the Wizard-of-Oz streams, their predicted RBFs
    against the BC runs recorded live (None without BC models to screen)."""
    model_ids = (bc_results or {}).get("model_ids")
    if not model_ids:
        return None
    from app.services.screening import validate_published

    t0 = time.perf_counter()
    out = validate_published(db, ids["evaluation"], model_ids, settings)
    out["seconds"] = round(time.perf_counter() - t0, 2)
    same = [rid for rid, v in out["rbf"].items() if v["same_conclusion"]]
    log(f"screening: predicted test reaches the recorded conclusion for {same or 'no RBF'}")
    cal = out.get("calibrated")
    if cal:
        same = [rid for rid, v in cal["rbf"].items() if v["same_conclusion"]]
        log(
            f"screening in the arm fitted to the recorded runs (tracking "
            f"{cal['tracking']['tracking_speed']}): the same for {same or 'no RBF'}"
        )
    return out


def _refinement(
    db: Database,
    ids: dict[str, int],
    bc_results: dict[str, Any] | None,
    settings: AnalysisSettings,
    log: Callable[[str], None],
    tracking_speed: float = 1.0,
) -> dict[str, Any] | None:
    """Issue #16 item 3: guided BC (the first seed) refined toward the Wizard-of-Oz robot's
    RBF-2 by each method, screened before and after on the evaluation study's streams (None
    without BC models), in a simulated arm tracking at ``tracking_speed``."""
    model_ids = (bc_results or {}).get("model_ids")
    if not model_ids:
        return None
    from sqlalchemy import select

    from app.services.errors import Invalid
    from app.services.refinement import METHODS, TIME_SCALED_RBF, refine
    from app.storage.models import BCModel

    with db.read() as s:
        guided = [
            m.id
            for m in s.scalars(select(BCModel).where(BCModel.id.in_(model_ids)))
            if m.dataset == "guided"
        ]
    if not guided:
        return None
    out: dict[str, Any] = {}
    for method in METHODS:
        try:
            r = refine(
                db, min(guided), ids["evaluation"], method, [TIME_SCALED_RBF], "reproduce",
                settings, tracking_speed=tracking_speed,
            )  # fmt: skip
        except Invalid as e:  # e.g. a model trained too briefly to reach: RBF-2 undefined
            out[method] = {"error": str(e)}
            log(f"refinement {method}: not possible: {e}")
            continue
        before, after = r["rbf_gap_before"][TIME_SCALED_RBF], r["rbf_gap_after"][TIME_SCALED_RBF]
        e0, e1 = r["e_imit_before"], r["e_imit_after"]
        r["target"] = {
            **r["target"],
            "issue_target": f"{TIME_SCALED_RBF} gap at least halved, e_imit within 5 %",
            "gap_halved": None
            if before is None or after is None
            else abs(after) <= abs(before) / 2,
            "e_imit_within_5_percent": None if not e0 or e1 is None else abs(e1 / e0 - 1) <= 0.05,
        }
        out[method] = r
        log(
            f"refinement {method} (tracking {tracking_speed}): {TIME_SCALED_RBF} gap {before} "
            f"-> {after}, e_imit {e0} -> {e1} rad, {r['train_seconds']} s"
        )
    return out


def _kinematics(data: PublishedDataset) -> dict[str, Any]:
    """The simulator's forward kinematics against the recorded robot hand (DATA-FORMAT.md §3)."""
    from app.domain.robots.pepper import fk_check

    return {
        "all_episodes": fk_check(data),
        "note": (
            "FK of expert_actions vs robot_hand_position (heights directly, horizontal "
            "displacements after the heading correction), metres; orientation in radians"
        ),
    }
