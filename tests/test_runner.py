"""Scripted participants (oTree-style bots) walking whole sessions through the real HTTP API,
with the controller process recording every episode from the simulated Pepper."""

from __future__ import annotations

import time
import uuid

import pytest
from sqlalchemy import func, select

from app.storage.models import Demographics, Episode, Rating
from tests.conftest import start_controller


def _wait_step(client, sid, kinds, timeout=30):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = client.get(f"/api/sessions/{sid}").json()
        if v["step"]["kind"] in kinds:
            return v
        time.sleep(0.2)
    raise AssertionError(f"session {sid} stuck at {v['step']}")


def _wait_controller_idle(client, timeout=20):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if not client.get("/api/controller/state").json()["running"]:
            return
        time.sleep(0.1)
    raise AssertionError("controller still running")


def _new_session(client, kind, **config):
    r = client.post(
        "/api/studies",
        # Study names are unique: one study per call.
        json={
            "name": f"bot {kind} {uuid.uuid4().hex[:8]}",
            "kind": kind,
            "config": {"master_seed": 7, **config},
        },
    )
    assert r.status_code == 201, r.text
    study = r.json()["id"]
    p = client.post(
        f"/api/studies/{study}/participants", json={"age_band": "25-34", "robot_experience": "some"}
    )
    assert p.status_code == 201
    return study, p.json()["session_id"]


# The bots test the session's flow through the real pages, not the robot's pace: their studies
# record at 50 Hz instead of 20 Hz (same 60 steps), which cuts each episode from 3 s to 1.2 s.
FAST = {"step_period": 0.02}


def _walk(client, tablet, sid, max_trials=None, tap_twice=False):
    """Consent, then record → (rate) every trial; returns the number of trials done."""
    v = client.get(f"/api/sessions/{sid}").json()
    assert v["step"]["kind"] == "consent"
    client.post(f"/api/sessions/{sid}/actions", json={"kind": "consent", "consent_version": "v1"})
    token = client.post(f"/api/sessions/{sid}/tablet").json()["token"] if tablet else None
    done = 0
    while True:
        v = client.get(f"/api/sessions/{sid}").json()
        kind = v["step"]["kind"]
        if kind == "done" or (max_trials is not None and done >= max_trials):
            return done
        if kind == "break":
            client.post(
                f"/api/sessions/{sid}/actions",
                json={
                    "kind": "continue_after_break",
                    "section_position": v["step"]["section_position"],
                },
            )
            continue
        assert kind in ("instructions", "record"), v["step"]
        _wait_controller_idle(client)
        r = client.post(f"/api/sessions/{sid}/record")
        assert r.status_code == 200, r.text
        v = _wait_step(client, sid, ("rating", "instructions", "done", "break"))
        if v["step"]["kind"] == "rating":
            eid = v["step"]["episode_id"]
            client.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": eid})
            st = tablet.get(f"/api/tablet/{token}/state").json()
            assert st["open"] and st["episode_id"] == eid
            body = {"value": 1 + done % 5, "client_request_id": uuid.uuid4().hex, "episode_id": eid}
            assert tablet.post(f"/api/tablet/{token}/ratings", json=body).status_code == 201
            if tap_twice:
                assert tablet.post(f"/api/tablet/{token}/ratings", json=body).status_code == 200
        done += 1


@pytest.mark.slow
def test_bot_walks_an_rbf_session_and_the_results_show_it(imported_db, client_for):
    exp = client_for(imported_db)
    tablet = client_for(imported_db, role=None)
    with start_controller(imported_db.url) as ctl:
        exp.app.state.settings.controller_url = ctl
        study, sid = _new_session(exp, "rbf_interpretation", **FAST)
        done = _walk(exp, tablet, sid, tap_twice=True)
    assert done == 12  # six RBFs, a normal and a diversion run each
    with imported_db.read() as s:
        eps = list(s.scalars(select(Episode).where(Episode.study_id == study)))
        assert len(eps) == 12 and all(not e.incomplete and e.n_steps == 60 for e in eps)
        assert s.scalar(select(func.count(Rating.id)).where(Rating.session_id == sid)) == 12
        assert s.scalar(select(func.count(Demographics.participant_id))) == 1
    res = exp.get(f"/api/studies/{study}/results").json()
    assert res["n_ratings"] == 12
    assert all(v["likert"]["n"] == 1 for v in res["rbfs"].values())
    overview = exp.get(f"/api/studies/{study}/overview").json()
    assert overview["participants"][0]["done"] == 12 and overview["health"]["missing_ratings"] == []
    page = exp.get(f"/studies/{study}")
    assert "Counterbalancing" in page.text and "Data health" in page.text


