"""Study configuration and section conditions: validated, pure."""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from app.domain.tasks import FISTBUMP

StudyKind = Literal["hbf_collection", "rbf_interpretation", "evaluation"]

_CONDITION = re.compile(
    r"^(natural|guided|guided:HBF-\d+|normal:RBF-\d+|diversion:RBF-\d+|wizard_of_oz|natural_bc|guided_bc)$"
)
CONDITIONS_BY_KIND: dict[str, tuple[str, ...]] = {
    "hbf_collection": ("natural", "guided"),
    "rbf_interpretation": ("normal", "diversion"),
    "evaluation": ("wizard_of_oz", "natural_bc", "guided_bc"),
}

# What the tablet asks after a rated trial, unless the study says otherwise (the fist bump's
# wording, as every study before revision 0011 asked it).
DEFAULT_RATING_QUESTION = "How well did the robot perform the fist bump?"
# One label per point of the 1..5 Likert scale the ratings are stored on.
RATING_SCALE = (1, 5)
DEFAULT_RATING_ANCHORS = ("very poor", "poor", "fair", "good", "excellent")
# Consent recorded under a study without its own consent text: the lab's paper form, as before
# the text was part of the design.
PAPER_CONSENT_VERSION = "v1"


# The diversion ratios a study may choose: the range in which every fist-bump RBF's diversion
# (app.domain.diversion) realises the ratio it is asked for. Measured on the published
# Wizard-of-Oz and normal runs (105 streams of 60 steps), each transform replayed at a range of
# r_div and the RBF measured on both streams:
# * Below 0.2 the diversion mostly does nothing. RBF-1 and RBF-6 shift the robot's reach or
#   withdrawal by whole control steps, round(r_div · |φ_nor|), and the published |φ_nor| are
#   1-4 steps (median 1 for RBF-1, 3 for RBF-6): at r_div = 0.1 the shift is zero in 98% (RBF-1)
#   and 84% (RBF-6) of the episodes, so the "diversion" run is the normal run.
# * Above 0.8 the diversion stops being the one the study states. RBF-2 replays the reach at
#   rate 1 − r_div: the slowed reach does not end within the episode (its speed is undefined
#   there) in 4 of 105 streams at 0.75, 12 at 0.8 and 48 at 0.9, where the measured ratio falls
#   to 0.83 (0.75 and 0.8 realise 0.750 and 0.799); at 1 the reach would stop and the transform
#   refuses to run. RBF-4 scales the hip motion by 1 − r_div: 1
#   removes it, more reverses it (r_div = 1.5 realises 0.5). RBF-3 and RBF-5 are bounded by the
#   joint limits only, and realise every ratio of the range.
# The published design, 0.5, lies in the middle. A study stored before the range existed loads
# with its own value (validation context STORED) and must be brought into it when edited.
R_DIV_MIN = 0.2
R_DIV_MAX = 0.8
# model_validate(..., context=STORED): a configuration read back from the database, not input.
STORED: dict[str, bool] = {"stored": True}


def r_div_problem(value: float) -> str | None:
    """Why ``value`` is not a usable diversion ratio, in words; None when it is."""
    if R_DIV_MIN <= value <= R_DIV_MAX:
        return None
    return (
        f"the diversion ratio r_div must be between {R_DIV_MIN:g} and {R_DIV_MAX:g}, not "
        f"{value:g}: below {R_DIV_MIN:g} the reach and withdrawal delays (RBF-1, RBF-6) round "
        f"to no delay at all in most episodes; above {R_DIV_MAX:g} the slowed reach (RBF-2) no "
        "longer ends within an episode and the scaled hip motion (RBF-4) vanishes or reverses"
    )


