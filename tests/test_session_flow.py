"""The study runner's plan and state machine: plans per kind, counterbalanced orders (against
the counterbalance module and the published sessions), walks, crash resume, redo, skip, pause,
end early, breaks, and a property test over random action sequences."""

from __future__ import annotations

import functools
import itertools
import math
from collections import Counter

import pytest
from hypothesis import given, note, settings
from hypothesis import strategies as hs

from app.domain import counterbalance as cb
from app.domain.published import EVALUATION, ROBOT_FACTOR
from app.domain.session_flow import (
    STREAM_HBF,
    STREAM_POLICIES,
    Action,
    EpisodeFact,
    FlowError,
    SessionFacts,
    SessionPlan,
    Step,
    TrialFacts,
    apply_action,
    apply_actions,
    is_noop,
    next_step,
    order_table,
    plan_session,
    progress,
    redo_target,
    trial_finished,
    validate_action,
)
from app.domain.study import StudyConfig
from app.domain.tasks import get_task

KINDS = ("hbf_collection", "rbf_interpretation", "evaluation")
CONFIG = StudyConfig(master_seed=7)
TASK = get_task("fistbump")
PLANS = {kind: plan_session(kind, CONFIG, 3) for kind in KINDS}
CONSENT = Action("consent", consent_version="v1")


def drive(
    plan: SessionPlan, facts: SessionFacts | None = None, first_id: int = 1, limit: int = 200
) -> tuple[SessionFacts, list[Step]]:
    """Answer every step the way a smooth session would, until done or ended."""
    facts = facts if facts is not None else SessionFacts()
    ids = itertools.count(first_id)
    steps: list[Step] = []
    for _ in range(limit):
        step = next_step(plan, facts)
        steps.append(step)
        if step.kind == "ended" or (step.kind == "done" and facts.status == "completed"):
            return facts, steps
        if step.kind == "consent":
            actions = [CONSENT]
        elif step.kind in ("instructions", "record"):
            key = step.trial.key
            actions = [
                Action("start_recording", trial=key),
                Action("episode_recorded", trial=key, episode_id=next(ids)),
            ]
        elif step.kind == "rating":
            actions = [Action("rate", episode_id=step.episode_id)]
        elif step.kind == "break":
            actions = [Action("continue_after_break", section_position=step.section_position)]
        elif step.kind == "paused":
            actions = [Action("resume")]
        else:
            actions = [Action("finish")]
        facts = apply_actions(plan, actions, facts)
    raise AssertionError("the session did not finish")


def at_step(plan: SessionPlan, kind: str, nth: int = 1) -> SessionFacts:
    """Facts of a smooth session stopped at its ``nth`` step of ``kind``."""
    facts = SessionFacts()
    seen = 0
    ids = itertools.count(1)
    while True:
        step = next_step(plan, facts)
        if step.kind == kind:
            seen += 1
            if seen == nth:
                return facts
        if step.kind == "done":
            raise AssertionError(f"no step {kind} #{nth}")
        if step.kind == "consent":
            facts = apply_action(plan, facts, CONSENT)
        elif step.kind in ("instructions", "record"):
            ep = Action("episode_recorded", trial=step.trial.key, episode_id=next(ids))
            facts = apply_action(plan, facts, ep)
        elif step.kind == "rating":
            facts = apply_action(plan, facts, Action("rate", episode_id=step.episode_id))
        elif step.kind == "break":
            cont = Action("continue_after_break", section_position=step.section_position)
            facts = apply_action(plan, facts, cont)


def refused(plan: SessionPlan, facts: SessionFacts, action: Action, words: str) -> None:
    with pytest.raises(FlowError, match=words):
        validate_action(plan, facts, action)
    with pytest.raises(FlowError):
        apply_action(plan, facts, action)


# ---------------------------------------------------------------------------------------------
# Plans


