"""The study runner's logic: what a session consists of, and which step comes next.

Two pure parts, no I/O; the web layer stores facts and drives them.

**Planning** (:func:`plan_session`). A session is a sequence of sections, each of one or more
trials, fixed by (study kind, :class:`~app.domain.study.StudyConfig`, participant index):

* ``hbf_collection`` (Module 1): section 1 ``natural`` (``natural_trials`` trials, no
  instruction about how to greet), then one section ``guided:HBF-k`` per candidate HBF, in the
  participant's order of stream ``"hbf"``, each showing the task's guidance text for HBF-k.
  No ratings.
* ``rbf_interpretation`` (Module 2): one block per candidate RBF in the order of stream
  ``"factors"``; each block is two one-trial sections ``normal:RBF-k`` and ``diversion:RBF-k``
  in the participant's mode order (:func:`~app.domain.counterbalance.mode_order_for`: pair i
  belongs to the i-th candidate RBF, as pair K belongs to factor K in the published lists).
  ``block`` is the block's 1-based position. Every run is rated.
* ``evaluation``: sections ``wizard_of_oz``, ``natural_bc``, ``guided_bc`` (one rated trial each)
  in the order of stream ``"policies"``, with a break after every section but the last.

Orders come from :mod:`app.domain.counterbalance` with ``config.order_design`` and
``config.master_seed``, so they re-derive from the participant index alone. With the design
``"published"`` they are read from ``config.published_orders`` (row = participant index + 1,
values as in DATA-FORMAT.md §4: ``factor_orders_list`` holds factor folder ids K = RBF-(K+1),
``mode_orders_list`` pair K belongs to factor K, ``baseline_orders_list`` codes 0 WoZ,
1 natural BC, 2 guided BC; ``hbf_orders_list``, not in the published data, indexes
``candidate_hbfs``). Section and trial positions are 1-based, as in the published reader.

**Flow** (:func:`next_step`). The current step is derived from recorded facts only
(:class:`SessionFacts`: consent, session status, per trial its episodes, rated episodes and skip
reason, and the breaks taken), never from in-memory progress, so a page reload, a server restart
or a controller crash resumes at the first unfinished step with nothing lost or doubled.
Sections and trials are done strictly in plan order. A trial is *finished* when it is skipped,
or when its latest usable (complete, not excluded) episode exists and, if the trial needs a
rating, that episode is rated. Recording itself leaves no fact until an episode is stored, so
"instructions" (the trial has no episode yet) and "record" (every episode so far is incomplete
or excluded: record again, the old ones kept) both wait for an episode of that trial.

:func:`validate_action` says whether an action is allowed now (raising :class:`FlowError` with a
message for the experimenter); repeats of an action already recorded (a second consent, a
resent episode or rating, pressing pause twice) are valid and change nothing, so retried
requests are harmless. :func:`apply_action` is the reference of what each action does to the
facts; the web layer performs the same change on its database rows. Choices beyond the brief:
``finish`` closes a session once every trial is finished (so the last demonstration can still
be redone before closing) and the study's end-of-session questionnaire is answered, or with the
experimenter's reason for finishing without it (recorded), and ``redo`` also applies to the trial just finished while nothing
has been recorded after it (HBF trials need no rating, so the step moves on at once).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Any, Literal, cast

from app.domain.counterbalance import STREAM_FACTORS, STREAM_MODES, mode_order_for, order_indices
from app.domain.design import rating_instruction
from app.domain.diversion import DIVERSIONS
from app.domain.published import (
    BASELINE_CODE_TO_CONDITION,
    MODE_CODE_TO_NAME,
    factor_folder_to_rbf,
)
from app.domain.study import StudyConfig, StudyKind
from app.domain.tasks import Task, get_task

STREAM_HBF = "hbf"
STREAM_POLICIES = "policies"
DEFAULT_BREAK_SECONDS = 60.0
EVALUATION_CONDITIONS = ("wizard_of_oz", "natural_bc", "guided_bc")
PUBLISHED_ORDER_LISTS = {
    STREAM_HBF: "hbf_orders_list",
    STREAM_FACTORS: "factor_orders_list",
    STREAM_MODES: "mode_orders_list",
    STREAM_POLICIES: "baseline_orders_list",
}
SESSION_STATUSES = ("planned", "running", "paused", "completed", "ended_early")

TrialKey = tuple[int, int]  # (section position, trial position), both 1-based
SessionStatus = Literal["planned", "running", "paused", "completed", "ended_early"]
StepKind = Literal[
    "consent", "instructions", "record", "rating", "break", "done", "paused", "ended"
]
ActionKind = Literal[
    "consent",
    "start_recording",
    "episode_recorded",
    "rate",
    "redo",
    "skip",
    "pause",
    "resume",
    "end_early",
    "continue_after_break",
    "finish",
    "open_rating",
    "open_questionnaire",
    "close_questionnaire",
]

_GREET = "Greet the robot as you naturally would."
_BLIND = "Do not tell the participant which {what} is running."
_CONTROLLER_MODE = {
    "natural": "wizard_of_oz",
    "guided": "wizard_of_oz",
    "normal": "wizard_of_oz",
    "wizard_of_oz": "wizard_of_oz",
    "natural_bc": "bc:natural",
    "guided_bc": "bc:guided",
}


class FlowError(ValueError):
    """An action that is not allowed now; the message tells the experimenter why."""


# ---------------------------------------------------------------------------------------------
# Planning


@dataclass(frozen=True)
class PlannedTrial:
    """One trial to run: what to tell whom, whether the participant rates it, how to drive."""

    section_position: int
    trial_position: int
    condition: str  # Section.condition, e.g. "guided:HBF-2", "diversion:RBF-4"
    block: int | None  # the RBF block a normal/diversion run belongs to
    experimenter_instructions: str
    participant_instructions: str
    needs_rating: bool
    # "wizard_of_oz", "diversion:RBF-k", "bc:natural" or "bc:guided" (the web layer resolves
    # a bc mode to the study's trained model).
    controller_mode: str

    @property
    def key(self) -> TrialKey:
        return (self.section_position, self.trial_position)

    def to_dict(self) -> dict[str, Any]:
        return {
            "section_position": self.section_position,
            "trial_position": self.trial_position,
            "condition": self.condition,
            "block": self.block,
            "experimenter_instructions": self.experimenter_instructions,
            "participant_instructions": self.participant_instructions,
            "needs_rating": self.needs_rating,
            "controller_mode": self.controller_mode,
        }


@dataclass(frozen=True)
class PlannedSection:
    """A section (``Section`` row): one condition, its trials, and whether a break follows."""

    position: int
    condition: str
    block: int | None
    trials: tuple[PlannedTrial, ...]
    break_after: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {
            "position": self.position,
            "condition": self.condition,
            "block": self.block,
            "break_after": self.break_after,
            "trials": [t.to_dict() for t in self.trials],
        }


@dataclass(frozen=True)
class SessionPlan:
    """Everything a session will run, in order; re-derivable from its inputs."""

    kind: StudyKind
    participant_index: int
    order_design: str
    master_seed: int
    break_seconds: float
    sections: tuple[PlannedSection, ...]

    @property
    def trials(self) -> tuple[PlannedTrial, ...]:
        return tuple(t for s in self.sections for t in s.trials)

    @property
    def conditions(self) -> list[str]:
        return [s.condition for s in self.sections]

    def section(self, position: int) -> PlannedSection:
        for s in self.sections:
            if s.position == position:
                return s
        raise KeyError(f"the plan has no section {position}")

    def trial(self, key: TrialKey) -> PlannedTrial:
        for t in self.trials:
            if t.key == tuple(key):
                return t
        raise KeyError(f"the plan has no trial {key}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "participant_index": self.participant_index,
            "order_design": self.order_design,
            "master_seed": self.master_seed,
            "break_seconds": self.break_seconds,
            "sections": [s.to_dict() for s in self.sections],
        }


def _published_row(config: StudyConfig, stream: str, participant_index: int) -> list[int]:
    name = PUBLISHED_ORDER_LISTS[stream]
    rows = config.published_orders.get(name)
    if not rows:
        raise ValueError(f"order design 'published' needs the order list {name!r} in the config")
    if participant_index >= len(rows):
        raise ValueError(
            f"{name} has {len(rows)} rows: none for participant index {participant_index}"
        )
    return [int(v) for v in rows[participant_index]]


def _order(config: StudyConfig, stream: str, n: int, participant_index: int) -> list[int]:
    """Indices 0..n-1 in the participant's order for ``stream``."""
    if config.order_design == "published":
        row = _published_row(config, stream, participant_index)
    else:
        row = order_indices(config.order_design, n, participant_index, config.master_seed, stream)
    if sorted(row) != list(range(n)):
        raise ValueError(f"order for stream {stream!r} is not a permutation of 0..{n - 1}: {row}")
    return row


