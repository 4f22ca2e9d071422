"""Sensitivity of the analyses to every open choice, as a grid: pure functions.

The published data leave many choices open (how to scale HBFs, the kNN graph, the heat-kernel
width, what to do with values the recording only partly shows, the true step period, the
segmentation thresholds). A curation or an influential-RBF verdict that holds under one choice
only is not a finding. So the analyses run over the grid of those choices and report, per
feature, how often it comes out as it does with the defaults.

``hbf_grid``: the Laplacian Score over scaling × k × t rule × censored handling × step period.
The default's representative set is **robust** when it comes out in at least ``ROBUST`` of the
settings; otherwise the verdict names the choice whose values disagree most ("depends on …").

``rbf_grid``: each paired test of an RBF over segmentation thresholds × censored handling ×
normalisation: the share of settings in which p < α with the sign of the default's effect.
"""

from __future__ import annotations

import itertools
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, cast

import numpy as np

from app.domain import stats
from app.domain.features import normalise
from app.domain.laplacian import TRule, laplacian_score, select_representative
from app.domain.tasks import FISTBUMP

ROBUST = 0.9

HBF_GRID: dict[str, tuple[Any, ...]] = {
    "scaling": ("none", "zscore", "minmax"),
    "k": (3, 5, 7, 10, "complete"),
    "t": ("mean_edge_sq", "median_edge_sq", 1.0),
    "censored": ("bound", "undefined"),
    # The nominal period, and a longer one: the true period is unknown (DATA-FORMAT.md §2).
    "step_period": (FISTBUMP.step_period, 0.1),
}
RBF_GRID: dict[str, tuple[Any, ...]] = {
    "thresholds": (0.5, 1.0, 1.5),
    "censored": ("bound", "undefined"),
    "normalisation": ("minmax", "zscore", "none"),
}


@dataclass(frozen=True)
class HbfDefault:
    scaling: str = "zscore"
    k: int | str = 5
    t: float | str = "mean_edge_sq"
    censored: str = "bound"
    step_period: float = FISTBUMP.step_period
    selection: str = "largest_gap"
    n_rep: int | None = None
    missing: str = "drop_rows"


def _impute(X: np.ndarray) -> np.ndarray:
    X = X.copy()
    for j in range(X.shape[1]):
        col = X[:, j]
        if np.isnan(col).any() and not np.isnan(col).all():
            col[np.isnan(col)] = np.nanmedian(col)
    return X


def _rank_key(ranking: Sequence[str]) -> str:
    return ",".join(r.split("-")[-1] for r in ranking)


def hbf_grid(
    matrices: Mapping[tuple[str, float], np.ndarray],
    names: Sequence[str],
    default: HbfDefault | None = None,
    grid: Mapping[str, Sequence[Any]] = HBF_GRID,
) -> dict[str, Any]:
    """``matrices[(censored, step_period)]`` is the demonstrations × HBFs value matrix (NaN for
    undefined) computed with that choice; every other choice only changes the score."""
    d = default or HbfDefault()
    keys = list(grid)
    settings = list(itertools.product(*(grid[k] for k in keys)))
    outcomes = []
    for combo in settings:
        c = dict(zip(keys, combo, strict=True))
        X = matrices[(c["censored"], c["step_period"])]
        if d.missing == "impute_median":
            X = _impute(X)
        n_rows = int((~np.isnan(X).any(axis=1)).sum())
        k = max(1, n_rows - 1) if c["k"] == "complete" else int(c["k"])
        # A string t is a rule name (laplacian_score checks it).
        t_rule = cast(TRule, c["t"]) if isinstance(c["t"], str) else "mean_edge_sq"
        t_fixed = None if isinstance(c["t"], str) else float(c["t"])
        res = laplacian_score(
            X, k=k, t=t_fixed, scaling=c["scaling"], feature_names=list(names),
            nan_policy="drop_rows", t_rule=t_rule,
        )  # fmt: skip
        method = cast(Literal["fixed", "largest_gap"], d.selection)  # checked by the callee
        sel = select_representative(res.scores, n_rep=d.n_rep, method=method)
        outcomes.append((c, tuple(sel.selected), tuple(res.ranking)))
    default_combo = {"scaling": d.scaling, "k": d.k, "t": d.t, "censored": d.censored,
                     "step_period": d.step_period}  # fmt: skip
    default_rep = next(
        (rep for c, rep, _ in outcomes if all(c[k] == default_combo[k] for k in keys)), None
    )
    n = len(outcomes)
    rep_share = {h: sum(h in rep for _, rep, _ in outcomes) / n for h in names}
    last_share = {h: sum(rk[-1] == h for _, _, rk in outcomes if rk) / n for h in names}
    rankings = Counter(_rank_key(rk) for _, _, rk in outcomes)
    same = [rep == default_rep for _, rep, _ in outcomes]
    agreement = sum(same) / n
    by_choice = {
        k: {str(v): _share([s for (c, _, _), s in zip(outcomes, same, strict=True) if c[k] == v])
            for v in grid[k]}
        for k in keys
    }  # fmt: skip
    return {
        "settings": n,
        "grid": {k: [str(v) for v in grid[k]] for k in keys},
        "default": {k: str(v) for k, v in default_combo.items()},
        "default_representative": list(default_rep or ()),
        "agreement": agreement,
        "representative_share": rep_share,
        "last_share": last_share,
        "rankings": dict(rankings.most_common()),
        "agreement_by_choice": by_choice,
        "verdict": _verdict(
            agreement, by_choice, default_combo, "the default's representative set"
        ),
    }