def test_hbf_collection_plan() -> None:
    plan = plan_session("hbf_collection", CONFIG, 0, natural_trials=3)
    first = plan.sections[0]
    assert (first.position, first.condition, len(first.trials)) == (1, "natural", 3)
    assert [t.trial_position for t in first.trials] == [1, 2, 3]
    assert all(
        t.participant_instructions == "Greet the robot as you naturally would."
        for t in first.trials
    )
    guided = plan.sections[1:]
    assert sorted(s.condition for s in guided) == [f"guided:{h}" for h in CONFIG.candidate_hbfs]
    assert [s.position for s in plan.sections] == list(range(1, len(CONFIG.candidate_hbfs) + 2))
    for s in guided:
        (trial,) = s.trials
        hbf = s.condition.split(":")[1]
        assert trial.participant_instructions == TASK.guidance(hbf) != ""
        assert hbf in trial.experimenter_instructions
    assert all(not t.needs_rating and t.controller_mode == "wizard_of_oz" for t in plan.trials)
    assert all(t.block is None for t in plan.trials)


def test_rbf_interpretation_plan() -> None:
    plan = PLANS["rbf_interpretation"]
    assert len(plan.sections) == 2 * len(CONFIG.candidate_rbfs)
    runs = Counter(s.condition for s in plan.sections)
    for rbf in CONFIG.candidate_rbfs:
        assert runs[f"normal:{rbf}"] == 1 and runs[f"diversion:{rbf}"] == 1
        pair = [s for s in plan.sections if s.condition.endswith(f":{rbf}")]
        # Both runs of one RBF are one block, shown back to back at that block's positions.
        (block,) = {s.block for s in pair}
        assert [s.position for s in pair] == [2 * block - 1, 2 * block]
    assert sorted({s.block for s in plan.sections}) == list(range(1, 7))
    for t in plan.trials:
        assert t.needs_rating and t.block is not None
        mode, rbf = t.condition.split(":")
        assert t.controller_mode == ("wizard_of_oz" if mode == "normal" else t.condition)
        # The participant is blind to the mode; the experimenter is told.
        assert mode not in t.participant_instructions and mode in t.experimenter_instructions
    assert {t.participant_instructions for t in plan.trials} == {
        plan.trials[0].participant_instructions
    }


def test_evaluation_plan_and_breaks() -> None:
    plan = PLANS["evaluation"]
    assert sorted(plan.conditions) == ["guided_bc", "natural_bc", "wizard_of_oz"]
    assert [s.break_after for s in plan.sections] == [True, True, False]
    assert plan.break_seconds == 60
    modes = {t.condition: t.controller_mode for t in plan.trials}
    assert modes == {
        "wizard_of_oz": "wizard_of_oz",
        "natural_bc": "bc:natural",
        "guided_bc": "bc:guided",
    }
    assert all(t.needs_rating and len(s.trials) == 1 for s in plan.sections for t in s.trials)
    short = plan_session("evaluation", CONFIG, 3, break_seconds=20)
    assert short.break_seconds == 20 and short.conditions == plan.conditions
    none = plan_session("evaluation", CONFIG, 3, break_seconds=0)
    assert not any(s.break_after for s in none.sections)
    assert "break" not in [s.kind for s in drive(none)[1]]


def test_plan_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="participant_index"):
        plan_session("evaluation", CONFIG, -1)
    with pytest.raises(ValueError, match="natural_trials"):
        plan_session("hbf_collection", CONFIG, 0, natural_trials=0)
    with pytest.raises(ValueError, match="kind"):
        plan_session("survey", CONFIG, 0)  # type: ignore[arg-type]
    with pytest.raises(KeyError, match="HBF-9"):
        plan_session("hbf_collection", StudyConfig(candidate_hbfs=["HBF-1", "HBF-9"]), 0)


