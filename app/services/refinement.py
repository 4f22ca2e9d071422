"""RBF-aware refinement of a BC policy toward the Wizard-of-Oz robot (issue #16, item 3).

Target. The RBFs to move (chosen by hand, or the influential RBFs of an RBF-interpretation
study) and, as their target values, the screened profile's reference: the robot that met each
person in the recording (the Wizard-of-Oz robot of an evaluation study). The participants are
split in two by their order (odd and even positions): the *calibration* half sets the target
value and, for time-scaling, the parameter; the *held-out* half is never looked at while
refining, so its gap is the honest one. Gaps on all participants are reported beside it.

Two methods, each stored as a model like the others (file + ``bc_model`` row, the refinement in
the row's ``hyperparameters["refinement"]`` and in the file's metadata):

* ``time_scale`` (issue's method c): the same weights with a run-time reach time-scale s
  (:mod:`app.bc.refine`), executed by the live BC mode and so by screening. s is calibrated by
  bisection on the calibration half's screened RBF-2 gap (reach velocity: time-scaling moves the
  reach speed and nothing it is not meant to, see the tests); s = 1 (no refinement) when the
  policy is not faster than the target, since a reach cannot be sped up by waiting.
* ``weighting`` (method a): the parent's training demonstrations reweighted by how close the RBFs
  of each demonstration's robot are to the target, w_i = exp(−½ Σ_k ((r_ik − r*_k) / sd_k)²),
  sd_k the SD of RBF k over those demonstrations (a demonstration one SD from the target weighs
  e^−½ of one on it; nothing is tuned); a demonstration whose target RBF is undefined weighs 0.
  Training is the parent's recipe (same seed, epochs and trainer) on N demonstrations drawn with
  replacement in proportion to w (N = the parent's count; draws from the parent's seed), since
  the stacked trainer has no per-sample loss weights.

Every check runs before anything is written; a bad request stores nothing.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np
from sqlalchemy import select

from app.domain.tasks import get_task
from app.services import bc_jobs, screening
from app.services.analyses import AnalysisSettings, LoadedEpisode, _clean_dict, _task_params
from app.services.errors import Invalid, NotFound
from app.storage import audit
from app.storage.db import Database
from app.storage.models import BCModel, Study

METHODS = ("time_scale", "weighting")
TIME_SCALED_RBF = "RBF-2"  # what a time-scaling of the reach can move: the reach velocity
SCALE_MIN = 0.05  # the slowest reach calibration tries (20 times the policy's duration)
BISECTION_STEPS = 7  # resolution (1 − 0.05) / 2^7 ≈ 0.007 in s


def split_participants(labels: Sequence[str]) -> tuple[list[str], list[str]]:
    """(calibration, held-out): alternate positions in the profile's participant order."""
    who = screening._order(set(labels))
    return who[0::2], who[1::2]


def _rbf_values(
    task_name: str, arrays: Any, rbfs: Sequence[str], settings: AnalysisSettings
) -> dict[str, float | None]:
    task, params = _task_params(task_name, settings)
    out: dict[str, float | None] = {}
    for f in task.rbfs:
        if f.id in rbfs:
            out[f.id] = f.compute(arrays, params).value
    return out


def _per_person(values: dict[str, list[float | None]]) -> dict[str, float | None]:
    return screening._mean_by_person(values)


def _gap(policy: dict[str, float | None], ref: dict[str, float | None], who: Sequence[str]) -> Any:
    d = [
        cast(float, policy[w]) - cast(float, ref[w])
        for w in who
        if policy.get(w) is not None and ref.get(w) is not None
    ]
    return float(np.mean(d)) if d else None


# -- checks ----------------------------------------------------------------------------------


