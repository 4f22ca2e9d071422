"""Study configuration and section conditions: validated, pure."""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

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


class StudyConfig(BaseModel):
    """What a study fixes before its first session. Stored as JSON on the study row."""

    model_config = ConfigDict(extra="forbid")

    # The defaults are the built-in task's own declaration (app.domain.tasks.fistbump).
    task: str = FISTBUMP.name
    candidate_hbfs: list[str] = Field(default_factory=lambda: [f.id for f in FISTBUMP.hbfs])
    candidate_rbfs: list[str] = Field(default_factory=lambda: [f.id for f in FISTBUMP.rbfs])
    r_div: float = Field(0.5, gt=0, le=10, description="divergence ratio |φ_nor − φ_div| / |φ_nor|")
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