@pytest.mark.parametrize("kind", KINDS)
def test_plans_rederive_identically(kind: str) -> None:
    again = plan_session(kind, StudyConfig(master_seed=7), 3)
    assert again == PLANS[kind] and again.to_dict() == PLANS[kind].to_dict()
    table = order_table(kind, CONFIG, 12)
    # Adding participants never changes the orders of earlier ones.
    assert order_table(kind, CONFIG, 5) == table[:5]
    assert table[3] == PLANS[kind].conditions
    assert len({tuple(row) for row in table}) > 1
    other = order_table(kind, StudyConfig(master_seed=8), 12)
    assert other != table


def _rbf_order(conditions: list[str]) -> list[str]:
    return [c.split(":")[1] for c in conditions[::2]]


@pytest.mark.parametrize("design", ["random", "latin", "williams"])
def test_orders_are_the_counterbalancing_design(design: str) -> None:
    config = StudyConfig(order_design=design, master_seed=11)
    for i in range(8):
        hbf = plan_session("hbf_collection", config, i).conditions[1:]
        want = cb.order_for(design, config.candidate_hbfs, i, 11, STREAM_HBF)
        assert hbf == [f"guided:{h}" for h in want]
        ev = plan_session("evaluation", config, i).conditions
        assert ev == cb.order_for(
            design, ["wizard_of_oz", "natural_bc", "guided_bc"], i, 11, STREAM_POLICIES
        )
        rbf = plan_session("rbf_interpretation", config, i).conditions
        assert _rbf_order(rbf) == cb.order_for(
            design, config.candidate_rbfs, i, 11, cb.STREAM_FACTORS
        )
        pairs = cb.mode_pairs(cb.mode_order_for(len(config.candidate_rbfs), i, 11))
        for k, rbf_id in enumerate(config.candidate_rbfs):
            first = next(c for c in rbf if c.endswith(f":{rbf_id}"))
            assert first.split(":")[0] == ("normal", "diversion")[pairs[k][0]]


@pytest.mark.parametrize("kind", KINDS)
def test_williams_rows_balanced_over_a_full_cycle(kind: str) -> None:
    config = StudyConfig(order_design="williams", master_seed=3)
    if kind == "hbf_collection":
        names = [f"guided:{h}" for h in config.candidate_hbfs]
    elif kind == "rbf_interpretation":
        names = list(config.candidate_rbfs)
    else:
        names = ["wizard_of_oz", "natural_bc", "guided_bc"]
    m = cb.cycle_length("williams", len(names))
    table_rows = order_table(kind, config, 2 * m)
    if kind == "hbf_collection":
        rows = [r[1:] for r in table_rows]
    elif kind == "rbf_interpretation":
        rows = [_rbf_order(r) for r in table_rows]
    else:
        rows = table_rows
    for c in range(2):
        table = [[names.index(x) for x in row] for row in rows[c * m : (c + 1) * m]]
        report = cb.balance_report(table, len(names))
        assert report["position_balanced"] and report["carryover_balanced"], report


def _published_config(published) -> StudyConfig:
    return StudyConfig(
        order_design="published",
        published_orders={
            "factor_orders_list": published.factor_orders,
            "mode_orders_list": published.mode_orders,
            "baseline_orders_list": published.baseline_orders,
        },
    )


def test_published_design_plans_the_published_sessions(published) -> None:
    """The published reader places every stored episode from the files; our plans must put
    the same conditions at the same positions and blocks."""
    config = _published_config(published)
    for experiment, kind in ((ROBOT_FACTOR, "rbf_interpretation"), (EVALUATION, "evaluation")):
        eps = [e for e in published.episodes if e.experiment == experiment]
        subjects = sorted({e.subject for e in eps})
        assert len(subjects) >= 15
        for subject in subjects:
            plan = plan_session(kind, config, subject - 1)
            seen = {(e.position, e.condition, e.block) for e in eps if e.subject == subject}
            assert seen == {(s.position, s.condition, s.block) for s in plan.sections}


