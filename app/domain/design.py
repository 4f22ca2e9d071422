"""What a study's design says, in one place, for every page and the runner's instructions.

A page that states a design value (r_div, the rating question and its labels, the trials, the
questionnaire blocks, the consent text, the orders' design and seed) reads it from
:func:`design_view`, never from the defaults of :class:`~app.domain.study.StudyConfig`: a study
with its own labels must not be described with the fist bump's. ``templates/_design.html``
renders the view.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from app.domain.diversion import DIVERSIONS
from app.domain.questionnaires import get_block
from app.domain.study import STORED, StudyConfig
from app.domain.tasks import Task, get_task

KIND_LABELS = {
    "hbf_collection": "HBF collection",
    "rbf_interpretation": "RBF interpretation",
    "evaluation": "evaluation",
}
ORDER_DESIGN_LABELS = {
    "williams": "Williams design",
    "latin": "balanced Latin square",
    "random": "random permutation",
    "published": "as published",
}
EVALUATION_SECTIONS = {
    "wizard_of_oz": "Wizard-of-Oz",
    "natural_bc": "natural BC",
    "guided_bc": "guided BC",
}


@dataclass(frozen=True)
class SectionView:
    """One kind of section a participant goes through (its position comes from the orders)."""

    condition: str  # "natural", "guided:HBF-2", "RBF-3" (its normal and diversion run), ...
    label: str
    trials: int  # per participant
    rated: bool
    detail: str  # the guidance text, the diversion, the model


@dataclass(frozen=True)
class BlockView:
    id: str
    title: str
    items: int
    scale_min: int
    scale_max: int


@dataclass(frozen=True)
class DesignView:
    kind: str
    kind_label: str
    task: str
    rated: bool  # whether participants rate trials (HBF collection: no)
    rating_question: str
    anchors: tuple[tuple[int, str], ...]  # (scale point, label), 1..5
    r_div: float | None  # RBF interpretation's only
    sections: tuple[SectionView, ...]
    trials_per_participant: int
    questionnaires: tuple[BlockView, ...]
    consent_text: str
    consent_version: str
    order_design: str
    order_design_label: str
    master_seed: int
    models: tuple[tuple[str, int], ...]  # evaluation: ("natural", model id), ...

    @property
    def low(self) -> str:
        return self.anchors[0][1]

    @property
    def high(self) -> str:
        return self.anchors[-1][1]

    @property
    def scale_phrase(self) -> str:
        """The scale's ends as a sentence reads them: "1 not at all … 5 completely"."""
        return scale_phrase(self.anchors)


def scale_phrase(anchors: tuple[tuple[int, str], ...]) -> str:
    (lo, low), (hi, high) = anchors[0], anchors[-1]
    return f"{lo} {low} … {hi} {high}"


def _anchors(config: StudyConfig) -> tuple[tuple[int, str], ...]:
    return tuple(config.anchors_by_value().items())


def rating_instruction(config: StudyConfig) -> str:
    """What the experimenter reads out before a rated trial: the study's own question and the
    ends of its own scale (the tablet shows the same)."""
    return (
        f"Afterwards, answer on the tablet: “{config.rating_question}” "
        f"({scale_phrase(_anchors(config))})."
    )


def _task(name: str) -> Task | None:
    try:
        return get_task(name)
    except KeyError:
        return None  # a study of a task this server has not registered: ids without names


def _feature_name(task: Task | None, feature_id: str) -> str:
    if task is None:
        return ""
    try:
        return task.feature(feature_id).name
    except KeyError:
        return ""


def _sections(kind: str, config: StudyConfig, task: Task | None) -> list[SectionView]:
    if kind == "hbf_collection":
        out = [
            SectionView(
                "natural",
                "natural",
                config.natural_trials,
                False,
                "no instruction about how to greet",
            )
        ]
        for hbf in config.candidate_hbfs:
            guidance = ""
            if task is not None:
                try:
                    guidance = task.guidance(hbf)
                except KeyError:
                    guidance = ""
            name = _feature_name(task, hbf)
            out.append(
                SectionView(f"guided:{hbf}", f"guided {hbf} {name}".strip(), 1, False, guidance)
            )
        return out
    if kind == "rbf_interpretation":
        out = []
        for rbf in config.candidate_rbfs:
            transform = DIVERSIONS.get(rbf)
            how = transform.summary if transform is not None else ""
            detail = (
                f"a normal and a diversion run ({how})" if how else "a normal and a diversion run"
            )
            name = _feature_name(task, rbf)
            out.append(SectionView(rbf, f"{rbf} {name}".strip(), 2, True, detail))
        return out
    if kind == "evaluation":
        out = []
        for cond, label in EVALUATION_SECTIONS.items():
            model = config.models.get(cond.removesuffix("_bc"))
            if cond == "wizard_of_oz":
                detail = "the experimenter moves the performer robot"
            else:
                detail = f"BC model #{model}" if model is not None else "no BC model chosen yet"
            out.append(SectionView(cond, label, config.evaluation_trials, True, detail))
        return out
    return []


def design_view(kind: str, config: StudyConfig | Mapping[str, Any] | None) -> DesignView:
    """The design of a study of ``kind`` with ``config`` (a study row's stored JSON or the
    typed config; a config stored before a field existed reads as its default, as the runner
    reads it)."""
    cfg = (
        config
        if isinstance(config, StudyConfig)
        else StudyConfig.model_validate(config or {}, context=STORED)
    )
    task = _task(cfg.task)
    sections = _sections(kind, cfg, task)
    blocks = []
    for b in cfg.questionnaires:
        block = get_block(b)
        blocks.append(
            BlockView(block.id, block.title, len(block.items), block.scale_min, block.scale_max)
        )
    return DesignView(
        kind=kind,
        kind_label=KIND_LABELS.get(kind, kind),
        task=cfg.task,
        rated=kind != "hbf_collection",
        rating_question=cfg.rating_question,
        anchors=_anchors(cfg),
        r_div=cfg.r_div if kind == "rbf_interpretation" else None,
        sections=tuple(sections),
        trials_per_participant=sum(s.trials for s in sections),
        questionnaires=tuple(blocks),
        consent_text=cfg.consent_text,
        consent_version=cfg.consent_version(),
        order_design=cfg.order_design,
        order_design_label=ORDER_DESIGN_LABELS.get(cfg.order_design, cfg.order_design),
        master_seed=cfg.master_seed,
        models=tuple(sorted(cfg.models.items())),
    )
