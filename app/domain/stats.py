"""Paired statistics for the RBF-informed interpreter and the evaluation study.

Module 2 compares each participant's Likert rating of the normal run with the rating of the
diversion run (per RBF); the evaluation study compares policies (WoZ, natural BC, guided BC) on
ratings, on RBF values and on imitation errors. All of these are paired comparisons across
participants, so this module computes one complete, reportable paired analysis:

* **Pairs and undefined values.** ``a[i]`` and ``b[i]`` belong to the same participant
  ``ids[i]``. ``None``, NaN or ±inf mean "undefined" (an RBF that cannot be computed on an
  episode, a missing rating). Such pairs are dropped and each dropped id is reported with its
  reason, so an analysis can always say which participants it used.
* **Direction.** Differences are ``d = a − b``; t, d_z and d_av carry that sign.
* **Paired t-test** on d (two-sided), computed here from the formulas and checked in the tests
  against ``scipy.stats.ttest_rel`` and ``pingouin.ttest``.
* **Shapiro–Wilk** on d (``scipy.stats.shapiro``) as the normality check that decides whether
  the t-test or the Wilcoxon test is the one to quote. It is ``None`` for n < 3 or when all
  differences are equal (W is undefined then).
* **Wilcoxon signed-rank test** with an explicit ``zero_method``. 5-point ratings produce many
  zero and tied differences, and the zero treatment changes the result:
  ``"wilcox"`` drops zeros before ranking (Wilcoxon 1945), ``"pratt"`` ranks zeros with the
  rest and then drops them (Pratt 1959), ``"zsplit"`` (default) ranks zeros and splits their
  rank sum equally between R+ and R−. The p value is either the **exact conditional** p value
  (all 2^n sign assignments of the observed ranks, ties and zeros included, enumerated with a
  dynamic programme over half-ranks; this equals scipy's permutation test) or the **normal
  approximation** with tie and zero corrections (equal to ``scipy.stats.wilcoxon(...,
  method="asymptotic")``). ``wilcoxon_method="auto"`` uses the exact p value up to
  ``exact_max_n`` pairs. The statistic is min(R+, R−) as in scipy. All-zero differences give
  ``None`` with a stated reason.
* **Effect sizes.** ``d_z = mean(d) / SD(d)`` (Cohen's d for paired samples; the one the power
  analysis needs). Its 95% CI inverts the noncentral t distribution: with t = d_z·√n and
  df = n − 1, the limits λ_L, λ_U solve ``nct.cdf(t, df, λ_L) = 1 − α/2`` and
  ``nct.cdf(t, df, λ_U) = α/2``; the CI is λ/√n (Steiger & Fouladi 1997; Cumming 2012).
  ``d_av = mean(d) / s_av`` with s_av the mean of the two SDs (Cumming 2012; Lakens 2013,
  eq. 10); ``d_av_sd="rms"`` uses √((s_a² + s_b²)/2) instead, which is what pingouin's paired
  ``cohen_d`` reports. The d_av CI is the Algina–Keselman (2003) approximation by default:
  the same noncentral-t limits for the paired t statistic, rescaled to the d_av metric by
  s_d / (√n · s_av); ``d_av_ci="bootstrap"`` gives a percentile bootstrap over participants
  (seeded) instead.
* **Sample size for 80% power** at the observed |d_z|: smallest n with exact power
  P(|T| > t_crit) ≥ target, T ~ nct(n − 1, d_z·√n), two-sided, alpha as given. A search over
  integer n starting from the normal approximation; capped at ``max_n`` (then ``None``).

Degenerate inputs (n < 2, zero variance, all-zero differences) never raise and never produce a
silent number: the affected values are ``None`` and ``notes`` says why. An SD of the
differences at most 1e-12 · max|d| counts as zero (float rounding, not variation).
``holm`` adjusts a family of p values (Holm 1979); ``describe`` summarises one sample.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping, Sequence
from typing import Any, Literal, cast

import numpy as np
from scipy import optimize, special, stats

ZeroMethod = Literal["wilcox", "pratt", "zsplit"]
ZERO_METHODS: tuple[str, ...] = ("wilcox", "pratt", "zsplit")
# SD of the differences at or below this fraction of max |d| is rounding noise.
_SD_RTOL = 1e-12
WilcoxonMethod = Literal["auto", "exact", "asymptotic"]


def _undefined(v: Any) -> bool:
    if v is None:
        return True
    try:
        return not math.isfinite(float(v))
    except (TypeError, ValueError):
        return True


def _f(v: float | np.floating | None) -> float | None:
    """A plain float for JSON, or None for anything non-finite."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def describe(x: Sequence[float | None] | np.ndarray) -> dict[str, Any]:
    """n, mean, SD (ddof=1), SE, median, min, max of the defined values of ``x``.

    Undefined values (None/NaN/inf) are counted in ``n_undefined`` and left out; SD and SE are
    None below two values.
    """
    raw = list(np.asarray(x, dtype=object).ravel()) if not isinstance(x, list) else list(x)
    vals = np.array([float(v) for v in raw if not _undefined(v)], dtype=np.float64)
    n = int(vals.size)
    out: dict[str, Any] = {"n": n, "n_undefined": len(raw) - n}
    if n == 0:
        out.update(mean=None, sd=None, se=None, median=None, min=None, max=None)
        return out
    sd = float(np.std(vals, ddof=1)) if n >= 2 else None
    out.update(
        mean=float(np.mean(vals)),
        sd=sd,
        se=sd / math.sqrt(n) if sd is not None else None,
        median=float(np.median(vals)),
        min=float(np.min(vals)),
        max=float(np.max(vals)),
    )
    return out