def test_published_design_needs_its_lists(published) -> None:
    config = _published_config(published)
    with pytest.raises(ValueError, match="hbf_orders_list"):
        plan_session("hbf_collection", config, 0)
    n = len(published.baseline_orders)
    with pytest.raises(ValueError, match=f"{n} rows"):
        plan_session("evaluation", config, n)
    subset = config.model_copy(update={"candidate_rbfs": ["RBF-1", "RBF-2"]})
    with pytest.raises(ValueError, match="not the candidates"):
        plan_session("rbf_interpretation", subset, 0)


# ---------------------------------------------------------------------------------------------
# Walks


@pytest.mark.parametrize("kind", KINDS)
def test_full_walk(kind: str) -> None:
    plan = PLANS[kind]
    facts, steps = drive(plan)
    assert steps[0].kind == "consent"
    expected: list[tuple[str, tuple[int, int] | None]] = []
    for s in plan.sections:
        for t in s.trials:
            expected.append(("instructions", t.key))
            if t.needs_rating:
                expected.append(("rating", t.key))
        if s.break_after:
            expected.append(("break", None))
    walked = [(st.kind, st.trial.key if st.trial else None) for st in steps[1:-2]]
    assert walked == expected
    assert [st.kind for st in steps[-2:]] == ["done", "done"]
    assert facts.status == "completed" and facts.consent_version == "v1"
    for t in plan.trials:
        tf = facts.trial(t.key)
        assert len(tf.episodes) == 1
        assert tf.rated == ({tf.episodes[0].id} if t.needs_rating else frozenset())
    ids = [ep.id for tf in facts.trials.values() for ep in tf.episodes]
    assert len(ids) == len(set(ids)) == len(plan.trials)
    assert progress(plan, facts)["done"] == progress(plan, facts)["total"] == len(plan.trials)
    if kind == "evaluation":
        assert facts.breaks_taken == {1, 2}


def test_rating_step_targets_the_latest_usable_episode() -> None:
    plan = PLANS["rbf_interpretation"]
    key = plan.trials[0].key
    facts = SessionFacts(
        consented=True,
        status="running",
        trials={key: TrialFacts((EpisodeFact(4), EpisodeFact(5, excluded=True)))},
    )
    step = next_step(plan, facts)
    assert (step.kind, step.trial.key, step.episode_id) == ("rating", key, 4)


def test_resume_after_controller_crash_records_again() -> None:
    plan = PLANS["rbf_interpretation"]
    key = plan.trials[0].key
    # As rebuilt from the database after a restart: plain containers are accepted.
    facts = SessionFacts(
        consented=True,
        consent_version="v1",
        status="running",
        trials={key: TrialFacts([EpisodeFact(9, incomplete=True)])},  # type: ignore[arg-type]
    )
    step = next_step(plan, facts)
    assert (step.kind, step.trial.key) == ("record", key)
    refused(plan, facts, Action("rate", episode_id=9), "no rating is due")
    refused(plan, facts, Action("redo", episode_id=9, reason="crash"), "no recorded episode")
    validate_action(plan, facts, Action("start_recording", trial=key))
    facts = apply_action(plan, facts, Action("episode_recorded", trial=key, episode_id=10))
    step = next_step(plan, facts)
    assert (step.kind, step.episode_id) == ("rating", 10)
    assert [e.id for e in facts.trial(key).episodes] == [9, 10]  # the incomplete one is kept
    # The incomplete recording was the controller's; a late resend of it changes nothing.
    assert is_noop(plan, facts, Action("episode_recorded", trial=key, episode_id=9))