def _rbf_blocks(config: StudyConfig, participant_index: int) -> list[tuple[str, tuple[str, str]]]:
    """(RBF id, (first mode, second mode)) per block, in presentation order."""
    rbfs = config.candidate_rbfs
    if config.order_design == "published":
        # Published values are factor folder ids; map them to the candidates they name.
        factors = _published_row(config, STREAM_FACTORS, participant_index)
        modes = _published_row(config, STREAM_MODES, participant_index)
        order_ids = [factor_folder_to_rbf(k) for k in factors]
        if sorted(order_ids) != sorted(rbfs):
            raise ValueError(
                f"published factor order {factors} names {order_ids}, not the candidates {rbfs}"
            )
        pair_of = {factor_folder_to_rbf(k): modes[2 * k : 2 * k + 2] for k in factors}
    else:
        order_ids = [rbfs[i] for i in _order(config, STREAM_FACTORS, len(rbfs), participant_index)]
        modes = mode_order_for(len(rbfs), participant_index, config.master_seed, STREAM_MODES)
        pair_of = {rbf: modes[2 * i : 2 * i + 2] for i, rbf in enumerate(rbfs)}
    out = []
    for rbf in order_ids:
        pair = pair_of[rbf]
        if sorted(pair) != [0, 1]:
            raise ValueError(f"mode order of {rbf} must hold one normal and one diversion: {pair}")
        out.append((rbf, (MODE_CODE_TO_NAME[pair[0]], MODE_CODE_TO_NAME[pair[1]])))
    return out


