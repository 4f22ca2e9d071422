"""The controller process over real HTTP: uvicorn in a subprocess on a free loopback port, the
simulated robots, poses replayed from a published WoZ episode, and the study's SQLite file."""

from __future__ import annotations

import json
import os
import time

import httpx
import pytest
from sqlalchemy import func, select

from app.storage.models import Episode, Section, Step, Trial
from app.storage.repo import list_episodes
from tests.conftest import start_controller

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def controller(imported_db):
    with start_controller(imported_db.url) as base:
        yield base


def _woz_and_trial(db) -> tuple[int, int]:
    with db.read() as s:
        infos, _ = list_episodes(s, study_id=3, condition="wizard_of_oz")
    src = next(i for i in infos if i.subject_number == 4)
    with db.write() as s:
        last = s.scalar(select(func.max(Trial.position)).where(Trial.section_id == src.section_id))
        trial = Trial(section_id=src.section_id, position=(last or 0) + 1)
        s.add(trial)
        s.flush()
        assert s.get(Section, src.section_id).condition == "wizard_of_oz"
        return src.id, trial.id


def _wait_idle(base, timeout=15.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = httpx.get(base + "/state").json()
        if not st["running"]:
            return st
        time.sleep(0.1)
    raise AssertionError("episode did not end")


def test_episode_live_stream_and_estop(controller, imported_db):
    base = controller
    replay, trial = _woz_and_trial(imported_db)
    body = {"trial_id": trial, "mode": "wizard_of_oz", "study_id": 3, "replay_episode_id": replay}
    r = httpx.post(base + "/episodes", json=body)
    assert r.status_code == 200, r.text
    eid = r.json()["episode_id"]
    assert httpx.post(base + "/episodes", json=body).status_code == 409  # one at a time

    # The live stream while the episode runs: count messages over one second.
    t0, n, last = time.monotonic(), 0, None
    with httpx.stream("GET", base + "/live", timeout=10) as resp:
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

    # E-stop during a second episode: it ends at once, stays incomplete, and blocks new ones.
    with imported_db.write() as s:
        t2 = Trial(section_id=s.get(Trial, trial).section_id, position=99)
        s.add(t2)
        s.flush()
        trial2 = t2.id
    eid2 = httpx.post(base + "/episodes", json={**body, "trial_id": trial2}).json()["episode_id"]
    time.sleep(0.6)
    assert httpx.post(base + "/estop").json()["estop"] is True
    st = _wait_idle(base, 2.0)
    assert st["estop"] is True and st["last_episode"]["estopped"] is True
    q1 = st["joints"]
    time.sleep(0.3)
    assert httpx.get(base + "/state").json()["joints"] == q1  # nothing moves
    assert httpx.post(base + "/episodes", json={**body, "trial_id": trial2}).status_code == 409
    with imported_db.read() as s:
        ep2 = s.get(Episode, eid2)
        assert ep2.incomplete and "estopped" in ep2.flags and 0 < ep2.n_steps < 60
    assert httpx.post(base + "/estop/release").json()["estop"] is False
    assert httpx.get(base + "/").status_code == 200


def test_bad_requests(controller, imported_db):
    base = controller
    assert httpx.post(base + "/episodes", json={"trial_id": 1, "mode": "dance"}).status_code == 422
    r = httpx.post(base + "/episodes", json={"trial_id": 10**6, "mode": "wizard_of_oz",
                                             "replay_episode_id": 1})  # fmt: skip
    assert r.status_code == 404