def test_resume_with_recorded_but_unrated_episode_asks_for_its_rating() -> None:
    plan = PLANS["evaluation"]
    facts = at_step(plan, "rating", 2)
    step = next_step(plan, facts)
    rebuilt = SessionFacts(
        consented=facts.consented,
        status=facts.status,
        trials={k: TrialFacts(list(v.episodes), set(v.rated)) for k, v in facts.trials.items()},
        breaks_taken=set(facts.breaks_taken),
    )
    assert next_step(plan, rebuilt) == step and step.kind == "rating"
    assert step.episode_id == facts.trial(step.trial.key).episodes[-1].id
    refused(plan, facts, Action("start_recording", trial=step.trial.key), "must be rated first")
    refused(plan, facts, Action("rate", episode_id=step.episode_id + 1), "not the one to rate")
    after = apply_action(plan, facts, Action("rate", episode_id=step.episode_id))
    # A retried submit of the same rating changes nothing, also once the step has moved on.
    assert is_noop(plan, after, Action("rate", episode_id=step.episode_id))
    assert apply_action(plan, after, Action("rate", episode_id=step.episode_id)) is after


def test_redo_at_rating_records_again_and_rates_the_new_episode() -> None:
    plan = PLANS["rbf_interpretation"]
    facts = at_step(plan, "rating", 3)
    step = next_step(plan, facts)
    old = step.episode_id
    refused(plan, facts, Action("redo", episode_id=old), "needs a reason")
    refused(plan, facts, Action("redo", episode_id=old, reason="  "), "needs a reason")
    refused(plan, facts, Action("redo", episode_id=1, reason="x"), "cannot be redone")
    facts = apply_action(plan, facts, Action("redo", episode_id=old, reason="looked away"))
    assert facts.trial(step.trial.key).episodes[-1].excluded
    again = next_step(plan, facts)
    assert (again.kind, again.trial) == ("record", step.trial)
    facts = apply_action(
        plan, facts, Action("episode_recorded", trial=step.trial.key, episode_id=100)
    )
    after = next_step(plan, facts)
    assert (after.kind, after.trial, after.episode_id) == ("rating", step.trial, 100)


def test_redo_of_the_trial_just_finished_without_rating() -> None:
    plan = PLANS["hbf_collection"]
    facts = at_step(plan, "instructions", 2)
    prev, cur = plan.trials[0], plan.trials[1]
    target = redo_target(plan, facts)
    assert target is not None and target[0] == prev
    facts = apply_action(plan, facts, Action("redo", episode_id=target[1], reason="froze"))
    assert next_step(plan, facts).kind == "record" and next_step(plan, facts).trial == prev
    facts = apply_action(plan, facts, Action("episode_recorded", trial=prev.key, episode_id=50))
    assert next_step(plan, facts).trial == cur
    # Once the next trial has been recorded, the earlier one is closed.
    facts = apply_action(plan, facts, Action("episode_recorded", trial=cur.key, episode_id=51))
    assert redo_target(plan, facts)[1] == 51
    refused(plan, facts, Action("redo", episode_id=50, reason="x"), "only episode 51")


def test_redo_after_a_break_is_refused() -> None:
    plan = PLANS["evaluation"]
    facts = at_step(plan, "break")
    assert redo_target(plan, facts) is not None
    facts = at_step(plan, "instructions", 2)
    assert facts.breaks_taken == {1} and redo_target(plan, facts) is None


def test_skip() -> None:
    plan = PLANS["hbf_collection"]
    facts = at_step(plan, "instructions", 2)
    cur = next_step(plan, facts).trial
    refused(plan, facts, Action("skip", trial=cur.key), "needs a reason")
    refused(plan, facts, Action("skip", trial=plan.trials[3].key, reason="x"), "current trial")
    facts = apply_action(plan, facts, Action("skip", trial=cur.key, reason="wrist pain"))
    assert next_step(plan, facts).trial == plan.trials[2]
    assert trial_finished(cur, facts.trial(cur.key))
    prog = progress(plan, facts)
    assert (prog["done"], prog["skipped"], prog["total"]) == (2, 1, len(plan.trials))
    assert [s["status"] for s in prog["sections"]][:3] == ["done", "done", "current"]
    facts, steps = drive(plan, facts, first_id=500)
    assert facts.status == "completed" and facts.trial(cur.key).episodes == ()