def _trial(
    section: int, position: int, condition: str, block: int | None, exp: str, part: str
) -> PlannedTrial:
    base = condition.partition(":")[0]
    mode = condition if base == "diversion" else _CONTROLLER_MODE[base]
    needs_rating = base not in ("natural", "guided")
    return PlannedTrial(section, position, condition, block, exp, part, needs_rating, mode)


def _hbf_sections(
    config: StudyConfig, task: Task, participant_index: int, natural_trials: int
) -> list[PlannedSection]:
    natural = tuple(
        _trial(
            1,
            i,
            "natural",
            None,
            f"Natural trial {i} of {natural_trials}: give no instruction about how to greet; "
            "start recording when the participant is ready.",
            _GREET,
        )
        for i in range(1, natural_trials + 1)
    )
    sections = [PlannedSection(1, "natural", None, natural)]
    hbfs = config.candidate_hbfs
    for pos, i in enumerate(_order(config, STREAM_HBF, len(hbfs), participant_index), start=2):
        hbf = task.feature(hbfs[i])
        exp = (
            f"Guided trial for {hbf.id} ({hbf.name}): make sure the participant has read the "
            "instruction on their screen, then start recording."
        )
        trial = _trial(pos, 1, f"guided:{hbf.id}", None, exp, task.guidance(hbf.id))
        sections.append(PlannedSection(pos, trial.condition, None, (trial,)))
    return sections


def _rbf_sections(config: StudyConfig, task: Task, participant_index: int) -> list[PlannedSection]:
    blocks = _rbf_blocks(config, participant_index)
    part = f"{_GREET} {rating_instruction(config)}"
    sections: list[PlannedSection] = []
    for block, (rbf_id, modes) in enumerate(blocks, start=1):
        rbf = task.feature(rbf_id)
        for run, mode in enumerate(modes, start=1):
            if mode == "normal":
                what = "normal mode: the puppet follows the performer exactly"
            else:
                transform = DIVERSIONS.get(rbf.id)
                how = transform.summary if transform is not None else rbf.diversion
                what = (
                    f"diversion mode: the puppet diverges along {rbf.id} only "
                    f"({how}), r_div = {config.r_div:g}"
                )
            exp = (
                f"Block {block} of {len(blocks)}, {rbf.id} ({rbf.name}), run {run} of 2, "
                f"{what}. " + _BLIND.format(what="mode")
            )
            pos = len(sections) + 1
            trial = _trial(pos, 1, f"{mode}:{rbf.id}", block, exp, part)
            sections.append(PlannedSection(pos, trial.condition, block, (trial,)))
    return sections


def _evaluation_sections(
    config: StudyConfig, participant_index: int, break_seconds: float
) -> list[PlannedSection]:
    what = {
        "wizard_of_oz": "Wizard-of-Oz: move the performer robot; the puppet replays it",
        "natural_bc": "the policy trained on the natural demonstrations drives the robot",
        "guided_bc": "the policy trained on the guided demonstrations drives the robot",
    }
    order = _order(config, STREAM_POLICIES, len(EVALUATION_CONDITIONS), participant_index)
    if config.order_design == "published":
        # Published codes are baseline-list codes, which need not follow our tuple's order.
        conditions = [BASELINE_CODE_TO_CONDITION[c] for c in order]
    else:
        conditions = [EVALUATION_CONDITIONS[c] for c in order]
    part = f"{_GREET} {rating_instruction(config)}"
    sections = []
    for pos, cond in enumerate(conditions, start=1):
        exp = f"Section {pos} of {len(conditions)}: {what[cond]}. " + _BLIND.format(what="policy")
        n = config.evaluation_trials
        trials = tuple(
            _trial(pos, i, cond, None, exp if n == 1 else f"{exp} Trial {i} of {n}.",
                   part)
            for i in range(1, n + 1)
        )  # fmt: skip
        brk = break_seconds > 0 and pos < len(conditions)
        sections.append(PlannedSection(pos, cond, None, trials, break_after=brk))
    return sections


