"""Imitation error of BC policies on test demonstrations, and the paired comparison of models.

This is the one evaluation pipeline: the product (app.services.bc_jobs: stored models scored on
the Wizard-of-Oz runs, the reproduction, leave-one-participant-out) and the tests run the same
functions, :func:`evaluate_policies` and the steps it is made of.

FRAMEWORK.md "Evaluation study": e_imit = (1/T) Σ_t ‖π_BC(s_t^e) − a_t^e‖ on each WoZ test
demonstration ξ^e, with ‖·‖ the Euclidean norm over the task's joints (radians) and π_BC the
executed output, the mean μ. The states s_t^e are built exactly as for training (same window and
padding, read from the model's metadata), and a_t^e = joints[t + label_offset] with the model's
own label offset unless one is given: a model trained to predict the joints one step later is
scored against them, and T is then one step shorter than the episode. Models evaluated together
must use the same pairing, which :func:`common_label_offset` checks: the errors of a model scored
against the next step's joints and of one scored against the current ones measure different
things, and comparing them would credit one model with the other's labels.

Errors are aggregated per participant (mean over that participant's test episodes; the
published evaluation has one WoZ episode per participant) and compared with the project's paired
test (:func:`app.domain.stats.paired_test`) over the participants both models were scored on.
Episodes can be left out by flag (``exclude_flags``): evaluation subject 1's WoZ pose track is
frozen (DATA-FORMAT.md §6), so its error is computed on a constant input; the analyses report the
comparison with and without it.

A participant is named by ``participant(episode)``: the published subject number by default
(``PublishedEpisode.subject``); the product passes its own label (``LoadedEpisode.label``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeAlias, TypeVar

import numpy as np

from app.bc.dataset import episode_pairs
from app.bc.policy import LoadedPolicy
from app.domain import stats

Participant: TypeAlias = int | str
ParticipantOf: TypeAlias = Callable[[Any], Participant]
FlagsOf: TypeAlias = Callable[[Any], Iterable[str]]
# A table keyed by one kind of participant name (Mapping is invariant in its key type).
Key = TypeVar("Key", bound=Participant)


def episode_subject(episode: Any) -> Participant:
    """The default participant key: the episode's ``subject`` (PublishedEpisode has it)."""
    return int(episode.subject)


def episode_flags(episode: Any) -> tuple[str, ...]:
    """The default flags: the episode's ``flags``, or its stored info's (LoadedEpisode)."""
    flags = getattr(episode, "flags", None)
    if flags is None:
        info = getattr(episode, "info", None)
        flags = getattr(info, "flags", None) or ()
    return tuple(str(f) for f in flags)


def participant_order(key: Participant) -> tuple[int, int, str]:
    """Numbers in numeric order, names by length then text ("subject_2" before "subject_10")."""
    if isinstance(key, int):
        return (0, key, "")
    return (1, len(key), key)


@dataclass(frozen=True)
class EpisodeError:
    subject: Participant
    error: float  # e_imit, radians
    steps: int  # T used in the mean
    flags: tuple[str, ...]


@dataclass(frozen=True)
class PairedTest:
    """The headline numbers of :func:`app.domain.stats.paired_test`, with its full report."""

    n: int
    mean_a: float | None
    mean_b: float | None
    sd_a: float | None
    sd_b: float | None
    mean_diff: float | None  # mean of a − b
    sd_diff: float | None
    t: float | None
    df: int | None
    p: float | None
    d_z: float | None
    full: dict[str, Any]

    @classmethod
    def from_report(cls, full: dict[str, Any]) -> PairedTest:
        la, lb = full["labels"]["a"], full["labels"]["b"]
        desc = full["descriptives"]
        tt = full.get("t_test") or {}
        return cls(
            n=int(full["n"]),
            mean_a=desc[la]["mean"],
            mean_b=desc[lb]["mean"],
            sd_a=desc[la]["sd"],
            sd_b=desc[lb]["sd"],
            mean_diff=desc["difference"]["mean"],
            sd_diff=desc["difference"]["sd"],
            t=tt.get("t"),
            df=full.get("df"),
            p=tt.get("p"),
            d_z=(full.get("effect_sizes") or {}).get("d_z", {}).get("value"),
            full=full,
        )

    def to_dict(self) -> dict[str, Any]:
        """What the product stores with an evaluation: t, df, p, d_z, n and the full report."""
        return {"t": self.t, "df": self.df, "p": self.p, "d_z": self.d_z, "n": self.n,
                "full": self.full}  # fmt: skip


@dataclass(frozen=True)
class Comparison:
    subjects: Sequence[Participant]  # a list
    errors_a: np.ndarray  # per-participant e_imit of model a, in the order of subjects
    errors_b: np.ndarray
    test: PairedTest
    excluded_flags: tuple[str, ...]


@dataclass(frozen=True)
class Evaluation:
    """Several models scored on the same test episodes with the same labels."""

    label_offset: int
    errors: list[list[EpisodeError]]  # per model, per episode
    per_model: list[dict[Participant, float]]  # per model: mean e_imit per participant
    comparison: Comparison | None  # the paired test when exactly two models were scored
    excluded_flags: tuple[str, ...]


def model_label_offset(policy: LoadedPolicy, label_offset: int | None = None) -> int:
    """``label_offset`` when given, else the offset the model was trained with."""
    if label_offset is not None:
        return int(label_offset)
    return int(policy.metadata.get("label_offset", 0))