def test_skip_a_rating() -> None:
    plan = PLANS["evaluation"]
    facts = at_step(plan, "rating")
    step = next_step(plan, facts)
    facts = apply_action(plan, facts, Action("skip", trial=step.trial.key, reason="no answer"))
    assert next_step(plan, facts).kind == "break"


def test_pause_and_resume() -> None:
    plan = PLANS["rbf_interpretation"]
    facts = at_step(plan, "instructions", 2)
    underlying = next_step(plan, facts)
    facts = apply_action(plan, facts, Action("pause"))
    step = next_step(plan, facts)
    assert (step.kind, step.resumes, step.trial) == ("paused", "instructions", underlying.trial)
    assert is_noop(plan, facts, Action("pause"))
    key = underlying.trial.key
    refused(plan, facts, Action("start_recording", trial=key), "paused")
    refused(plan, facts, Action("skip", trial=key, reason="x"), "paused")
    # A recording that was running when the pause came is kept, not lost.
    facts = apply_action(plan, facts, Action("episode_recorded", trial=key, episode_id=77))
    step = next_step(plan, facts)
    assert (step.kind, step.resumes, step.episode_id) == ("paused", "rating", 77)
    refused(plan, facts, Action("rate", episode_id=77), "paused")
    facts = apply_action(plan, facts, Action("resume"))
    assert facts.status == "running" and is_noop(plan, facts, Action("resume"))
    assert next_step(plan, facts).kind == "rating"


def test_end_early() -> None:
    plan = PLANS["evaluation"]
    facts = at_step(plan, "rating")
    refused(plan, facts, Action("end_early"), "needs a reason")
    facts = apply_action(plan, facts, Action("end_early", reason="participant withdrew"))
    assert facts.status == "ended_early" and facts.ended_reason == "participant withdrew"
    assert next_step(plan, facts).kind == "ended"
    assert progress(plan, facts)["step"] == "ended"
    refused(plan, facts, Action("start_recording", trial=(1, 1)), "ended early")
    refused(plan, facts, Action("resume"), "ended early")
    refused(plan, facts, Action("finish"), "ended early")
    assert is_noop(plan, facts, Action("end_early", reason="again"))
    assert redo_target(plan, facts) is None


def test_break_between_evaluation_sections() -> None:
    plan = PLANS["evaluation"]
    facts = at_step(plan, "break")
    step = next_step(plan, facts)
    assert (step.section_position, step.break_seconds) == (1, 60)
    prog = progress(plan, facts)
    assert prog["done"] == 1 and prog["sections"][0]["status"] == "done"
    refused(plan, facts, Action("start_recording", trial=(2, 1)), "break after section 1")
    refused(plan, facts, Action("continue_after_break", section_position=2), "after section 1")
    refused(plan, facts, Action("continue_after_break"), "needs a section position")
    facts = apply_action(plan, facts, Action("continue_after_break", section_position=1))
    assert next_step(plan, facts).trial == plan.sections[1].trials[0]
    assert is_noop(plan, facts, Action("continue_after_break", section_position=1))


def test_consent_and_refusals_before_it() -> None:
    plan = PLANS["hbf_collection"]
    facts = SessionFacts()
    refused(plan, facts, Action("start_recording", trial=(1, 1)), "not consented")
    refused(plan, facts, Action("consent"), "needs a consent version")
    refused(plan, facts, Action("rate", episode_id=1), "no rating is due")
    refused(plan, facts, Action("dance"), "unknown action")  # type: ignore[arg-type]
    facts = apply_action(plan, facts, CONSENT)
    # Consent starts the session (the runner stores started_at then).
    assert facts.status == "running" and next_step(plan, facts).kind == "instructions"
    second = Action("consent", consent_version="v2")
    assert is_noop(plan, facts, second) and apply_action(plan, facts, second) is facts
    refused(plan, facts, Action("start_recording", trial=(2, 1)), "next trial is trial 1.1")
    refused(plan, facts, Action("start_recording", trial=(1,)), "section position")
    facts = apply_action(plan, facts, Action("start_recording", trial=(1, 1)))
    assert facts.status == "running"
    refused(plan, facts, Action("finish"), "cannot be finished yet")