def check_request(
    db: Database,
    model_id: int,
    study_id: int,
    method: str,
    rbfs: Sequence[str] | None,
    settings: AnalysisSettings,
    condition: str | None = None,
) -> tuple[dict[str, Any], str, list[LoadedEpisode], Any, list[str]]:
    if method not in METHODS:
        raise Invalid(f"unknown method {method!r}: {' or '.join(METHODS)}")
    study, cond, streams = screening.human_streams(db, study_id, condition, settings)
    policy = screening.check_models(db, [model_id], study["task"])[0]
    task = get_task(study["task"])
    defined = [f.id for f in task.rbfs]
    chosen = list(dict.fromkeys(rbfs or [TIME_SCALED_RBF]))
    unknown = [r for r in chosen if r not in defined]
    if unknown:
        raise Invalid(
            f"the task {study['task']} does not define {', '.join(unknown)}: its RBFs are "
            f"{', '.join(defined)}"
        )
    if method == "time_scale" and TIME_SCALED_RBF not in chosen:
        raise Invalid(
            f"time-scaling of the reach moves {TIME_SCALED_RBF} (reach velocity) only: "
            f"target {', '.join(chosen)} needs the weighting method"
        )
    return study, cond, streams, policy, chosen


def influential_rbfs(db: Database, study_id: int, settings: AnalysisSettings) -> list[str]:
    """The influential RBFs an RBF-interpretation study found (the refinement's default)."""
    from app.services.analyses import rbf_interpreter

    with db.read() as s:
        st = s.get(Study, study_id)
        if st is None:
            raise NotFound(f"study {study_id} not found")
        kind = st.kind
    if kind != "rbf_interpretation":
        raise Invalid(f"study {study_id} is not an RBF-interpretation study")
    found = list(rbf_interpreter(db, study_id, settings).get("influential") or [])
    if not found:
        raise Invalid(f"study {study_id} found no influential RBF: name the RBFs with --rbf")
    return found


# -- simulation without storing (calibration) ------------------------------------------------


def simulated_values(
    policy: Any,
    streams: Sequence[LoadedEpisode],
    task_name: str,
    rbfs: Sequence[str],
    settings: AnalysisSettings,
    tracking_speed: float = 1.0,
) -> dict[str, dict[str, float | None]]:
    """Per RBF, per participant: the mean over their streams of the policy's screened value,
    replayed by the live loop exactly as screening does but not stored."""
    from app.controller.screening import replay_policy

    acc: dict[str, dict[str, list[float | None]]] = {r: {} for r in rbfs}
    for e in streams:
        obs = cast(np.ndarray, e.arrays["observation"])  # human_streams kept only these
        run = replay_policy(policy, obs, e.info.step_period, tracking_speed=tracking_speed).arrays()
        for rid, v in _rbf_values(task_name, run, rbfs, settings).items():
            acc[rid].setdefault(e.label, []).append(v)
    return {r: _per_person(v) for r, v in acc.items()}


def reference_values(
    streams: Sequence[LoadedEpisode],
    task_name: str,
    rbfs: Sequence[str],
    settings: AnalysisSettings,
) -> dict[str, dict[str, float | None]]:
    """Per RBF, per participant: the recorded robot's value (the target)."""
    acc: dict[str, dict[str, list[float | None]]] = {r: {} for r in rbfs}
    for e in streams:
        for rid, v in _rbf_values(task_name, e.feature_arrays, rbfs, settings).items():
            acc[rid].setdefault(e.label, []).append(v)
    return {r: _per_person(v) for r, v in acc.items()}


# -- the methods -----------------------------------------------------------------------------


def _with_run_time(policy: Any, scale: float, period_s: float | None = None) -> Any:
    from app.bc.policy import LoadedPolicy
    from app.bc.refine import REACH_TIME_SCALE, RUN_TIME, STEP_PERIOD, run_time_period

    meta = dict(policy.metadata)
    period = run_time_period(meta) if period_s is None else float(period_s)
    meta[RUN_TIME] = {
        **(meta.get(RUN_TIME) or {}),
        REACH_TIME_SCALE: float(scale),
        STEP_PERIOD: period,
    }
    return LoadedPolicy(policy.model, meta)