def _share(xs: Sequence[bool]) -> float | None:
    return sum(xs) / len(xs) if xs else None


def _verdict(
    agreement: float, by_choice: Mapping[str, Mapping[str, float | None]],
    default: Mapping[str, Any], what: str,
) -> str:  # fmt: skip
    if agreement >= ROBUST:
        return f"robust: {what} comes out in {agreement:.0%} of the settings"
    worst = None
    for k, vals in by_choice.items():
        for v, s in vals.items():
            if s is None or v == str(default.get(k)):
                continue
            if worst is None or s < worst[2]:
                worst = (k, v, s)
    if worst is None:
        return f"depends on the settings: {what} comes out in {agreement:.0%} of them"
    k, v, s = worst
    return (
        f"depends on {k}: {what} comes out in {agreement:.0%} of the settings, "
        f"in {s:.0%} of those with {k} = {v}"
    )


def rbf_grid(
    compute: Callable[[float, str], Mapping[str, Sequence[tuple[float | None, float | None]]]],
    alpha: float = 0.05,
    grid: Mapping[str, Sequence[Any]] = RBF_GRID,
    default: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """``compute(threshold_scale, censored)`` gives, per test name, the paired (a, b) values of
    each participant. Each test's p < α and sign are compared with the default's."""
    d = {"thresholds": 1.0, "censored": "bound", "normalisation": "minmax", **(default or {})}
    keys = list(grid)
    cache: dict[tuple[float, str], Mapping[str, Sequence[tuple[float | None, float | None]]]] = {}
    results: dict[str, list[tuple[dict[str, Any], bool, int]]] = {}
    for combo in itertools.product(*(grid[k] for k in keys)):
        c = dict(zip(keys, combo, strict=True))
        key = (c["thresholds"], c["censored"])
        if key not in cache:
            cache[key] = compute(*key)
        for test, pairs in cache[key].items():
            a = [x for x, _ in pairs]
            b = [y for _, y in pairs]
            # Normalised over both conditions together, as the results tables show them.
            norm = normalise(a + b, c["normalisation"])["values"]
            na, nb = norm[: len(a)], norm[len(a) :]
            t, p = stats.paired_t(na, nb)
            sig = p is not None and p < alpha
            sign = 0 if t is None or t == 0 else (1 if t > 0 else -1)
            results.setdefault(test, []).append((c, sig, sign))
    out: dict[str, Any] = {}
    for test, rows in results.items():
        ref = next((r for r in rows if all(r[0][k] == d[k] for k in keys)), rows[0])
        agree = [sig == ref[1] and (not sig or sign == ref[2]) for _, sig, sign in rows]
        sig_same = [sig and sign == ref[2] for _, sig, sign in rows]
        by_choice = {
            k: {str(v): _share([a for (c, _, _), a in zip(rows, agree, strict=True) if c[k] == v])
                for v in grid[k]}
            for k in keys
        }  # fmt: skip
        share = sum(agree) / len(rows)
        what = "p < α with the default's sign" if ref[1] else "p ≥ α as with the defaults"
        out[test] = {
            "settings": len(rows),
            "default_significant": ref[1],
            "default_sign": ref[2],
            "significant_same_sign_share": sum(sig_same) / len(rows),
            "agreement": share,
            "agreement_by_choice": by_choice,
            "verdict": _verdict(share, by_choice, d, what),
        }
    return {
        "settings": int(np.prod([len(v) for v in grid.values()])),
        "grid": {k: [str(v) for v in grid[k]] for k in keys},
        "default": {k: str(v) for k, v in d.items()},
        "alpha": alpha,
        "note": "normalisation is a linear rescaling over all values of a test; a paired t-test "
        "is invariant to it, so it cannot change a verdict (shown to make that visible)",
        "tests": out,
    }