def plan_session(
    kind: StudyKind,
    config: StudyConfig,
    participant_index: int,
    task: Task | str | None = None,
    natural_trials: int = 1,
    break_seconds: float = DEFAULT_BREAK_SECONDS,
) -> SessionPlan:
    """The sections and trials of participant ``participant_index`` (0-based) in a ``kind``
    study. ``break_seconds`` is the evaluation break between sections (0: no break step)."""
    if participant_index < 0:
        raise ValueError(f"participant_index must be >= 0, not {participant_index}")
    if natural_trials < 1:
        raise ValueError(f"natural_trials must be >= 1, not {natural_trials}")
    if break_seconds < 0:
        raise ValueError(f"break_seconds must be >= 0, not {break_seconds}")
    t = get_task(task if task is not None else config.task)
    if kind == "hbf_collection":
        sections = _hbf_sections(config, t, participant_index, natural_trials)
    elif kind == "rbf_interpretation":
        sections = _rbf_sections(config, t, participant_index)
    elif kind == "evaluation":
        sections = _evaluation_sections(config, participant_index, break_seconds)
    else:
        raise ValueError(f"unknown study kind {kind!r}")
    return SessionPlan(
        kind=kind,
        participant_index=participant_index,
        order_design=config.order_design,
        master_seed=config.master_seed,
        break_seconds=float(break_seconds) if kind == "evaluation" else 0.0,
        sections=tuple(sections),
    )


def order_table(
    kind: StudyKind, config: StudyConfig, n_participants: int, task: Task | str | None = None
) -> list[list[str]]:
    """Section conditions in order, one row per participant index 0..n_participants-1."""
    return [plan_session(kind, config, i, task=task).conditions for i in range(n_participants)]


# ---------------------------------------------------------------------------------------------
# Facts and steps


@dataclass(frozen=True)
class EpisodeFact:
    """An episode stored for a trial (``Episode`` row)."""

    id: int
    excluded: bool = False
    incomplete: bool = False  # the recording stopped before its last step (controller killed)
    # Being recorded now (started, not ended yet): not usable yet, and not a failed try either.
    recording: bool = False

    @property
    def usable(self) -> bool:
        return not (self.excluded or self.incomplete)


@dataclass(frozen=True)
class TrialFacts:
    """What is recorded for one planned trial."""

    episodes: tuple[EpisodeFact, ...] = ()  # in recording order
    rated: frozenset[int] = frozenset()  # ids of its episodes that have a rating
    skipped: str | None = None  # the reason, when the trial was skipped

    def __post_init__(self) -> None:
        object.__setattr__(self, "episodes", tuple(self.episodes))
        object.__setattr__(self, "rated", frozenset(self.rated))

    @property
    def latest_usable(self) -> EpisodeFact | None:
        for ep in reversed(self.episodes):
            if ep.usable:
                return ep
        return None


@dataclass(frozen=True)
class SessionFacts:
    """Everything the flow depends on, as stored. Trials without facts may be left out."""

    consented: bool = False
    consent_version: str | None = None
    status: SessionStatus = "planned"
    trials: Mapping[TrialKey, TrialFacts] = field(default_factory=dict)
    breaks_taken: frozenset[int] = frozenset()  # section positions whose break is over
    ended_reason: str | None = None
    # What the participant's tablet shows now: a rating (episode id, item) or the blocks of
    # the end-of-session questionnaire; at most one of the two.
    open_rating: tuple[int, str] | None = None
    open_questionnaire: tuple[str, ...] = ()
    # The study's end-of-session questionnaire: how many items it has and how many of them
    # the participant answered; "finish" wants them all, or the experimenter's reason.
    questionnaire_items: int = 0
    questionnaire_answered: int = 0
    # Why the session was finished with its questionnaire (partly) unanswered.
    finish_reason: str | None = None

    @property
    def questionnaire_missing(self) -> int:
        return max(0, self.questionnaire_items - self.questionnaire_answered)

    def __post_init__(self) -> None:
        object.__setattr__(self, "open_questionnaire", tuple(self.open_questionnaire))
        if self.open_rating is not None:
            object.__setattr__(
                self, "open_rating", (int(self.open_rating[0]), str(self.open_rating[1]))
            )
        if self.status not in SESSION_STATUSES:
            raise ValueError(f"session status must be one of {SESSION_STATUSES}: {self.status!r}")
        trials = {(int(k[0]), int(k[1])): v for k, v in self.trials.items()}
        object.__setattr__(self, "trials", MappingProxyType(trials))
        object.__setattr__(self, "breaks_taken", frozenset(self.breaks_taken))

    def trial(self, key: TrialKey) -> TrialFacts:
        return self.trials.get(_key(key), TrialFacts())

    def episode_ids(self) -> dict[int, TrialKey]:
        return {ep.id: key for key, tf in self.trials.items() for ep in tf.episodes}