@pytest.mark.slow
def test_bots_walk_hbf_and_evaluation_sessions_to_the_end(imported_db, client_for, tmp_path):
    from app.services import bc_jobs

    exp = client_for(imported_db)
    tablet = client_for(imported_db, role=None)
    with start_controller(imported_db.url) as ctl:
        exp.app.state.settings.controller_url = ctl
        _, sid = _new_session(exp, "hbf_collection", **FAST)
        assert _walk(exp, tablet, sid) == 5  # natural + one guided trial per candidate HBF
        assert (
            exp.post(f"/api/sessions/{sid}/actions", json={"kind": "finish"}).json()["status"]
            == "completed"
        )
        # Evaluation: its BC sections need models; without them the runner says so.
        _, sid2 = _new_session(exp, "evaluation")
        exp.post(f"/api/sessions/{sid2}/actions", json={"kind": "consent", "consent_version": "v1"})
        plan = exp.get(f"/api/sessions/{sid2}").json()["plan"]
        first = plan["sections"][0]["trials"][0]["controller_mode"]
        if first.startswith("bc:"):
            r = exp.post(f"/api/sessions/{sid2}/record")
            assert r.status_code == 422 and "BC model chosen" in r.json()["detail"]
        # With two (quickly trained) models the whole evaluation session runs, breaks included.
        ids = bc_jobs.train_and_store(
            imported_db, 1, ["natural", "guided"], [0], epochs=1, out_dir=tmp_path
        )
        study, sid3 = _new_session(
            exp, "evaluation", models={"natural": ids[0], "guided": ids[1]}, **FAST
        )
        assert _walk(exp, tablet, sid3) == 3
        done = exp.post(f"/api/sessions/{sid3}/actions", json={"kind": "finish"}).json()
        assert done["status"] == "completed" and done["progress"]["done"] == 3
    res = exp.get(f"/api/studies/{study}/results").json()
    assert res["n_ratings"] == 3
    assert {p: res["likert"][p]["n"] for p in ("wizard_of_oz", "natural_bc", "guided_bc")} == {
        "wizard_of_oz": 1, "natural_bc": 1, "guided_bc": 1,
    }  # fmt: skip


@pytest.mark.slow
def test_crash_of_controller_and_restart_of_server_resume_the_session(
    imported_db, client_for, tmp_path
):
    exp = client_for(imported_db)
    with start_controller(imported_db.url) as ctl:
        exp.app.state.settings.controller_url = ctl
        study, sid = _new_session(exp, "rbf_interpretation")
        exp.post(f"/api/sessions/{sid}/actions", json={"kind": "consent", "consent_version": "v1"})
        assert exp.post(f"/api/sessions/{sid}/record").status_code == 200
        time.sleep(1.2)
    # The context manager terminated the controller mid-episode (SIGTERM; the SIGKILL case
    # is covered in test_loop.py): the episode stays incomplete with its steps.
    with imported_db.read() as s:
        ep = s.scalars(select(Episode).where(Episode.study_id == study)).one()
        assert ep.n_steps < 60 or ep.incomplete
    # A "restarted server" (a new app on the same database) shows the same step: record again.
    exp2 = client_for(imported_db)
    v = exp2.get(f"/api/sessions/{sid}").json()
    assert v["step"]["kind"] == "record" and v["progress"]["done"] == 0
    with start_controller(imported_db.url) as ctl:
        exp2.app.state.settings.controller_url = ctl
        _wait_controller_idle(exp2)
        assert exp2.post(f"/api/sessions/{sid}/record").status_code == 200
        v = _wait_step(exp2, sid, ("rating",))
    with imported_db.read() as s:
        eps = list(s.scalars(select(Episode).where(Episode.study_id == study).order_by(Episode.id)))
    assert len(eps) == 2 and eps[0].incomplete and not eps[1].incomplete
    assert v["step"]["episode_id"] == eps[1].id