def holm(pvalues: Mapping[str, float | None]) -> dict[str, float | None]:
    """Holm–Bonferroni adjusted p values for a family, keyed like the input.

    adj_(i) = min(1, max_{j ≤ i} (m − j + 1) · p_(j)) over the ascending p values, so the
    adjusted values are monotone in the raw ones. None/NaN stays None and does not count in m.
    Equal raw p values get equal adjusted values.
    """
    # _undefined(p) is False only for a finite number, never for None.
    defined = [(k, float(cast(float, p))) for k, p in pvalues.items() if not _undefined(p)]
    for k, p in defined:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p value for {k!r} is outside [0, 1]: {p}")
    m = len(defined)
    # Stable sort keeps the input order among ties; ties end up equal anyway.
    ordered = sorted(defined, key=lambda kv: kv[1])
    adjusted: dict[str, float | None] = {}
    running = 0.0
    for i, (k, p) in enumerate(ordered):
        running = max(running, min(1.0, (m - i) * p))
        adjusted[k] = running
    return {k: adjusted.get(k) for k in pvalues}


# ---------------------------------------------------------------- noncentral t helpers


def _nct_cdf(t: float, df: float, ncp: float) -> float:
    # scipy.stats.nct.cdf is special.nctdtr behind argument checks and broadcasting that cost
    # ~30 times the computation: the CI and power searches call it hundreds of times a test.
    # Same value for every argument (NaN where the distribution's arguments are invalid).
    return float(special.nctdtr(df, ncp, t))


def _solve_ncp(t_obs: float, df: float, target: float) -> float | None:
    """λ with nct.cdf(t_obs, df, λ) = target (the cdf decreases in λ)."""

    def f(lam: float) -> float:
        return _nct_cdf(t_obs, df, lam) - target

    span = 2.0 + abs(t_obs)
    lo, hi = t_obs - span, t_obs + span
    for _ in range(60):
        f_lo, f_hi = f(lo), f(hi)
        if not (math.isfinite(f_lo) and math.isfinite(f_hi)):
            # scipy's nct loses accuracy (NaN) for extreme t / noncentrality.
            return None
        if f_lo > 0 and f_hi < 0:
            try:
                root = optimize.brentq(f, lo, hi, xtol=1e-12, rtol=1e-12, maxiter=500)
            except (ValueError, RuntimeError):
                return None
            return float(root)
        span *= 2.0
        lo, hi = t_obs - span, t_obs + span
    return None