def calibrate_time_scale(
    policy: Any,
    streams: Sequence[LoadedEpisode],
    task_name: str,
    ref: dict[str, float | None],
    who: Sequence[str],
    settings: AnalysisSettings,
    tracking_speed: float = 1.0,
) -> dict[str, Any]:
    """Bisection on s in [SCALE_MIN, 1] for a zero calibration gap in RBF-2 (the gap grows with
    s: a slower playback makes a slower reach); the s with the smallest |gap| tried.

    A scale at which RBF-2 is defined on fewer than half the calibration streams it is defined
    on at s = 1 counts as too slow: the reach no longer ends inside the episode, and a mean gap
    over the few that still do would say nothing about the rest."""
    mine = [e for e in streams if e.label in set(who)]
    period = get_task(task_name).step_period

    unrefined: dict[str, float | None] = {}

    def gap(s: float) -> tuple[float | None, int]:
        p = policy if s == 1.0 else _with_run_time(policy, s, period)
        vals = simulated_values(p, mine, task_name, [TIME_SCALED_RBF], settings, tracking_speed)[
            TIME_SCALED_RBF
        ]
        if s == 1.0:
            unrefined.update(vals)
        n = sum(1 for w in who if vals.get(w) is not None and ref.get(w) is not None)
        return cast(float | None, _gap(vals, ref, who)), n

    tried: list[tuple[float, float, int]] = []
    g1, n1 = gap(1.0)
    if g1 is None:
        raise Invalid(f"{TIME_SCALED_RBF} is undefined on every calibration stream")
    tried.append((1.0, g1, n1))
    test = gap_test(unrefined, ref, who, settings.alpha)
    # A gap the calibration half cannot tell from zero is noise: slowing the reach to close it
    # would fit that half and move the others away (seen on held-out streams). A reach slower
    # than the target cannot be sped up by waiting.
    why = None
    if not test["reliable"]:
        why = (
            f"no reliable {TIME_SCALED_RBF} gap on the calibration half ({test['text']}): the "
            "reach is left at its own speed"
        )
    elif g1 < 0:
        why = (
            f"the policy's reach is already slower than the target ({TIME_SCALED_RBF} gap "
            f"{g1:+.3f} on the calibration half, {test['text']}), and time-scaling can only "
            "slow a reach"
        )
    if why is not None:
        return {
            "reach_time_scale": 1.0,
            "calibration_gap": g1,
            "tried": [{"scale": 1.0, "gap": g1, "defined": n1}],
            "gap_test": test,
            "not_refined": why,
        }

    def too_slow(g: float | None, n: int) -> bool:
        return g is None or 2 * n < n1 or g < 0

    if g1 > 0:
        lo, hi = SCALE_MIN, 1.0
        g_lo, n_lo = gap(lo)
        if g_lo is not None and 2 * n_lo >= n1:
            tried.append((lo, g_lo, n_lo))
        if too_slow(g_lo, n_lo):
            for _ in range(BISECTION_STEPS):
                mid = (lo + hi) / 2
                g, n = gap(mid)
                if g is not None and 2 * n >= n1:
                    tried.append((mid, g, n))
                lo, hi = (mid, hi) if too_slow(g, n) else (lo, mid)
    best = min(tried, key=lambda t: abs(t[1]))
    return {
        "reach_time_scale": round(best[0], 6),
        "calibration_gap": best[1],
        "tried": [{"scale": round(s, 6), "gap": g, "defined": n} for s, g, n in tried],
        "gap_test": test,
    }


def gap_test(
    policy: dict[str, float | None],
    ref: dict[str, float | None],
    who: Sequence[str],
    alpha: float,
) -> dict[str, Any]:
    """Paired t-test of the policy's values against the target's on ``who``: is the gap
    there at all (p < alpha, at least 3 pairs)?"""
    from scipy import stats

    pairs = [
        (cast(float, policy[w]), cast(float, ref[w]))
        for w in who
        if policy.get(w) is not None and ref.get(w) is not None
    ]
    if len(pairs) < 3:
        return {"n": len(pairs), "t": None, "p": None, "reliable": False,
                "text": f"{len(pairs)} pairs, too few for a test"}  # fmt: skip
    a, b = np.asarray(pairs).T
    d = a - b
    if np.allclose(d, d[0]):  # no spread: t is undefined, the gap is its constant value
        p = 0.0 if abs(d[0]) > 1e-12 else 1.0
        return {"n": len(pairs), "t": None, "p": p, "reliable": p < alpha,
                "text": f"every difference {d[0]:.3g}, n = {len(pairs)}"}  # fmt: skip
    res = stats.ttest_rel(a, b)
    t, p = float(res.statistic), float(res.pvalue)
    p_text = "p < .001" if p < 0.001 else f"p = {p:.3f}"
    return {"n": len(pairs), "t": t, "p": p, "reliable": bool(p < alpha),
            "text": f"paired t = {t:.2f}, {p_text}, n = {len(pairs)}"}  # fmt: skip


