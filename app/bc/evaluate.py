"""Imitation error of BC policies on test demonstrations, and the paired comparison of two models.

FRAMEWORK.md "Evaluation study": e_imit = (1/T) Σ_t ‖π_BC(s_t^e) − a_t^e‖ on each WoZ test
demonstration ξ^e, with ‖·‖ the Euclidean norm over the 6 joints (radians) and π_BC the executed
output, the mean μ. The states s_t^e are built exactly as for training (same window and padding,
read from the model's metadata), and a_t^e = joints[t + label_offset] with the model's own label
offset unless one is given: a model trained to predict the joints one step later is scored
against them, and T is then 59 rather than 60. Both models of a comparison must use the same
pairing, which :func:`compare_models` checks.

Errors are aggregated per participant (mean over that participant's test episodes; the
published evaluation has one WoZ episode per participant) and compared with a paired t-test
over participants. Episodes can be left out by flag (``exclude_flags``): evaluation subject 1's
WoZ pose track is frozen (DATA-FORMAT.md §6), so its error is computed on a constant input; the
analyses report the comparison with and without it.

:func:`paired_test` is a small stand-in to be swapped for the project's statistics module:
t, df and p from ``scipy.stats.ttest_rel`` (two-sided) and Cohen's d_z = mean(diff) / SD(diff)
with the n − 1 SD, diff = a − b.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy import stats

from app.bc.dataset import episode_pairs
from app.bc.policy import LoadedPolicy


class EvalEpisode(Protocol):
    """What evaluation needs of an episode (PublishedEpisode has it)."""

    subject: int
    arrays: Mapping[str, np.ndarray]
    flags: list[str]


@dataclass(frozen=True)
class EpisodeError:
    subject: int
    error: float  # e_imit, radians
    steps: int  # T used in the mean
    flags: tuple[str, ...]


@dataclass(frozen=True)
class PairedTest:
    n: int
    mean_a: float
    mean_b: float
    sd_a: float
    sd_b: float
    mean_diff: float  # mean of a − b
    sd_diff: float
    t: float
    df: int
    p: float
    d_z: float


@dataclass(frozen=True)
class Comparison:
    subjects: list[int]
    errors_a: np.ndarray  # per-participant e_imit of model a, in the order of subjects
    errors_b: np.ndarray
    test: PairedTest
    excluded_flags: tuple[str, ...]


def _label_offset(policy: LoadedPolicy, label_offset: int | None) -> int:
    if label_offset is not None:
        return int(label_offset)
    return int(policy.metadata.get("label_offset", 0))


def episode_imitation_error(
    policy: LoadedPolicy,
    arrays: Mapping[str, np.ndarray],
    label_offset: int | None = None,
) -> tuple[float, int]:
    """e_imit of one episode and the number of steps T it averages over."""
    states, actions, _ = episode_pairs(
        arrays,
        window=policy.window,
        label_offset=_label_offset(policy, label_offset),
        pad=policy.pad,
    )
    mu, _ = policy.act_batch(states)
    return float(np.linalg.norm(mu - actions, axis=1).mean()), int(len(actions))


def imitation_errors(
    policy: LoadedPolicy,
    episodes: Iterable[EvalEpisode],
    label_offset: int | None = None,
) -> list[EpisodeError]:
    out = []
    for ep in episodes:
        e, t = episode_imitation_error(policy, ep.arrays, label_offset)
        out.append(EpisodeError(int(ep.subject), e, t, tuple(ep.flags)))
    return out


def per_participant(
    errors: Iterable[EpisodeError], exclude_flags: Sequence[str] = ()
) -> dict[int, float]:
    """Mean e_imit per participant, over episodes carrying none of ``exclude_flags``."""
    by: dict[int, list[float]] = {}
    for e in errors:
        if any(f in exclude_flags for f in e.flags):
            continue
        by.setdefault(e.subject, []).append(e.error)
    return {s: float(np.mean(v)) for s, v in sorted(by.items())}


def paired_test(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> PairedTest:
    x = np.asarray(a, dtype=np.float64)
    y = np.asarray(b, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1 or len(x) < 2:
        raise ValueError("paired_test needs two 1-D arrays of the same length >= 2")
    diff = x - y
    res = stats.ttest_rel(x, y)
    sd_diff = float(np.std(diff, ddof=1))
    return PairedTest(
        n=len(x),
        mean_a=float(x.mean()),
        mean_b=float(y.mean()),
        sd_a=float(np.std(x, ddof=1)),
        sd_b=float(np.std(y, ddof=1)),
        mean_diff=float(diff.mean()),
        sd_diff=sd_diff,
        t=float(res.statistic),
        df=len(x) - 1,
        p=float(res.pvalue),
        d_z=float(diff.mean() / sd_diff) if sd_diff > 0 else float("nan"),
    )


def compare_models(
    policy_a: LoadedPolicy,
    policy_b: LoadedPolicy,
    episodes: Sequence[EvalEpisode],
    exclude_flags: Sequence[str] = (),
    label_offset: int | None = None,
) -> Comparison:
    """Per-participant e_imit of two models on the same test episodes, and their paired test."""
    off_a, off_b = _label_offset(policy_a, label_offset), _label_offset(policy_b, label_offset)
    if off_a != off_b:
        raise ValueError(
            f"the models pair states with different labels (label_offset {off_a} vs {off_b}); "
            "pass label_offset to score both against the same joints"
        )
    pa = per_participant(imitation_errors(policy_a, episodes, off_a), exclude_flags)
    pb = per_participant(imitation_errors(policy_b, episodes, off_b), exclude_flags)
    subjects = sorted(set(pa) & set(pb))
    ea = np.array([pa[s] for s in subjects])
    eb = np.array([pb[s] for s in subjects])
    return Comparison(subjects, ea, eb, paired_test(ea, eb), tuple(exclude_flags))