def common_label_offset(policies: Sequence[LoadedPolicy], label_offset: int | None = None) -> int:
    """The label offset every one of ``policies`` is scored with; they must agree."""
    if not policies:
        raise ValueError("no models to evaluate")
    offsets = [model_label_offset(p, label_offset) for p in policies]
    if len(set(offsets)) > 1:
        raise ValueError(
            "the models pair states with different labels (label_offset "
            + " vs ".join(str(o) for o in offsets)
            + "); pass label_offset to score them against the same joints"
        )
    return offsets[0]


def episode_imitation_error(
    policy: LoadedPolicy,
    arrays: Mapping[str, np.ndarray],
    label_offset: int | None = None,
) -> tuple[float, int]:
    """e_imit of one episode and the number of steps T it averages over."""
    states, actions, _ = episode_pairs(
        arrays,
        window=policy.window,
        label_offset=model_label_offset(policy, label_offset),
        pad=policy.pad,
    )
    mu, _ = policy.act_batch(states)
    return float(np.linalg.norm(mu - actions, axis=1).mean()), int(len(actions))


def imitation_errors(
    policy: LoadedPolicy,
    episodes: Iterable[Any],
    label_offset: int | None = None,
    participant: ParticipantOf = episode_subject,
    flags: FlagsOf = episode_flags,
) -> list[EpisodeError]:
    out = []
    for ep in episodes:
        e, t = episode_imitation_error(policy, ep.arrays, label_offset)
        out.append(EpisodeError(participant(ep), e, t, tuple(flags(ep))))
    return out


def per_participant(
    errors: Iterable[EpisodeError], exclude_flags: Sequence[str] = ()
) -> dict[Participant, float]:
    """Mean e_imit per participant, over episodes carrying none of ``exclude_flags``."""
    by: dict[Participant, list[float]] = {}
    for e in errors:
        if any(f in exclude_flags for f in e.flags):
            continue
        by.setdefault(e.subject, []).append(e.error)
    return {s: float(np.mean(by[s])) for s in sorted(by, key=participant_order)}


def summarise(per: Mapping[Key, float]) -> dict[str, Any]:
    """Mean and SD (n − 1) over participants of one model's per-participant e_imit."""
    v = np.asarray(list(per.values()), dtype=np.float64)
    return {
        "e_imit_mean": float(v.mean()) if len(v) else None,
        "e_imit_sd": float(v.std(ddof=1)) if len(v) > 1 else None,
        "per_participant": dict(per),
    }


def paired_test(
    a: Sequence[float] | np.ndarray,
    b: Sequence[float] | np.ndarray,
    ids: Sequence[Participant] | None = None,
    labels: tuple[str, str] = ("a", "b"),
) -> PairedTest:
    """The project's paired test of a against b (d = a − b): t, df, p (two-sided), d_z."""
    x = np.asarray(a, dtype=np.float64)
    y = np.asarray(b, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1 or len(x) < 2:
        raise ValueError("paired_test needs two 1-D arrays of the same length >= 2")
    return PairedTest.from_report(stats.paired_test(x.tolist(), y.tolist(), ids=ids, labels=labels))


def compare_errors(
    per_a: Mapping[Key, float],
    per_b: Mapping[Key, float],
    labels: tuple[str, str] = ("a", "b"),
    exclude_flags: Sequence[str] = (),
) -> Comparison:
    """The paired test of two per-participant error tables over the participants in both."""
    subjects = sorted(set(per_a) & set(per_b), key=participant_order)
    ea = np.array([per_a[s] for s in subjects], dtype=np.float64)
    eb = np.array([per_b[s] for s in subjects], dtype=np.float64)
    return Comparison(subjects, ea, eb, paired_test(ea, eb, subjects, labels), tuple(exclude_flags))


def evaluate_policies(
    policies: Sequence[LoadedPolicy],
    episodes: Sequence[Any],
    exclude_flags: Sequence[str] = (),
    label_offset: int | None = None,
    participant: ParticipantOf = episode_subject,
    flags: FlagsOf = episode_flags,
    labels: tuple[str, str] = ("a", "b"),
) -> Evaluation:
    """Score every model on the same episodes against the same labels; two are also compared."""
    offset = common_label_offset(policies, label_offset)
    errors = [imitation_errors(p, episodes, offset, participant, flags) for p in policies]
    tables = [per_participant(e, exclude_flags) for e in errors]
    comparison = (
        compare_errors(tables[0], tables[1], labels, exclude_flags) if len(tables) == 2 else None
    )
    return Evaluation(offset, errors, tables, comparison, tuple(exclude_flags))


def compare_models(
    policy_a: LoadedPolicy,
    policy_b: LoadedPolicy,
    episodes: Sequence[Any],
    exclude_flags: Sequence[str] = (),
    label_offset: int | None = None,
    participant: ParticipantOf = episode_subject,
    labels: tuple[str, str] = ("a", "b"),
) -> Comparison:
    """Per-participant e_imit of two models on the same test episodes, and their paired test."""
    ev = evaluate_policies(
        [policy_a, policy_b], episodes, exclude_flags, label_offset, participant, labels=labels
    )
    assert ev.comparison is not None  # two models are always compared
    return ev.comparison