def test_episode_reports_are_checked() -> None:
    plan = PLANS["rbf_interpretation"]
    facts = apply_actions(plan, [CONSENT, Action("episode_recorded", trial=(1, 1), episode_id=3)])
    assert next_step(plan, facts).kind == "rating"
    refused(plan, facts, Action("episode_recorded", trial=(2, 1), episode_id=4), "rated first")
    refused(plan, facts, Action("episode_recorded", trial=(2, 1), episode_id=3), "stored for")
    # Resending the stored episode is harmless.
    assert is_noop(plan, facts, Action("episode_recorded", trial=(1, 1), episode_id=3))


def test_step_and_progress_serialise() -> None:
    plan = PLANS["evaluation"]
    facts = at_step(plan, "rating")
    d = next_step(plan, facts).to_dict()
    assert d["kind"] == "rating" and d["trial"]["section_position"] == 1
    assert "Rating of episode" in d["message"]
    assert plan.to_dict()["sections"][0]["trials"][0]["needs_rating"] is True
    prog = progress(plan, SessionFacts())
    assert (prog["done"], prog["step"]) == (0, "consent")
    assert [s["status"] for s in prog["sections"]] == ["pending"] * 3


# ---------------------------------------------------------------------------------------------
# Property: random sequences of actions


ACTION_KINDS = (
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
)
# What a session at each step usually does next; drawn often so that the random walks get deep
# into sessions, while any action at all stays possible.
LIKELY = {
    "consent": ("consent",),
    "instructions": ("start_recording", "episode_recorded"),
    "record": ("start_recording", "episode_recorded"),
    "rating": ("rate", "rate", "redo"),
    "break": ("continue_after_break",),
    "paused": ("resume",),
    "done": ("finish", "redo"),
    "ended": ACTION_KINDS,
}


