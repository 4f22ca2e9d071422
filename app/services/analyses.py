"""The framework's analyses over a study in the database.

* :func:`hbf_selection` — Module 1: HBFs of the natural demonstrations, Laplacian Score per
  HBF, the representative HBFs and the curated guided set.
* :func:`rbf_interpreter` — Module 2: Likert scores normal vs diversion per RBF (paired tests,
  Holm across the candidate RBFs, influential RBFs) and the manipulation check on the
  objective RBF values of the same runs.
* :func:`evaluation` — the evaluation study: Likert by policy, each RBF by policy, and the
  imitation error table when BC results are given.

Every choice the data leaves open is a field of :class:`AnalysisSettings`, and every result
carries the settings it used and the episodes or participants it left out, with the reason.
"""

from __future__ import annotations

import math
import re
import threading
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import asdict, dataclass, field, replace
from functools import cache
from itertools import combinations
from typing import Any, Literal, cast

import numpy as np
from sqlalchemy import func, select

from app.domain import sensitivity, stats
from app.domain.features import DiversionPair, manipulation_check, normalise
from app.domain.laplacian import laplacian_score, select_representative
from app.domain.segmentation import memoised as memoised_segmentation
from app.domain.segmentation import segment
from app.domain.tasks import get_task
from app.domain.tasks.base import Arrays, FeatureDef, FeatureValue, Task
from app.storage import repo
from app.storage.db import Database
from app.storage.models import STEP_ARRAYS, AuditEvent, Episode, Rating, Study

POLICIES = ("wizard_of_oz", "natural_bc", "guided_bc")


@dataclass(frozen=True)
class AnalysisSettings:
    # Laplacian Score (see app.domain.laplacian for each choice).
    k: int = 5
    t: float | None = None
    scaling: Literal["zscore", "minmax", "none"] = "zscore"
    # Demonstrations with an undefined HBF: "drop_rows" uses complete cases only;
    # "impute_median" fills each undefined value with that HBF's median over the defined
    # ones (keeps every demonstration in the graph, at the cost of invented values); reported
    # side by side as a sensitivity check.
    hbf_missing: Literal["drop_rows", "impute_median"] = "drop_rows"
    selection: Literal["fixed", "largest_gap"] = "largest_gap"
    n_rep: int | None = None
    # The published data does not say which guided trial followed which HBF's instruction:
    # "pool" keeps every guided trial; "by_label" keeps sections labelled guided:HBF-k only.
    guided_mapping: Literal["pool", "by_label"] = "pool"
    # Delays whose human onset happened before the recording began: "bound" takes step 0 as
    # the onset (a lower bound, flagged), "undefined" leaves them out.
    censored: Literal["undefined", "bound"] = "bound"
    zero_method: Literal["wilcox", "pratt", "zsplit"] = "zsplit"
    alpha: float = 0.05
    normalisation: Literal["minmax", "zscore", "none"] = "minmax"
    rating_item: str = "performance"
    # Leave out episodes carrying these flags (the frozen pose track of DATA-FORMAT.md §6).
    exclude_flags: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["exclude_flags"] = list(self.exclude_flags)
        return d


@dataclass
class LoadedEpisode:
    info: repo.EpisodeInfo
    arrays: dict[str, np.ndarray | None]

    @property
    def feature_arrays(self) -> Arrays:
        """``arrays`` as a feature takes them: those of ``_total_task`` also take an array that
        is None (not recorded at every step), and give an undefined value for it."""
        return cast(Arrays, self.arrays)

    @property
    def participant(self) -> str:
        return self.info.participant_code

    @property
    def label(self) -> str:
        """How results name a participant: the published subject number where there is one."""
        n = self.info.subject_number
        return f"subject_{n}" if n is not None else self.info.participant_code


@dataclass
class StudyData:
    study: dict[str, Any]
    episodes: list[LoadedEpisode]
    left_out: list[dict[str, Any]] = field(default_factory=list)


def load_study(db: Database, study_id: int, settings: AnalysisSettings) -> StudyData:
    """Episodes usable for analysis; excluded, incomplete or flagged ones are listed, not used."""
    with db.read() as s:
        st = s.get(Study, study_id)
        if st is None:
            raise LookupError(f"study {study_id} not found")
        meta = {"id": st.id, "name": st.name, "kind": st.kind, "task": st.task}
        keep, left_out = [], []
        for info, arrays in repo.iter_study_episodes(s, study_id):
            why = None
            if info.participant_excluded:
                why = "participant excluded"
            elif info.excluded:
                why = f"episode excluded: {info.excluded_reason}"
            elif info.incomplete:
                why = "episode incomplete"
            elif flags := set(info.flags) & set(settings.exclude_flags):
                why = f"flag {', '.join(sorted(flags))}"
            if why:
                left_out.append(
                    {"episode_id": info.id, "participant": info.participant_code, "reason": why}
                )
            else:
                keep.append(LoadedEpisode(info, arrays))
                if (known := _STORED_ARRAYS.get()) is not None and info.content_hash:
                    known[id(arrays)] = (arrays, (db.url, info.id, info.content_hash))
    return StudyData(meta, keep, left_out)