def demonstration_weights(
    rbf_of_demo: Sequence[dict[str, float | None]], target: dict[str, float]
) -> np.ndarray:
    """w_i = exp(−½ Σ_k ((r_ik − r*_k) / sd_k)²); 0 where an RBF of demonstration i is
    undefined. sd_k is over the demonstrations where RBF k is defined."""
    n = len(rbf_of_demo)
    logw = np.zeros(n)
    for rid, want in target.items():
        vals = np.array([np.nan if d.get(rid) is None else d[rid] for d in rbf_of_demo], float)
        ok = np.isfinite(vals)
        sd = float(np.std(vals[ok], ddof=1)) if ok.sum() > 1 else 0.0
        if sd <= 0:
            raise Invalid(f"{rid} does not vary over the training demonstrations: no weighting")
        z = np.where(ok, (vals - want) / sd, np.inf)
        logw -= 0.5 * z**2
    return np.exp(logw)


def _weighted_training(
    db: Database,
    parent: BCModel,
    task_name: str,
    target: dict[str, float],
    rbfs: Sequence[str],
    settings: AnalysisSettings,
) -> tuple[Any, dict[str, Any], dict[str, Any], list[float], float]:
    from app.bc.dataset import build_dataset
    from app.bc.train import train_policies

    ids = [int(e["id"]) for e in (parent.dataset_snapshot or {}).get("episodes", [])]
    if not ids:
        raise Invalid(f"model {parent.id} records no training demonstrations to reweight")
    try:
        ts = bc_jobs.training_set(db, parent.study_id, "selection", episode_ids=ids)
    except bc_jobs.BCError as e:
        raise Invalid(str(e)) from None
    order = {i: k for k, i in enumerate(ids)}
    demos = sorted(ts.episodes, key=lambda e: order[e.info.id])  # the parent's order
    per_demo = [_rbf_values(task_name, e.feature_arrays, rbfs, settings) for e in demos]
    w = demonstration_weights(per_demo, target)
    if not np.any(w > 0):
        raise Invalid("no training demonstration has the target RBFs defined")
    p = w / w.sum()
    rng = np.random.default_rng(int(parent.seed))
    draw = np.sort(rng.choice(len(demos), size=len(demos), replace=True, p=p))
    chosen = [demos[i] for i in draw]
    epochs = int((parent.hyperparameters or {}).get("epochs", 500))
    task = get_task(task_name)
    ds = build_dataset(
        [e.feature_arrays for e in chosen],
        window=task.window,
        name="weighted",
        episode_ids=[str(e.info.id) for e in chosen],
    )
    t0 = time.perf_counter()
    trained = train_policies([ds], [int(parent.seed)], bc_jobs.train_config(epochs))[0]
    seconds = time.perf_counter() - t0
    weights = {
        "kernel": "exp(-1/2 sum_k ((r_ik - target_k) / sd_k)^2), sd_k over the demonstrations",
        "sampling": "N draws with replacement in proportion to the weights (seed = parent's)",
        "per_demonstration": [
            {"id": e.info.id, **{r: v for r, v in d.items()}, "weight": float(wi)}
            for e, d, wi in zip(demos, per_demo, w, strict=True)
        ],
        "effective_n": float(w.sum() ** 2 / (w**2).sum()),
        "distinct_drawn": len(set(draw.tolist())),
        "epochs": epochs,
    }
    snapshot = {
        "name": "weighted",
        "study_id": parent.study_id,
        "subsample_seed": int(parent.seed),
        "note": f"{len(chosen)} demonstrations drawn by RBF weight from model {parent.id}'s "
        f"{len(demos)} ({len(set(draw.tolist()))} distinct)",
        "episodes": [{"id": e.info.id, "content_hash": e.info.content_hash} for e in chosen],
    }
    return trained.policy, weights, snapshot, [float(x) for x in trained.loss_curve], seconds


