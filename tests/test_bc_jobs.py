"""BC in the product: datasets from the database, jobs in their own process, stored models."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from sqlalchemy import func, select

from app.services import bc_jobs
from app.storage.models import BCModel, Episode, Job, Study


def _hbf(db):
    with db.read() as s:
        return s.scalar(select(Study.id).where(Study.kind == "hbf_collection"))


def test_training_sets(imported_db):
    sid = _hbf(imported_db)
    nat = bc_jobs.training_set(imported_db, sid, "natural")
    g0 = bc_jobs.training_set(imported_db, sid, "guided", seed=0)
    g0b = bc_jobs.training_set(imported_db, sid, "guided", seed=0)
    g1 = bc_jobs.training_set(imported_db, sid, "guided", seed=1)
    assert len(nat.episodes) == 60 and len(g0.episodes) == 60
    assert [e.info.id for e in g0.episodes] == [e.info.id for e in g0b.episodes]
    assert [e.info.id for e in g0.episodes] != [e.info.id for e in g1.episodes]
    assert {e.info.condition for e in g0.episodes} == {"guided"}
    snap = g0.snapshot()
    assert snap["subsample_seed"] == 0 and all(
        len(x["content_hash"]) == 64 for x in snap["episodes"]
    )
    # Excluded episodes never reach a training set.
    victim = nat.episodes[0].info.id
    with imported_db.write() as s:
        ep = s.get(Episode, victim)
        ep.excluded, ep.excluded_reason = True, "tracker lost the hand"
    nat2 = bc_jobs.training_set(imported_db, sid, "natural")
    assert len(nat2.episodes) == 59 and victim not in {e.info.id for e in nat2.episodes}
    with pytest.raises(bc_jobs.BCError, match="not usable for training"):
        bc_jobs.training_set(imported_db, sid, "selection", episode_ids=[victim])
    with pytest.raises(bc_jobs.BCError, match="unknown dataset"):
        bc_jobs.training_set(imported_db, sid, "everything")


def test_train_store_and_evaluate(imported_db, tmp_path):
    sid = _hbf(imported_db)
    ids = bc_jobs.train_and_store(
        imported_db, sid, ["natural", "guided"], [0], epochs=3, out_dir=tmp_path
    )
    assert len(ids) == 2
    with imported_db.read() as s:
        rows = [s.get(BCModel, i) for i in ids]
        assert [r.dataset for r in rows] == ["natural", "guided"]
        assert all(len(r.loss_curve) == 3 and r.hyperparameters["epochs"] == 3 for r in rows)
        assert all(len(r.dataset_snapshot["episodes"]) == 60 for r in rows)
        assert rows[0].hyperparameters.get("lr") == pytest.approx(1e-3)
    res = bc_jobs.evaluate_models(imported_db, ids)
    assert res["n_test_episodes"] == 16
    for m in res["models"].values():
        assert len(m["per_participant"]) == 16 and m["e_imit_mean"] > 0
    # The comparison is the paired test of the per-participant errors.
    from scipy.stats import ttest_rel

    a, b = (res["models"][str(i)]["per_participant"] for i in ids)
    who = sorted(a)
    ref = ttest_rel([a[w] for w in who], [b[w] for w in who])
    assert res["test"]["t"] == pytest.approx(ref.statistic, rel=1e-9)
    assert res["test"]["df"] == 15
    # A tampered model file is refused.
    path = bc_jobs.model_path(rows[0])
    path.write_bytes(path.read_bytes() + b"x")
    with pytest.raises(bc_jobs.BCError, match="does not match its sha256"):
        bc_jobs.load_model(imported_db, ids[0])


def _wait(client, job_id, until, timeout=120):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        j = client.get(f"/api/bc/jobs/{job_id}").json()
        if until(j):
            return j
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} stuck: {j}")


@pytest.mark.slow
def test_background_job_runs_in_its_own_process_and_can_be_cancelled(
    imported_db, client_for, tmp_path, monkeypatch
):
    client = client_for(imported_db)
    sid = _hbf(imported_db)
    r = client.post(
        "/api/bc/jobs", json={"study_id": sid, "datasets": ["natural"], "seeds": [0], "epochs": 4}
    )
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["status"] in ("queued", "running")
    done = _wait(client, job["id"], lambda j: j["status"] in ("done", "failed"))
    assert done["status"] == "done", done["error"]
    assert done["progress"]["epoch"] == 4 and done["progress"]["loss_curve"][-1][0] == 4
    models = client.get("/api/bc/models").json()
    assert [m["id"] for m in models] == done["result"]["model_ids"]
    page = client.get("/bc")
    assert page.status_code == 200 and "natural BC (seed 0)" in page.text
    assert "Imitation error" in page.text and "16 participants" in page.text
    n_models = len(client.get("/api/bc/models").json())
    # A long job, cancelled while it runs: stops between epochs, stores nothing.
    r = client.post(
        "/api/bc/jobs", json={"study_id": sid, "datasets": ["guided"], "seeds": [0], "epochs": 5000}
    )
    long_id = r.json()["id"]
    _wait(client, long_id, lambda j: (j["progress"].get("epoch") or 0) >= 2)
    assert client.post(f"/api/bc/jobs/{long_id}/cancel").json()["cancel_requested"] is True
    final = _wait(client, long_id, lambda j: j["status"] not in ("queued", "running"))
    assert final["status"] == "cancelled" and final["result"] == {"model_ids": []}
    assert len(client.get("/api/bc/models").json()) == n_models  # no half-written model row
    with imported_db.read() as s:
        assert s.get(Job, long_id).pid is not None
    # An unknown study is refused before anything is queued (the study access check: 404).
    bad = client.post("/api/bc/jobs", json={"study_id": 999, "epochs": 2})
    assert bad.status_code == 404 and "study 999 not found" in bad.json()["detail"]
    with imported_db.read() as s:
        assert s.scalar(select(func.count()).select_from(Job).where(Job.status == "queued")) == 0


def test_cli_train_and_evaluate(imported_db, monkeypatch, tmp_path, capsys):
    from app.cli import main
    from app.config import get_settings

    monkeypatch.setenv("APP_DATABASE_URL", imported_db.url)
    monkeypatch.setenv("APP_DATA_DIR", str(tmp_path))
    get_settings.cache_clear()
    try:
        assert main(["migrate"]) == 0
        assert (
            main(
                [
                    "train-bc",
                    "--study",
                    str(_hbf(imported_db)),
                    "--dataset",
                    "natural",
                    "--epochs",
                    "2",
                ]
            )
            == 0
        )
        out = capsys.readouterr()
        assert "epoch 2/2" in out.err and "model 1 stored" in out.out
        assert main(["evaluate-bc", "1", "--json", str(tmp_path / "e.json")]) == 0
        out = capsys.readouterr().out
        assert "model 1: e_imit" in out and "over 16 participants" in out
        assert json.loads((tmp_path / "e.json").read_text())["n_test_episodes"] == 16
        assert main(["evaluate-bc", "77"]) == 2
        assert "model 77 not found" in capsys.readouterr().err
        assert main(["train-bc", "--study", "999", "--dataset", "natural"]) == 2
    finally:
        get_settings.cache_clear()


@pytest.mark.slow
def test_reproduce_fills_bc(published_dir, tmp_path):
    from app.cli import main

    out = tmp_path / "r"
    assert (
        main(
            [
                "reproduce",
                str(published_dir),
                "--out",
                str(out),
                "--bc-epochs",
                "2",
                "--seeds",
                "0,1",
            ]
        )
        == 0
    )
    results = json.loads((out / "results.json").read_text())
    tracking = results["screening"]["calibrated"]["tracking"]
    assert 0 < tracking["tracking_speed"] <= 1 and tracking["calibration_participants"]
    if tracking["tracking_speed"] != 1.0:  # the refinements are run in that arm too
        assert set(results["refinement_calibrated_tracking"]) == {"time_scale", "weighting"}
    bc = results["bc"]
    assert bc["epochs"] == 2 and bc["seeds"] == [0, 1] and bc["train_seconds"] > 0
    for d in ("natural", "guided"):
        assert len(bc[d]["per_participant"]) == 16 and len(bc["per_seed"][d]) == 2
        vals = np.array(list(bc[d]["per_participant"].values()))
        assert bc[d]["e_imit_mean"] == pytest.approx(vals.mean())
    assert set(bc["test"]) == {"t", "df", "p", "d_z", "n"} and bc["test"]["df"] == 15
    report = (out / "report.html").read_text()
    assert "Behavioural cloning" in report
    assert 'id="report-screening"' in report and 'id="report-refinement"' in report


@pytest.mark.slow
def test_leave_one_participant_out(imported_db, monkeypatch, tmp_path, capsys):
    from app.cli import main
    from app.config import get_settings

    res = bc_jobs.lopo_evaluate(imported_db, _hbf(imported_db), "natural", epochs=2)
    assert res["folds"] == 15 and len(res["per_participant"]) == 15
    vals = np.array(list(res["per_participant"].values()))
    assert res["e_imit_mean"] == pytest.approx(vals.mean()) and (vals > 0).all()
    monkeypatch.setenv("APP_DATABASE_URL", imported_db.url)
    get_settings.cache_clear()
    try:
        assert (
            main(["evaluate-bc", "--lopo", "--study", str(_hbf(imported_db)), "--epochs", "1"]) == 0
        )
        assert "15 folds" in capsys.readouterr().out
        assert main(["evaluate-bc", "--lopo"]) == 2
    finally:
        get_settings.cache_clear()
