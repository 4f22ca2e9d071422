"""Laplacian Score of the candidate HBFs (He, Cai & Niyogi, NIPS 2005) and the choice of N_rep.

Module 1 scores every candidate HBF on the natural demonstrations Γ_nat: rows are
demonstrations, columns are HBF values. A feature that respects the local structure of the
demonstrations (nearby demonstrations have similar values) and varies a lot overall gets a low
score; **lower is more important**.

Steps, with every choice a parameter recorded in the result:

1. **Undefined values.** An HBF can be undefined on a demonstration (e.g. no hold phase found).
   ``nan_policy="drop_rows"`` (default) drops every demonstration with any undefined value, so
   all scores use the same graph; the dropped row indices are reported.
   ``"drop_features"`` keeps all rows and gives features with undefined values an undefined
   score instead. ``"raise"`` refuses such input.
2. **Scaling** before the distances, so HBFs in different units (m/s, s, m) weigh alike:
   ``"zscore"`` (default; population SD), ``"minmax"`` or ``"none"``. A constant feature is
   only centred. The score of a single feature does not depend on its own scale or offset
   (the ratio below is invariant to f → a·f + b); scaling changes the graph only.
3. **Graph.** Euclidean distances on the scaled data; i ~ j if j is among the k nearest
   neighbours of i *or* i among those of j (the paper's rule; a symmetric kNN graph).
   Neighbours tied with the k-th distance are all included (``knn_ties="include"``), which
   keeps the graph independent of the order of the demonstrations; ``"index"`` breaks ties by
   row order like a plain argsort. k larger than n − 1 is capped (noted).
4. **Weights.** Heat kernel S_ij = exp(−‖x_i − x_j‖² / t) on the edges. With ``t=None`` the
   rule ``t_rule`` chooses it from the data: ``"mean_edge_sq"`` (default) the mean squared
   distance over the graph's edges, ``"median_edge_sq"`` their median. Both put the typical
   edge weight near e^{-1}, so neither every edge saturates at 1 (t too large: the score
   degenerates to the plain kNN graph) nor underflows to 0 (t too small). If all edge
   distances are 0, t = 1 is used (noted; every weight is 1 whatever t is). The paper's graph
   has no self-loops (``self_loops=False``); ``self_loops=True`` adds S_ii = 1, which is what
   scikit-feature's ``construct_W`` does (it changes D, hence the scores).
5. **Score.** D = diag(S·1), L = D − S, f̃ = f − (fᵀD1 / 1ᵀD1)·1 and
   L_r = (f̃ᵀ L f̃) / (f̃ᵀ D f̃). A feature that is constant on the rows used (or whose
   denominator vanishes) has an undefined score (None) with a note and is ranked last.
6. **Ranking.** Ascending score; ties keep the input feature order; undefined scores last.

``select_representative`` then keeps the N_rep best HBFs, fixed or cut at the largest gap.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal, cast

import numpy as np

Scaling = Literal["zscore", "minmax", "none"]
NanPolicy = Literal["drop_rows", "drop_features", "raise"]
TRule = Literal["mean_edge_sq", "median_edge_sq"]


@dataclass(frozen=True)
class LaplacianResult:
    features: list[str]
    scores: dict[str, float | None]  # raw Laplacian Scores; lower = more important
    ranking: list[str]  # best first, undefined last
    settings: dict[str, Any]  # k, t and how it was chosen, scaling, graph details
    n_rows_used: int
    dropped_rows: list[int]
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _scale(X: np.ndarray, scaling: str) -> np.ndarray:
    if scaling == "none":
        return X.copy()
    centred = X - X.mean(axis=0)
    if scaling == "zscore":
        spread = X.std(axis=0)
        scaled: np.ndarray = np.divide(centred, spread, out=np.zeros_like(X), where=spread > 0)
        return scaled
    if scaling == "minmax":
        lo = X.min(axis=0)
        spread = X.max(axis=0) - lo
        ranged: np.ndarray = np.divide(X - lo, spread, out=np.zeros_like(X), where=spread > 0)
        return ranged
    raise ValueError(f"scaling must be 'zscore', 'minmax' or 'none', not {scaling!r}")


def knn_graph(Z: np.ndarray, k: int, ties: Literal["include", "index"] = "include") -> np.ndarray:
    """Boolean adjacency of the symmetric kNN graph (either rule), no self-loops."""
    n = Z.shape[0]
    sq = np.sum((Z[:, None, :] - Z[None, :, :]) ** 2, axis=-1)
    off = sq + np.diag(np.full(n, np.inf))
    adj = np.zeros((n, n), dtype=bool)
    if ties == "include":
        kth = np.sort(off, axis=1)[:, k - 1]
        # Relative slack so that equal distances computed in a different order still tie.
        slack = 1e-12 * np.maximum(kth, 1e-300)
        adj = off <= (kth + slack)[:, None]
    elif ties == "index":
        order = np.argsort(off, axis=1, kind="stable")[:, :k]
        adj[np.repeat(np.arange(n), k), order.ravel()] = True
    else:
        raise ValueError(f"knn_ties must be 'include' or 'index', not {ties!r}")
    np.fill_diagonal(adj, False)
    return adj | adj.T


def laplacian_score(
    X: np.ndarray | Sequence[Sequence[float | None]],
    k: int = 5,
    t: float | None = None,
    scaling: Scaling = "zscore",
    *,
    feature_names: Sequence[str] | None = None,
    nan_policy: NanPolicy = "drop_rows",
    t_rule: TRule = "mean_edge_sq",
    self_loops: bool = False,
    knn_ties: Literal["include", "index"] = "include",
) -> LaplacianResult:
    """Laplacian Score per column of ``X`` (rows = demonstrations); see the module notes."""
    arr = np.array(
        [[np.nan if v is None else float(v) for v in row] for row in X]
        if not isinstance(X, np.ndarray)
        else X,
        dtype=np.float64,
    )
    if arr.ndim != 2:
        raise ValueError(f"X must be 2-D (demonstrations x features), got shape {arr.shape}")
    if k < 1:
        raise ValueError(f"k must be >= 1, not {k}")
    if t is not None and not (math.isfinite(t) and t > 0):
        raise ValueError(f"t must be a positive number or None, not {t}")
    if t_rule not in ("mean_edge_sq", "median_edge_sq"):
        raise ValueError(f"t_rule must be 'mean_edge_sq' or 'median_edge_sq', not {t_rule!r}")
    n_all, p = arr.shape
    names = list(feature_names) if feature_names is not None else [f"f{j}" for j in range(p)]
    if len(names) != p or len(set(names)) != p:
        raise ValueError("feature_names must be unique and one per column")
    notes: list[str] = []
    undefined = ~np.isfinite(arr)
    dropped_rows: list[int] = []
    usable: np.ndarray = np.ones(p, dtype=bool)
    if undefined.any():
        if nan_policy == "raise":
            bad = sorted({int(i) for i in np.nonzero(undefined)[0]})
            raise ValueError(f"undefined values in rows {bad}")
        if nan_policy == "drop_rows":
            row_bad = undefined.any(axis=1)
            dropped_rows = [int(i) for i in np.nonzero(row_bad)[0]]
            arr = arr[~row_bad]
            notes.append(f"dropped {len(dropped_rows)} row(s) with undefined values")
        elif nan_policy == "drop_features":
            usable = cast(np.ndarray, ~undefined.any(axis=0))  # (p, m) -> (m,)
            for j in np.nonzero(~usable)[0]:
                notes.append(f"{names[j]}: undefined on some rows, score undefined")
        else:
            raise ValueError(f"unknown nan_policy {nan_policy!r}")
    n = arr.shape[0]
    settings: dict[str, Any] = {
        "k_requested": k,
        "k": None,
        "t": None,
        "t_given": t is not None,
        "t_rule": None if t is not None else t_rule,
        "scaling": scaling,
        "nan_policy": nan_policy,
        "self_loops": self_loops,
        "knn_ties": knn_ties,
        "graph": "symmetric kNN (i~j if either is among the other's k nearest), Euclidean",
        "weights": "heat kernel exp(-||xi - xj||^2 / t)",
        "n_edges": 0,
        "isolated_rows": 0,
    }
    scores: dict[str, float | None] = {name: None for name in names}
    if n < 2:
        notes.append(f"only {n} usable row(s): the graph and all scores are undefined")
        return _finish(names, scores, settings, n, dropped_rows, notes)
    k_used = min(k, n - 1)
    if k_used < k:
        notes.append(f"k = {k} capped at n - 1 = {k_used}")
    settings["k"] = k_used

    data = arr[:, usable]
    Z = _scale(data, scaling)
    adj = knn_graph(Z, k_used, knn_ties)
    sq = np.sum((Z[:, None, :] - Z[None, :, :]) ** 2, axis=-1)
    edge_sq = sq[np.triu(adj, 1)]
    settings["n_edges"] = int(edge_sq.size)
    if t is None:
        stat = float(np.mean(edge_sq)) if t_rule == "mean_edge_sq" else float(np.median(edge_sq))
        if stat > 0:
            t_used = stat
        else:
            t_used = 1.0
            notes.append("all edge distances are 0: t = 1 used (every weight is 1)")
    else:
        t_used = float(t)
    settings["t"] = t_used
    S = np.where(adj, np.exp(-sq / t_used), 0.0)
    if self_loops:
        np.fill_diagonal(S, 1.0)
    deg = S.sum(axis=1)
    settings["isolated_rows"] = int(np.sum(deg == 0))
    if settings["isolated_rows"]:
        notes.append(f"{settings['isolated_rows']} row(s) have zero degree (weights underflow)")
    L = np.diag(deg) - S
    total = deg.sum()

    cols = np.nonzero(usable)[0]
    for jj, j in enumerate(cols):
        f = data[:, jj]
        name = names[j]
        if np.all(f == f[0]):
            notes.append(f"{name}: constant on the rows used, score undefined")
            continue
        if total <= 0:
            continue
        ft = f - (f @ deg) / total
        den = float(ft @ (deg * ft))
        # Below this the weighted variance is rounding noise relative to the feature's values.
        if den <= 1e-24 * float(np.max(np.abs(f))) ** 2 * total:
            notes.append(f"{name}: zero weighted variance on the graph, score undefined")
            continue
        scores[name] = float(ft @ L @ ft) / den
    return _finish(names, scores, settings, n, dropped_rows, notes)


def _finish(
    names: list[str],
    scores: dict[str, float | None],
    settings: dict[str, Any],
    n: int,
    dropped_rows: list[int],
    notes: list[str],
) -> LaplacianResult:
    defined = [nm for nm in names if scores[nm] is not None]
    # stable: ties keep input order; every score in ``defined`` is a float
    ranking = sorted(defined, key=lambda nm: cast(float, scores[nm]))
    ranking += [nm for nm in names if scores[nm] is None]
    return LaplacianResult(names, scores, ranking, settings, n, dropped_rows, notes)


@dataclass(frozen=True)
class Selection:
    selected: list[str]  # representative HBFs, best first
    method: str
    n_rep: int
    sorted_scores: list[tuple[str, float]]  # defined scores, ascending
    gap: dict[str, Any] | None  # largest-gap details, None for "fixed"
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def select_representative(
    scores: Mapping[str, float | None],
    n_rep: int | None = None,
    method: Literal["fixed", "largest_gap"] = "fixed",
    *,
    gap_tol: float = 1e-12,
) -> Selection:
    """Choose the representative HBFs from Laplacian Scores (lower = more important).

    ``"fixed"``: the ``n_rep`` lowest scores. Features tied at the cut keep their input order,
    and a note names the tie. ``"largest_gap"``: sort the defined scores ascending, take the
    largest difference between consecutive scores and keep everything *below* the gap (the
    more important side). Equal largest gaps (within ``gap_tol`` of each other) resolve to the
    first one, i.e. the smallest set, and the note lists the alternatives. Features with equal
    scores are never split by the gap rule (their gap is 0). Undefined scores are never
    selected. With fewer than two defined scores, or when all scores are equal, there is no
    gap and all defined features are kept, with a note.
    """
    notes: list[str] = []
    defined = [(k, float(v)) for k, v in scores.items() if v is not None and math.isfinite(v)]
    skipped = [k for k, v in scores.items() if v is None or not math.isfinite(v)]
    if skipped:
        notes.append(f"undefined scores not selectable: {skipped}")
    ordered = sorted(defined, key=lambda kv: kv[1])
    if method == "fixed":
        if n_rep is None or n_rep < 1:
            raise ValueError("method 'fixed' needs n_rep >= 1")
        if n_rep > len(ordered):
            notes.append(f"n_rep = {n_rep} > {len(ordered)} defined scores: all kept")
        keep = ordered[:n_rep]
        if 0 < n_rep < len(ordered) and ordered[n_rep - 1][1] == ordered[n_rep][1]:
            tied = [k for k, v in ordered if v == ordered[n_rep][1]]
            notes.append(f"tie at the cut between {tied}: input order decided")
        return Selection([k for k, _ in keep], method, len(keep), ordered, None, notes)
    if method != "largest_gap":
        raise ValueError(f"method must be 'fixed' or 'largest_gap', not {method!r}")
    if n_rep is not None:
        raise ValueError("method 'largest_gap' chooses n_rep itself; pass n_rep=None")
    if len(ordered) < 2:
        notes.append("fewer than two defined scores: no gap, all kept")
        return Selection([k for k, _ in ordered], method, len(ordered), ordered, None, notes)
    values = np.array([v for _, v in ordered])
    gaps = np.diff(values)
    best = float(gaps.max())
    if best <= 0:
        notes.append("all scores are equal: no gap, all kept")
        return Selection([k for k, _ in ordered], method, len(ordered), ordered, None, notes)
    candidates = [int(i) for i in np.nonzero(gaps >= best - gap_tol)[0]]
    cut = candidates[0]
    if len(candidates) > 1:
        notes.append(
            f"{len(candidates)} equal largest gaps; kept the smallest set (cut after "
            f"position {cut + 1}; alternatives after {[c + 1 for c in candidates[1:]]})"
        )
    gap = {
        "size": best,
        "after": ordered[cut][0],
        "before": ordered[cut + 1][0],
        "position": cut + 1,
        "kept_side": "lower scores (more important)",
        "all_gaps": [float(g) for g in gaps],
    }
    keep = ordered[: cut + 1]
    return Selection([k for k, _ in keep], method, len(keep), ordered, gap, notes)
