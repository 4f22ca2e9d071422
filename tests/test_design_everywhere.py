"""Issue #24 item 3: every page and the runner's instructions state the study's own design.

A study whose every design value differs from the default (r_div, rating question and its five
labels, consent text, a questionnaire block, trials, orders' design and seed) is created through
the HTTP API, one participant walks a few steps with the controller recording, and every page of
the study (study page, edit page, session page, timeline, results, running, the tablet's page and
state at each of its states, the session view's instructions) is read: none of the defaults'
wording appears, the study's own values do.
"""

from __future__ import annotations

import time
import uuid
from typing import Any

import pytest

from app.domain import session_flow as flow
from app.domain.design import design_view
from app.domain.study import DEFAULT_RATING_ANCHORS, DEFAULT_RATING_QUESTION, StudyConfig
from tests.conftest import start_controller

QUESTION = "How comfortable did the robot's greeting make you feel?"
LABELS = ["not at all", "slightly", "moderately", "very", "completely"]
CONSENT = "I agree that my arm movements are recorded for this greeting study (lab form B-7)."
# What a page would say if it fell back on the defaults (the fist bump's question and labels,
# r_div 0.5, the old instruction sentence).
DEFAULT_WORDING = (
    DEFAULT_RATING_QUESTION,
    "very poor",
    "excellent",
    "rate how well the robot performed",
    "r_div is 0.5",
    "r_div = 0.5",
    "r_div 0.5",
)


def _own_design(**extra: Any) -> dict[str, Any]:
    return {
        "rating_question": QUESTION,
        "rating_anchors": LABELS,
        "consent_text": CONSENT,
        "questionnaires": ["godspeed_likeability"],
        "order_design": "latin",
        "step_period": 0.02,  # the pages are under test, not the robot's pace: 1.2 s episodes
        **extra,
    }


def _no_default(where: str, text: str) -> None:
    low = text.lower()
    found = [w for w in DEFAULT_WORDING if w.lower() in low]
    assert found == [], f"{where} states the default design: {found}"
    # The default labels in between the ends ("poor", "fair", "good") are ordinary words: a
    # page listing the default scale has them beside their points.
    middle = [f"{i} {a}" for i, a in enumerate(DEFAULT_RATING_ANCHORS, start=1)][1:-1]
    assert [m for m in middle if m in low] == [], where


def _wait(client, sid: int, kinds: tuple[str, ...], timeout: float = 30) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        v = client.get(f"/api/sessions/{sid}").json()
        if v["step"]["kind"] in kinds:
            return v
        assert time.monotonic() < deadline, f"session {sid} stuck at {v['step']}"
        time.sleep(0.1)


def _wait_idle(client, timeout: float = 20) -> None:
    deadline = time.monotonic() + timeout
    while client.get("/api/controller/state").json()["running"]:
        assert time.monotonic() < deadline, "the controller is still recording"
        time.sleep(0.1)


def _record(client, sid: int) -> dict[str, Any]:
    _wait_idle(client)
    r = client.post(f"/api/sessions/{sid}/record")
    assert r.status_code == 200, r.text
    # "record" is the step while the episode being recorded is still incomplete.
    return _wait(client, sid, ("rating", "instructions", "break", "done"))


class Pages:
    """Reads every page of one study and session; each read is checked for the defaults."""

    def __init__(self, exp, tablet, study: int, sid: int) -> None:
        self.exp, self.tablet, self.study, self.sid = exp, tablet, study, sid
        self.token: str | None = None
        self.seen: dict[str, str] = {}

    def get(self, name: str, client, url: str) -> str:
        r = client.get(url)
        assert r.status_code == 200, (url, r.status_code, r.text[:300])
        _no_default(name, r.text)
        self.seen[name] = r.text
        return r.text

    def tablet_now(self, state: str) -> dict[str, Any]:
        assert self.token is not None
        self.get(f"tablet page ({state})", self.tablet, f"/t/{self.token}")
        self.get(f"tablet state ({state})", self.tablet, f"/api/tablet/{self.token}/state")
        page = self.seen[f"tablet page ({state})"]
        # The page itself is rendered with the study's question and labels.
        assert QUESTION.replace("'", "&#39;") in page and all(label in page for label in LABELS)
        return self.tablet.get(f"/api/tablet/{self.token}/state").json()

    def experimenter_pages(self, step: str) -> None:
        s, sid = self.study, self.sid
        for name, url in {
            "study page": f"/studies/{s}",
            "edit page": f"/studies/{s}/edit",
            "session page": f"/sessions/{sid}",
            "timeline": f"/sessions/{sid}/timeline",
            "results page": f"/studies/{s}/results",
            "running": "/running",
            "session view": f"/api/sessions/{sid}",
            "design JSON": f"/api/studies/{s}/design",
            "overview JSON": f"/api/studies/{s}/overview",
        }.items():
            self.get(f"{name} ({step})", self.exp, url)


