"""Paired statistics against independent oracles: scipy, pingouin, statsmodels."""

from __future__ import annotations

import gc
import json
import math

import numpy as np
import pingouin as pg
import pytest
import scipy.stats as st
from hypothesis import given, settings
from hypothesis import strategies as hs
from statsmodels.stats.multitest import multipletests
from statsmodels.stats.power import TTestPower

from app.domain.stats import (
    ZERO_METHODS,
    cohen_dz_ci,
    describe,
    holm,
    n_for_power,
    paired_t_power,
    paired_test,
    wilcoxon_signed_rank,
)


def _random_pairs(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    a = rng.normal(3.0, 1.0, n)
    b = 0.6 * a + rng.normal(1.0, 0.8, n)
    return a, b


def _likert_pairs(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """5-point ratings with many equal pairs: b is a copy of a shifted on about half."""
    rng = np.random.default_rng(seed)
    a = rng.integers(1, 6, n)
    shift = rng.choice([-1, 0, 0, 1, 1], n)
    b = np.clip(a - shift, 1, 5)
    return a.astype(float), b.astype(float)


DATASETS = [("random", s, n) for s, n in ((0, 8), (1, 15), (2, 40))] + [
    ("likert", s, n) for s, n in ((3, 10), (4, 12), (5, 20), (6, 30))
]


def _data(kind: str, seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    return _random_pairs(seed, n) if kind == "random" else _likert_pairs(seed, n)


@pytest.mark.parametrize(("kind", "seed", "n"), DATASETS)
def test_t_test_and_effect_sizes_match_scipy_and_pingouin(kind: str, seed: int, n: int) -> None:
    a, b = _data(kind, seed, n)
    res = paired_test(a, b, d_av_sd="rms")
    ref = st.ttest_rel(a, b)
    assert res["n"] == n and res["df"] == n - 1
    assert res["t_test"]["t"] == pytest.approx(ref.statistic, rel=1e-10)
    assert res["t_test"]["p"] == pytest.approx(ref.pvalue, rel=1e-9)
    pgr = pg.ttest(a, b, paired=True).iloc[0]
    assert res["t_test"]["t"] == pytest.approx(pgr["T"], rel=1e-10)
    assert res["t_test"]["df"] == pytest.approx(pgr["dof"])
    assert res["t_test"]["p"] == pytest.approx(pgr["p_val"], rel=1e-9)
    # pingouin's paired cohen_d is d_av with the root-mean-square SD.
    assert res["effect_sizes"]["d_av"]["value"] == pytest.approx(pgr["cohen_d"], rel=1e-10)
    dz = pg.compute_effsize(a, b, paired=True, eftype="cohen_dz")
    assert res["effect_sizes"]["d_z"]["value"] == pytest.approx(dz, rel=1e-10)
    # d_av with the mean of the two SDs, from numpy directly.
    mean_sd = paired_test(a, b)["effect_sizes"]["d_av"]["value"]
    assert mean_sd == pytest.approx(
        np.mean(a - b) / ((np.std(a, ddof=1) + np.std(b, ddof=1)) / 2), rel=1e-12
    )
    desc = res["descriptives"]
    assert desc["a"]["sd"] == pytest.approx(np.std(a, ddof=1))
    assert desc["difference"]["mean"] == pytest.approx(np.mean(a - b))
    sh = st.shapiro(a - b)
    assert res["shapiro"]["W"] == pytest.approx(sh.statistic)
    assert res["shapiro"]["p"] == pytest.approx(sh.pvalue)
    json.dumps(res, allow_nan=False)


@pytest.mark.parametrize("zero_method", ZERO_METHODS)
@pytest.mark.parametrize(("kind", "seed", "n"), DATASETS)
def test_wilcoxon_asymptotic_matches_scipy(kind: str, seed: int, n: int, zero_method: str) -> None:
    a, b = _data(kind, seed, n)
    d = a - b
    if zero_method == "wilcox" and np.all(d == 0):
        pytest.skip("all zero")
    for correction in (False, True):
        mine = wilcoxon_signed_rank(d, zero_method, "asymptotic", correction)
        ref = st.wilcoxon(a, b, zero_method=zero_method, method="asymptotic", correction=correction)
        assert mine["statistic"] == pytest.approx(ref.statistic)
        assert mine["p"] == pytest.approx(ref.pvalue, rel=1e-9)


@pytest.mark.parametrize("zero_method", ZERO_METHODS)
@pytest.mark.parametrize("seed", [10, 11, 12, 13])
@pytest.mark.slow
def test_wilcoxon_exact_with_ties_and_zeros_matches_scipy_permutation(
    seed: int, zero_method: str
) -> None:
    a, b = _likert_pairs(seed, 12)
    d = a - b
    assert np.any(d == 0), "the Likert fixture must contain zero differences"
    mine = wilcoxon_signed_rank(d, zero_method, "exact")
    # 2**12 sign flips <= n_resamples: scipy enumerates them all, so its p value is exact too.
    ref = st.wilcoxon(
        a, b, zero_method=zero_method, method=st.PermutationMethod(n_resamples=10_000)
    )
    assert mine["statistic"] == pytest.approx(ref.statistic)
    assert mine["p"] == pytest.approx(ref.pvalue, rel=1e-9)
    assert mine["zero_method"] == zero_method and mine["method"] == "exact"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_wilcoxon_exact_without_ties_matches_scipy_exact(seed: int) -> None:
    a, b = _random_pairs(seed, 18)
    mine = wilcoxon_signed_rank(a - b, "wilcox", "exact")
    ref = st.wilcoxon(a, b, method="exact")
    assert mine["statistic"] == pytest.approx(ref.statistic)
    assert mine["p"] == pytest.approx(ref.pvalue, rel=1e-12)


def test_all_zero_differences_are_reported_not_raised() -> None:
    a = [3, 4, 5, 2, 4, 3]
    res = paired_test(a, list(a), labels=("normal", "diversion"))
    assert res["n"] == 6
    assert res["t_test"]["t"] is None and res["t_test"]["p"] is None
    assert res["significant"] is None
    assert res["effect_sizes"]["d_z"]["value"] is None
    assert res["effect_sizes"]["d_av"]["value"] == 0.0
    assert res["power"]["n_required"] is None
    assert res["shapiro"]["W"] is None and res["shapiro"]["reason"]
    assert res["wilcoxon"]["p"] is None and "zero" in res["wilcoxon"]["reason"]
    assert res["notes"]
    json.dumps(res, allow_nan=False)


def test_constant_nonzero_differences_and_zero_variance() -> None:
    res = paired_test([4, 4, 4, 4], [2, 2, 2, 2])
    assert res["t_test"]["t"] is None
    assert res["effect_sizes"]["d_z"]["value"] is None
    assert res["effect_sizes"]["d_av"]["value"] is None  # both SDs are 0
    assert res["wilcoxon"]["p"] == pytest.approx(
        st.wilcoxon([4] * 4, [2] * 4, method="exact").pvalue
    )
    assert len(res["notes"]) >= 2


def test_differences_equal_up_to_rounding_count_as_zero_variance() -> None:
    res = paired_test([0.3, 0.6, 0.9], [0.1, 0.4, 0.7])  # 0.2 each, up to float rounding
    assert res["t_test"]["t"] is None and res["effect_sizes"]["d_z"]["value"] is None
    assert any("SD of differences = 0" in n for n in res["notes"])


@pytest.mark.parametrize("n", [0, 1])
def test_fewer_than_two_pairs(n: int) -> None:
    res = paired_test([1.0] * n, [2.0] * n)
    assert res["n"] == n and res["df"] is None
    assert res["t_test"]["p"] is None and res["shapiro"]["W"] is None
    assert any("< 2" in note for note in res["notes"])
    json.dumps(res, allow_nan=False)


def test_undefined_values_are_dropped_with_reasons() -> None:
    a = [1.0, None, 3.0, float("nan"), 5.0, 2.0, 4.0]
    b = [2.0, 2.0, None, float("nan"), 3.0, 2.5, 1.0]
    ids = [101, 102, 103, 104, 105, 106, 107]
    res = paired_test(a, b, ids=ids, labels=("normal", "diversion"))
    assert res["dropped"] == [
        {"id": 102, "reason": "undefined in normal"},
        {"id": 103, "reason": "undefined in diversion"},
        {"id": 104, "reason": "undefined in normal and diversion"},
    ]
    assert res["ids"] == [101, 105, 106, 107]
    ref = st.ttest_rel([1.0, 5.0, 2.0, 4.0], [2.0, 3.0, 2.5, 1.0])
    assert res["t_test"]["t"] == pytest.approx(ref.statistic)
    assert res["direction"] == "normal - diversion"


def test_dz_ci_solves_the_noncentral_t_equations_and_matches_large_sample_formula() -> None:
    d, n = 0.4, 25
    lo, hi = cohen_dz_ci(d, n)
    t = d * math.sqrt(n)
    assert st.nct.cdf(t, n - 1, lo * math.sqrt(n)) == pytest.approx(0.975, abs=1e-9)
    assert st.nct.cdf(t, n - 1, hi * math.sqrt(n)) == pytest.approx(0.025, abs=1e-9)
    # Large n: the normal approximation d ± z·sqrt(1/n + d²/(2n)) becomes accurate.
    n = 2000
    lo, hi = cohen_dz_ci(d, n)
    se = math.sqrt(1 / n + d**2 / (2 * n))
    assert lo == pytest.approx(d - 1.959964 * se, abs=2e-3)
    assert hi == pytest.approx(d + 1.959964 * se, abs=2e-3)


@pytest.mark.slow
def test_dz_and_dav_ci_coverage_by_simulation() -> None:
    """Both 95% intervals cover the true effect in about 95% of simulated studies."""
    rng = np.random.default_rng(2024)
    n, reps, mu = 12, 400, 0.5
    cover_z = cover_av = 0
    for _ in range(reps):
        a = rng.normal(mu, 1.0, n)
        b = rng.normal(0.0, 1.0, n)  # independent: true d_z = mu/sqrt(2), d_av = mu
        res = paired_test(a, b, d_av_sd="rms")
        ez, ea = res["effect_sizes"]["d_z"], res["effect_sizes"]["d_av"]
        cover_z += ez["ci_low"] <= mu / math.sqrt(2) <= ez["ci_high"]
        cover_av += ea["ci_low"] <= mu <= ea["ci_high"]
    se = math.sqrt(0.95 * 0.05 / reps)
    assert abs(cover_z / reps - 0.95) < 4 * se
    assert abs(cover_av / reps - 0.95) < 4 * se


def test_bootstrap_dav_ci_agrees_with_algina_keselman_for_large_n() -> None:
    a, b = _random_pairs(7, 300)
    ak = paired_test(a, b)["effect_sizes"]["d_av"]
    bs = paired_test(a, b, d_av_ci="bootstrap", n_boot=2000, boot_seed=3)["effect_sizes"]["d_av"]
    assert bs["value"] == ak["value"]
    assert bs["ci_low"] == pytest.approx(ak["ci_low"], abs=0.06)
    assert bs["ci_high"] == pytest.approx(ak["ci_high"], abs=0.06)
    assert "bootstrap" in bs["ci_method"] and "Algina" in ak["ci_method"]


@pytest.mark.parametrize("d", [0.2, 0.35, 0.5, 0.8, 1.2, -0.6, 2.5])
def test_power_sample_size_matches_statsmodels(d: float) -> None:
    n = n_for_power(d, 0.8, 0.05)
    ref = TTestPower()
    exact = ref.solve_power(effect_size=abs(d), alpha=0.05, power=0.8, alternative="two-sided")
    assert n == max(2, math.ceil(exact - 1e-9))
    assert ref.power(abs(d), n, 0.05, alternative="two-sided") >= 0.8
    if n > 2:
        assert ref.power(abs(d), n - 1, 0.05, alternative="two-sided") < 0.8
    assert paired_t_power(abs(d), n) == pytest.approx(
        ref.power(abs(d), n, 0.05, alternative="two-sided"), rel=1e-9
    )


def test_power_block_in_paired_test() -> None:
    a, b = _random_pairs(1, 15)
    res = paired_test(a, b)
    dz = res["effect_sizes"]["d_z"]["value"]
    assert res["power"]["n_required"] == n_for_power(dz)
    assert res["power"]["achieved_power"] >= 0.8


@pytest.mark.slow
def test_holm_matches_statsmodels(monkeypatch) -> None:
    # statsmodels' holm branch ends with a gc.collect() that has no part in its result; in a
    # test process holding the published data set it took seconds a call. Skip just that.
    monkeypatch.setattr(gc, "collect", lambda generation=2: 0)
    rng = np.random.default_rng(5)
    for _ in range(20):
        m = int(rng.integers(1, 9))
        p = rng.uniform(0, 0.2, m)
        p[rng.random(m) < 0.2] = p[0]  # ties
        keys = [f"RBF-{i + 1}" for i in range(m)]
        given_p: dict[str, float | None] = dict(zip(keys, p.tolist(), strict=True))
        given_p["RBF-x"] = None
        given_p["RBF-y"] = float("nan")
        got = holm(given_p)
        ref = multipletests(p, method="holm")[1]
        assert got["RBF-x"] is None and got["RBF-y"] is None
        assert [got[k] for k in keys] == pytest.approx(ref.tolist(), rel=1e-12)


@settings(max_examples=40, deadline=None)
@given(hs.dictionaries(hs.text(min_size=1, max_size=4), hs.floats(0, 1), max_size=8))
def test_holm_properties(p: dict[str, float]) -> None:
    adj = holm(p)
    assert set(adj) == set(p)
    for k, v in p.items():
        assert v <= adj[k] + 1e-15 <= 1.0 + 1e-15
    keys = sorted(p, key=p.get)
    assert all(adj[x] <= adj[y] for x, y in zip(keys, keys[1:], strict=False))


@settings(max_examples=30, deadline=None)
@given(
    hs.integers(0, 10_000),
    hs.integers(3, 25),
    hs.sampled_from(["random", "likert"]),
    hs.sampled_from(ZERO_METHODS),
)
def test_swapping_a_and_b_flips_signs_and_keeps_p(
    seed: int, n: int, kind: str, zero_method: str
) -> None:
    a, b = _data(kind, seed, n)
    ab = paired_test(a, b, zero_method=zero_method)
    ba = paired_test(b, a, zero_method=zero_method)
    for key in ("t", "p"):
        x, y = ab["t_test"][key], ba["t_test"][key]
        if x is None:
            assert y is None
        elif key == "t":
            assert y == pytest.approx(-x)
        else:
            assert y == pytest.approx(x)
    for es in ("d_z", "d_av"):
        x, y = ab["effect_sizes"][es], ba["effect_sizes"][es]
        if x["value"] is None:
            assert y["value"] is None
            continue
        assert y["value"] == pytest.approx(-x["value"])
        if x["ci_low"] is not None:
            assert y["ci_low"] == pytest.approx(-x["ci_high"], abs=1e-9)
    assert ab["wilcoxon"]["p"] == ba["wilcoxon"]["p"]
    assert ab["wilcoxon"]["statistic"] == ba["wilcoxon"]["statistic"]
    assert ab["power"]["n_required"] == ba["power"]["n_required"]


def test_describe() -> None:
    x = [1.0, 2.0, None, 4.0, float("nan")]
    d = describe(x)
    assert d["n"] == 3 and d["n_undefined"] == 2
    assert d["mean"] == pytest.approx(7 / 3)
    assert d["sd"] == pytest.approx(np.std([1, 2, 4], ddof=1))
    assert d["median"] == 2.0
    assert describe([5.0])["sd"] is None
    assert describe([])["mean"] is None