# What a feature raises when an episode's arrays cannot give it (an array absent, too few steps).
_DATA_ERRORS = (KeyError, TypeError, ValueError, IndexError)


# Inside one results computation (``_memoised``): each feature's value by (feature, the arrays
# object, params), with the arrays it was computed on (held, so an id is not reused). The status
# counts, the tests, the manipulation check and the grid's default point ask for the same values.
_FEATURE_MEMO: ContextVar[dict[tuple[str, int, Any], tuple[Any, FeatureValue]] | None] = ContextVar(
    "feature_memo", default=None
)


# Inside ``_memoised``: the arrays load_study read, by id, with the stored episode they are
# (database, episode id, content hash: the hash covers every step array).
_STORED_ARRAYS: ContextVar[dict[int, tuple[Any, tuple[str, int, str]]] | None] = ContextVar(
    "stored_arrays", default=None
)
# Feature values of stored episodes across requests, by (episode, content hash, feature,
# params): a new rating or exclusion recomputes the statistics, not every episode's features
# (an episode's values change only with its arrays, which change its hash). Bounded: cleared
# when it grows past _STORE_MAX entries (a published study holds about 10,000).
_FEATURE_STORE: dict[tuple[Any, ...], FeatureValue] = {}
_STORE_MAX = 200_000


@contextmanager
def _memoised() -> Iterator[None]:
    """Features and segmentations computed once per request: the episodes' arrays do not
    change while their results are computed. Stored episodes' values are kept across
    requests (``_FEATURE_STORE``)."""
    token = _FEATURE_MEMO.set({})
    stored = _STORED_ARRAYS.set({})
    try:
        with memoised_segmentation():
            yield
    finally:
        _STORED_ARRAYS.reset(stored)
        _FEATURE_MEMO.reset(token)


def _total(f: FeatureDef) -> FeatureDef:
    """``f`` whose compute never raises on an episode's data: a value it cannot compute is
    undefined, with the reason (and the arrays the episode lacks), as any other undefined value.

    A controller-recorded episode can be complete and still lack a whole array: one step
    without a pose (the camera lost the person, or, on a loaded machine, a late loop ran past
    the end of the replayed pose) stores a null pose, and ``repo.load_step_arrays`` then gives
    ``None`` for the episode's whole ``observation`` and ``human_hand``. Each feature raised on
    that (segmentation needs a (T, 3) trajectory), and so did every analysis of the study: a
    500 on its results pages that depended on the timing of the recording.
    """
    compute = f.compute

    def total(arrays: Any, params: Any) -> FeatureValue:
        memo = _FEATURE_MEMO.get()
        key = (f.id, id(arrays), params)
        if memo is not None and (hit := memo.get(key)) is not None and hit[0] is arrays:
            return hit[1]
        known = _STORED_ARRAYS.get()
        episode = known.get(id(arrays)) if known is not None else None
        store_key = None
        if episode is not None and episode[0] is arrays:
            store_key = (episode[1], f.id, params)
            if (kept := _FEATURE_STORE.get(store_key)) is not None:
                return kept
        try:
            value = compute(arrays, params)
        except _DATA_ERRORS as e:
            absent = [k for k in STEP_ARRAYS if k in arrays and arrays[k] is None]
            why = f"cannot be computed: {e}"
            if absent:
                why += f" (not recorded at every step: {', '.join(absent)})"
            value = FeatureValue(None, f.unit, reason=why)
        if memo is not None:
            memo[key] = (arrays, value)
        if store_key is not None:
            if len(_FEATURE_STORE) >= _STORE_MAX:
                _FEATURE_STORE.clear()
            _FEATURE_STORE[store_key] = value
        return value

    return replace(f, compute=total)


@cache
def _total_task(task_name: str) -> Task:
    """The task with every feature made total (``_total``); one per task name."""
    task = get_task(task_name)
    return replace(
        task, hbfs=tuple(_total(f) for f in task.hbfs), rbfs=tuple(_total(f) for f in task.rbfs)
    )