def noncentral_t_ci(
    t_obs: float, df: float, confidence: float = 0.95
) -> tuple[float, float] | None:
    """Confidence limits (λ_L, λ_U) for the noncentrality parameter of an observed t."""
    alpha = 1.0 - confidence
    lo = _solve_ncp(t_obs, df, 1.0 - alpha / 2.0)
    hi = _solve_ncp(t_obs, df, alpha / 2.0)
    if lo is None or hi is None:
        return None
    return lo, hi


def cohen_dz_ci(d_z: float, n: int, confidence: float = 0.95) -> tuple[float, float] | None:
    """CI for d_z by noncentral-t inversion (t = d_z·√n, df = n − 1)."""
    if n < 2 or not math.isfinite(d_z):
        return None
    lim = noncentral_t_ci(d_z * math.sqrt(n), n - 1, confidence)
    if lim is None:
        return None
    return lim[0] / math.sqrt(n), lim[1] / math.sqrt(n)


def paired_t_power(d: float, n: int, alpha: float = 0.05) -> float:
    """Exact power of the two-sided paired (one-sample) t-test at effect size d with n pairs."""
    df = n - 1
    ncp = d * math.sqrt(n)
    crit = float(stats.t.ppf(1.0 - alpha / 2.0, df))
    return float(stats.nct.sf(crit, df, ncp) + stats.nct.cdf(-crit, df, ncp))


def n_for_power(
    d: float, power: float = 0.8, alpha: float = 0.05, max_n: int = 1_000_000
) -> int | None:
    """Smallest n ≥ 2 whose exact two-sided paired t power at |d| reaches ``power``.

    None when d is 0/undefined or no n ≤ max_n reaches it. Power increases with n for n ≥ 2,
    so an exponential bracket followed by bisection finds the smallest such n.
    """
    if not math.isfinite(d) or d == 0.0:
        return None
    d = abs(d)
    if paired_t_power(d, 2, alpha) >= power:
        return 2
    z = stats.norm.ppf(1.0 - alpha / 2.0) + stats.norm.ppf(power)
    guess = max(3, int(math.ceil((z / d) ** 2)))
    lo, hi = 2, min(guess, max_n)
    # Power at lo is known to be short; widen hi until it is enough.
    while paired_t_power(d, hi, alpha) < power:
        if hi >= max_n:
            return None
        lo, hi = hi, min(max_n, hi * 2)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if paired_t_power(d, mid, alpha) >= power:
            hi = mid
        else:
            lo = mid
    return hi


# ---------------------------------------------------------------- Wilcoxon signed-rank


def _signed_rank_parts(d: np.ndarray, zero_method: str) -> dict[str, Any]:
    """Ranks and R+/R− as in Wilcoxon/Pratt/zero-split; ranks of |d| use average ties."""
    zeros = d == 0
    if zero_method == "wilcox":
        d = d[~zeros]
        zeros = np.zeros(d.size, dtype=bool)
    ranks = stats.rankdata(np.abs(d), method="average")
    r_plus = float(ranks[d > 0].sum())
    r_minus = float(ranks[d < 0].sum())
    r_zero = float(ranks[zeros].sum())
    if zero_method == "zsplit":
        r_plus += r_zero / 2.0
        r_minus += r_zero / 2.0
    return {
        "d": d,
        "ranks": ranks,
        "zeros": zeros,
        "r_plus": r_plus,
        "r_minus": r_minus,
        "count": int(d.size),
        "n_zero": int(zeros.sum()),
    }