def _start(exp, tablet, kind: str, config: dict[str, Any]) -> Pages:
    r = exp.post(
        "/api/studies",
        json={"name": f"own design {kind} {uuid.uuid4().hex[:6]}", "kind": kind, "config": config},
    )
    assert r.status_code == 201, r.text
    study = r.json()["id"]
    p = exp.post(f"/api/studies/{study}/participants", json={})
    assert p.status_code == 201, p.text
    return Pages(exp, tablet, study, p.json()["session_id"])


def _consent(pages: Pages) -> None:
    exp, sid = pages.exp, pages.sid
    pages.experimenter_pages("before consent")
    # Before the first session the edit form holds the study's own values.
    edit = pages.seen["edit page (before consent)"]
    assert QUESTION.replace("'", "&#39;") in edit and all(label in edit for label in LABELS)
    pages.token = exp.post(f"/api/sessions/{sid}/tablet").json()["token"]
    st = pages.tablet_now("consent")
    assert st["consent"] == CONSENT
    v = exp.get(f"/api/sessions/{sid}").json()
    assert v["step"]["kind"] == "consent" and v["consent_text"] == CONSENT
    r = exp.post(
        f"/api/sessions/{sid}/actions",
        json={"kind": "consent", "consent_version": v["consent_version"]},
    )
    assert r.status_code == 200, r.text


def _rate_on_tablet(pages: Pages, value: int) -> None:
    exp, sid = pages.exp, pages.sid
    v = exp.get(f"/api/sessions/{sid}").json()
    assert v["step"]["kind"] == "rating", v["step"]
    eid = v["step"]["episode_id"]
    locked = pages.tablet_now("locked, before the rating opens")
    assert not locked["open"] and locked["answer"] is None and locked["question"] is None
    exp.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": eid})
    st = pages.tablet_now("rating open")
    assert st["open"] and st["question"] == QUESTION
    assert [st["anchors"][str(i)] for i in range(1, 6)] == LABELS
    body = {"value": value, "client_request_id": uuid.uuid4().hex, "episode_id": eid}
    assert pages.tablet.post(f"/api/tablet/{pages.token}/ratings", json=body).status_code == 201
    st = pages.tablet_now("answered, changeable")
    assert st["answer"]["value"] == value


def _instructions(pages: Pages) -> list[str]:
    plan = pages.exp.get(f"/api/sessions/{pages.sid}").json()["plan"]
    return [t["participant_instructions"] for s in plan["sections"] for t in s["trials"]]


def _check_rated_design(pages: Pages) -> None:
    """The study's own question and labels on the study page, in the instructions."""
    read_out = _instructions(pages)
    assert read_out and all(QUESTION in text for text in read_out)
    assert all(f"1 {LABELS[0]} … 5 {LABELS[-1]}" in text for text in read_out)
    study = pages.seen["study page (after ratings)"]
    assert QUESTION.replace("'", "&#39;") in study
    assert " · ".join(f"{i} {label}" for i, label in enumerate(LABELS, start=1)) in study
    # The ratings table's scale is the study's.
    assert f"1 {LABELS[0]} … 5 {LABELS[-1]}" in study
    for name in ("study page (after ratings)", "results page (after ratings)"):
        text = pages.seen[name]
        assert CONSENT in text and "Please rate your impression of the robot" in text, name
        assert "balanced Latin square" in text, name