# One draw per action from a strategy built once per shape of the choice (the step's kind and
# how many trials, episode ids and sections there are to pick from), each field one flat
# sampled_from: building hypothesis strategies anew for each of the thousands of draws, and
# hs.data()'s cost per draw and per nested one_of, were most of this test's time. The odds are
# those of the nested one_of strategies they replace (each branch of a one_of equally likely,
# then each element of it): the kind is one of the likely kinds at the step, redo/skip, or any
# kind at all, a third each; the trial, episode and section are the likely one (None here) half
# the time, else any of them.
def _evenly(*branches: tuple) -> hs.SearchStrategy:
    """Like one_of(sampled_from(b) for b in branches), as one flat draw (shrinks the same way,
    to the first element of the first branch)."""
    n = math.lcm(*(len(b) for b in branches))
    return hs.sampled_from([x for b in branches for x in b * (n // len(b))])


@functools.cache
def _choices(step_kind: str, n_keys: int, n_ids: int, n_sections: int) -> hs.SearchStrategy:
    return hs.tuples(
        _evenly(LIKELY[step_kind], ("redo", "skip"), ACTION_KINDS),
        _evenly((None,), tuple(range(n_keys))),
        _evenly((None,), tuple(range(n_ids))),
        hs.sampled_from([None, "", "tracking lost", "tracking lost"]),
        hs.sampled_from([None, "v1", "v1"]),
        hs.sampled_from([False, False, True]),
        _evenly((None,), tuple(range(n_sections))),
    )


def _action(draw, plan: SessionPlan, facts: SessionFacts, next_id: int) -> Action:
    step = next_step(plan, facts)
    keys = [t.key for t in plan.trials]
    trial = step.trial.key if step.trial else keys[0]
    target = redo_target(plan, facts)
    ids = sorted(facts.episode_ids()) + [next_id]
    positions = [s.position for s in plan.sections]
    kind, i_trial, i_id, reason, consent_version, incomplete, i_section = draw(
        _choices(step.kind, len(keys), len(ids), len(positions))
    )
    if kind == "rate" and step.episode_id is not None:
        best = step.episode_id
    elif kind == "redo" and target is not None:
        best = target[1]
    else:
        best = next_id
    return Action(
        kind=kind,
        trial=trial if i_trial is None else keys[i_trial],
        episode_id=best if i_id is None else ids[i_id],
        reason=reason,
        consent_version=consent_version,
        incomplete=incomplete,
        section_position=(step.section_position or 1)
        if i_section is None
        else positions[i_section],
    )


def _finished(plan: SessionPlan, facts: SessionFacts) -> list[bool]:
    return [trial_finished(t, facts.trial(t.key)) for t in plan.trials]


def _check_invariants(plan: SessionPlan, before: SessionFacts, facts: SessionFacts) -> None:
    step = next_step(plan, facts)
    done = _finished(plan, facts)
    trials = list(plan.trials)
    if step.trial is not None:
        i = trials.index(step.trial)
        assert all(done[:i]), "the step is past an unfinished trial"
        assert not done[i]
    if step.kind == "break" or (step.kind == "paused" and step.resumes == "break"):
        last = max(j for j, t in enumerate(trials) if t.section_position <= step.section_position)
        assert all(done[: last + 1])
    if step.kind == "rating" or step.resumes == "rating":
        tf = facts.trial(step.trial.key)
        ep = {e.id: e for e in tf.episodes}[step.episode_id]
        assert ep.usable and ep.id not in tf.rated
    if step.kind == "done" or facts.status == "completed":
        assert all(done)
    target = redo_target(plan, facts)
    if target is not None:
        assert {e.id: e for e in facts.trial(target[0].key).episodes}[target[1]].usable
    # Nothing recorded is ever lost or doubled; exclusion, ratings and skips only accumulate.
    old = {e.id: (k, e) for k, tf in before.trials.items() for e in tf.episodes}
    new = {e.id: (k, e) for k, tf in facts.trials.items() for e in tf.episodes}
    assert sum(len(tf.episodes) for tf in facts.trials.values()) == len(new)
    assert old.keys() <= new.keys()
    for eid, (k, e) in old.items():
        k2, e2 = new[eid]
        assert k2 == k and e2.incomplete == e.incomplete and e2.excluded >= e.excluded
    for k, tf in before.trials.items():
        assert tf.rated <= facts.trial(k).rated
        assert tf.skipped is None or facts.trial(k).skipped == tf.skipped
    # At most one trial finishes per action, and only the one the session was at.
    was = _finished(plan, before)
    newly = [t for t, a, b in zip(trials, was, done, strict=True) if b and not a]
    assert len(newly) <= 1
    if newly:
        prev = next_step(plan, before)
        assert prev.trial == newly[0]


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=120, deadline=None)
@given(data=hs.data())
@pytest.mark.slow
def test_random_valid_actions_keep_the_flow_sound(kind: str, data) -> None:
    plan = PLANS[kind]
    facts = SessionFacts()
    next_id = 1
    for _ in range(data.draw(hs.integers(0, 60))):
        action = _action(data.draw, plan, facts, next_id)
        note(action)  # a failing example lists its actions, not just the raw draws
        try:
            validate_action(plan, facts, action)
        except FlowError as e:
            assert str(e)
            with pytest.raises(FlowError):
                apply_action(plan, facts, action)
            continue
        before = facts
        facts = apply_action(plan, facts, action)
        if action.episode_id == next_id:
            next_id += 1
        _check_invariants(plan, before, facts)
    # From wherever the actions left it, a smooth continuation always ends the session.
    final, steps = drive(plan, facts, first_id=next_id)
    assert final.status in ("completed", "ended_early")
    assert all(_finished(plan, final)) or final.status == "ended_early"
