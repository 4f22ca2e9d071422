"""The controller process over real HTTP: uvicorn in a subprocess on a free loopback port, the
simulated robots, poses replayed from a published WoZ episode, and the study's SQLite file."""

from __future__ import annotations

import json
import os
import time

import httpx
import pytest
from sqlalchemy import func, select

from app import signing
from app.services.controller_client import ControllerClient
from app.storage.models import Episode, Step, Trial
from tests.conftest import replay_and_trial, start_controller

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def controller(imported_db):
    with start_controller(imported_db.url) as base:
        yield base


def ctl(base: str) -> ControllerClient:
    """The web server's side: commands signed with the secret both processes share."""
    return ControllerClient(base, os.environ["APP_SECRET_KEY"])


def _woz_and_trial(db) -> tuple[int, int]:
    src, trial = replay_and_trial(
        db,
        "wizard_of_oz",
        study_id=3,
        pick=lambda infos: next(i for i in infos if i.subject_number == 4),
    )
    return src.id, trial


def _wait_idle(base, timeout=15.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = httpx.get(base + "/state").json()
        if not st["running"]:
            return st
        time.sleep(0.1)
    raise AssertionError("episode did not end")


@pytest.mark.slow
def test_episode_live_stream_and_estop(controller, imported_db):
    base = controller
    replay, trial = _woz_and_trial(imported_db)
    body = {"trial_id": trial, "mode": "wizard_of_oz", "study_id": 3, "replay_episode_id": replay}
    r = ctl(base).post("/episodes", body)
    assert r.status_code == 200, r.text
    eid = r.json()["episode_id"]
    assert ctl(base).post("/episodes", body).status_code == 409  # one at a time

    # The live stream while the episode runs: count messages over one second.
    t0, n, last = time.monotonic(), 0, None
    live_headers = {
        signing.HEADER: signing.sign_request(os.environ["APP_SECRET_KEY"], "GET", "/live")
    }
    with httpx.stream("GET", base + "/live", headers=live_headers, timeout=10) as resp:
        for line in resp.iter_lines():
            if line.startswith("data: "):
                last = json.loads(line[6:])
                n += 1
            if time.monotonic() - t0 >= 1.0:
                break
    rate = n / (time.monotonic() - t0)
    assert rate >= 10, rate
    assert last["episode_id"] == eid and last["mode"] == "wizard_of_oz"
    assert last["skeleton"] is None or len(last["skeleton"]["wrist"]) == 3

    st = _wait_idle(base)
    assert st["last_episode"]["steps"] == 60 and st["health"] == "ok"
    assert {"p50", "p99"} <= set(st["timing"]["total"])
    with imported_db.read() as s:
        ep = s.get(Episode, eid)
        n_steps = s.scalar(select(func.count()).where(Step.episode_id == eid))
        assert not ep.incomplete and ep.n_steps == 60 == n_steps and ep.content_hash
        # Where its poses came from: the replayed episode.
        assert ep.flags == ["mode:wizard_of_oz", f"pose:replay:episode {replay}"]

    # E-stop during a second episode: it ends at once, stays incomplete, and blocks new ones.
    with imported_db.write() as s:
        t2 = Trial(section_id=s.get(Trial, trial).section_id, position=99)
        s.add(t2)
        s.flush()
        trial2 = t2.id
    eid2 = ctl(base).post("/episodes", {**body, "trial_id": trial2}).json()["episode_id"]
    time.sleep(0.6)
    assert httpx.post(base + "/estop").json()["estop"] is True
    st = _wait_idle(base, 2.0)
    assert st["estop"] is True and st["last_episode"]["estopped"] is True
    q1 = st["joints"]
    time.sleep(0.3)
    assert httpx.get(base + "/state").json()["joints"] == q1  # nothing moves
    assert ctl(base).post("/episodes", {**body, "trial_id": trial2}).status_code == 409
    with imported_db.read() as s:
        ep2 = s.get(Episode, eid2)
        assert ep2.incomplete and "estopped" in ep2.flags and 0 < ep2.n_steps < 60
    assert ctl(base).post("/estop/release").json()["estop"] is False


def test_bad_requests(controller, imported_db):
    base = controller
    assert ctl(base).post("/episodes", {"trial_id": 1, "mode": "dance"}).status_code == 422
    r = ctl(base).post("/episodes", {"trial_id": 10**6, "mode": "wizard_of_oz",
                                             "replay_episode_id": 1})  # fmt: skip
    assert r.status_code == 404


@pytest.mark.slow
def test_delay_diversion_is_sized_with_the_study_prior(controller, imported_db, published):
    """diversion:RBF-1 takes its prior from the study's normal runs and records what it chose."""
    from app.controller.diversion_prior import study_prior
    from app.domain.diversion import phi_prior_steps, reference_phi
    from app.domain.robots.pepper import hand_pose

    src, trial_id = replay_and_trial(imported_db, "normal:RBF-1")
    t0 = time.monotonic()
    want = study_prior(imported_db, src.study_id, "RBF-1")
    print(f"\nstudy prior {want} in {time.monotonic() - t0:.2f} s")
    # The same prior from the published files directly (not through the database).
    ref = [
        reference_phi("RBF-1", e.arrays["joints"], e.arrays["human_hand"], hand_pose)
        for e in published.episodes
        if e.experiment == "robot_factor_experiment" and e.condition.startswith("normal:")
    ]
    assert want.phi_prior_steps is not None
    assert want.phi_prior_steps == phi_prior_steps(ref)
    assert want.reference_episodes == len(ref)

    body = {"trial_id": trial_id, "mode": "diversion:RBF-1", "study_id": src.study_id,
            "replay_episode_id": src.id, "steps": 40}  # fmt: skip
    r = ctl(controller).post("/episodes", body)
    assert r.status_code == 200, r.text
    eid = r.json()["episode_id"]
    st = _wait_idle(controller)
    info = st["last_episode"]["mode_info"]["diversion"]
    assert info["phi_prior_steps"] == want.phi_prior_steps
    assert info["r_div"] == 0.5 and "trigger_step" in info
    with imported_db.read() as s:
        stored = s.get(Episode, eid).mode_info
    assert stored["diversion"] == info
    # ... and goes out with the csv export, for the manipulation check elsewhere.
    import io
    import zipfile

    from app.services.exporter import export_study

    blob = b"".join(export_study(imported_db, src.study_id, "csv"))
    episodes = json.loads(zipfile.ZipFile(io.BytesIO(blob)).read("episodes.json"))
    (row,) = [e for e in episodes if e["episode_id"] == eid]
    assert row["mode_info"]["diversion"]["phi_prior_steps"] == want.phi_prior_steps
    assert httpx.get(controller + "/state").json()["robot_health"] == {}  # the simulator


@pytest.mark.slow
def test_recorded_diversion_runs_are_checked_within_the_run(controller, imported_db, client_for):
    """A controller-recorded diversion run keeps both streams; the analyses measure r inside it."""
    from app.services.analyses import AnalysisSettings, rbf_interpreter

    made, no_pose = {}, {}
    for rbf in ("RBF-4", "RBF-5"):
        src, trial_id = replay_and_trial(imported_db, f"diversion:{rbf}")
        body = {"trial_id": trial_id, "mode": f"diversion:{rbf}", "study_id": src.study_id,
                "replay_episode_id": src.id}  # fmt: skip
        r = ctl(controller).post("/episodes", body)
        assert r.status_code == 200, r.text
        made[rbf] = r.json()["episode_id"]
        st = _wait_idle(controller)
        assert not st["last_error"]
        no_pose[rbf] = st["last_episode"]["no_pose_steps"]
    res = rbf_interpreter(imported_db, src.study_id, AnalysisSettings())
    within = res["manipulation_within_run"]
    assert set(within) == {"RBF-4", "RBF-5"}  # the imported runs have no performer stream
    for rbf, eid in made.items():
        (row,) = within[rbf]["episodes"]
        assert row["episode_id"] == eid
        print(f"\n{rbf}: realised ratio inside the run {row.get('ratio')}")
        with imported_db.read() as s:
            steps = list(s.scalars(select(Step).where(Step.episode_id == eid)))
        gaps = no_pose[rbf] or any(st.performer_joints is None for st in steps)
        if gaps:
            # On a loaded machine the late loop can outrun the replayed recording (no pose, or
            # the wizard's stream has ended): the run is still listed, with why it has no ratio.
            assert "not recorded at every step" in row["reason"]
            continue
        # The commands are exact (tests/test_diversion.py); the puppet's measured joints follow
        # them through the simulated motors' speed limits, which is what the participant saw.
        assert abs(row["ratio"] - 0.5) < 0.05
    page = client_for(imported_db).get(f"/studies/{src.study_id}/results")
    assert page.status_code == 200
    assert "Within each recorded diversion run" in page.text


@pytest.mark.slow
def test_state_and_estop_answer_while_an_episode_start_waits_for_the_database(
    imported_db, monkeypatch
):
    """Starting an episode writes its row, which waits for SQLite's write lock while other
    writers hold it (a lab day's tablets: the load test saw /state time out behind it). The
    start waits; /state and the e-stop's halt do not wait with it, and the episode then starts
    and records as usual. (The timeouts below only keep a regression from hanging the run.)"""
    import threading

    from app.controller import service
    from app.controller.service import Controller, EpisodeRequest
    from tests.test_loop import wait_for

    replay, trial = _woz_and_trial(imported_db)
    c = Controller(imported_db)
    held, release, writing = threading.Event(), threading.Event(), threading.Event()
    start_row = service.EpisodeRecorder.start

    def start_and_say_so(self):
        writing.set()  # the start has done its reads and now writes the episode row
        return start_row(self)

    monkeypatch.setattr(service.EpisodeRecorder, "start", start_and_say_so)

    def writer() -> None:
        with imported_db.write():
            held.set()
            release.wait(60)

    started: dict[str, int] = {}
    req = EpisodeRequest(trial_id=trial, mode="wizard_of_oz", study_id=3,
                         replay_episode_id=replay, steps=5)  # fmt: skip
    w = threading.Thread(target=writer)
    starter = threading.Thread(target=lambda: started.update(id=c.start_episode(req)))
    try:
        w.start()
        assert held.wait(30)
        starter.start()
        assert writing.wait(30)
        answered: dict[str, object] = {}
        asker = threading.Thread(target=lambda: answered.update(state=c.state()))
        asker.start()
        asker.join(30)
        assert not release.is_set() and starter.is_alive()  # the start still waits
        assert not asker.is_alive(), "/state waited for the episode start's database write"
        state = answered["state"]
        assert isinstance(state, dict) and state["running"] is False and state["joints"]
        stopper = threading.Thread(target=c.estop)
        stopper.start()
        stopper.join(30)
        assert not stopper.is_alive(), "the e-stop waited for the episode start's database write"
        assert c.state()["estop"] and starter.is_alive()
        c.release()  # the e-stop was the test's; the episode below runs un-stopped
        release.set()
        starter.join(30)
        assert not starter.is_alive() and started["id"] > 0
        wait_for(lambda: not c.running, timeout=30)
    finally:
        release.set()
        w.join(30)
        c.close()
    with imported_db.read() as s:
        assert s.scalar(select(func.count(Step.id)).where(Step.episode_id == started["id"])) == 5
