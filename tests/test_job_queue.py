"""The training-job queue: claims (exactly once, within the limit, on both backends), the
per-user limit, queue positions, dead workers (a real worker process killed with SIGKILL),
retry, and the dispatcher that starts queued jobs when the server starts."""

from __future__ import annotations

import os
import signal
import threading
import time
from datetime import timedelta

import pytest
from sqlalchemy import func, select

from app.services import bc_jobs, bc_training, job_queue
from app.services.job_queue import QueueConfig
from app.storage.audit import as_utc
from app.storage.db import Database
from app.storage.models import AuditEvent, Job, Study, utcnow


def _hbf(db):
    with db.read() as s:
        return s.scalar(select(Study.id).where(Study.kind == "hbf_collection"))


def _queued(db, n: int, params=None) -> list[int]:
    with db.write() as s:
        jobs = [Job(kind="train_bc", status="queued", params=params or {}) for _ in range(n)]
        s.add_all(jobs)
        s.flush()
        return [j.id for j in jobs]


def _job(db, job_id: int) -> Job:
    with db.read() as s:
        job = s.get(Job, job_id)
        assert job is not None
        return job


def _wait(fn, what: str, timeout: float = 180):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = fn()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


class FakeSpawn:
    """Stands in for the worker process where a test is about the queue, not the training."""

    def __init__(self) -> None:
        self.started: list[int] = []

    def __call__(self, job_id: int, _url: str, _config: QueueConfig) -> int:
        self.started.append(job_id)
        return 4_000_000 + job_id