def _wilcoxon_exact_p(parts: dict[str, Any]) -> float:
    """Two-sided exact conditional p value: 2·min(P(R+ ≤ r), P(R+ ≥ r)) over sign flips.

    Only non-zero differences can flip; zero ranks (zsplit) add a constant. Average ranks are
    multiples of 1/2, so doubled ranks are integers and the null distribution of R+ is a
    convolution computed exactly with integer counts.
    """
    d, ranks = parts["d"], parts["ranks"]
    nz = d != 0
    r2 = np.rint(2.0 * ranks[nz]).astype(np.int64)
    total = int(r2.sum())
    counts = np.zeros(total + 1, dtype=object)  # Python ints: exact for any n
    counts[0] = 1
    for r in r2:
        shifted = np.zeros_like(counts)
        shifted[r:] = counts[: total + 1 - r]
        counts = counts + shifted
    n_assign = 2 ** int(nz.sum())
    # Observed R+ over the flippable part, doubled.
    obs2 = int(np.rint(2.0 * float(ranks[nz & (d > 0)].sum())))
    le = int(sum(counts[: obs2 + 1]))
    ge = int(sum(counts[obs2:]))
    return float(min(1.0, 2.0 * min(le, ge) / n_assign))


def _wilcoxon_asymptotic(parts: dict[str, Any], zero_method: str, correction: bool) -> float:
    """Normal approximation with tie correction; Pratt's zero adjustment (Cureton 1967)."""
    count = parts["count"]
    ranks = parts["ranks"]
    zeros = parts["zeros"]
    mn = count * (count + 1.0) * 0.25
    var = count * (count + 1.0) * (2.0 * count + 1.0)
    tie_ranks = ranks
    if zero_method == "pratt":
        nz = parts["n_zero"]
        mn -= nz * (nz + 1.0) * 0.25
        var -= nz * (nz + 1.0) * (2.0 * nz + 1.0)
        tie_ranks = ranks[~zeros]  # zeros are not part of the tie correction
    _, tie_sizes = np.unique(tie_ranks, return_counts=True)
    var -= 0.5 * float(np.sum(tie_sizes.astype(float) ** 3 - tie_sizes))
    se = math.sqrt(var / 24.0)
    z = (parts["r_plus"] - mn) / se
    if correction:
        z -= math.copysign(0.5, z) / se if z != 0 else 0.0
    return float(min(1.0, 2.0 * stats.norm.sf(abs(z))))


def wilcoxon_signed_rank(
    d: Sequence[float] | np.ndarray,
    zero_method: ZeroMethod = "zsplit",
    method: WilcoxonMethod = "auto",
    correction: bool = False,
    exact_max_n: int = 50,
) -> dict[str, Any]:
    """Two-sided Wilcoxon signed-rank test on paired differences ``d`` (see module notes)."""
    if zero_method not in ZERO_METHODS:
        raise ValueError(f"zero_method must be one of {ZERO_METHODS}, not {zero_method!r}")
    if method not in ("auto", "exact", "asymptotic"):
        raise ValueError(f"method must be 'auto', 'exact' or 'asymptotic', not {method!r}")
    arr = np.asarray(d, dtype=np.float64)
    out: dict[str, Any] = {
        "statistic": None,
        "r_plus": None,
        "r_minus": None,
        "p": None,
        "zero_method": zero_method,
        "method": None,
        "correction": bool(correction),
        "n": int(arr.size),
        "n_zero": int(np.sum(arr == 0)),
        "n_tied": 0,
        "reason": None,
    }
    if arr.size == 0:
        out["reason"] = "no pairs"
        return out
    if np.all(arr == 0):
        out["reason"] = "all differences are zero: the signed-rank test is undefined"
        return out
    parts = _signed_rank_parts(arr, zero_method)
    _, sizes = np.unique(np.abs(parts["d"][parts["d"] != 0]), return_counts=True)
    out["n_tied"] = int(sizes[sizes > 1].sum())
    use = method
    if method == "auto":
        use = "exact" if arr.size <= exact_max_n else "asymptotic"
    if use == "exact":
        p = _wilcoxon_exact_p(parts)
        out["correction"] = False
    else:
        p = _wilcoxon_asymptotic(parts, zero_method, correction)
    out.update(
        statistic=min(parts["r_plus"], parts["r_minus"]),
        r_plus=parts["r_plus"],
        r_minus=parts["r_minus"],
        p=p,
        method=use,
    )
    return out


# ---------------------------------------------------------------- the paired analysis