@dataclass(frozen=True)
class Step:
    """What the session waits for now.

    ``trial`` is the trial the step is about (for "paused": the one it resumes at),
    ``episode_id`` the episode to rate, ``section_position`` the section just finished for a
    "break", ``resumes`` the step kind that "paused" goes back to.
    """

    kind: StepKind
    trial: PlannedTrial | None = None
    episode_id: int | None = None
    section_position: int | None = None
    break_seconds: float | None = None
    resumes: StepKind | None = None
    # The episode of ``trial`` being recorded now, if any, and whether an earlier try of the
    # trial ended unusable (the recording is then a second one).
    recording_episode_id: int | None = None
    retried: bool = False

    @property
    def message(self) -> str:
        t = self.trial
        where = f"trial {t.section_position}.{t.trial_position} ({t.condition})" if t else ""
        if self.recording_episode_id is not None and self.kind in ("instructions", "record"):
            again = " again" if self.retried else ""
            return f"Recording {where}{again}: episode {self.recording_episode_id} is running."
        text = {
            "consent": "Record the participant's consent.",
            "instructions": f"Show the instructions, then record {where}.",
            "record": f"Record {where} again: no usable episode yet.",
            "rating": f"Rating of episode {self.episode_id} of {where}.",
            "break": f"Break after section {self.section_position}: continue when ready.",
            "done": "All trials are finished.",
            "paused": f"Paused; resumes at: {self.resumes} {where}".rstrip(),
            "ended": "The session was ended early.",
        }
        return text[self.kind]

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "trial": self.trial.to_dict() if self.trial else None,
            "episode_id": self.episode_id,
            "section_position": self.section_position,
            "break_seconds": self.break_seconds,
            "resumes": self.resumes,
            "recording_episode_id": self.recording_episode_id,
            "message": self.message,
        }


def _key(key: Sequence[int] | None) -> TrialKey:
    if key is None or len(key) != 2:
        raise FlowError(f"a trial is named by (section position, trial position), not {key!r}")
    return (int(key[0]), int(key[1]))


def trial_finished(trial: PlannedTrial, facts: TrialFacts) -> bool:
    """Skipped, or its latest usable episode exists and (if rated trials) has its rating."""
    if facts.skipped is not None:
        return True
    ep = facts.latest_usable
    return ep is not None and (not trial.needs_rating or ep.id in facts.rated)


def _pending(plan: SessionPlan, facts: SessionFacts) -> Step:
    """The first unfinished item in plan order, ignoring consent and session status."""
    for section in plan.sections:
        for trial in section.trials:
            tf = facts.trial(trial.key)
            if trial_finished(trial, tf):
                continue
            ep = tf.latest_usable
            if ep is None:
                # The kinds as ever ("record" once an episode exists, also while it is being
                # recorded); the message says "again" only after a try that ended unusable.
                now = next((e.id for e in reversed(tf.episodes) if e.recording), None)
                tried = any(not e.recording for e in tf.episodes)
                return Step(
                    "record" if tf.episodes else "instructions",
                    trial=trial,
                    recording_episode_id=now,
                    retried=tried,
                )
            return Step("rating", trial=trial, episode_id=ep.id)
        if section.break_after and section.position not in facts.breaks_taken:
            return Step(
                "break", section_position=section.position, break_seconds=plan.break_seconds
            )
    return Step("done")


def next_step(plan: SessionPlan, facts: SessionFacts) -> Step:
    """The step the session is at, from the facts alone."""
    if facts.status == "ended_early":
        return Step("ended")
    if facts.status == "completed":
        return Step("done")
    if not facts.consented:
        return Step("consent")
    step = _pending(plan, facts)
    if facts.status == "paused" and step.kind != "done":
        return replace(step, kind="paused", resumes=step.kind)
    return step


def redo_target(plan: SessionPlan, facts: SessionFacts) -> tuple[PlannedTrial, int] | None:
    """The trial and episode a redo would exclude now, or None.

    The episode waiting for its rating, or else the usable episode of the trial finished just
    before the current step, as long as nothing was recorded and no break was taken since.
    """
    if not facts.consented or facts.status in ("completed", "ended_early"):
        return None
    step = _pending(plan, facts)
    if step.kind == "rating":
        assert step.trial is not None and step.episode_id is not None
        return step.trial, step.episode_id
    if step.kind == "record":
        return None
    trials = plan.trials
    if step.kind == "instructions":
        assert step.trial is not None
        i = trials.index(step.trial) - 1
    elif step.kind == "break":
        i = max(j for j, t in enumerate(trials) if t.section_position == step.section_position)
    else:
        i = len(trials) - 1
    if i < 0:
        return None
    prev = trials[i]
    # A break taken after the previous section closes it: the participant has moved on.
    if step.trial is not None and prev.section_position in facts.breaks_taken:
        return None
    tf = facts.trial(prev.key)
    ep = tf.latest_usable
    if tf.skipped is not None or ep is None:
        return None
    return prev, ep.id