def _claim_race(url: str, limit: int | None, rounds: int | None = None) -> list[list[int]]:
    """Two claimers, each with its own engine (as two servers would be), claiming at once."""
    got: list[list[int]] = [[], []]
    barrier = threading.Barrier(2)
    errors: list[BaseException] = []

    def claimer(mine: list[int]) -> None:
        db = Database(url)
        try:
            barrier.wait()
            n = 0
            while rounds is None or n < rounds:
                n += 1
                job_id = job_queue.claim_next(db, limit)
                if job_id is None and rounds is None:
                    return
                if job_id is not None:
                    mine.append(job_id)
                time.sleep(0.002)  # a dispatcher starts a process between claims
        except BaseException as e:  # noqa: BLE001 - re-raised in the test thread
            errors.append(e)
        finally:
            db.dispose()

    threads = [threading.Thread(target=claimer, args=(got[i],)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors
    return got


def test_two_concurrent_claimers_claim_every_job_exactly_once(any_db):
    ids = _queued(any_db, 150)
    a, b = _claim_race(any_db.url, limit=None)
    claimed = a + b
    assert len(claimed) == len(set(claimed)), "a job was claimed twice"
    assert sorted(claimed) == ids
    assert a and b, "the claimers did not overlap"
    with any_db.read() as s:
        assert set(s.scalars(select(Job.status))) == {"running"}
        assert s.scalar(select(func.count()).where(Job.started_at.is_(None))) == 0


def test_concurrent_claimers_stay_within_the_limit(any_db):
    ids = _queued(any_db, 20)
    a, b = _claim_race(any_db.url, limit=3, rounds=30)
    assert sorted(a + b) == ids[:3]  # three, the oldest, each once
    with any_db.read() as s:
        running = list(s.scalars(select(Job.id).where(Job.status == "running").order_by(Job.id)))
    assert running == ids[:3]


def test_limits_positions_and_429(imported_db, client_for, monkeypatch):
    spawn = FakeSpawn()
    monkeypatch.setattr(job_queue, "spawn_job", spawn)
    monkeypatch.setenv("APP_MAX_TRAINING_JOBS", "1")
    monkeypatch.setenv("APP_MAX_JOBS_PER_USER", "3")
    alice = client_for(imported_db)  # user test-experimenter
    bob = client_for(imported_db, role="admin")  # user test-admin
    body = {"study_id": _hbf(imported_db), "datasets": ["natural"], "seeds": [0], "epochs": 2}
    jobs = [alice.post("/api/bc/jobs", json=body) for _ in range(3)]
    assert [r.status_code for r in jobs] == [202, 202, 202], jobs[-1].text
    first, second, third = (r.json() for r in jobs)
    assert first["status"] == "running" and first["queue_position"] is None
    assert (second["status"], second["queue_position"]) == ("queued", 1)
    assert (third["status"], third["queue_position"]) == ("queued", 2)
    assert first["requested_by"] == "test-experimenter" and spawn.started == [first["id"]]
    # A fourth of alice's own is refused, with a detail that says why and what to do.
    r = alice.post("/api/bc/jobs", json=body)
    assert r.status_code == 429
    detail = r.json()["detail"]
    assert "test-experimenter has 3 training jobs queued or running" in detail
    assert "APP_MAX_JOBS_PER_USER=3" in detail and "cancel one" in detail
    # Another user still queues, behind alice's.
    r = bob.post("/api/bc/jobs", json=body)
    assert r.status_code == 202 and r.json()["queue_position"] == 3
    fourth = r.json()
    listed = {j["id"]: j["queue_position"] for j in alice.get("/api/bc/jobs").json()}
    assert listed == {first["id"]: None, second["id"]: 1, third["id"]: 2, fourth["id"]: 3}
    page = alice.get("/bc").text
    assert "(#1 in line)" in page and "(#2 in line)" in page
    assert "at most 1 job at once (1 running, 3 queued)" in page
    # Cancelling a queued job moves the ones behind it up and gives alice a slot back.
    alice.post(f"/api/bc/jobs/{second['id']}/cancel")
    assert alice.get(f"/api/bc/jobs/{third['id']}").json()["queue_position"] == 1
    assert alice.get(f"/api/bc/jobs/{fourth['id']}").json()["queue_position"] == 2
    assert alice.post("/api/bc/jobs", json=body).status_code == 202
    assert alice.post("/api/bc/jobs", json=body).status_code == 429
    # The running job ends: reading the list starts the next one in line, and only one.
    with imported_db.write() as s:
        s.get(Job, first["id"]).status = "done"
    assert spawn.started == [first["id"]]
    jobs_now = {j["id"]: j for j in alice.get("/api/bc/jobs").json()}
    assert spawn.started == [first["id"], third["id"]]
    assert jobs_now[third["id"]]["status"] == "running"
    assert jobs_now[fourth["id"]]["queue_position"] == 1
    with imported_db.read() as s:
        assert s.get(Job, third["id"]).pid == 4_000_000 + third["id"]


def test_heartbeat_thread_beats_and_notices_a_job_marked_dead(db):
    job_id = bc_jobs.create_job(db, "train_bc", {}, run_here=True)
    with job_queue.Heartbeat(db, job_id, every_s=0.05) as hb:
        before = _job(db, job_id).heartbeat_at
        _wait(lambda: _job(db, job_id).heartbeat_at > before, "a heartbeat", timeout=10)
        assert not hb.lost.is_set()
        with db.write() as s:
            s.get(Job, job_id).status = "failed"
        assert hb.lost.wait(2)


def test_reaper_uses_the_last_sign_of_life(any_db):
    db = any_db
    fresh, stale, never = _queued(db, 3)
    old = utcnow() - timedelta(seconds=60)
    with db.write() as s:
        for job_id, beat in ((fresh, utcnow()), (stale, old), (never, None)):
            job = s.get(Job, job_id)
            job.status, job.started_at, job.heartbeat_at = "running", old, beat
    assert job_queue.reap_dead(db) == [stale, never]
    assert _job(db, fresh).status == "running"
    for job_id in (stale, never):
        job = _job(db, job_id)
        assert job.status == "failed" and job.finished_at is not None
        assert job.error == job_queue.WORKER_DIED.format(s=30)
    assert job_queue.reap_dead(db) == []  # once


@pytest.mark.slow
def test_a_worker_killed_with_sigkill_is_marked_failed_and_retried(
    imported_db, client_for, monkeypatch
):
    monkeypatch.setenv("APP_MAX_TRAINING_JOBS", "1")
    client = client_for(imported_db)
    sid = _hbf(imported_db)
    body = {"study_id": sid, "datasets": ["natural"], "seeds": [0], "epochs": 5000}
    r = client.post("/api/bc/jobs", json=body)
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    assert r.json()["status"] == "running"  # claimed and its worker process started
    _wait(
        lambda: (client.get(f"/api/bc/jobs/{job_id}").json()["progress"].get("epoch") or 0) >= 2,
        "the worker to train",
    )
    job = _job(imported_db, job_id)
    pid = job.pid
    assert pid and pid != os.getpid() and job.status == "running"
    # Alive: its heartbeat stays fresh (thread every 2 s, progress every 0.5 s).
    for _ in range(3):
        time.sleep(1)
        beat = as_utc(_job(imported_db, job_id).heartbeat_at)
        assert utcnow() - beat < timedelta(seconds=job_queue.HEARTBEAT_S + 2)
    assert job_queue.reap_dead(imported_db, stale_after_s=5) == []

    os.kill(pid, signal.SIGKILL)
    assert os.waitpid(pid, 0)[0] == pid  # our child (the test client's server started it)
    assert _job(imported_db, job_id).status == "running"  # looks alive: nothing ended it
    # The server notices on reading the job list once the heartbeat is older than the limit.
    monkeypatch.setattr(job_queue, "STALE_AFTER_S", 3.0)
    time.sleep(3.5)
    spawn = FakeSpawn()
    monkeypatch.setattr(job_queue, "spawn_job", spawn)  # no second training process from here
    dead = {j["id"]: j for j in client.get("/api/bc/jobs").json()}[job_id]
    assert dead["status"] == "failed" and dead["error"].startswith("worker died: no heartbeat")
    assert dead["finished_at"] is not None
    assert "worker died" in client.get("/bc").text
    with imported_db.read() as s:
        ev = s.scalars(
            select(AuditEvent).where(AuditEvent.target == f"job:{job_id}").order_by(AuditEvent.id)
        ).all()
    assert [e.action for e in ev] == ["job_created", "job_failed"] and ev[1].actor == "server"
    # Its slot is free: a new job starts at once.
    r = client.post("/api/bc/jobs", json=body | {"epochs": 3})
    assert r.json()["status"] == "running" and spawn.started == [r.json()["id"]]
    client.post(f"/api/bc/jobs/{r.json()['id']}/cancel")
    with imported_db.write() as s:  # its stand-in worker will never end it
        s.get(Job, r.json()["id"]).status = "cancelled"
    # Retry: a new job with the same request, audited on the old one.
    r = client.post(f"/api/bc/jobs/{job_id}/retry")
    assert r.status_code == 202, r.text
    new = r.json()
    assert new["id"] != job_id and new["status"] == "running"
    assert job_queue.request_of(new["params"]) == job_queue.request_of(dead["params"])
    assert new["params"]["retry_of"] == job_id and new["requested_by"] == "test-experimenter"
    with imported_db.read() as s:
        retried = s.scalar(
            select(AuditEvent).where(
                AuditEvent.action == "job_retried", AuditEvent.target == f"job:{job_id}"
            )
        )
    assert retried is not None and retried.details == {"new_job": new["id"]}
    assert retried.actor == "test-experimenter"
    # Only a failed or cancelled job is retried; an unknown one is 404.
    r = client.post(f"/api/bc/jobs/{new['id']}/retry")
    assert r.status_code == 409 and "only a failed or cancelled job" in r.json()["detail"]
    assert client.post("/api/bc/jobs/98765/retry").status_code == 404


def test_queued_jobs_start_when_the_server_starts(db, tmp_path, monkeypatch):
    from fastapi.testclient import TestClient

    from app.config import Settings
    from app.main import create_app

    spawn = FakeSpawn()
    monkeypatch.setattr(job_queue, "spawn_job", spawn)
    left = _queued(db, 3, {"study_id": 1})  # queued before a restart
    settings = Settings(
        env="test", database_url=db.url, data_dir=tmp_path / "var", max_training_jobs=2
    )
    with TestClient(create_app(settings, db)):
        _wait(lambda: len(spawn.started) == 2, "the dispatcher", timeout=10)
    assert spawn.started == left[:2]
    assert [_job(db, i).status for i in left] == ["running", "running", "queued"]


def test_whoever_finishes_starts_the_next(db, tmp_path, monkeypatch):
    from app.cli import main
    from app.config import get_settings

    spawn = FakeSpawn()
    monkeypatch.setattr(job_queue, "spawn_job", spawn)
    monkeypatch.setenv("APP_DATABASE_URL", db.url)
    monkeypatch.setenv("APP_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("APP_MAX_TRAINING_JOBS", "1")
    get_settings.cache_clear()
    try:
        first, second = _queued(db, 2, {"study_id": 999, "datasets": ["natural"], "epochs": 1})
        assert job_queue.claim_next(db, 1) == first  # as the server's dispatcher does
        assert job_queue.claim_next(db, 1) is None  # the one slot is taken
        assert main(["run-job", str(first)]) == 1  # this worker: study 999 does not exist
        assert _job(db, first).status == "failed" and "999" in _job(db, first).error
        assert spawn.started == [second] and _job(db, second).status == "running"
        # A job running in another process is not taken over.
        with db.write() as s:
            s.get(Job, second).pid = os.getpid() + 1
        assert main(["run-job", str(second)]) == 2
    finally:
        get_settings.cache_clear()


def test_retry_keeps_the_request_and_respects_the_user_limit(imported_db, tmp_path):
    spawn = FakeSpawn()
    config = QueueConfig(data_dir=tmp_path, max_running=1, max_per_user=2)
    sid = _hbf(imported_db)
    request = {"study_id": sid, "datasets": ["natural"], "seeds": [0], "epochs": 2}
    a = bc_training.start_training(
        imported_db, sid, ["natural"], [0], request, config, owner="carol", spawn=spawn
    )
    bc_training.cancel_job(imported_db, a["id"])  # running: asks it to stop
    with imported_db.write() as s:
        s.get(Job, a["id"]).status = "cancelled"  # as its worker would
    b = bc_training.retry_job(imported_db, a["id"], config, owner="carol", spawn=spawn)
    assert b["params"] == request | {"requested_by": "carol", "retry_of": a["id"]}
    c = bc_training.retry_job(imported_db, a["id"], config, owner="carol", spawn=spawn)
    assert c["queue_position"] == 1
    with pytest.raises(job_queue.TooManyJobs, match="carol has 2 training jobs"):
        bc_training.retry_job(imported_db, a["id"], config, owner="carol", spawn=spawn)
    # The retry of a retry asks for the same training, not a pile of bookkeeping keys.
    bc_training.cancel_job(imported_db, c["id"])
    d = bc_training.retry_job(imported_db, c["id"], config, owner="dave", spawn=spawn)
    assert d["params"] == request | {"requested_by": "dave", "retry_of": c["id"]}
