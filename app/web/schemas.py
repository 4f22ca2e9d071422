"""API models that describe the services' own types: one definition of each field.

``fields_from`` gives a pydantic model the fields of a dataclass of the lower layers (its types
and defaults), so the API documents an episode, the analysis settings or a feature value with
the very fields the code behind it uses; the web layer adds only what HTTP needs on top
(constraints on query values, descriptions). The analyses' results are nested dicts: their
models name every top-level part and the small fixed records, and keep the deeper, data-shaped
parts (statistics, sensitivity grids) as objects; ``extra="allow"`` passes any part a model does
not name through unchanged, so documenting a result never drops a field of it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Annotated, Any, Literal, TypeVar, get_type_hints

from pydantic import BaseModel, ConfigDict, Field, RootModel, create_model
from pydantic.fields import FieldInfo

from app.domain.tasks.base import FeatureDef, FeatureValue
from app.services.analyses import AnalysisSettings
from app.storage.repo import EpisodeInfo

M = TypeVar("M", bound=BaseModel)


def fields_from(source: type, *names: str, **extra: FieldInfo) -> Callable[[type[M]], type[M]]:
    """Class decorator: the model gets the fields ``names`` (all when none are named) of the
    dataclass ``source``, in ``source``'s order and after the model's own, with their types and
    defaults; ``extra`` adds ``Field(...)`` arguments (constraints, a description) by name."""
    chosen = [f for f in dataclasses.fields(source) if not names or f.name in names]
    known = {f.name for f in chosen}
    if unknown := (set(names) | set(extra)) - known:
        raise TypeError(f"{source.__name__} has no field {', '.join(sorted(unknown))}")
    hints = get_type_hints(source)
    definitions: dict[str, Any] = {}
    for f in chosen:
        info = extra.get(f.name, Field())
        if f.default is not dataclasses.MISSING:
            default: Any = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = Field(default_factory=f.default_factory)
        else:
            default = ...
        definitions[f.name] = (Annotated[hints[f.name], info], default)

    def build(cls: type[M]) -> type[M]:
        return create_model(
            cls.__name__,
            __base__=cls,
            __module__=cls.__module__,
            __doc__=cls.__doc__,
            **definitions,
        )

    return build


class Open(BaseModel):
    """A record whose parts not named here pass through unchanged."""

    model_config = ConfigDict(extra="allow")


# --- episodes ---------------------------------------------------------------------------------

MODE_INFO = (
    "what the controller's mode chose (a diversion's sizes and prior); null for imported episodes"
)


@fields_from(
    EpisodeInfo,
    "id", "study_id", "participant_code", "session_id", "section_position", "condition",
    "block", "trial_position", "n_steps", "step_period", "content_hash", "incomplete",
    "excluded", "excluded_reason", "flags", "source", "mode_info",
    mode_info=Field(description=MODE_INFO),
)  # fmt: skip
class EpisodeOut(BaseModel):
    """An episode as the API lists it: the public fields of ``repo.EpisodeInfo`` (its internal
    ids, the participant's external reference and the timestamps stay out)."""

    model_config = ConfigDict(from_attributes=True)


# --- analysis settings ------------------------------------------------------------------------


@fields_from(
    AnalysisSettings,
    "k", "t", "scaling", "hbf_missing", "selection", "n_rep", "guided_mapping", "censored",
    "zero_method", "exclude_flags",
    k=Field(ge=1, le=100, description="Laplacian Score: neighbours in the kNN graph"),
    t=Field(
        gt=0,
        allow_inf_nan=False,
        description="heat-kernel width; default: mean squared edge distance",
    ),
    n_rep=Field(ge=1, le=50),
    exclude_flags=Field(description="leave out episodes with these flags"),
)  # fmt: skip
class AnalysisQuery(BaseModel):
    """The ``AnalysisSettings`` a results request may choose, as query parameters (the others
    keep their defaults). ``t`` must be a finite number: inf or NaN is refused, not computed."""


@fields_from(AnalysisSettings)
class AnalysisSettingsOut(Open):
    """Every ``AnalysisSettings`` field, as the analysis used it."""


class ResultSettings(AnalysisSettingsOut):
    task_params: dict[str, Any] | None = Field(
        description="the task's segmentation and feature parameters"
    )


# --- results ------------------------------------------------------------------------------------


class AnalysedStudy(Open):
    id: int
    name: str
    kind: str
    task: str


class LeftOut(Open):
    episode_id: int
    participant: str
    reason: str = Field(description="excluded, incomplete, or the flags that left it out")


class StatusCounts(Open):
    """How many episodes gave each status of a feature."""

    n: int
    ok: int
    censored: int
    bound: int
    undefined: int
    undefined_by_reason: dict[str, int]


@fields_from(FeatureDef, "id", "kind", "name", "definition", "unit", "expected_direction",
             "diversion", "guidance")  # fmt: skip
class FeatureDefOut(Open):
    """A candidate HBF or RBF of the task (``FeatureDef`` less its function)."""


class Curation(Open):
    guided_mapping: str
    note: str
    n_guided: int
    episode_ids: list[int]


class HbfResults(Open):
    """Module 1: the Laplacian Score of each HBF over the natural demonstrations."""

    kind: Literal["hbf_collection"]
    study: AnalysedStudy
    laplacian_scores: dict[str, float | None]
    ranking: list[str]
    representative: list[str]
    n_natural: int
    n_demonstrations_scored: int
    undefined_per_hbf: dict[str, int]
    status_counts: dict[str, StatusCounts]
    grid: dict[str, Any] = Field(description="the ranking over the sensitivity grid")
    detail: dict[str, Any] = Field(description="the scoring with the chosen settings")
    sensitivity: dict[str, Any] = Field(description="the scoring with the other missing-value rule")
    curation: Curation
    hbfs: list[FeatureDefOut]
    table: list[dict[str, Any]] = Field(description="each natural demonstration's HBF values")
    left_out: list[LeftOut]
    settings: ResultSettings


class RbfLikert(Open):
    name: str
    likert: dict[str, Any] = Field(description="normal vs diversion ratings: the paired test")
    n_rated: int
    p_holm: float | None
    influential: bool


class ManipulationCheck(Open):
    name: str
    unit: str
    expected_direction: int
    n: int
    fraction_in_expected_direction: float | None
    fraction_higher: float | None
    fraction_lower: float | None
    median_change: float | None
    median_realised_ratio: float | None
    n_lower_bounds: int
    undefined: list[Any]
    subjects: list[dict[str, Any]]


class RbfResults(Open):
    """Module 2: which RBFs change the ratings when diverted."""

    kind: Literal["rbf_interpretation"]
    study: AnalysedStudy
    rbfs: dict[str, RbfLikert]
    influential: list[str]
    n_ratings: int = Field(description="ratings of the analysed item, a changed answer once")
    n_ratings_changed: int = Field(0, description="earlier answers a change replaced (history)")
    manipulation_check: dict[str, ManipulationCheck]
    manipulation_within_run: dict[str, Any]
    status_counts: dict[str, StatusCounts]
    grid: dict[str, Any] = Field(description="the tests over the sensitivity grid")
    rbf_definitions: list[FeatureDefOut]
    left_out: list[LeftOut]
    settings: ResultSettings


class Descriptives(Open):
    mean: float | None
    sd: float | None
    n: int


class ByPolicy(Open):
    """One measure per policy, the paired tests between policies and every value."""

    wizard_of_oz: Descriptives
    natural_bc: Descriptives
    guided_bc: Descriptives
    tests: dict[str, dict[str, Any]] = Field(description="a..._vs_b...: t, df, p, d_z, n")
    tests_full: dict[str, dict[str, Any]]
    values: dict[str, dict[str, float | None]] = Field(description="policy -> participant -> value")


class RbfByPolicy(ByPolicy):
    name: str
    unit: str
    normalisation: dict[str, Any]
    undefined: list[Any]


class EvaluationResults(Open):
    """Module 3: the policies compared on the ratings and on each RBF."""

    kind: Literal["evaluation"]
    study: AnalysedStudy
    participants: list[str]
    likert: ByPolicy
    n_ratings: int = Field(description="ratings of the analysed item, a changed answer once")
    n_ratings_changed: int = Field(0, description="earlier answers a change replaced (history)")
    rbf: dict[str, RbfByPolicy]
    rbf_selection: str
    status_counts: dict[str, dict[str, StatusCounts]] = Field(description="RBF -> policy -> counts")
    grid: dict[str, Any] = Field(description="the tests over the sensitivity grid")
    imitation_error: dict[str, Any] | None
    left_out: list[LeftOut]
    settings: ResultSettings


class StudyResults(
    RootModel[Annotated[HbfResults | RbfResults | EvaluationResults, Field(discriminator="kind")]]
):
    """The results of whichever analysis fits the study's kind."""


# --- an episode's segmentation ------------------------------------------------------------------


class Boundary(Open):
    step: int | None
    state: Literal["observed", "censored_start", "censored_end", "absent"]


class PhaseBand(Open):
    phase: str = Field(description="reach | hold | withdraw | away")
    start: int
    end: int = Field(description="exclusive")


class HandSegmentation(Open):
    status: str = Field(description="ok, or the first of issues")
    issues: list[str]
    boundaries: dict[str, Boundary]
    phases: list[PhaseBand]
    labels: list[str] = Field(description="the phase of each step")
    distance_from_rest: list[float | None]
    rest_end: str = Field(description="the end of the episode that gave the rest pose")
    params: dict[str, Any]


@fields_from(FeatureDef, "id", "kind", "name")
class _FeatureName(Open):
    pass


@fields_from(FeatureValue)
class _FeatureValue(_FeatureName):
    pass


class FeatureValueOut(_FeatureValue):
    """One feature of the episode: ``FeatureDef``'s name, ``FeatureValue`` and its status."""

    status: Literal["ok", "censored", "bound", "undefined"]


class EpisodeSegmentation(Open):
    episode_id: int
    hands: dict[str, HandSegmentation] = Field(description="human and robot, where recorded")
    features: list[FeatureValueOut]
    params: dict[str, Any]