def test_runner_refuses_out_of_order_actions(imported_db, client_for):
    exp = client_for(imported_db)
    _, sid = _new_session(exp, "rbf_interpretation")
    r = exp.post(f"/api/sessions/{sid}/record")
    assert r.status_code == 409 and "consent" in r.json()["detail"]
    r = exp.post(f"/api/sessions/{sid}/actions", json={"kind": "skip", "trial": [1, 1]})
    assert r.status_code == 409 and "reason" in r.json()["detail"]
    exp.post(f"/api/sessions/{sid}/actions", json={"kind": "consent", "consent_version": "v1"})
    r = exp.post(
        f"/api/sessions/{sid}/actions",
        json={"kind": "skip", "trial": [1, 1], "reason": "robot fault"},
    )
    assert r.status_code == 200 and r.json()["progress"]["skipped"] == 1
    exp.post(f"/api/sessions/{sid}/actions", json={"kind": "pause"})
    r = exp.post(f"/api/sessions/{sid}/record")
    assert r.status_code == 409 and "paused" in r.json()["detail"]
    r = exp.post(
        f"/api/sessions/{sid}/actions", json={"kind": "end_early", "reason": "participant left"}
    )
    assert r.json()["status"] == "ended_early"
    # Published studies are read-only.
    r = exp.post("/api/studies/1/participants", json={})
    assert r.status_code == 403 and "published data is read-only" in r.json()["detail"]


def test_session_view_says_a_tablet_is_paired(imported_db, client_for):
    exp = client_for(imported_db)
    _, sid = _new_session(exp, "evaluation")
    assert exp.get(f"/api/sessions/{sid}").json()["tablet_paired"] is False
    exp.post(f"/api/sessions/{sid}/tablet")
    assert exp.get(f"/api/sessions/{sid}").json()["tablet_paired"] is True
    exp.delete(f"/api/sessions/{sid}/tablet")
    assert exp.get(f"/api/sessions/{sid}").json()["tablet_paired"] is False


@pytest.mark.slow
def test_exclusions_keep_data_visible_but_out_of_the_analyses(imported_db, client_for):
    from app.storage import repo
    from tests.harness.members import own_copy_of_published

    exp = client_for(imported_db)
    # Published data is read-only: the lab's own copy of the evaluation study takes exclusions.
    own_copy_of_published(imported_db, 3)
    with imported_db.read() as s:
        info = repo.list_episodes(s, 3, condition="wizard_of_oz")[0][0]
    r = exp.post(f"/api/episodes/{info.id}/exclude", json={"reason": "tracker lost the arm"})
    assert r.json() == {"id": info.id, "excluded": True, "reason": "tracker lost the arm"}
    assert exp.get(f"/api/episodes/{info.id}").json()["excluded_reason"] == "tracker lost the arm"
    res = exp.get("/api/studies/3/results").json()
    assert res["rbf"]["RBF-4"]["wizard_of_oz"]["n"] == 15
    assert any(x["episode_id"] == info.id for x in res["left_out"])
    r = exp.post(
        f"/api/participants/{info.participant_id}/exclude", json={"reason": "withdrew consent"}
    )
    assert r.status_code == 200
    res = exp.get("/api/studies/3/results").json()
    assert len(res["participants"]) == 15
    assert exp.post("/api/episodes/999999/exclude", json={"reason": "x"}).json() == {
        "detail": "episode 999999 not found"
    }