def progress(plan: SessionPlan, facts: SessionFacts) -> dict[str, Any]:
    """Finished / total trials and each section's status ("done" | "current" | "pending")."""
    step = next_step(plan, facts)
    current = step.trial.section_position if step.trial else step.section_position
    sections: list[dict[str, Any]] = []
    for s in plan.sections:
        finished = [trial_finished(t, facts.trial(t.key)) for t in s.trials]
        skipped = sum(facts.trial(t.key).skipped is not None for t in s.trials)
        status = "done" if all(finished) else ("current" if s.position == current else "pending")
        sections.append(
            {
                "position": s.position,
                "condition": s.condition,
                "block": s.block,
                "trials": len(s.trials),
                "finished": sum(finished),
                "skipped": skipped,
                "status": status,
            }
        )
    done = sum(x["finished"] for x in sections)
    total = sum(x["trials"] for x in sections)
    return {
        "done": done,
        "total": total,
        "skipped": sum(x["skipped"] for x in sections),
        "step": step.kind,
        "sections": sections,
    }


# ---------------------------------------------------------------------------------------------
# Actions


@dataclass(frozen=True)
class Action:
    """Something the experimenter, the tablet or the controller reports.

    Fields each kind needs: consent → consent_version; start_recording → trial;
    episode_recorded → trial, episode_id (and incomplete); rate → episode_id;
    redo → episode_id, reason; skip → trial, reason; end_early → reason; finish → a reason
    when the study's questionnaire is (partly) unanswered;
    continue_after_break → section_position; open_rating → episode_id (and item);
    open_questionnaire → blocks. They name what the sender saw, so a request from a stale page
    is refused instead of acting on another trial.
    """

    kind: ActionKind
    trial: TrialKey | None = None
    episode_id: int | None = None
    reason: str | None = None
    consent_version: str | None = None
    incomplete: bool = False
    section_position: int | None = None
    item: str = "performance"
    blocks: tuple[str, ...] | None = None


_REQUIRED: dict[str, tuple[str, ...]] = {
    "consent": ("consent_version",),
    "start_recording": ("trial",),
    "episode_recorded": ("trial", "episode_id"),
    "rate": ("episode_id",),
    "redo": ("episode_id", "reason"),
    "skip": ("trial", "reason"),
    "pause": (),
    "resume": (),
    "end_early": ("reason",),
    "continue_after_break": ("section_position",),
    "finish": (),
    "open_rating": ("episode_id",),
    "open_questionnaire": ("blocks",),
    "close_questionnaire": (),
}


def _blocked(step: Step) -> str:
    """Why a step that is not the one asked for stands in the way."""
    return {
        "consent": "the participant has not consented yet",
        "instructions": f"the session waits for a recording of {_where(step)}",
        "record": f"the session waits for a new recording of {_where(step)}",
        "rating": f"episode {step.episode_id} of {_where(step)} must be rated first",
        "break": f"the break after section {step.section_position} is on: continue first",
        "done": "all trials are finished",
        "paused": "the session is paused: resume first",
        "ended": "the session was ended early",
    }[step.kind]


def _where(step: Step) -> str:
    t = step.trial
    return f"trial {t.section_position}.{t.trial_position} ({t.condition})" if t else "no trial"


# One validator per action: each raises FlowError when the action is refused now and returns
# False when it is allowed but already recorded (a retried request stores nothing). The fields
# its kind needs are set (validate checks _REQUIRED first), hence the casts of episode_id.
Validator = Callable[[SessionPlan, SessionFacts, Action, Step], bool]


def _closed(facts: SessionFacts) -> bool:
    return facts.status in ("completed", "ended_early")


def _v_consent(plan: SessionPlan, facts: SessionFacts, action: Action, step: Step) -> bool:
    if facts.consented:
        return False
    if _closed(facts):
        raise FlowError(f"consent cannot be recorded: {_blocked(step)}")
    return True


def _v_pause(plan: SessionPlan, facts: SessionFacts, action: Action, step: Step) -> bool:
    if facts.status == "paused":
        return False
    if _closed(facts) or step.kind == "done":
        raise FlowError(f"nothing to pause: {_blocked(step)}")
    return True


def _v_resume(plan: SessionPlan, facts: SessionFacts, action: Action, step: Step) -> bool:
    if facts.status != "paused":
        if _closed(facts):
            raise FlowError(f"nothing to resume: {_blocked(step)}")
        return False
    return True


def _v_end_early(plan: SessionPlan, facts: SessionFacts, action: Action, step: Step) -> bool:
    if facts.status == "ended_early":
        return False
    if facts.status == "completed":
        raise FlowError("the session is already completed")
    return True


def questionnaire_unanswered(facts: SessionFacts) -> str | None:
    """Why the planned questionnaire keeps the session from finishing, in words; None when
    there is none or every item is answered."""
    missing, total = facts.questionnaire_missing, facts.questionnaire_items
    if not missing:
        return None
    if missing == total:
        opened = "is open on the tablet" if facts.open_questionnaire else "has not been opened"
        return f"the questionnaire ({total} items) {opened} and is not answered yet"
    return f"{missing} of the questionnaire's {total} items are not answered yet"