def _task_params(task_name: str, settings: AnalysisSettings) -> tuple[Task, Any]:
    task = _total_task(task_name)
    params = task.default_params
    if hasattr(params, "censored"):
        params = replace(params, censored=settings.censored)
    return task, params


def _scaled(params: Any, scale: float) -> Any:
    """The task parameters with every segmentation threshold (still speed, away distance, hold
    tolerance) of both hands multiplied by ``scale``: the grid's threshold axis."""
    if scale == 1.0 or not hasattr(params, "human"):
        return params

    def seg(s: Any) -> Any:
        return replace(
            s,
            still_speed=s.still_speed * scale,
            away_threshold=s.away_threshold * scale,
            hold_near_peak=None if s.hold_near_peak is None else s.hold_near_peak * scale,
        )

    return replace(params, human=seg(params.human), robot=seg(params.robot))


def status_counts(values: list[Any]) -> dict[str, Any]:
    """ok / censored / bound / undefined counts of FeatureValues, undefined split by reason."""
    counts = Counter(v.status for v in values)
    reasons = Counter(_reason_kind(v.reason) for v in values if v.status == "undefined")
    return {
        "n": len(values),
        **{k: counts.get(k, 0) for k in ("ok", "censored", "bound", "undefined")},
        "undefined_by_reason": dict(reasons.most_common()),
    }


def _reason_kind(reason: str | None) -> str:
    # Reasons name steps ("phase [16, 16)"); the count groups them by what is missing.
    return re.sub(r"\[\d+, \d+\)", "[a, b)", reason or "?")


PHASE_NAMES = ("reach", "hold", "withdraw", "away")


def _phase_bands(labels: list[str]) -> list[dict[str, Any]]:
    """Runs of one phase label as [start, end) step intervals (rest left out)."""
    out: list[dict[str, Any]] = []
    for i, lab in enumerate(labels):
        if out and out[-1]["phase"] == lab and out[-1]["end"] == i:
            out[-1]["end"] = i + 1
        else:
            out.append({"phase": lab, "start": i, "end": i + 1})
    return [b for b in out if b["phase"] in PHASE_NAMES]


def episode_segmentation(arrays: dict[str, Any], task_name: str = "fistbump") -> dict[str, Any]:
    """What an episode page draws: each hand's segmentation (phases, boundaries with their
    state, distance from rest) and every feature with its status, flag and reason.

    Any episode, also one still being recorded (no step or one step flushed yet) or e-stopped
    after its first step: a hand with fewer than two steps has no segmentation and is left out,
    as a hand never recorded is; its features say why they are undefined."""
    task, params = _task_params(task_name, AnalysisSettings())
    hands: dict[str, Any] = {}
    for hand in ("human", "robot"):
        key = f"{hand}_hand"
        if arrays.get(key) is None or not hasattr(params, hand):
            continue
        try:
            seg = segment(arrays[key], getattr(params, hand))
        except _DATA_ERRORS:
            continue
        d = seg.to_dict()
        hands[hand] = {
            "status": d["status"],
            "issues": d["issues"],
            "boundaries": d["boundaries"],
            "phases": _phase_bands(d["labels"]),
            "labels": d["labels"],
            "distance_from_rest": np.linalg.norm(seg.smoothed - seg.rest_pose, axis=1).tolist(),
            "rest_end": d["rest_end"],
            "params": d["params"],
        }
    features = [
        {"id": f.id, "kind": f.kind, "name": f.name, **f.compute(arrays, params).to_dict()}
        for f in task.hbfs + task.rbfs
    ]
    return _clean_dict({"hands": hands, "features": features, "params": params.to_dict()})