def _bootstrap_dav_ci(
    a: np.ndarray, b: np.ndarray, sd_kind: str, confidence: float, n_boot: int, seed: int
) -> tuple[float, float] | None:
    rng = np.random.default_rng(seed)
    n = a.size
    idx = rng.integers(0, n, size=(n_boot, n))
    aa, bb = a[idx], b[idx]
    diff = (aa - bb).mean(axis=1)
    sa, sb = aa.std(axis=1, ddof=1), bb.std(axis=1, ddof=1)
    s_av = (sa + sb) / 2.0 if sd_kind == "mean" else np.sqrt((sa**2 + sb**2) / 2.0)
    ok = s_av > 0
    if ok.sum() < 0.5 * n_boot:
        return None
    vals = diff[ok] / s_av[ok]
    alpha = 1.0 - confidence
    lo, hi = np.quantile(vals, [alpha / 2.0, 1.0 - alpha / 2.0])
    return float(lo), float(hi)


def _sd_of_differences(diff: np.ndarray) -> float | None:
    n = int(diff.size)
    sd_d = float(diff.std(ddof=1)) if n >= 2 else None
    if sd_d is not None and sd_d <= _SD_RTOL * float(np.max(np.abs(diff))):
        # Differences equal up to float rounding (e.g. 0.3 - 0.1 vs 0.2): a t of 1e15 would be
        # an artefact, so this counts as zero variance.
        sd_d = 0.0
    return sd_d


def _t_and_p(mean_d: float, sd_d: float, n: int) -> tuple[float, float]:
    t = mean_d / (sd_d / math.sqrt(n))
    return t, float(min(1.0, 2.0 * stats.t.sf(abs(t), n - 1)))


def paired_t(
    a: Sequence[float | None] | np.ndarray, b: Sequence[float | None] | np.ndarray
) -> tuple[float | None, float | None]:
    """The two-sided paired t-test's (t, p) alone, exactly as :func:`paired_test` reports them
    (undefined pairs dropped, None where t is undefined).

    For callers that run many tests and read only t and p, such as the sensitivity grids:
    :func:`paired_test`'s effect-size intervals and power search (noncentral t inversions) cost
    tens of milliseconds a test, which made a results page take seconds.
    """
    a_raw, b_raw = list(a), list(b)
    if len(a_raw) != len(b_raw):
        raise ValueError(f"a and b must be paired: lengths {len(a_raw)} and {len(b_raw)}")
    kept = [(float(va), float(vb)) for va, vb in zip(a_raw, b_raw, strict=True)
            if not (_undefined(va) or _undefined(vb))]  # fmt: skip
    xa = np.array([x for x, _ in kept], dtype=np.float64)
    xb = np.array([y for _, y in kept], dtype=np.float64)
    diff = xa - xb
    n = int(diff.size)
    sd_d = _sd_of_differences(diff)
    if n < 2 or sd_d is None or sd_d == 0.0:
        return None, None
    t, p = _t_and_p(float(diff.mean()), sd_d, n)
    return _f(t), _f(p)