def _v_finish(plan: SessionPlan, facts: SessionFacts, action: Action, step: Step) -> bool:
    if facts.status == "completed":
        return False
    if step.kind != "done":
        raise FlowError(f"the session cannot be finished yet: {_blocked(step)}")
    why = questionnaire_unanswered(facts)
    if why and not (action.reason and action.reason.strip()):
        raise FlowError(
            f"the session cannot be finished yet: {why}; open it on the tablet, or give a "
            "reason to finish without it (it is recorded)"
        )
    return True


def _v_episode_recorded(plan: SessionPlan, facts: SessionFacts, action: Action, step: Step) -> bool:
    # A report of a recording that happened: kept while paused, since refusing it would lose
    # data; a resent report of a stored episode changes nothing.
    owner = facts.episode_ids().get(int(cast(int, action.episode_id)))
    if owner is not None:
        if owner != action.trial:
            raise FlowError(f"episode {action.episode_id} is stored for trial {owner}")
        return False
    pending = _pending(plan, facts)
    if not facts.consented or _closed(facts):
        raise FlowError(f"no recording expected: {_blocked(step)}")
    if pending.kind not in ("instructions", "record") or pending.trial is None:
        raise FlowError(f"no recording expected: {_blocked(pending)}")
    if pending.trial.key != action.trial:
        raise FlowError(f"recording is for {_where(pending)}, not trial {action.trial}")
    return True


def _v_rate(plan: SessionPlan, facts: SessionFacts, action: Action, step: Step) -> bool:
    owner = facts.episode_ids().get(int(cast(int, action.episode_id)))
    if owner is not None and action.episode_id in facts.trial(owner).rated:
        return False
    if step.kind != "rating":
        raise FlowError(f"no rating is due now: {_blocked(step)}")
    if step.episode_id != action.episode_id:
        raise FlowError(
            f"episode {action.episode_id} is not the one to rate: rate episode "
            f"{step.episode_id} of {_where(step)}"
        )
    return True


def _v_continue_after_break(
    plan: SessionPlan, facts: SessionFacts, action: Action, step: Step
) -> bool:
    if action.section_position in facts.breaks_taken:
        return False
    if step.kind != "break":
        raise FlowError(f"no break is on: {_blocked(step)}")
    if step.section_position != action.section_position:
        raise FlowError(
            f"the break is after section {step.section_position}, not {action.section_position}"
        )
    return True


def _v_start_recording(plan: SessionPlan, facts: SessionFacts, action: Action, step: Step) -> bool:
    if step.kind not in ("instructions", "record"):
        raise FlowError(f"cannot start recording: {_blocked(step)}")
    assert step.trial is not None
    if step.trial.key != action.trial:
        raise FlowError(f"the next trial is {_where(step)}, not trial {action.trial}")
    return True


def _v_skip(plan: SessionPlan, facts: SessionFacts, action: Action, step: Step) -> bool:
    if step.kind not in ("instructions", "record", "rating"):
        raise FlowError(f"nothing to skip: {_blocked(step)}")
    assert step.trial is not None
    if step.trial.key != action.trial:
        raise FlowError(f"the current trial is {_where(step)}, not trial {action.trial}")
    return True


def _v_redo(plan: SessionPlan, facts: SessionFacts, action: Action, step: Step) -> bool:
    if step.kind in ("paused", "consent", "ended"):
        raise FlowError(f"cannot redo: {_blocked(step)}")
    target = redo_target(plan, facts)
    if target is None:
        raise FlowError("there is no recorded episode to redo now")
    if target[1] != action.episode_id:
        raise FlowError(
            f"episode {action.episode_id} cannot be redone now: only episode {target[1]} of "
            f"trial {target[0].section_position}.{target[0].trial_position} can"
        )
    return True


def _v_open_rating(plan: SessionPlan, facts: SessionFacts, action: Action, step: Step) -> bool:
    eid = int(cast(int, action.episode_id))
    owner = facts.episode_ids().get(eid)
    if owner is None:
        raise FlowError(f"episode {eid} does not belong to this session")
    if facts.open_rating == (eid, action.item):
        return False
    if action.item == "performance" and eid in facts.trial(owner).rated:
        raise FlowError(
            f"episode {eid} is already rated for {action.item!r}: redo the trial to rate again"
        )
    return True


def _v_open_questionnaire(
    plan: SessionPlan, facts: SessionFacts, action: Action, step: Step
) -> bool:
    if not action.blocks:
        raise FlowError("open_questionnaire needs the blocks to show")
    return facts.open_questionnaire != tuple(action.blocks)


def _v_close_questionnaire(
    plan: SessionPlan, facts: SessionFacts, action: Action, step: Step
) -> bool:
    return bool(facts.open_questionnaire)


VALIDATORS: dict[str, Validator] = {
    "consent": _v_consent,
    "pause": _v_pause,
    "resume": _v_resume,
    "end_early": _v_end_early,
    "finish": _v_finish,
    "episode_recorded": _v_episode_recorded,
    "rate": _v_rate,
    "continue_after_break": _v_continue_after_break,
    "start_recording": _v_start_recording,
    "skip": _v_skip,
    "redo": _v_redo,
    "open_rating": _v_open_rating,
    "open_questionnaire": _v_open_questionnaire,
    "close_questionnaire": _v_close_questionnaire,
}


