"""What a task plugin declares: its state and action layout, timing and candidate HBFs/RBFs.

A task is plain data plus pure functions. Each feature's ``compute`` takes one episode's arrays
(the names of ``PublishedEpisode.arrays``: observation, human_hand, joints, robot_hand,
robot_ori) and the task's parameter object, and returns a :class:`FeatureValue` that is either a
number with its unit or ``None`` with the reason.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

Arrays = Mapping[str, np.ndarray]


@dataclass(frozen=True)
class FeatureValue:
    """One feature of one episode.

    ``reason`` is None for a clean value; it says why when ``value`` is None, and what the
    value is when it is only a bound (``bound`` = "lower" | "upper", e.g. a delay whose start
    happened before the recording began).
    """

    value: float | None
    unit: str
    reason: str | None = None
    bound: str | None = None
    # A velocity measured over only the observed part of its phase: "start" (the phase began
    # before the recording), "end" (it ended after) or "both". The value is kept, flagged.
    censored: str | None = None

    @property
    def status(self) -> str:
        """ok | censored | bound | undefined: how far the recording supports the value."""
        if self.value is None:
            return "undefined"
        if self.bound:
            return "bound"
        return "censored" if self.censored else "ok"

    @property
    def defined(self) -> bool:
        return self.value is not None

    def to_dict(self) -> dict[str, Any]:
        return {
            "value": self.value,
            "unit": self.unit,
            "reason": self.reason,
            "bound": self.bound,
            "censored": self.censored,
            "status": self.status,
        }


@dataclass(frozen=True)
class FeatureDef:
    """A candidate HBF or RBF of a task."""

    id: str  # "HBF-1", "RBF-3", ...
    kind: str  # "HBF" | "RBF"
    name: str
    definition: str
    unit: str
    compute: Callable[[Arrays, Any], FeatureValue] = field(repr=False, compare=False)
    # RBFs: the sign of (diversion - normal) the diversion is designed to produce:
    # +1 higher, -1 lower, 0 not fixed by the design (the check then only reports what happened).
    expected_direction: int = 0
    # How the published deployment produced the diversion (DATA-FORMAT.md §4); the controller's
    # own transforms are described in app.domain.diversion.
    diversion: str = ""
    guidance: str = ""  # HBFs: the instruction given in the guided trial for this feature

    def __post_init__(self) -> None:
        if self.kind not in ("HBF", "RBF"):
            raise ValueError(f"{self.id}: kind must be HBF or RBF, not {self.kind!r}")
        if self.expected_direction not in (-1, 0, 1):
            raise ValueError(f"{self.id}: expected_direction must be -1, 0 or +1")

    def describe(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "kind": self.kind,
            "name": self.name,
            "definition": self.definition,
            "unit": self.unit,
            "expected_direction": self.expected_direction,
            "diversion": self.diversion,
            "guidance": self.guidance,
        }


@dataclass(frozen=True)
class JointSpec:
    name: str
    lower: float  # rad
    upper: float  # rad
    max_velocity: float | None = None  # rad/s

    def __post_init__(self) -> None:
        if not self.lower < self.upper:
            raise ValueError(f"{self.name}: lower limit must be below the upper limit")


@dataclass(frozen=True)
class Task:
    """A human-centred interactive task: layout, timing, features and their parameters."""

    name: str
    title: str
    observation_columns: tuple[str, ...]  # one pose P_t
    window: int  # w: poses stacked into the state s_t
    joints: tuple[JointSpec, ...]  # the action a_t, in recorded order
    steps: int  # T
    step_period: float  # s per step, nominal
    hbfs: tuple[FeatureDef, ...]
    rbfs: tuple[FeatureDef, ...]
    default_params: Any = None  # the parameter object every feature's compute accepts
    description: str = ""
    sources: tuple[str, ...] = ()  # where the layout and limits come from

    def __post_init__(self) -> None:
        ids = [f.id for f in self.hbfs + self.rbfs]
        if len(set(ids)) != len(ids):
            raise ValueError(f"task {self.name}: duplicate feature ids {ids}")
        for f in self.hbfs:
            if f.kind != "HBF":
                raise ValueError(f"task {self.name}: {f.id} listed as an HBF")
        for f in self.rbfs:
            if f.kind != "RBF":
                raise ValueError(f"task {self.name}: {f.id} listed as an RBF")

    @property
    def state_dim(self) -> int:
        return self.window * len(self.observation_columns)

    @property
    def action_dim(self) -> int:
        return len(self.joints)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    def feature(self, feature_id: str) -> FeatureDef:
        for f in self.hbfs + self.rbfs:
            if f.id == feature_id:
                return f
        raise KeyError(f"task {self.name} has no feature {feature_id!r}")

    def guidance(self, hbf_id: str) -> str:
        return self.feature(hbf_id).guidance

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "title": self.title,
            "description": self.description,
            "observation_columns": list(self.observation_columns),
            "window": self.window,
            "state_dim": self.state_dim,
            "joints": [
                {"name": j.name, "lower": j.lower, "upper": j.upper, "max_velocity": j.max_velocity}
                for j in self.joints
            ],
            "steps": self.steps,
            "step_period": self.step_period,
            "hbfs": [f.describe() for f in self.hbfs],
            "rbfs": [f.describe() for f in self.rbfs],
            "sources": list(self.sources),
        }