def paired_test(
    a: Sequence[float | None] | np.ndarray,
    b: Sequence[float | None] | np.ndarray,
    ids: Sequence[Hashable] | None = None,
    labels: tuple[str, str] = ("a", "b"),
    zero_method: ZeroMethod = "zsplit",
    alpha: float = 0.05,
    *,
    confidence: float = 0.95,
    wilcoxon_method: WilcoxonMethod = "auto",
    wilcoxon_correction: bool = False,
    exact_max_n: int = 50,
    d_av_sd: Literal["mean", "rms"] = "mean",
    d_av_ci: Literal["algina_keselman", "bootstrap"] = "algina_keselman",
    n_boot: int = 5000,
    boot_seed: int = 0,
    target_power: float = 0.8,
    max_n: int = 1_000_000,
) -> dict[str, Any]:
    """The complete paired comparison of ``a`` against ``b`` (d = a − b) as a JSON-able dict.

    Keys: ``labels``, ``direction``, ``n``, ``df``, ``dropped`` (id + reason),
    ``descriptives`` (per label and ``difference``), ``t_test``, ``shapiro``, ``wilcoxon``,
    ``effect_sizes`` (``d_z``, ``d_av``: value, CI, method, definition), ``power``,
    ``alpha``, ``significant`` (t-test p < alpha, or None) and ``notes``.
    """
    if zero_method not in ZERO_METHODS:
        raise ValueError(f"zero_method must be one of {ZERO_METHODS}, not {zero_method!r}")
    if d_av_sd not in ("mean", "rms"):
        raise ValueError(f"d_av_sd must be 'mean' or 'rms', not {d_av_sd!r}")
    if d_av_ci not in ("algina_keselman", "bootstrap"):
        raise ValueError(f"d_av_ci must be 'algina_keselman' or 'bootstrap', not {d_av_ci!r}")
    a_raw, b_raw = list(a), list(b)
    if len(a_raw) != len(b_raw):
        raise ValueError(f"a and b must be paired: lengths {len(a_raw)} and {len(b_raw)}")
    id_list: list[Hashable] = list(ids) if ids is not None else list(range(len(a_raw)))
    if len(id_list) != len(a_raw):
        raise ValueError(f"ids has {len(id_list)} entries for {len(a_raw)} pairs")
    la, lb = labels
    notes: list[str] = []
    dropped: list[dict[str, Any]] = []
    keep_a: list[float] = []
    keep_b: list[float] = []
    kept_ids: list[Hashable] = []
    for pid, va, vb in zip(id_list, a_raw, b_raw, strict=True):
        ua, ub = _undefined(va), _undefined(vb)
        if ua or ub:
            reason = (
                f"undefined in {la} and {lb}"
                if ua and ub
                else (f"undefined in {la}" if ua else f"undefined in {lb}")
            )
            dropped.append({"id": pid, "reason": reason})
            continue
        keep_a.append(float(va))
        keep_b.append(float(vb))
        kept_ids.append(pid)
    if dropped:
        notes.append(f"{len(dropped)} pair(s) dropped because a value was undefined")
    xa = np.array(keep_a, dtype=np.float64)
    xb = np.array(keep_b, dtype=np.float64)
    diff = xa - xb
    n = int(diff.size)
    df = n - 1 if n >= 1 else None

    result: dict[str, Any] = {
        "labels": {"a": la, "b": lb},
        "direction": f"{la} - {lb}",
        "n": n,
        "df": df if n >= 2 else None,
        "ids": kept_ids,
        "dropped": dropped,
        "descriptives": {la: describe(xa), lb: describe(xb), "difference": describe(diff)},
        "alpha": alpha,
        "confidence": confidence,
    }

    mean_d = float(diff.mean()) if n else None
    sd_d = _sd_of_differences(diff)
    sd_a = float(xa.std(ddof=1)) if n >= 2 else None
    sd_b = float(xb.std(ddof=1)) if n >= 2 else None

    # Paired t.
    t_res: dict[str, Any] = {"t": None, "df": None, "p": None, "alternative": "two-sided"}
    if n < 2:
        notes.append(f"n = {n} < 2: t-test, effect sizes and power are undefined")
    elif sd_d == 0.0:
        notes.append("all differences are equal (SD of differences = 0): t and d_z are undefined")
        t_res["df"] = n - 1
    else:
        assert sd_d is not None and mean_d is not None
        t, p = _t_and_p(mean_d, sd_d, n)
        t_res.update(t=t, df=n - 1, p=p)
    result["t_test"] = t_res
    result["significant"] = (t_res["p"] < alpha) if t_res["p"] is not None else None

    # Shapiro–Wilk on the differences.
    sh: dict[str, Any] = {"W": None, "p": None, "reason": None}
    if n < 3:
        sh["reason"] = f"n = {n} < 3"
    elif np.all(diff == diff[0]):
        sh["reason"] = "all differences are equal"
    else:
        w = stats.shapiro(diff)
        sh.update(W=_f(w.statistic), p=_f(w.pvalue))
    result["shapiro"] = sh

    result["wilcoxon"] = wilcoxon_signed_rank(
        diff, zero_method, wilcoxon_method, wilcoxon_correction, exact_max_n
    )
    if result["wilcoxon"]["reason"]:
        notes.append(f"Wilcoxon: {result['wilcoxon']['reason']}")

    # Effect sizes.
    dz: dict[str, Any] = {
        "value": None,
        "ci_low": None,
        "ci_high": None,
        "ci_level": confidence,
        "definition": "mean(a - b) / SD(a - b)",
        "ci_method": "noncentral t inversion (scipy.stats.nct), lambda / sqrt(n)",
    }
    dav: dict[str, Any] = {
        "value": None,
        "ci_low": None,
        "ci_high": None,
        "ci_level": confidence,
        "definition": (
            "mean(a - b) / ((SD(a) + SD(b)) / 2)"
            if d_av_sd == "mean"
            else "mean(a - b) / sqrt((SD(a)^2 + SD(b)^2) / 2)"
        ),
        "ci_method": (
            "Algina-Keselman (2003) approximation: noncentral t limits of the paired t, "
            "scaled by SD(a - b) / (sqrt(n) * s_av)"
            if d_av_ci == "algina_keselman"
            else f"percentile bootstrap over pairs ({n_boot} resamples, seed {boot_seed})"
        ),
    }
    if n >= 2 and sd_d is not None and sd_d > 0 and mean_d is not None:
        d_z = mean_d / sd_d
        dz["value"] = d_z
        ci = cohen_dz_ci(d_z, n, confidence)
        if ci is None:
            notes.append("d_z CI undefined: the noncentral t limits could not be computed")
        else:
            dz["ci_low"], dz["ci_high"] = ci
    if n >= 2 and sd_a is not None and sd_b is not None and mean_d is not None:
        s_av = (sd_a + sd_b) / 2.0 if d_av_sd == "mean" else math.sqrt((sd_a**2 + sd_b**2) / 2.0)
        if s_av == 0.0:
            notes.append(f"both {la} and {lb} have zero variance: d_av is undefined")
        else:
            dav["value"] = mean_d / s_av
            if d_av_ci == "algina_keselman":
                if sd_d is not None and sd_d > 0:
                    lim = noncentral_t_ci(mean_d / (sd_d / math.sqrt(n)), n - 1, confidence)
                    if lim is None:
                        notes.append(
                            "d_av CI undefined: the noncentral t limits could not be computed"
                        )
                    else:
                        scale = sd_d / (math.sqrt(n) * s_av)
                        dav["ci_low"], dav["ci_high"] = lim[0] * scale, lim[1] * scale
                else:
                    notes.append("d_av CI undefined: the SD of the differences is 0")
            else:
                ci = _bootstrap_dav_ci(xa, xb, d_av_sd, confidence, n_boot, boot_seed)
                if ci is None:
                    notes.append("d_av bootstrap CI undefined: most resamples had s_av = 0")
                else:
                    dav["ci_low"], dav["ci_high"] = ci
    result["effect_sizes"] = {"d_z": dz, "d_av": dav}

    pw: dict[str, Any] = {
        "target_power": target_power,
        "alpha": alpha,
        "effect_size": "d_z (observed)",
        "test": "two-sided paired t, exact power via noncentral t",
        "n_required": None,
        "achieved_power": None,
    }
    if dz["value"] is None:
        pass
    elif dz["value"] == 0.0:
        notes.append("observed d_z = 0: no sample size reaches the target power")
    else:
        n_req = n_for_power(dz["value"], target_power, alpha, max_n)
        if n_req is None:
            notes.append(f"no n <= {max_n} reaches power {target_power} at d_z = {dz['value']}")
        else:
            pw["n_required"] = n_req
            pw["achieved_power"] = paired_t_power(abs(dz["value"]), n_req, alpha)
    result["power"] = pw
    result["notes"] = notes
    cleaned: dict[str, Any] = _clean(result)
    return cleaned


def _clean(obj: Any) -> Any:
    """numpy scalars -> Python; non-finite floats -> None (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return _f(obj)
    return obj
