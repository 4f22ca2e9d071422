"""Laplacian Score against scikit-feature and an independent dense version of the paper."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs
from skfeature.function.similarity_based.lap_score import lap_score
from skfeature.utility.construct_W import construct_W

from app.domain.laplacian import laplacian_score, select_representative


def _zscore(X: np.ndarray) -> np.ndarray:
    sd = X.std(axis=0)
    sd[sd == 0] = 1.0
    return (X - X.mean(axis=0)) / sd


def _paper_scores(Z: np.ndarray, k: int, t: float, W: np.ndarray | None = None) -> np.ndarray:
    """He, Cai & Niyogi (2005), written out loop by loop from the paper, on prepared data Z."""
    n, p = Z.shape
    if W is None:
        W = np.zeros((n, n))
        for i in range(n):
            dist = [float(np.sum((Z[i] - Z[j]) ** 2)) if j != i else math.inf for j in range(n)]
            for j in sorted(range(n), key=lambda j: dist[j])[:k]:
                # "xi among the k nearest neighbours of xj or xj among those of xi"
                w = math.exp(-dist[j] / t)
                W[i, j] = W[j, i] = w
    D = np.diag(W.sum(axis=1))
    L = D - W
    one = np.ones(n)
    out = np.empty(p)
    for r in range(p):
        f = Z[:, r]
        ft = f - (f @ D @ one) / (one @ D @ one) * one
        out[r] = (ft @ L @ ft) / (ft @ D @ ft)
    return out


def _random(seed: int, n: int, p: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    scales = rng.uniform(0.1, 10.0, p)
    base = rng.normal(size=(n, 2))
    mix = rng.normal(size=(2, p))
    # Some structure shared across features, so scores differ clearly.
    return (base @ mix * rng.uniform(0, 1, p) + rng.normal(size=(n, p))) * scales


@pytest.mark.parametrize(("seed", "n", "p", "k"), [(0, 30, 4, 5), (1, 60, 7, 5), (2, 45, 5, 8)])
def test_ranking_and_scores_match_skfeature(seed: int, n: int, p: int, k: int) -> None:
    X = _random(seed, n, p)
    res = laplacian_score(X, k=k, self_loops=True)  # construct_W puts S_ii = 1
    t = res.settings["t"]
    Z = _zscore(X)
    # construct_W's heat kernel is exp(-d²/(2 t_sk²)); the paper's is exp(-d²/t).
    W = construct_W(
        Z, metric="euclidean", neighbor_mode="knn", weight_mode="heat_kernel", k=k,
        t=math.sqrt(t / 2),
    )  # fmt: skip
    idx = lap_score(Z, W=W, mode="index")
    assert res.ranking == [f"f{j}" for j in idx]
    # skfeature returns no raw scores: take its graph and apply the paper's formula.
    ref = _paper_scores(Z, k, t, W=W.toarray())
    assert [res.scores[f"f{j}"] for j in range(p)] == pytest.approx(ref.tolist(), rel=1e-9)


@pytest.mark.parametrize("scaling", ["zscore", "minmax", "none"])
@pytest.mark.parametrize("seed", [3, 4])
def test_scores_match_dense_paper_implementation(seed: int, scaling: str) -> None:
    X = _random(seed, 35, 5)
    res = laplacian_score(X, k=4, scaling=scaling)
    if scaling == "zscore":
        Z = _zscore(X)
    elif scaling == "minmax":
        Z = (X - X.min(axis=0)) / (X.max(axis=0) - X.min(axis=0))
    else:
        Z = X
    ref = _paper_scores(Z, 4, res.settings["t"])
    assert [res.scores[f"f{j}"] for j in range(5)] == pytest.approx(ref.tolist(), rel=1e-9)
    assert res.settings["scaling"] == scaling and res.settings["k"] == 4
    assert res.ranking == [f"f{j}" for j in np.argsort(ref, kind="stable")]


def test_t_rule_is_the_mean_squared_edge_distance_and_a_given_t_is_used() -> None:
    X = _random(5, 25, 3)
    Z = _zscore(X)
    res = laplacian_score(X, k=3)
    sq = ((Z[:, None] - Z[None]) ** 2).sum(-1)
    edges = set()
    for i in range(25):
        for j in np.argsort(sq[i] + np.diag(np.full(25, np.inf))[i])[:3]:
            edges.add((min(i, j), max(i, j)))
    assert res.settings["n_edges"] == len(edges)
    assert res.settings["t"] == pytest.approx(np.mean([sq[i, j] for i, j in edges]))
    assert res.settings["t_rule"] == "mean_edge_sq" and not res.settings["t_given"]
    med = laplacian_score(X, k=3, t_rule="median_edge_sq")
    assert med.settings["t"] == pytest.approx(np.median([sq[i, j] for i, j in edges]))
    fixed = laplacian_score(X, k=3, t=2.5)
    assert fixed.settings["t"] == 2.5 and fixed.settings["t_given"]
    assert fixed.settings["t_rule"] is None
    ref = _paper_scores(Z, 3, 2.5)
    assert [fixed.scores[f"f{j}"] for j in range(3)] == pytest.approx(ref.tolist(), rel=1e-9)


def test_constant_feature_is_undefined_and_ranked_last() -> None:
    X = _random(6, 20, 3)
    X = np.column_stack([X[:, 0], np.full(20, 7.0), X[:, 1:]])
    res = laplacian_score(X, feature_names=["a", "const", "b", "c"])
    assert res.scores["const"] is None
    assert res.ranking[-1] == "const"
    assert any("const" in n and "constant" in n for n in res.notes)
    # The constant column adds nothing to distances, so the others equal the 3-feature run.
    other = laplacian_score(np.delete(X, 1, axis=1), feature_names=["a", "b", "c"])
    for name in ("a", "b", "c"):
        assert res.scores[name] == pytest.approx(other.scores[name], rel=1e-12)


def test_nan_rows_dropped_by_default_and_other_policies() -> None:
    X = _random(7, 30, 4)
    X[[2, 11], 1] = np.nan
    X[20, 3] = np.nan
    res = laplacian_score(X)
    assert res.dropped_rows == [2, 11, 20] and res.n_rows_used == 27
    clean = laplacian_score(np.delete(X, [2, 11, 20], axis=0))
    assert res.scores == pytest.approx(clean.scores)
    by_feature = laplacian_score(X, nan_policy="drop_features")
    assert by_feature.scores["f1"] is None and by_feature.scores["f3"] is None
    assert by_feature.ranking[-2:] == ["f1", "f3"] and by_feature.n_rows_used == 30
    ref = laplacian_score(X[:, [0, 2]], feature_names=["f0", "f2"])
    assert by_feature.scores["f0"] == pytest.approx(ref.scores["f0"])
    with pytest.raises(ValueError, match="undefined"):
        laplacian_score(X, nan_policy="raise")
    lists = laplacian_score([[1.0, None], [2.0, 1.0], [3.0, 5.0], [0.5, 2.0]], k=2)
    assert lists.dropped_rows == [0]


def test_small_inputs_cap_k_and_do_not_raise() -> None:
    res = laplacian_score(np.array([[0.0, 1.0], [1.0, 0.5], [2.0, 3.0]]), k=5)
    assert res.settings["k"] == 2 and any("capped" in n for n in res.notes)
    one = laplacian_score(np.array([[0.0, 1.0]]))
    assert one.scores == {"f0": None, "f1": None} and one.notes
    res.to_dict()


@settings(max_examples=25, deadline=None)
@given(hs.integers(0, 2**31 - 1), hs.integers(12, 40), hs.integers(2, 6))
def test_row_permutation_invariance(seed: int, n: int, p: int) -> None:
    X = _random(seed, n, p)
    perm = np.random.default_rng(seed + 1).permutation(n)
    a = laplacian_score(X, k=4)
    b = laplacian_score(X[perm], k=4)
    assert b.settings["t"] == pytest.approx(a.settings["t"], rel=1e-12)
    for name in a.features:
        assert b.scores[name] == pytest.approx(a.scores[name], rel=1e-9)
    vals = sorted(v for v in a.scores.values() if v is not None)
    if all(y - x > 1e-9 for x, y in zip(vals, vals[1:], strict=False)):
        assert a.ranking == b.ranking


@settings(max_examples=25, deadline=None)
@given(hs.integers(0, 2**31 - 1), hs.integers(12, 40), hs.integers(2, 6))
def test_column_permutation_permutes_scores(seed: int, n: int, p: int) -> None:
    X = _random(seed, n, p)
    perm = np.random.default_rng(seed + 2).permutation(p)
    names = [f"h{j}" for j in range(p)]
    a = laplacian_score(X, feature_names=names)
    b = laplacian_score(X[:, perm], feature_names=[names[j] for j in perm])
    for name in names:
        assert b.scores[name] == pytest.approx(a.scores[name], rel=1e-9)


# At most 3 noise features: the property needs the kNN graph to follow the clusters. Z-scored,
# the planted feature is about ±1 however far apart its clusters are, so its share of a squared
# distance across clusters is 4 / (4 + 2m); with m = 4 the graph follows the noise often enough
# that a noise feature ranks first in about 1 % of data sets (hypothesis found seed=0, half=10,
# m=4, zscore; 3 of 300 seeds), which is the method, not a fault.
@settings(max_examples=30, deadline=None)
@given(
    hs.integers(0, 2**31 - 1),
    hs.integers(10, 30),
    hs.integers(1, 3),
    hs.sampled_from(["zscore", "minmax", "none"]),
)
def test_planted_cluster_feature_ranks_first(seed: int, half: int, m: int, scaling: str) -> None:
    rng = np.random.default_rng(seed)
    n = 2 * half
    planted = np.where(np.arange(n) % 2, 3.0, -3.0) + rng.normal(0, 0.3, n)
    X = np.column_stack([rng.normal(size=(n, m)), planted])
    perm = rng.permutation(m + 1)
    names = [f"noise{j}" for j in range(m)] + ["planted"]
    res = laplacian_score(X[:, perm], k=5, scaling=scaling, feature_names=[names[j] for j in perm])
    assert res.ranking[0] == "planted"


def test_skfeature_agrees_on_published_natural_demonstrations(published) -> None:
    """Real data: simple per-episode summaries of the natural human hand trajectories."""
    rows = []
    for ep in published.episodes:
        if ep.experiment == "human_feature_experiment" and ep.condition == "natural":
            hand = ep.arrays["human_hand"]
            step = np.linalg.norm(np.diff(hand, axis=0), axis=1)
            rows.append([hand[:, 2].max(), hand[:, 0].min(), step.sum(), step.max()])
    X = np.array(rows)
    assert X.shape == (60, 4)
    res = laplacian_score(X, k=5, self_loops=True)
    Z = _zscore(X)
    W = construct_W(
        Z, metric="euclidean", neighbor_mode="knn", weight_mode="heat_kernel", k=5,
        t=math.sqrt(res.settings["t"] / 2),
    )  # fmt: skip
    assert res.ranking == [f"f{j}" for j in lap_score(Z, W=W, mode="index")]


# ------------------------------------------------------------------ selection


def test_select_fixed() -> None:
    s = {"HBF-1": 0.30, "HBF-2": 0.12, "HBF-3": None, "HBF-4": 0.25}
    sel = select_representative(s, n_rep=2)
    assert sel.selected == ["HBF-2", "HBF-4"] and sel.n_rep == 2
    assert any("HBF-3" in n for n in sel.notes)
    assert select_representative(s, n_rep=9).selected == ["HBF-2", "HBF-4", "HBF-1"]
    tie = select_representative({"a": 0.1, "b": 0.2, "c": 0.2}, n_rep=2)
    assert tie.selected == ["a", "b"] and any("tie" in n for n in tie.notes)
    with pytest.raises(ValueError):
        select_representative(s, n_rep=None, method="fixed")


def test_select_largest_gap() -> None:
    s = {"HBF-1": 0.31, "HBF-2": 0.10, "HBF-3": 0.12, "HBF-4": 0.35}
    sel = select_representative(s, method="largest_gap")
    assert sel.selected == ["HBF-2", "HBF-3"]
    assert sel.gap["after"] == "HBF-3" and sel.gap["before"] == "HBF-1"
    assert sel.gap["size"] == pytest.approx(0.19)
    # Equal largest gaps: the smallest set is kept and the alternative is named.
    eq = select_representative({"a": 0.0, "b": 1.0, "c": 2.0}, method="largest_gap")
    assert eq.selected == ["a"] and eq.notes
    # Equal scores are never split.
    same = select_representative({"a": 0.2, "b": 0.2, "c": 0.9}, method="largest_gap")
    assert same.selected == ["a", "b"]
    flat = select_representative({"a": 0.5, "b": 0.5}, method="largest_gap")
    assert flat.selected == ["a", "b"] and flat.gap is None and flat.notes
    assert select_representative({"a": 0.5}, method="largest_gap").selected == ["a"]
    sel.to_dict()


@settings(max_examples=50, deadline=None)
@given(hs.dictionaries(hs.text(min_size=1, max_size=3), hs.floats(0, 2), min_size=2, max_size=8))
def test_largest_gap_keeps_a_lower_prefix(scores: dict[str, float]) -> None:
    sel = select_representative(scores, method="largest_gap")
    kept = [scores[k] for k in sel.selected]
    rest = [v for k, v in scores.items() if k not in sel.selected]
    assert kept and (not rest or max(kept) < min(rest))
    if rest:
        ordered = sorted(scores.values())
        assert min(rest) - max(kept) == pytest.approx(max(np.diff(ordered)))