# -- storing ---------------------------------------------------------------------------------


def _store(
    db: Database,
    parent: BCModel,
    policy: Any,
    dataset: str,
    snapshot: dict[str, Any],
    loss_curve: list[float],
    seconds: float,
    card: dict[str, Any],
    evaluation: dict[str, Any] | None,
    actor: str,
) -> int:
    from app.bc.policy import LoadedPolicy, save_policy
    from app.services.reproduce import code_version

    meta = {**policy.metadata, "refinement": card}
    refined = LoadedPolicy(policy.model, meta)
    out_dir = _folder(parent)
    with db.write() as s:
        row = BCModel(
            study_id=parent.study_id,
            job_id=None,
            name=f"{parent.name} refined ({card['method'].replace('_', '-')})"[:120],
            dataset=dataset,
            seed=parent.seed,
            path="",
            file_sha256="",
            hyperparameters={**(parent.hyperparameters or {}), "refinement": card},
            dataset_snapshot=snapshot,
            loss_curve=loss_curve,
            evaluation=evaluation,
            train_seconds=float(seconds),
            code_version=code_version(),
        )
        s.add(row)
        s.flush()
        path = out_dir / f"bc-{row.id}-refined-{card['method']}.pt"
        save_policy(path, refined)
        row.path = str(path)
        row.file_sha256 = bc_jobs._sha256(path)
        audit.record(s, actor, "refine_bc", f"bc_model:{row.id}", card)
        return row.id


def _folder(parent: BCModel) -> Path:
    """The parent's folder: a refined model's file sits beside the file it came from."""
    return Path(parent.path).parent


# -- the request -----------------------------------------------------------------------------


def refine(
    db: Database,
    model_id: int,
    study_id: int,
    method: str,
    rbfs: Sequence[str] | None = None,
    actor: str = "cli",
    settings: AnalysisSettings | None = None,
    condition: str | None = None,
    tracking_speed: float = 1.0,
) -> dict[str, Any]:
    """Refine model ``model_id`` toward the recorded robot of ``study_id``'s human streams
    (``condition``'s episodes; screening's default) by ``method``; store the refined model and
    a screening of parent and refined model; return the comparison (gaps before/after, e_imit
    before/after, seconds). ``tracking_speed``: the simulated arm's, for the calibration and
    the screenings (screening.screen); it is part of the card."""
    settings = settings or AnalysisSettings()
    tracking_speed = screening.check_tracking_speed(tracking_speed)
    study, cond, streams, policy, chosen = check_request(
        db, model_id, study_id, method, rbfs, settings, condition
    )
    with db.read() as s:
        parent = cast(BCModel, s.get(BCModel, model_id))  # check_models found it
        s.expunge(parent)
    task_name = study["task"]
    calib, held = split_participants([e.label for e in streams])
    ref = reference_values(streams, task_name, chosen, settings)
    target = {}
    for rid in chosen:
        vals = [ref[rid].get(w) for w in calib]
        ok = [v for v in vals if v is not None]
        if not ok:
            raise Invalid(f"{rid} of the recorded robot is undefined for every calibration person")
        target[rid] = float(np.mean(ok))
    t0 = time.perf_counter()
    base_card: dict[str, Any] = {
        "method": method,
        "parent_model_id": model_id,
        "tracking_speed": tracking_speed,
        "target": {
            "study_id": study["id"],
            "study_name": study["name"],
            "condition": cond,
            "rbfs": chosen,
            "values": target,
            "calibration_participants": calib,
            "held_out_participants": held,
        },
    }
    if method == "time_scale":
        cal = calibrate_time_scale(
            policy, streams, task_name, ref[TIME_SCALED_RBF], calib, settings, tracking_speed
        )
        seconds = time.perf_counter() - t0
        refined = _with_run_time(policy, cal["reach_time_scale"], get_task(task_name).step_period)
        card = {
            **base_card,
            "parameters": {"reach_time_scale": cal["reach_time_scale"]},
            "calibration": cal,
            "summary": (
                f"same weights as model {model_id}, not slowed: {cal['not_refined']}"
                if cal.get("not_refined")
                else f"same weights as model {model_id}, reach played back at "
                f"{cal['reach_time_scale']:.3f}× speed (calibrated on {len(calib)} "
                f"participants' {TIME_SCALED_RBF})"
            ),
        }
        dataset, snapshot = parent.dataset, dict(parent.dataset_snapshot or {})
        loss = list(parent.loss_curve or [])
    else:
        refined, weights, snapshot, loss, seconds = _weighted_training(
            db, parent, task_name, target, chosen, settings
        )
        card = {
            **base_card,
            "parameters": {"epochs": weights["epochs"], "seed": parent.seed},
            "weights": weights,
            "summary": f"retrained from model {model_id}'s demonstrations weighted by "
            f"{', '.join(chosen)} distance to the target (effective n "
            f"{weights['effective_n']:.1f} of {len(weights['per_demonstration'])})",
        }
        dataset = "selection"
    from app.bc.refine import executed

    card["train_seconds"] = round(seconds, 3)
    e_before = bc_jobs.summarise(bc_jobs.imitation_error_table(executed(policy), streams))
    e_after = bc_jobs.summarise(bc_jobs.imitation_error_table(executed(refined), streams))
    new_id = _store(
        db, parent, refined, dataset, snapshot, loss, seconds, card,
        {**e_after, "test": cond}, actor,
    )  # fmt: skip
    profile = screening.screen(
        db, [model_id, new_id], study_id, cond, actor=actor, settings=settings,
        tracking_speed=tracking_speed,
    )  # fmt: skip
    return _report(profile, model_id, new_id, card, e_before, e_after, seconds, calib, held)