def test_the_design_view_reads_the_studys_own_values():
    cfg = StudyConfig(**_own_design(r_div=0.4, master_seed=11))
    d = design_view("rbf_interpretation", cfg)
    assert (d.r_div, d.rating_question, d.master_seed) == (0.4, QUESTION, 11)
    assert [
        label for _, label in d.anchors
    ] == LABELS and d.scale_phrase == "1 not at all … 5 completely"
    assert [b.id for b in d.questionnaires] == ["godspeed_likeability"]
    assert d.trials_per_participant == 2 * len(cfg.candidate_rbfs) and d.rated
    ev = design_view("evaluation", StudyConfig(evaluation_trials=3, models={"natural": 4}))
    assert ev.r_div is None and [s.trials for s in ev.sections] == [3, 3, 3]
    assert [s.detail for s in ev.sections][1:] == ["BC model #4", "no BC model chosen yet"]
    hbf = design_view("hbf_collection", {"natural_trials": 2})  # a stored row's JSON
    assert not hbf.rated and hbf.sections[0].trials == 2
    assert hbf.trials_per_participant == 2 + len(StudyConfig().candidate_hbfs)
    # The runner's instruction before a rated trial reads out the same question and ends.
    plan = flow.plan_session("rbf_interpretation", cfg, 0)
    assert all(QUESTION in t.participant_instructions for t in plan.trials)
    assert all("1 not at all … 5 completely" in t.participant_instructions for t in plan.trials)


@pytest.mark.slow
def test_rbf_and_evaluation_pages_say_the_studys_own_design(imported_db, client_for):
    exp = client_for(imported_db)
    tablet = client_for(imported_db, role=None)
    # Evaluation: a seed whose first participant starts with the Wizard-of-Oz section, so the
    # walk records without BC models (their sections need trained ones).
    ev_cfg = _own_design(evaluation_trials=2)
    seed = next(
        i
        for i in range(1, 200)
        if flow.plan_session("evaluation", StudyConfig(**ev_cfg, master_seed=i), 0)
        .sections[0]
        .condition
        == "wizard_of_oz"
    )
    with start_controller(imported_db.url) as ctl:
        exp.app.state.settings.controller_url = ctl

        rbf = _start(exp, tablet, "rbf_interpretation", _own_design(r_div=0.4, master_seed=11))
        _consent(rbf)
        assert _record(rbf.exp, rbf.sid)["step"]["kind"] == "rating"
        _rate_on_tablet(rbf, 2)
        assert _record(rbf.exp, rbf.sid)["step"]["kind"] == "rating"  # the second run, unrated
        rbf.tablet_now("locked after the answer was moved on from")
        rbf.experimenter_pages("after ratings")
        _check_rated_design(rbf)
        for name in ("study page (after ratings)", "results page (after ratings)"):
            assert 'r_div</dt><dd id="design-r-div">0.4' in rbf.seen[name], name
        assert "(the design's r_div is 0.4)" in rbf.seen["results page (after ratings)"]
        assert "master seed 11" in rbf.seen["study page (after ratings)"]
        view = rbf.exp.get(f"/api/sessions/{rbf.sid}").json()
        diversion = [
            t["experimenter_instructions"]
            for s in view["plan"]["sections"]
            for t in s["trials"]
            if t["condition"].startswith("diversion")
        ]
        assert diversion and all("r_div = 0.4" in text for text in diversion)

        ev = _start(exp, tablet, "evaluation", {**ev_cfg, "master_seed": seed})
        _consent(ev)
        for trial in (1, 2):
            assert _record(ev.exp, ev.sid)["step"]["kind"] == "rating"
            _rate_on_tablet(ev, trial + 2)
        assert _wait(ev.exp, ev.sid, ("break",))["step"]["section_position"] == 1
        ev.experimenter_pages("after ratings")
        _check_rated_design(ev)
        study = ev.seen["study page (after ratings)"]
        assert 'id="design-trials">6,' in study  # 3 sections × 2 trials
        assert "Trial 2 of 2" in ev.seen["session view (after ratings)"]
        assert "r_div" not in ev.seen["results page (after ratings)"]

        # HBF collection: no ratings; its natural trials, consent and questionnaire are its own.
        hbf = _start(exp, tablet, "hbf_collection", _own_design(natural_trials=2, master_seed=5))
        _consent(hbf)
        assert _record(hbf.exp, hbf.sid)["step"]["trial"]["trial_position"] == 2
        hbf.tablet_now("between natural trials")
        hbf.experimenter_pages("after a trial")
        study = hbf.seen["study page (after a trial)"]
        assert CONSENT in study and "master seed 5" in study
        assert 'id="design-trials">6, none rated' in study  # 2 natural + one guided per HBF (4)
        assert "Natural trial 2 of 2" in hbf.seen["session view (after a trial)"]