def _check(plan: SessionPlan, facts: SessionFacts, action: Action) -> bool:
    """Raise FlowError if ``action`` is not allowed; return False if it would change nothing."""
    kind = action.kind
    if kind not in VALIDATORS:
        raise FlowError(f"unknown action {kind!r}")
    for name in _REQUIRED[kind]:
        value = getattr(action, name)
        if value is None or (isinstance(value, str) and not value.strip()):
            raise FlowError(f"{kind} needs a {name.replace('_', ' ')}")
    if action.trial is not None:
        action = replace(action, trial=_key(action.trial))
    if action.episode_id is None:
        action = replace(action, episode_id=-1)
    return VALIDATORS[kind](plan, facts, action, next_step(plan, facts))


def validate_action(plan: SessionPlan, facts: SessionFacts, action: Action) -> None:
    """Raise FlowError if ``action`` is not allowed in the state ``facts`` describe."""
    _check(plan, facts, action)


def is_noop(plan: SessionPlan, facts: SessionFacts, action: Action) -> bool:
    """True for an allowed action that is already recorded (store nothing); raises like
    :func:`validate_action` for a refused one."""
    return not _check(plan, facts, action)


def _with_trial(facts: SessionFacts, key: TrialKey, **changes: Any) -> SessionFacts:
    trials = dict(facts.trials)
    trials[key] = replace(facts.trial(key), **changes)
    return replace(facts, trials=trials)


def apply_action(plan: SessionPlan, facts: SessionFacts, action: Action) -> SessionFacts:
    """The facts after ``action``: validated, pure. The runner service stores exactly what this
    returns (app.services.runner), so this is the session's only transition function."""
    if not _check(plan, facts, action):
        return facts
    kind = action.kind
    started = "running" if facts.status == "planned" else facts.status
    episode_id = int(action.episode_id) if action.episode_id is not None else -1
    if kind == "consent":
        return replace(
            facts, consented=True, consent_version=action.consent_version, status=started
        )
    if kind == "start_recording":
        return replace(facts, status=started)
    if kind == "episode_recorded":
        key = _key(action.trial)
        ep = EpisodeFact(episode_id, incomplete=action.incomplete)
        new = _with_trial(facts, key, episodes=facts.trial(key).episodes + (ep,))
        return replace(new, status=started)
    if kind == "rate":
        key = facts.episode_ids()[episode_id]
        return close_rating(_with_trial(facts, key, rated=facts.trial(key).rated | {episode_id}),
                            episode_id)  # fmt: skip
    if kind == "redo":
        key = facts.episode_ids()[episode_id]
        episodes = tuple(
            replace(e, excluded=True) if e.id == episode_id else e
            for e in facts.trial(key).episodes
        )
        return replace(_with_trial(facts, key, episodes=episodes), open_rating=None)
    if kind == "skip":
        key = _key(action.trial)
        new = _with_trial(facts, key, skipped=action.reason)
        return replace(new, status=started, open_rating=None)
    if kind == "pause":
        return replace(facts, status="paused")
    if kind == "resume":
        return replace(facts, status="running")
    if kind == "end_early":
        return replace(facts, status="ended_early", ended_reason=action.reason, open_rating=None)
    if kind == "continue_after_break":
        taken = facts.breaks_taken | {int(action.section_position or 0)}
        return replace(facts, breaks_taken=taken)
    if kind == "open_rating":
        # The tablet shows one thing at a time: a rating replaces an open questionnaire.
        return replace(facts, open_rating=(episode_id, action.item), open_questionnaire=())
    if kind == "open_questionnaire":
        return replace(facts, open_questionnaire=tuple(action.blocks or ()), open_rating=None)
    if kind == "close_questionnaire":
        return replace(facts, open_questionnaire=())
    # finish: a reason is kept only when the questionnaire was left (partly) unanswered.
    reason = action.reason.strip() if action.reason and facts.questionnaire_missing else None
    # The tablet shows its closing screen: a questionnaire left open closes with the session.
    return replace(
        facts, status="completed", open_rating=None, open_questionnaire=(), finish_reason=reason
    )


def close_rating(facts: SessionFacts, episode_id: int) -> SessionFacts:
    """The facts once the rating of ``episode_id`` is stored: the tablet locks again if that
    was the rating it showed."""
    if facts.open_rating is not None and facts.open_rating[0] == episode_id:
        return replace(facts, open_rating=None)
    return facts


def apply_actions(
    plan: SessionPlan, actions: Sequence[Action], facts: SessionFacts | None = None
) -> SessionFacts:
    """Fold :func:`apply_action` over ``actions`` from ``facts`` (default: a new session)."""
    state = facts if facts is not None else SessionFacts()
    for action in actions:
        state = apply_action(plan, state, action)
    return state