def _report(
    profile: dict[str, Any],
    before_id: int,
    after_id: int,
    card: dict[str, Any],
    e_before: dict[str, Any],
    e_after: dict[str, Any],
    seconds: float,
    calib: Sequence[str],
    held: Sequence[str],
) -> dict[str, Any]:
    out: dict[str, Any] = {
        "rbf_gap_before": {},
        "rbf_gap_after": {},
        "rbf_gap_before_held_out": {},
        "rbf_gap_after_held_out": {},
        "units": {},
    }
    for rid, r in profile["rbf"].items():
        ref = r["reference"]["values"]
        b = r["models"][str(before_id)]["values"]
        a = r["models"][str(after_id)]["values"]
        out["rbf_gap_before"][rid] = _gap(b, ref, profile["participants"])
        out["rbf_gap_after"][rid] = _gap(a, ref, profile["participants"])
        out["rbf_gap_before_held_out"][rid] = _gap(b, ref, held)
        out["rbf_gap_after_held_out"][rid] = _gap(a, ref, held)
        out["units"][rid] = r["unit"]
    return _clean_dict(
        {
            "method": card["method"],
            "parent_model_id": before_id,
            "model_id": after_id,
            "screening_id": profile["screening_id"],
            "target": card["target"],
            "parameters": card["parameters"],
            "summary": card["summary"],
            **({"calibration": card["calibration"]} if "calibration" in card else {}),
            **out,
            "e_imit_before": e_before.get("e_imit_mean"),
            "e_imit_after": e_after.get("e_imit_mean"),
            "e_imit_change": (
                e_after["e_imit_mean"] / e_before["e_imit_mean"] - 1
                if e_before.get("e_imit_mean") and e_after.get("e_imit_mean") is not None
                else None
            ),
            "train_seconds": round(seconds, 2),
            "n_calibration": len(calib),
            "n_held_out": len(held),
            "note": (
                "gap = policy minus the recorded robot, mean over participants, in the RBF's "
                "unit; the target value and any calibration use the calibration half only, so "
                "the held-out gaps are out of sample; the all-participant gaps reuse the "
                "calibration streams. Screened gaps are predictions from replayed streams: the "
                "person reacted to the robot they met, not to this policy."
            ),
        }
    )


def list_refinements(db: Database) -> dict[int, dict[str, Any]]:
    """Model id → its refinement card, for the models that are refinements."""
    with db.read() as s:
        return {
            m.id: dict(m.hyperparameters["refinement"])
            for m in s.scalars(select(BCModel))
            if isinstance(m.hyperparameters, dict) and m.hyperparameters.get("refinement")
        }
