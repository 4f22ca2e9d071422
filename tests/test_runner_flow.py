"""The runner service runs the domain's state machine: after every action, the facts it loads
back from the database are exactly what ``session_flow.apply_action`` predicts (property test
over random action sequences, on a real SQLite file)."""

from __future__ import annotations

import uuid

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.domain import session_flow as flow
from app.domain.study import StudyConfig
from app.services import runner
from app.storage.models import Episode

KINDS = (
    "pause", "resume", "skip", "redo", "end_early", "finish", "record", "rate",
    "continue_after_break", "open_questionnaire", "close_questionnaire", "open_rating",
)  # fmt: skip


def _record(db, session_id: int) -> flow.Action | None:
    """What the controller does: store an episode for the pending trial; the action the
    domain sees for it."""
    with db.write() as s:
        ld = runner._load(s, session_id)
        step = flow._pending(ld.plan, ld.facts)
        if step.kind not in ("instructions", "record") or step.trial is None:
            return None
        if not ld.facts.consented or ld.facts.status in ("completed", "ended_early"):
            return None
        ep = Episode(trial_id=ld.trial_ids[step.trial.key], study_id=ld.study.id, n_steps=0)
        s.add(ep)
        s.flush()
        return flow.Action("episode_recorded", trial=step.trial.key, episode_id=ep.id)


def _action(kind: str, facts: flow.SessionFacts, plan: flow.SessionPlan) -> flow.Action:
    step = flow.next_step(plan, facts)
    trial = step.trial.key if step.trial else (1, 1)
    eid = step.episode_id or next(iter(facts.episode_ids()), 1)
    target = flow.redo_target(plan, facts)
    return {
        "pause": flow.Action("pause"),
        "resume": flow.Action("resume"),
        "skip": flow.Action("skip", trial=trial, reason="robot fault"),
        "redo": flow.Action("redo", episode_id=target[1] if target else eid, reason="looked away"),
        "end_early": flow.Action("end_early", reason="participant left"),
        "finish": flow.Action("finish"),
        "rate": flow.Action("rate", episode_id=eid),
        "continue_after_break": flow.Action(
            "continue_after_break", section_position=step.section_position or 1
        ),
        "open_questionnaire": flow.Action("open_questionnaire", blocks=("godspeed_likeability",)),
        "close_questionnaire": flow.Action("close_questionnaire"),
        "open_rating": flow.Action("open_rating", episode_id=eid),
    }[kind]


@settings(
    max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(kinds=st.lists(st.sampled_from(KINDS), min_size=3, max_size=14))
def test_the_runner_stores_what_the_domain_predicts(db, kinds):
    cfg = StudyConfig(questionnaires=["godspeed_likeability"], master_seed=2)
    # Hypothesis reuses the database across examples, and study names are unique.
    sid = runner.create_study(db, f"flow {uuid.uuid4().hex[:8]}", "evaluation", cfg, "test")
    session_id = runner.add_participant(db, sid, None, "test")["session_id"]
    runner.act(db, session_id, flow.Action("consent", consent_version="v1"), "test")
    for kind in kinds:
        with db.read() as s:
            ld = runner._load(s, session_id)
        if kind == "record":
            action = _record(db, session_id)
            if action is None:
                continue
            # The episode row is the controller's; the domain's fact is the same recording.
            expected = flow.apply_action(ld.plan, ld.facts, action)
        elif kind == "rate":
            # A rating is stored by the tablet; the runner is told nothing else.
            continue
        else:
            action = _action(kind, ld.facts, ld.plan)
            try:
                expected = flow.apply_action(ld.plan, ld.facts, action)
            except flow.FlowError:
                try:
                    runner.act(db, session_id, action, "test")
                except runner.RunnerError as e:
                    assert e.status == 409  # refused by the same rule
                    continue
                raise AssertionError(f"the runner accepted a refused {action}") from None
            runner.act(db, session_id, action, "test")
        with db.read() as s:
            got = runner._load(s, session_id).facts
        assert got == expected, (kind, got, expected)
