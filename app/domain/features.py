"""HBF/RBF extraction for any registered task, normalisation, and the manipulation check.

* :func:`compute_hbfs` / :func:`compute_rbfs` run a task's candidate features on one episode.
* :func:`normalise` rescales the raw values of the compared episodes; the method travels with
  the output, raw values stay available from the FeatureValues.
* :func:`manipulation_check` asks, per RBF, whether the diversion run of the robot-factor
  experiment moved the RBF the way the diversion is designed to (FRAMEWORK.md Module 2): n
  subjects with both values defined, the fraction whose change (diversion - normal) has the
  expected sign, the median change, and the subjects left out and why. It is descriptive, not a
  test: the paired t-test of the Likert scores lives in the statistics module.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.domain.segmentation import segment
from app.domain.tasks import get_task
from app.domain.tasks.base import Arrays, FeatureValue, Task

__all__ = [
    "DiversionPair",
    "FeatureValue",
    "compute_features",
    "compute_hbfs",
    "compute_rbfs",
    "diversion_pairs",
    "manipulation_check",
    "normalise",
    "segment",
]


def _params(task: Task, params: Any) -> Any:
    return task.default_params if params is None else params


def compute_features(
    task: Task | str, arrays: Arrays, ids: Iterable[str], params: Any = None
) -> dict[str, FeatureValue]:
    t = get_task(task)
    p = _params(t, params)
    return {fid: t.feature(fid).compute(arrays, p) for fid in ids}


def compute_hbfs(task: Task | str, arrays: Arrays, params: Any = None) -> dict[str, FeatureValue]:
    """Every candidate HBF of ``task`` on one demonstration."""
    t = get_task(task)
    return compute_features(t, arrays, [f.id for f in t.hbfs], params)


def compute_rbfs(task: Task | str, arrays: Arrays, params: Any = None) -> dict[str, FeatureValue]:
    """Every candidate RBF of ``task`` on one episode."""
    t = get_task(task)
    return compute_features(t, arrays, [f.id for f in t.rbfs], params)


def normalise(values: Sequence[float | None], method: str = "minmax") -> dict[str, Any]:
    """Rescale the defined values over the compared episodes; None stays None.

    "minmax" maps to [0, 1]; "zscore" subtracts the mean and divides by the sample SD (ddof=1);
    "none" returns the values as they are. A constant set maps to 0.0 (there is no spread to
    scale by), and the output says so.
    """
    if method not in ("minmax", "zscore", "none"):
        raise ValueError(f"method must be minmax, zscore or none: {method!r}")
    defined = np.array([v for v in values if v is not None], dtype=np.float64)
    out: dict[str, Any] = {"method": method, "center": 0.0, "scale": 1.0, "note": None}
    if method != "none" and len(defined) > 0:
        if method == "minmax":
            center, scale = float(defined.min()), float(defined.max() - defined.min())
        else:
            center = float(defined.mean())
            scale = float(defined.std(ddof=1)) if len(defined) > 1 else 0.0
        if scale == 0.0:
            out["note"] = "no spread among the defined values: all mapped to 0.0"
        out["center"], out["scale"] = center, scale
    c, s = out["center"], out["scale"]
    out["values"] = [
        None if v is None else (float(v) if method == "none" else (0.0 if s == 0 else (v - c) / s))
        for v in values
    ]
    return out


@dataclass(frozen=True)
class DiversionPair:
    """One subject's two runs of one RBF trial."""

    subject: int
    rbf: str  # "RBF-k"
    normal: Arrays
    diversion: Arrays


def diversion_pairs(episodes: Iterable[Any]) -> list[DiversionPair]:
    """Pair normal and diversion runs by (subject, RBF) from episodes whose ``condition`` is
    "normal:RBF-k" / "diversion:RBF-k" (e.g. ``PublishedEpisode``); other episodes are ignored."""
    runs: dict[tuple[int, str], dict[str, Arrays]] = {}
    for ep in episodes:
        mode, _, rbf = str(ep.condition).partition(":")
        if mode in ("normal", "diversion") and rbf:
            slot = runs.setdefault((int(ep.subject), rbf), {})
            if mode in slot:
                raise ValueError(f"subject {ep.subject}, {rbf}: two {mode} runs")
            slot[mode] = ep.arrays
    return [
        DiversionPair(subject, rbf, modes["normal"], modes["diversion"])
        for (subject, rbf), modes in sorted(runs.items())
        if "normal" in modes and "diversion" in modes
    ]


def manipulation_check(
    pairs: Iterable[DiversionPair], task: Task | str = "fistbump", params: Any = None
) -> dict[str, Any]:
    """Per RBF: did the diversion move the RBF in the direction it is designed to?"""
    t = get_task(task)
    p = _params(t, params)
    by_rbf: dict[str, list[DiversionPair]] = {}
    for pair in pairs:
        by_rbf.setdefault(pair.rbf, []).append(pair)
    report: dict[str, Any] = {}
    for rbf_id in sorted(by_rbf):
        feature = t.feature(rbf_id)
        subjects, undefined = [], []
        for pair in sorted(by_rbf[rbf_id], key=lambda q: q.subject):
            nor, div = feature.compute(pair.normal, p), feature.compute(pair.diversion, p)
            row = {"subject": pair.subject, "normal": nor.to_dict(), "diversion": div.to_dict()}
            if nor.value is None or div.value is None:
                why = "; ".join(
                    f"{mode}: {fv.reason}" for mode, fv in (("normal", nor), ("diversion", div))
                    if fv.value is None
                )  # fmt: skip
                undefined.append({"subject": pair.subject, "reason": why})
            else:
                row["change"] = div.value - nor.value
                subjects.append(row)
        changes = np.array([r["change"] for r in subjects], dtype=np.float64)
        n = len(changes)
        direction = feature.expected_direction
        report[rbf_id] = {
            "name": feature.name,
            "unit": feature.unit,
            "expected_direction": direction,
            "n": n,
            "fraction_expected": (
                float(np.mean(np.sign(changes) == direction)) if n and direction else None
            ),
            "fraction_higher": float(np.mean(changes > 0)) if n else None,
            "fraction_lower": float(np.mean(changes < 0)) if n else None,
            "median_change": float(np.median(changes)) if n else None,
            "subjects": subjects,
            "undefined": undefined,
        }
    report["params"] = p.to_dict() if hasattr(p, "to_dict") else repr(p)
    return report


def hbf_table(
    task: Task | str, demonstrations: Iterable[Arrays], params: Any = None
) -> list[Mapping[str, FeatureValue]]:
    """The HBFs of many demonstrations, in order (input for the Laplacian Score)."""
    return [compute_hbfs(task, arrays, params) for arrays in demonstrations]