class StudyConfig(BaseModel):
    """What a study fixes before its first session. Stored as JSON on the study row."""

    model_config = ConfigDict(extra="forbid")

    # The defaults are the built-in task's own declaration (app.domain.tasks.fistbump).
    task: str = FISTBUMP.name
    candidate_hbfs: list[str] = Field(default_factory=lambda: [f.id for f in FISTBUMP.hbfs])
    candidate_rbfs: list[str] = Field(default_factory=lambda: [f.id for f in FISTBUMP.rbfs])
    r_div: float = Field(
        0.5,
        gt=0,
        le=10,
        description=(
            "diversion ratio r_div = |φ_nor − φ_div| / |φ_nor| of the RBF interpretation's "
            f"diversion runs, from {R_DIV_MIN:g} to {R_DIV_MAX:g} (the range in which every "
            "RBF's diversion realises it); the published design uses 0.5"
        ),
        json_schema_extra={"minimum": R_DIV_MIN, "maximum": R_DIV_MAX},
    )
    steps: int = Field(FISTBUMP.steps, ge=2, le=10000, description="T, steps per episode")
    window: int = Field(FISTBUMP.window, ge=1, le=1000, description="w, pose steps in a BC state")
    step_period: float = Field(
        FISTBUMP.step_period, gt=0, le=10, description="seconds per step (nominal)"
    )
    master_seed: int = Field(0, ge=0, description="seeds every counterbalanced order")
    order_design: Literal["random", "latin", "williams", "published"] = "williams"
    # Order lists as published (one row per planned participant), when imported.
    published_orders: dict[str, list[list[int]]] = Field(default_factory=dict)
    notes: list[str] = Field(default_factory=list)
    # Evaluation studies: the BC model id behind each policy section ("natural", "guided").
    models: dict[str, int] = Field(default_factory=dict)
    natural_trials: int = Field(1, ge=1, le=20, description="natural trials per participant")
    # End-of-session questionnaire blocks on the tablet (app.domain.questionnaires.BLOCKS).
    questionnaires: list[str] = Field(default_factory=list)
    evaluation_trials: int = Field(
        1, ge=1, le=20, description="trials per evaluation section (each rated)"
    )
    # What the participant is shown: the consent text the experimenter reads out and records
    # consent to (empty: the lab's paper form), the rating question and its scale's anchors.
    consent_text: str = Field("", max_length=10000)
    rating_question: str = Field(DEFAULT_RATING_QUESTION, min_length=1, max_length=300)
    rating_anchors: list[str] = Field(default_factory=lambda: list(DEFAULT_RATING_ANCHORS))

    @field_validator("r_div")
    @classmethod
    def _r_div(cls, v: float, info: ValidationInfo) -> float:
        # The field's bounds (0, 10] are what may be stored; a new design must lie in the
        # range the diversions realise. A stored one outside it still loads (R_DIV_MIN).
        if not (info.context or {}).get("stored") and (why := r_div_problem(v)) is not None:
            raise ValueError(why)
        return v

    @field_validator("consent_text")
    @classmethod
    def _consent(cls, v: str) -> str:
        # A browser's textarea sends CRLF: the same text must give the same version.
        return v.replace("\r\n", "\n").replace("\r", "\n").strip()

    @field_validator("rating_question")
    @classmethod
    def _question(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("the rating question is empty")
        return v.strip()

    @field_validator("rating_anchors")
    @classmethod
    def _anchors(cls, v: list[str]) -> list[str]:
        lo, hi = RATING_SCALE
        if len(v) != hi - lo + 1:
            raise ValueError(
                f"give one label per point of the {lo}..{hi} scale: {hi - lo + 1}, not {len(v)}"
            )
        out = [a.strip() for a in v]
        for point, a in enumerate(out, start=lo):
            if not a:
                raise ValueError(f"the label of point {point} is empty")
            if len(a) > 40:
                raise ValueError(f"the label of point {point} is longer than 40 characters")
        return out

    def anchors_by_value(self) -> dict[int, str]:
        return dict(enumerate(self.rating_anchors, start=RATING_SCALE[0]))

    def consent_version(self) -> str:
        """The version of the consent text a session records consent to: a changed text is a
        new version (its digest), no text the paper form's version."""
        text = self.consent_text.strip()
        if not text:
            return PAPER_CONSENT_VERSION
        return "text-" + hashlib.sha256(text.encode()).hexdigest()[:12]

    @field_validator("questionnaires")
    @classmethod
    def _blocks(cls, v: list[str]) -> list[str]:
        from app.domain.questionnaires import get_block

        for b in v:
            get_block(b)
        return v

    @field_validator("candidate_hbfs")
    @classmethod
    def _hbf_ids(cls, v: list[str]) -> list[str]:
        for x in v:
            if not re.fullmatch(r"HBF-\d+", x):
                raise ValueError(f"not an HBF id: {x!r} (expected HBF-k)")
        return v

    @field_validator("candidate_rbfs")
    @classmethod
    def _rbf_ids(cls, v: list[str]) -> list[str]:
        for x in v:
            if not re.fullmatch(r"RBF-\d+", x):
                raise ValueError(f"not an RBF id: {x!r} (expected RBF-k)")
        return v


def validate_condition(condition: str, kind: str | None = None) -> str:
    if not _CONDITION.match(condition):
        raise ValueError(f"unknown section condition {condition!r}")
    if kind is not None and condition.split(":")[0] not in CONDITIONS_BY_KIND[kind]:
        raise ValueError(f"condition {condition!r} does not belong to a {kind} study")
    return condition


def episode_hash(arrays: Mapping[str, Sequence[Sequence[float]] | np.ndarray | None]) -> str:
    """sha256 of an episode's arrays, independent of how they are stored.

    Floats are written with ``repr`` (exact), keys sorted, absent arrays left out.
    """
    canon: dict[str, Any] = {}
    for key in sorted(arrays):
        value = arrays[key]
        if value is None:
            continue
        rows = np.asarray(value, dtype=np.float64).tolist()
        canon[key] = rows
    blob = json.dumps(canon, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(blob.encode()).hexdigest()
