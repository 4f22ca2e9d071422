"""A messy study: what a real lab day does to a study, walked through the real HTTP API by
scripted participants (the oTree-bots idea), for each template.

One call of :func:`walk_messy_study` creates a study, edits its design, clones it and runs the
clone (edited once more) with three participants, the controller process recording every
episode from the simulated Pepper:

* P1: consent, a tablet; a rating and a changed answer; an e-stop mid-recording and its
  release, then the trial recorded again; a redo with a reason; a pause and a resume; a
  ``kill -9`` of the controller mid-recording (the episode stays incomplete) and a restarted
  controller; the tablet re-paired; a skipped trial; every other trial; the questionnaire on
  the tablet; finish.
* P2: consent, a few trials, one episode excluded by the experimenter, an ended-early session.
* P3: consent, a few trials, then the participant excluded.

Evaluation studies need two BC models: the caller passes them (trained quickly, once).
Everything goes through the HTTP API but the controller's processes, which the harness starts
and kills itself. The :class:`MessyStudy` it returns names what it did, so that a test can
check each event in every export, page and ``verify``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from dataclasses import dataclass, field
from typing import Any

from tests.conftest import start_controller

QUESTIONNAIRE = "godspeed_likeability"
# Full-length episodes (the published layout holds 60 steps), at 50 Hz to keep the walk short.
FAST = {"step_period": 0.02}


@dataclass
class MessyStudy:
    kind: str
    study_id: int  # the clone the sessions ran in
    original_id: int  # the edited study it was cloned from (no session)
    sessions: dict[str, int] = field(default_factory=dict)  # P1/P2/P3 -> session id
    participants: dict[str, int] = field(default_factory=dict)
    estopped_episode: int | None = None
    killed_episode: int | None = None  # left incomplete by the controller's kill -9
    redone_episode: int | None = None
    excluded_episode: int | None = None
    changed_rating: tuple[int, int] | None = None  # (first value, changed value)
    skipped_trial: tuple[int, int] | None = None
    tokens: dict[str, list[str]] = field(default_factory=dict)  # tablet tokens in pairing order
    events: list[str] = field(default_factory=list)


class Controller:
    """The controller process; ``kill9`` and ``restart`` as a lab would meet them."""

    def __init__(self, database_url: str, app: Any) -> None:
        self.database_url = database_url
        self.app = app
        self.stack = ExitStack()
        self.procs: list[subprocess.Popen[bytes]] = []
        self.restarts = 0

    def start(self) -> str:
        url = self.stack.enter_context(start_controller(self.database_url, procs=self.procs))
        self.app.state.settings.controller_url = url
        return url

    def kill9(self) -> None:
        proc = self.procs[-1]
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)

    def restart(self) -> str:
        self.restarts += 1
        return self.start()

    def close(self) -> None:
        self.stack.close()


def _ok(r: Any, *codes: int) -> dict[str, Any]:
    assert r.status_code in (codes or (200,)), f"{r.request.method} {r.request.url}: {r.text}"
    return r.json() if r.content else {}


def _view(exp: Any, sid: int) -> dict[str, Any]:
    return _ok(exp.get(f"/api/sessions/{sid}"))


def _wait(pred: Any, what: str, timeout: float = 30.0) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        got = pred()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _idle(exp: Any) -> None:
    _wait(lambda: not exp.get("/api/controller/state").json()["running"], "an idle controller")


def _step(exp: Any, sid: int, *kinds: str) -> dict[str, Any]:
    return _wait(
        lambda: (v := _view(exp, sid))["step"]["kind"] in kinds and v, f"step {kinds} of {sid}"
    )


def _act(exp: Any, sid: int, kind: str, **kw: Any) -> dict[str, Any]:
    return _ok(exp.post(f"/api/sessions/{sid}/actions", json={"kind": kind, **kw}))


def _rid() -> str:
    return uuid.uuid4().hex


class Walker:
    """One session's experimenter and tablet.

    ``ctl`` is anything with ``kill9()`` and ``restart()`` (:class:`Controller` here, the real
    stack's controller process in tests/harness/soak.py). ``think``, called before each tablet
    answer, is the participant's pace (none here); ``acked`` lists every answer the tablet had
    acknowledged: (client_request_id, session id, episode id or None, item, value, status).
    """

    def __init__(self, exp: Any, tablet: Any, ctl: Any, study_id: int, m: MessyStudy):
        self.exp, self.tablet, self.ctl, self.m = exp, tablet, ctl, m
        p = _ok(exp.post(f"/api/studies/{study_id}/participants", json={"age_band": "25-34"}), 201)
        self.sid, self.pid, self.code = p["session_id"], p["participant_id"], p["code"]
        self.study_id = study_id
        self.token: str | None = None
        self.n = 0
        self.think: Callable[[], None] = lambda: None
        self.acked: list[tuple[str, int, int | None, str, int, int]] = []

    def _answer(self, route: str, body: dict[str, Any], code: int) -> None:
        assert self.token is not None
        _ok(self.tablet.post(f"/api/tablet/{self.token}/{route}", json=body), code)
        item = body.get("item", "performance")
        self.acked.append(
            (body["client_request_id"], self.sid, body.get("episode_id"), item, body["value"], code)
        )

    def consent(self) -> None:
        # The version of the text read out, as the session page sends it.
        version = _view(self.exp, self.sid)["consent_version"]
        _act(self.exp, self.sid, "consent", consent_version=version)

    def pair(self, name: str) -> str:
        self.token = _ok(self.exp.post(f"/api/sessions/{self.sid}/tablet"), 201)["token"]
        self.m.tokens.setdefault(name, []).append(self.token)
        return self.token

    def step(self) -> dict[str, Any]:
        v = _view(self.exp, self.sid)
        while v["step"]["kind"] == "break":
            v = _act(
                self.exp, self.sid, "continue_after_break",
                section_position=v["step"]["section_position"],
            )  # fmt: skip
        return v

    def start_recording(self) -> int:
        _idle(self.exp)
        # One click: a start that loads a BC policy or waits for SQLite's write lock is still
        # answered (the first BC recording of a controller process once timed out, with the
        # episode started anyway).
        return int(_ok(self.exp.post(f"/api/sessions/{self.sid}/record"))["episode_id"])

    def episode_ids(self) -> set[int]:
        q = f"study={self.study_id}&participant={self.code}&page_size=500"
        return {e["id"] for e in _ok(self.exp.get(f"/api/episodes?{q}"))["items"]}

    def record(self) -> dict[str, Any]:
        """Record the current trial to its end; the view after it."""
        eid = self.start_recording()
        # Stored once the controller is idle again and the episode is no longer incomplete.
        _wait(
            lambda: not _ok(self.exp.get(f"/api/episodes/{eid}"))["incomplete"],
            f"episode {eid} to complete",
        )
        _idle(self.exp)
        return _view(self.exp, self.sid)

    def rate(self, v: dict[str, Any], value: int | None = None) -> int:
        eid = int(v["step"]["episode_id"])
        _ok(self.exp.post(f"/api/sessions/{self.sid}/open-rating", json={"episode_id": eid}))
        self.n += 1
        value = value if value is not None else 1 + self.n % 5
        body = {"value": value, "client_request_id": _rid(), "episode_id": eid}
        self.think()
        self._answer("ratings", body, 201)
        # A duplicated tap is answered from the stored rating, never stored twice.
        self._answer("ratings", body, 200)
        return eid

    def change_answer(self, eid: int, value: int) -> None:
        """The participant changes their answer before the experimenter moves on."""
        self.think()
        body = {"value": value, "client_request_id": _rid(), "episode_id": eid}
        self._answer("ratings", body, 201)

    def _reaches(self, min_step: int) -> bool:
        """Wait for the recording just started to reach ``min_step``; False when it had ended
        already (its start answered late, and the second click found it finished)."""

        def at() -> str | None:
            st = _ok(self.exp.get("/api/controller/state"))
            if not st["running"]:
                return "ended"
            return "at" if (st.get("step") or 0) >= min_step else None

        return _wait(at, f"the recording to reach step {min_step}") == "at"

    def estop_during_recording(self) -> int | None:
        """An e-stop mid-recording and its release; the episode it stopped (None: the
        recording had ended before it could be stopped, see :meth:`_reaches`)."""
        self.step()
        eid = self.start_recording()
        if not self._reaches(5):
            return None
        _ok(self.exp.post("/api/controller/estop"))
        _idle(self.exp)
        _ok(self.exp.post("/api/controller/estop/release", json={"confirm_session_id": self.sid}))
        _step(self.exp, self.sid, "record", "instructions")
        return eid

    def kill_controller_during_recording(self) -> int | None:
        """The controller killed mid-recording and restarted; the episode left incomplete
        (None: the recording had ended before the kill, see :meth:`_reaches`)."""
        self.step()
        eid = self.start_recording()
        if not self._reaches(5):
            return None
        self.ctl.kill9()
        self.ctl.restart()
        return eid

    def repair(self, name: str) -> None:
        """The tablet paired again: the old link stops working."""
        old = self.token
        self.pair(name)
        assert self.tablet.get(f"/api/tablet/{old}/state").status_code in (404, 410)

    def skip_current(self, reason: str) -> tuple[int, int] | None:
        """Skip the current trial (if one is to be recorded); its (section, trial) position."""
        v = self.step()
        if v["step"]["kind"] not in ("instructions", "record"):
            return None
        t = v["step"]["trial"]
        key = [t["section_position"], t["trial_position"]]
        _act(self.exp, self.sid, "skip", trial=key, reason=reason)
        return key[0], key[1]

    def trial(self, value: int | None = None) -> int:
        """Record and (where the trial is rated) rate the current trial; its episode id."""
        v = self.record()
        if v["step"]["kind"] == "rating":
            return self.rate(v, value)
        return int(self.last_episode())

    def last_episode(self) -> int:
        return max(self.episode_ids())

    def walk_to_done(self) -> None:
        while (v := self.step())["step"]["kind"] != "done":
            assert v["step"]["kind"] in ("instructions", "record"), v["step"]
            self.trial()

    def questionnaire(self) -> None:
        from app.domain.questionnaires import BLOCKS

        _ok(self.exp.post(f"/api/sessions/{self.sid}/open-questionnaire"))
        for i, it in enumerate(BLOCKS[QUESTIONNAIRE].items):
            body = {"item": it.id, "value": 1 + (i + 2) % 5, "client_request_id": _rid()}
            self.think()
            self._answer("answers", body, 201)


def walk_messy_study(
    exp: Any, tablet: Any, database_url: str, kind: str, models: dict[str, int] | None = None
) -> MessyStudy:
    """The messy day for one template; see the module's docstring."""
    m = create_messy_study(exp, kind, models)
    ctl = Controller(database_url, exp.app)
    ctl.start()
    try:
        _p1(exp, tablet, ctl, m)
        _p2(exp, tablet, ctl, m)
        _p3(exp, tablet, ctl, m)
    finally:
        ctl.close()
    return m


def create_messy_study(
    exp: Any, kind: str, models: dict[str, int] | None = None, **config_: Any
) -> MessyStudy:
    """A study of this template, its design edited, cloned and the clone edited again (the
    clone is the one to run); ``config_`` overrides the messy design's values."""
    config: dict[str, Any] = {"master_seed": 11, "questionnaires": [QUESTIONNAIRE], **FAST}
    if kind == "rbf_interpretation":
        config["r_div"] = 0.4
    if kind == "hbf_collection":
        config["natural_trials"] = 2  # P1's events need six trials
    if kind == "evaluation":
        assert models, "an evaluation study needs its natural and guided BC models"
        config["models"] = models
        config["evaluation_trials"] = 2
    config |= config_
    name = f"messy {kind} {uuid.uuid4().hex[:6]}"
    original = _ok(
        exp.post("/api/studies", json={"name": name, "kind": kind, "config": config}), 201
    )
    oid = original["id"]
    # An edited design (version 2), then a clone of it, edited once more before anyone starts.
    design = _ok(exp.get(f"/api/studies/{oid}/design"))
    design["config"]["consent_text"] = "I agree to take part in this fist-bump study."
    _ok(exp.patch(f"/api/studies/{oid}", json={"config": design["config"]}))
    clone = _ok(exp.post(f"/api/studies/{oid}/clone", json={"name": name + " (run)"}), 200, 201)
    sid_ = clone["id"]
    design = _ok(exp.get(f"/api/studies/{sid_}/design"))
    design["config"]["rating_question"] = "How well did the robot greet you?"
    _ok(exp.patch(f"/api/studies/{sid_}", json={"config": design["config"]}))
    return MessyStudy(kind, sid_, oid)


def _p1(exp: Any, tablet: Any, ctl: Controller, m: MessyStudy) -> None:
    w = Walker(exp, tablet, ctl, m.study_id, m)
    m.sessions["P1"] = w.sid
    m.participants["P1"] = w.pid
    w.consent()
    w.pair("P1")
    rated = m.kind != "hbf_collection"
    # 1. A rating, then a changed answer while the experimenter has not moved on.
    eid = w.trial(value=2)
    if rated:
        w.change_answer(eid, 4)
        m.changed_rating = (2, 4)
        m.events.append("changed answer")
    # 2. An e-stop mid-recording and its release; the trial is recorded again.
    m.estopped_episode = w.estop_during_recording()
    m.events.append("e-stop")
    w.trial()
    # 3. A redo: the recorded (and rated) episode is kept, excluded, and recorded again.
    w.step()
    redone = w.trial()
    _act(exp, w.sid, "redo", episode_id=redone, reason="participant sneezed")
    m.redone_episode = redone
    m.events.append("redo")
    w.trial()
    # 4. A pause and a resume.
    _act(exp, w.sid, "pause")
    _act(exp, w.sid, "resume")
    m.events.append("pause")
    # 5. The controller killed mid-recording and restarted; the trial is recorded again.
    m.killed_episode = w.kill_controller_during_recording()
    m.events.append("controller restart")
    w.trial()
    # 6. The tablet re-paired (the old link stops working), then a skipped trial.
    w.repair("P1")
    m.events.append("re-pair")
    if (skipped := w.skip_current("robot arm overheated")) is not None:
        m.skipped_trial = skipped
        m.events.append("skip")
    w.walk_to_done()
    w.questionnaire()
    m.events.append("questionnaire")
    _act(exp, w.sid, "finish")


def _p2(exp: Any, tablet: Any, ctl: Controller, m: MessyStudy) -> None:
    w = Walker(exp, tablet, ctl, m.study_id, m)
    m.sessions["P2"] = w.sid
    m.participants["P2"] = w.pid
    w.consent()
    w.pair("P2")
    first = w.trial()
    w.trial()
    _ok(exp.post(f"/api/episodes/{first}/exclude", json={"reason": "tracker lost the arm"}))
    m.excluded_episode = first
    m.events.append("excluded episode")
    _act(exp, w.sid, "end_early", reason="participant had to leave")
    m.events.append("ended early")


def _p3(exp: Any, tablet: Any, ctl: Controller, m: MessyStudy) -> None:
    w = Walker(exp, tablet, ctl, m.study_id, m)
    m.sessions["P3"] = w.sid
    pid = m.participants["P3"] = w.pid
    w.consent()
    w.pair("P3")
    w.trial()
    w.trial()
    _ok(exp.post(f"/api/participants/{pid}/exclude", json={"reason": "withdrew consent"}))
    _act(exp, w.sid, "end_early", reason="withdrew consent")
    m.events.append("excluded participant")


def iter_events(m: MessyStudy) -> Iterator[str]:
    yield from m.events