def _clean(x: Any) -> Any:
    """JSON-safe: NaN and inf become None."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, np.floating):
        return _clean(float(x))
    if isinstance(x, np.integer):
        return int(x)
    return x


def _clean_dict(x: dict[str, Any]) -> dict[str, Any]:
    return cast(dict[str, Any], _clean(x))  # _clean keeps a dict a dict


# -- Module 1 ---------------------------------------------------------------------------------


def hbf_selection(db: Database, study_id: int, settings: AnalysisSettings) -> dict[str, Any]:
    data = load_study(db, study_id, settings)
    task, params = _task_params(data.study["task"], settings)
    hbf_ids = [f.id for f in task.hbfs]
    natural = [e for e in data.episodes if e.info.condition == "natural"]
    rows, table = [], []
    for e in natural:
        values = {fid: task.feature(fid).compute(e.feature_arrays, params) for fid in hbf_ids}
        rows.append([np.nan if v.value is None else v.value for v in values.values()])
        table.append(
            {
                "episode_id": e.info.id,
                "participant": e.label,
                "trial": e.info.trial_position,
                **{fid: v.to_dict() for fid, v in values.items()},
            }
        )
    X = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(hbf_ids))
    undefined = {fid: int(np.isnan(X[:, j]).sum()) for j, fid in enumerate(hbf_ids)}
    hbf_status = {
        fid: status_counts([task.feature(fid).compute(e.feature_arrays, params) for e in natural])
        for fid in hbf_ids
    }

    def score(policy: str) -> dict[str, Any]:
        Xp = X.copy()
        notes = []
        if policy == "impute_median":
            for j, fid in enumerate(hbf_ids):
                col = Xp[:, j]
                if np.isnan(col).all():
                    notes.append(f"{fid}: undefined on every demonstration, left undefined")
                    continue
                col[np.isnan(col)] = np.nanmedian(col)
        res = laplacian_score(
            Xp,
            k=settings.k,
            t=settings.t,
            scaling=settings.scaling,
            feature_names=hbf_ids,
            nan_policy="drop_rows",
        )
        sel = select_representative(res.scores, n_rep=settings.n_rep, method=settings.selection)
        return {
            "missing_values": policy,
            "laplacian_scores": res.scores,
            "ranking": res.ranking,
            "representative": sel.selected,
            "n_demonstrations": res.n_rows_used,
            "dropped": [table[i]["episode_id"] for i in res.dropped_rows],
            "laplacian_settings": res.settings,
            "selection": {
                "method": sel.method,
                "n_rep": sel.n_rep,
                "sorted_scores": sel.sorted_scores,
                "gap": sel.gap,
                "notes": sel.notes,
            },
            "notes": [*res.notes, *notes],
        }

    main = score(settings.hbf_missing)
    grid = hbf_sensitivity(natural, task, params, hbf_ids, settings)
    other = "impute_median" if settings.hbf_missing == "drop_rows" else "drop_rows"
    sensitivity = score(other)
    guided = [e for e in data.episodes if e.info.condition.startswith("guided")]
    if settings.guided_mapping == "pool":
        curated = guided
        curation_note = (
            "guided trials are not labelled with their HBF (published data: DATA-FORMAT.md "
            "§7.2), so every guided trial is kept as one pool"
        )
    else:
        curated = [
            e for e in guided if e.info.condition.split(":")[-1] in set(main["representative"])
        ]
        curation_note = "guided sections labelled guided:HBF-k of a representative HBF"
    return _clean_dict(
        {
            "study": data.study,
            "laplacian_scores": main["laplacian_scores"],
            "ranking": main["ranking"],
            "representative": main["representative"],
            "n_natural": len(natural),
            "n_demonstrations_scored": main["n_demonstrations"],
            "undefined_per_hbf": undefined,
            "status_counts": hbf_status,
            "grid": grid,
            "detail": main,
            "sensitivity": sensitivity,
            "curation": {
                "guided_mapping": settings.guided_mapping,
                "note": curation_note,
                "n_guided": len(guided),
                "episode_ids": [e.info.id for e in curated],
            },
            "hbfs": [f.describe() for f in task.hbfs],
            "table": table,
            "left_out": data.left_out,
            "settings": {
                **settings.to_dict(),
                "task_params": params.to_dict() if hasattr(params, "to_dict") else None,
            },
        }
    )


def hbf_sensitivity(
    natural: list[LoadedEpisode],
    task: Task,
    params: Any,
    hbf_ids: list[str],
    settings: AnalysisSettings,
) -> dict[str, Any]:
    """The Laplacian Score over the grid of open choices (app.domain.sensitivity)."""
    matrices = {}
    for cens in sensitivity.HBF_GRID["censored"]:
        for dt in sensitivity.HBF_GRID["step_period"]:
            p = (
                replace(params, censored=cens, step_period=dt)
                if hasattr(params, "censored")
                else params
            )
            matrices[(cens, dt)] = np.asarray(
                [
                    [np.nan if (v := task.feature(f).compute(e.feature_arrays, p).value) is None else v
                     for f in hbf_ids]
                    for e in natural
                ],
                dtype=np.float64,
            ).reshape(len(natural), len(hbf_ids))  # fmt: skip
    default = sensitivity.HbfDefault(
        scaling=settings.scaling,
        k=settings.k if settings.k in sensitivity.HBF_GRID["k"] else settings.k,
        t="mean_edge_sq" if settings.t is None else settings.t,
        censored=settings.censored,
        step_period=getattr(params, "step_period", task.step_period),
        selection=settings.selection,
        n_rep=settings.n_rep,
        missing=settings.hbf_missing,
    )
    return sensitivity.hbf_grid(matrices, hbf_ids, default)


# The paired (a, b) values of each test at one (threshold scale, censored) point of the grid.
_GridValues = dict[str, list[tuple[float | None, float | None]]]
_GridCompute = Callable[[float, str], _GridValues]


def _rbf_grid(compute: _GridCompute, settings: AnalysisSettings) -> dict[str, Any]:
    return sensitivity.rbf_grid(
        compute,
        alpha=settings.alpha,
        default={"censored": settings.censored, "normalisation": settings.normalisation},
    )


# -- Module 2 ---------------------------------------------------------------------------------


def _ratings(db: Database, study_id: int, item: str) -> dict[int, list[int]]:
    """episode id -> rating values of that episode (normally one)."""
    out: dict[int, list[int]] = defaultdict(list)
    with db.read() as s:
        q = (
            select(Rating.episode_id, Rating.value)
            .join(Episode, Episode.id == Rating.episode_id)
            .where(Episode.study_id == study_id, Rating.item == item)
            .order_by(Rating.id)
        )
        for eid, value in s.execute(q):
            # The join on Episode.id leaves out ratings without an episode.
            out[cast(int, eid)].append(value)
    return out


def _rating_counts(db: Database, study_id: int, item: str) -> dict[str, int]:
    """``n_ratings`` as every page and the API count them (a changed answer once, its earlier
    answers in ``n_ratings_changed``): outcomes.rating_counts."""
    from app.services.outcomes import rating_counts

    with db.read() as s:
        counts = rating_counts(s, study_id, item)
    return {"n_ratings": counts["ratings"], "n_ratings_changed": counts["changed"]}


def _rating_of(ratings: dict[int, list[int]], eid: int) -> float | None:
    vals = ratings.get(eid)
    # More than one rating of a run means a re-rating; the latest answer stands.
    return float(vals[-1]) if vals else None


def _paired(
    a: Sequence[float | None],
    b: Sequence[float | None],
    ids: Sequence[str],
    labels: tuple[str, str],
    settings: AnalysisSettings,
) -> dict[str, Any]:
    return stats.paired_test(
        a, b, ids=ids, labels=labels, zero_method=settings.zero_method, alpha=settings.alpha
    )


def _short(test: dict[str, Any]) -> dict[str, Any]:
    tt = test.get("t_test") or {}
    return {
        "t": tt.get("t"),
        "df": test.get("df"),
        "p": tt.get("p"),
        "d_z": (test.get("effect_sizes") or {}).get("d_z", {}).get("value"),
        "n": test.get("n"),
    }


def rbf_interpreter(db: Database, study_id: int, settings: AnalysisSettings) -> dict[str, Any]:
    data = load_study(db, study_id, settings)
    task, params = _task_params(data.study["task"], settings)
    ratings = _ratings(db, study_id, settings.rating_item)
    runs: dict[tuple[int, str], dict[str, LoadedEpisode]] = defaultdict(dict)
    label: dict[int, str] = {}
    for e in data.episodes:
        mode, _, rbf = e.info.condition.partition(":")
        if mode in ("normal", "diversion"):
            runs[(e.info.participant_id, rbf)][mode] = e
            label[e.info.participant_id] = e.label
    per_rbf: dict[str, Any] = {}
    pvals: dict[str, float | None] = {}
    for f in task.rbfs:
        ids, nor, div = [], [], []
        for (pid, rbf), modes in sorted(runs.items()):
            if rbf != f.id or not {"normal", "diversion"} <= modes.keys():
                continue
            ids.append(label[pid])
            nor.append(_rating_of(ratings, modes["normal"].info.id))
            div.append(_rating_of(ratings, modes["diversion"].info.id))
        test = _paired(nor, div, ids, ("normal", "diversion"), settings)
        pvals[f.id] = (test.get("t_test") or {}).get("p")
        per_rbf[f.id] = {"name": f.name, "likert": test, "n_rated": test.get("n", 0)}
    adjusted = stats.holm(pvals)
    influential = [rid for rid, p in adjusted.items() if p is not None and p < settings.alpha]
    for rid, p in adjusted.items():
        per_rbf[rid]["p_holm"] = p
        per_rbf[rid]["influential"] = rid in influential
    pairs = [
        DiversionPair(pid, rbf, m["normal"].feature_arrays, m["diversion"].feature_arrays)
        for (pid, rbf), m in sorted(runs.items())
        if {"normal", "diversion"} <= m.keys()
    ]
    check = manipulation_check(pairs, task, params)
    runs_of = [m for _, m in sorted(runs.items())]
    rbf_status = {
        f.id: status_counts(
            [f.compute(m[mode].feature_arrays, params) for m in runs_of for mode in m
             if m[mode].info.condition.endswith(f":{f.id}")]
        )
        for f in task.rbfs
    }  # fmt: skip

    def grid_values(scale: float, censored: str) -> _GridValues:
        p = _scaled(
            replace(params, censored=censored) if hasattr(params, "censored") else params, scale
        )
        out = {}
        for f in task.rbfs:
            out[f"{f.id}: normal vs diversion"] = [
                (
                    f.compute(m["normal"].feature_arrays, p).value,
                    f.compute(m["diversion"].feature_arrays, p).value,
                )
                for (pid, rbf), m in sorted(runs.items())
                if rbf == f.id and {"normal", "diversion"} <= m.keys()
            ]
        return out

    grid = _rbf_grid(grid_values, settings)
    for c in check.values():
        # Name participants as the rest of the results do.
        for row in c.get("subjects", []) if isinstance(c, dict) else []:
            row["subject"] = label[row["subject"]]
        for row in c.get("undefined", []) if isinstance(c, dict) else []:
            row["subject"] = label[row["subject"]]
    manip = {}
    for f in task.rbfs:
        c = check.get(f.id)
        if not c:
            continue
        ratios = [
            abs(r["change"]) / abs(r["normal"]["value"])
            for r in c["subjects"]
            if r["normal"]["value"]
        ]
        n_bound = sum(
            1 for r in c["subjects"] if r["normal"].get("bound") or r["diversion"].get("bound")
        )
        manip[f.id] = {
            "name": f.name,
            "unit": f.unit,
            "expected_direction": c["expected_direction"],
            "n": c["n"],
            "fraction_in_expected_direction": c["fraction_expected"],
            "fraction_higher": c["fraction_higher"],
            "fraction_lower": c["fraction_lower"],
            "median_change": c["median_change"],
            "median_realised_ratio": float(np.median(ratios)) if ratios else None,
            "n_lower_bounds": n_bound,
            "undefined": c["undefined"],
            "subjects": c["subjects"],
        }
    return _clean_dict(
        {
            "study": data.study,
            "rbfs": per_rbf,
            "influential": influential,
            **_rating_counts(db, study_id, settings.rating_item),
            "manipulation_check": manip,
            "manipulation_within_run": within_run_check(data.episodes, task, params),
            "status_counts": rbf_status,
            "grid": grid,
            "rbf_definitions": [f.describe() for f in task.rbfs],
            "left_out": data.left_out,
            "settings": {
                **settings.to_dict(),
                "task_params": params.to_dict() if hasattr(params, "to_dict") else None,
            },
        }
    )


def within_run_check(episodes: list[LoadedEpisode], task: Task, params: Any) -> dict[str, Any]:
    """Per RBF, the realised ratio inside each controller-recorded diversion run.

    A diversion run recorded by the controller holds both streams: the performer's joints (what
    normal mode would have sent) and the puppet's measured joints. φ_nor is the RBF on the
    performer stream (clamped into the joint limits, as normal mode commands it), φ_div on the
    puppet's, both with the robot hand from the same forward kinematics and the same human hand,
    so the ratio |φ_nor − φ_div| / |φ_nor| isolates the transform (and the puppet's tracking)
    from everything else that differs between two runs. Imported runs have no performer stream.
    """
    from app.domain.diversion import robot_stream_arrays
    from app.domain.robots.pepper import clamp, hand_pose

    rows: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for e in episodes:
        mode, _, rbf = e.info.condition.partition(":")
        a = cast(Arrays, e.arrays)  # the three arrays used below are checked not None first
        if mode != "diversion" or a.get("joints") is None:
            continue
        # app.controller.recorder.CONTROLLER_SOURCE, the prefix of every run recorded here.
        recorded_here = (e.info.source or "").startswith("controller")
        if a.get("performer_joints") is None and not recorded_here:
            continue  # imported runs: no performer stream, nothing to compare inside the run
        # A run recorded here stays in the check, with why it has no ratio: dropping it would
        # hide a run the researcher made.
        missing = None
        if a.get("performer_joints") is None:
            # The wizard's stream ended or did not answer at some step (a late loop can outrun
            # a replayed wizard): φ_nor cannot be measured over the whole run.
            missing = "the performer's joints were not recorded at every step"
        elif a.get("human_hand") is None:
            missing = "the human hand was not recorded at every step (a step without a pose)"
        if missing is not None:
            rows[rbf].append({"episode_id": e.info.id, "subject": e.label, "reason": missing})
            continue
        values = {}
        for name, q in (("performer", clamp(a["performer_joints"])), ("puppet", a["joints"])):
            arrays = robot_stream_arrays(q, a["human_hand"], hand_pose)
            values[name] = task.feature(rbf).compute(arrays, params)
        nor, div = values["performer"], values["puppet"]
        row: dict[str, Any] = {"episode_id": e.info.id, "subject": e.label,
                               "performer": nor.to_dict(), "puppet": div.to_dict()}  # fmt: skip
        if nor.value is None or div.value is None:
            row["reason"] = nor.reason or div.reason
        elif nor.value == 0:
            row["reason"] = "phi_nor = 0: the ratio is undefined"
        else:
            row["ratio"] = abs(nor.value - div.value) / abs(nor.value)
        rows[rbf].append(row)
    out = {}
    for f in task.rbfs:
        if f.id not in rows:
            continue
        ratios = [r["ratio"] for r in rows[f.id] if "ratio" in r]
        out[f.id] = {
            "name": f.name,
            "runs": len(rows[f.id]),
            "n": len(ratios),
            "median_realised_ratio": float(np.median(ratios)) if ratios else None,
            "episodes": rows[f.id],
        }
    return out


# -- Evaluation -------------------------------------------------------------------------------


def evaluation(
    db: Database,
    study_id: int,
    settings: AnalysisSettings,
    influential: list[str] | None = None,
    imitation: dict[str, Any] | None = None,
) -> dict[str, Any]:
    data = load_study(db, study_id, settings)
    task, params = _task_params(data.study["task"], settings)
    ratings = _ratings(db, study_id, settings.rating_item)
    by: dict[str, dict[str, LoadedEpisode]] = defaultdict(dict)
    for e in data.episodes:
        if e.info.condition in POLICIES:
            by[e.label][e.info.condition] = e
    who = sorted(by, key=lambda w: (len(w), w))
    rbf_ids = influential if influential else [f.id for f in task.rbfs]
    rbf_note = (
        "RBFs found influential by the RBF interpreter"
        if influential
        else "no influential RBFs known (no Likert scores in the RBF study): every candidate RBF"
    )
    pairs_of = [(a, b) for a, b in combinations(POLICIES, 2)]

    def by_policy(value_of: Callable[[LoadedEpisode], float | None]) -> dict[str, Any]:
        vals = {p: [value_of(by[w][p]) if p in by[w] else None for w in who] for p in POLICIES}
        out: dict[str, Any] = {
            p: {
                "mean": stats.describe(v)["mean"],
                "sd": stats.describe(v)["sd"],
                "n": stats.describe(v)["n"],
            }
            for p, v in vals.items()
        }
        out["tests"] = {}
        out["tests_full"] = {}
        for a, b in pairs_of:
            t = _paired(vals[a], vals[b], who, (a, b), settings)
            out["tests"][f"{a}_vs_{b}"] = _short(t)
            out["tests_full"][f"{a}_vs_{b}"] = t
        out["values"] = {p: dict(zip(who, v, strict=True)) for p, v in vals.items()}
        return out

    likert = by_policy(lambda e: _rating_of(ratings, e.info.id))
    rbf_status = {
        f.id: {
            pol: status_counts(
                [f.compute(by[w][pol].feature_arrays, params) for w in who if pol in by[w]]
            )
            for pol in POLICIES
        }
        for f in task.rbfs
    }

    def grid_values(scale: float, censored: str) -> _GridValues:
        p = _scaled(
            replace(params, censored=censored) if hasattr(params, "censored") else params, scale
        )
        out = {}
        for rid in rbf_ids:
            f = task.feature(rid)
            vals = {
                pol: [
                    f.compute(by[w][pol].feature_arrays, p).value if pol in by[w] else None
                    for w in who
                ]
                for pol in POLICIES
            }
            for a, b in pairs_of:
                out[f"{rid}: {a} vs {b}"] = list(zip(vals[a], vals[b], strict=True))
        return out

    grid = _rbf_grid(grid_values, settings)
    rbf: dict[str, Any] = {}
    for rid in rbf_ids:
        f = task.feature(rid)
        raw: dict[int, Any] = {}

        def value(e: LoadedEpisode, f: FeatureDef = f, raw: dict[int, Any] = raw) -> float | None:
            fv = f.compute(e.feature_arrays, params)
            raw[e.info.id] = fv.to_dict()
            return fv.value

        res = by_policy(value)
        flat = [v for p in POLICIES for v in res["values"][p].values()]
        norm = normalise(flat, settings.normalisation)
        res.update(
            {
                "name": f.name,
                "unit": f.unit,
                "normalisation": {k: v for k, v in norm.items() if k != "values"},
                "undefined": [
                    {"episode_id": eid, "reason": d["reason"]}
                    for eid, d in raw.items()
                    if d["value"] is None
                ],
            }
        )
        rbf[rid] = res
    return _clean_dict(
        {
            "study": data.study,
            "participants": who,
            "likert": likert,
            **_rating_counts(db, study_id, settings.rating_item),
            "rbf": rbf,
            "rbf_selection": rbf_note,
            "status_counts": rbf_status,
            "grid": grid,
            "imitation_error": imitation,
            "left_out": data.left_out,
            "settings": {
                **settings.to_dict(),
                "task_params": params.to_dict() if hasattr(params, "to_dict") else None,
            },
        }
    )


_CACHE: dict[tuple[Any, ...], dict[str, Any]] = {}
_CACHE_LOCK = threading.Lock()
# One computation per key at a time: requests that arrive while it runs wait for its result.
_COMPUTING: dict[tuple[Any, ...], threading.Lock] = {}


# Audited actions that change no analysis input (episodes, ratings, exclusions, designs):
# account events (their target is a user) and exports. They leave the cache as it is, so that
# a login, which writes an event, does not make the next results page compute everything again.
_NOT_INPUTS = ("login_failed", "export", "export_failed")


def _state(db: Database, study_id: int) -> tuple[str, int | None]:
    """The study's kind and the latest audit event that can change an analysis: what the cache
    is keyed by."""
    with db.read() as s:
        st = s.get(Study, study_id)
        if st is None:
            raise LookupError(f"study {study_id} not found")
        # Newest first on the primary key: stops at the first event that counts.
        last = s.scalar(
            select(AuditEvent.id)
            .where(
                ~AuditEvent.action.in_(_NOT_INPUTS),
                func.coalesce(AuditEvent.target, "").not_like("user:%"),
            )
            .order_by(AuditEvent.id.desc())
            .limit(1)
        )
        return st.kind, last


def study_results(
    db: Database, study_id: int, settings: AnalysisSettings | None = None
) -> dict[str, Any]:
    """The results of whichever analysis fits the study's kind.

    Cached per (database, study, settings, latest audit event): every change that can alter a
    result (import, rating, exclusion, an episode created, completed or aborted: the row
    ledger's event) writes an audit event, so a new event invalidates the cache and an
    unchanged database answers from memory. Account events and exports (``_NOT_INPUTS``)
    change no input and are not counted. A recording's step flushes write none; they only
    touch incomplete episodes, which the analyses leave out.

    Thread-safe: concurrent requests for one key compute it once (the others wait for that
    result), and a result is cached only when no event was written while it was computed (it
    reads the database in more than one transaction, so it may mix two states; it is then
    returned but not kept). The returned dict is shared between requests: read-only.
    """
    settings = settings or AnalysisSettings()
    kind, last = _state(db, study_id)
    key = (db.url, study_id, settings, last)
    with _CACHE_LOCK:
        hit = _CACHE.get(key)
        if hit is not None:
            return hit
        gate = _COMPUTING.setdefault(key, threading.Lock())
    try:
        with gate:
            with _CACHE_LOCK:
                hit = _CACHE.get(key)  # computed by the request this one waited for
            if hit is not None:
                return hit
            # Each RBF segments both hands of an episode again, at every point of the
            # sensitivity grid: once per request is enough (the arrays do not change in it).
            with _memoised():
                out = _study_results(db, study_id, kind, settings)
            if _state(db, study_id)[1] == last:
                with _CACHE_LOCK:
                    if len(_CACHE) > 64:
                        _CACHE.clear()
                    _CACHE[key] = out
            return out
    finally:
        with _CACHE_LOCK:
            if _COMPUTING.get(key) is gate and not gate.locked():
                del _COMPUTING[key]


def _study_results(
    db: Database, study_id: int, kind: str, settings: AnalysisSettings
) -> dict[str, Any]:
    if kind == "hbf_collection":
        return {"kind": kind, **hbf_selection(db, study_id, settings)}
    if kind == "rbf_interpretation":
        return {"kind": kind, **rbf_interpreter(db, study_id, settings)}
    return {"kind": kind, **evaluation(db, study_id, settings)}
