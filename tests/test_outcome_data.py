"""The study's outcome data, whole: sessions walked through the HTTP API with tablet ratings,
an experimenter's rating, questionnaires, a pause, an exclusion, a skip and an early end, in two
studies with interleaved sessions; then exported (csv and published), checked row by row,
validated as a Frictionless Data Package and re-imported into fresh SQLite and PostgreSQL
databases with the same results."""

from __future__ import annotations

import csv
import io
import json
import shutil
import uuid
import zipfile
from dataclasses import dataclass

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from app.config import Settings
from app.domain.questionnaires import BLOCKS
from app.main import create_app
from app.storage.db import Database
from app.storage.models import Episode, Participant, Rating, Section, StudySession, Trial
from tests.conftest import _migrated, login, new_pg_database, start_controller
from tests.test_runner import _wait_controller_idle, _wait_step

STEPS = 8  # short episodes: this test is about the outcome data, not the trajectories


@dataclass
class Recorded:
    db: Database
    studies: tuple[int, int]
    csv_zip: bytes
    published_zip: bytes
    other_csv_zip: bytes
    results: dict
    data_dir: object


def _record_and_rate(exp, tab, token, sid, value, item="performance"):
    _wait_controller_idle(exp)
    r = exp.post(f"/api/sessions/{sid}/record")
    assert r.status_code == 200, r.text
    v = _wait_step(exp, sid, ("rating", "instructions", "done", "break"))
    assert v["step"]["kind"] == "rating", v["step"]
    eid = v["step"]["episode_id"]
    assert exp.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": eid}).status_code == 200
    body = {"value": value, "client_request_id": uuid.uuid4().hex, "episode_id": eid}
    assert tab.post(f"/api/tablet/{token}/ratings", json=body).status_code == 201
    # A duplicated tap is answered from the stored rating, never stored twice.
    assert tab.post(f"/api/tablet/{token}/ratings", json=body).status_code == 200
    return eid


def _start(exp, study):
    p = exp.post(f"/api/studies/{study}/participants", json={"age_band": "25-34"})
    sid = p.json()["session_id"]
    exp.post(f"/api/sessions/{sid}/actions", json={"kind": "consent", "consent_version": "v1"})
    token = exp.post(f"/api/sessions/{sid}/tablet").json()["token"]
    return sid, token


@pytest.fixture(scope="module")
def recorded(imported_sqlite_template, tmp_path_factory) -> Recorded:
    d = tmp_path_factory.mktemp("outcome")
    shutil.copy(imported_sqlite_template, d / "src.db")
    db = Database(f"sqlite:///{d / 'src.db'}")
    settings = Settings(env="test", database_url=db.url, data_dir=d / "var")
    exp = TestClient(create_app(settings, db))
    login(exp, db, username="exp-a")
    tab = TestClient(create_app(settings, db))
    cfg = {
        "master_seed": 3,
        "steps": STEPS,
        "step_period": 0.02,
        "questionnaires": ["godspeed_likeability"],
    }
    s1 = exp.post(
        "/api/studies", json={"name": "rbf one", "kind": "rbf_interpretation", "config": cfg}
    )
    s2 = exp.post(
        "/api/studies", json={"name": "rbf two", "kind": "rbf_interpretation", "config": cfg}
    )
    s1, s2 = s1.json()["id"], s2.json()["id"]
    with start_controller(db.url) as ctl:
        exp.app.state.settings.controller_url = ctl
        a, ta = _start(exp, s1)
        c, tc = _start(exp, s2)  # another study's session, interleaved with a's
        for i in range(12):
            _record_and_rate(exp, tab, ta, a, 1 + (i % 5))
            if i == 3:
                exp.post(f"/api/sessions/{a}/actions", json={"kind": "pause"})
                exp.post(f"/api/sessions/{a}/actions", json={"kind": "resume"})
            if i < 4:
                _record_and_rate(exp, tab, tc, c, 5 - (i % 5))
        b, tb = _start(exp, s1)
        for i in range(4):
            _record_and_rate(exp, tab, tb, b, 2 + (i % 4))
        # b: skip the next trial with a reason, then end early.
        nxt = exp.get(f"/api/sessions/{b}").json()["step"]["trial"]
        key = [nxt["section_position"], nxt["trial_position"]]
        r = exp.post(
            f"/api/sessions/{b}/actions",
            json={"kind": "skip", "trial": key, "reason": "robot fault"},
        )
        assert r.status_code == 200, r.text
        r = exp.post(
            f"/api/sessions/{b}/actions", json={"kind": "end_early", "reason": "participant left"}
        )
        assert r.json()["status"] == "ended_early"
    # a: the end-of-session questionnaire on the tablet, then finish.
    assert exp.post(f"/api/sessions/{a}/open-questionnaire").status_code == 200
    for i, it in enumerate(BLOCKS["godspeed_likeability"].items):
        body = {"item": it.id, "value": 1 + (i + 2) % 5, "client_request_id": f"qa-{i:08d}"}
        assert tab.post(f"/api/tablet/{ta}/answers", json=body).status_code == 201
    assert exp.post(f"/api/sessions/{a}/actions", json={"kind": "finish"}).status_code == 200
    # An experimenter's rating (a second item, from a paper form) and an exclusion of one of
    # a's episodes, undone and redone (each an audit event).
    first_a = exp.get(f"/api/episodes?study={s1}&page_size=500").json()["items"][0]["id"]
    r = exp.post(
        f"/api/sessions/{a}/ratings",
        json={
            "value": 4,
            "client_request_id": "paper-0001",
            "episode_id": first_a,
            "item": "comfort",
        },
    )
    assert r.status_code == 201 and r.json()["source"] == "experimenter"
    excl = exp.get(f"/api/episodes?study={s1}&page_size=500").json()["items"][2]["id"]
    exp.post(f"/api/episodes/{excl}/exclude", json={"reason": "tracker lost the arm"})
    assert exp.delete(f"/api/episodes/{excl}/exclude").status_code == 200
    exp.post(f"/api/episodes/{excl}/exclude", json={"reason": "tracker lost the arm"})
    csv_zip = exp.get(f"/api/studies/{s1}/export?format=csv").content
    published_zip = exp.get(f"/api/studies/{s1}/export?format=published").content
    other = exp.get(f"/api/studies/{s2}/export?format=csv").content
    results = exp.get(f"/api/studies/{s1}/results").json()
    exp.close()
    tab.close()
    yield Recorded(db, (s1, s2), csv_zip, published_zip, other, results, d / "var")
    db.dispose()


def _table(blob: bytes, name: str) -> list[dict[str, str]]:
    with zipfile.ZipFile(io.BytesIO(blob)) as z:
        return list(csv.DictReader(io.StringIO(z.read(name).decode())))


def _stored_ratings(db, study_id):
    with db.read() as s:
        q = (
            select(Rating, Participant.code, Section.condition)
            .join(StudySession, StudySession.id == Rating.session_id)
            .join(Participant, Participant.id == StudySession.participant_id)
            .outerjoin(Episode, Episode.id == Rating.episode_id)
            .outerjoin(Trial, Trial.id == Episode.trial_id)
            .outerjoin(Section, Section.id == Trial.section_id)
            .where(StudySession.study_id == study_id)
        )
        return [
            (r.id, r.episode_id, r.item, r.value, code, cond, r.source)
            for r, code, cond in s.execute(q)
        ]


def test_every_rating_and_answer_is_exported_once_and_only_its_studys(recorded):
    s1, s2 = recorded.studies
    stored = _stored_ratings(recorded.db, s1)
    ratings = _table(recorded.csv_zip, "ratings.csv")
    answers = _table(recorded.csv_zip, "questionnaires.csv")
    # 12 + 4 tablet ratings and one experimenter's; 5 questionnaire answers.
    assert len(ratings) == 17 and len(answers) == 5
    got = sorted(
        (int(r["rating_id"]), int(r["episode_id"]), r["item"], int(r["value"]), r["participant"],
         r["condition"], r["source"])
        for r in ratings
    ) + sorted(
        (int(a["rating_id"]), None, a["item"], int(a["value"]), a["participant"], None, a["source"])
        for a in answers
    )  # fmt: skip
    assert sorted(got, key=lambda x: x[0]) == sorted(stored, key=lambda x: x[0])
    assert len({r["rating_id"] for r in ratings}) == len(ratings)
    # The other study's four ratings are in its own export only.
    other = {r["rating_id"] for r in _table(recorded.other_csv_zip, "ratings.csv")}
    assert len(other) == 4 and not other & {r["rating_id"] for r in ratings}
    assert {x[0] for x in _stored_ratings(recorded.db, s2)} == {int(x) for x in other}
    # Attribution: the tablet's link, or the experimenter's account.
    assert {r["source"] for r in ratings} == {"tablet", "experimenter"}
    paper = next(r for r in ratings if r["client_request_id"] == "paper-0001")
    assert paper["source_ref"] == "exp-a" and paper["item"] == "comfort"
    assert all(
        r["source_ref"].startswith("tablet_token:") for r in ratings if r["source"] == "tablet"
    )
    assert {a["block"] for a in answers} == {"godspeed_likeability"}
    assert {a["item_version"] for a in answers} == {"1"} and {a["reversed"] for a in answers} == {
        "0"
    }
    # Episodes: complete, the one exclusion with its reason; trials: the skip with its reason.
    episodes = _table(recorded.csv_zip, "episodes.csv")
    assert len(episodes) == 16 and all(e["complete"] == "1" for e in episodes)
    assert [e["excluded_reason"] for e in episodes if e["excluded"] == "1"] == [
        "tracker lost the arm"
    ]
    excluded = {e["episode_id"] for e in episodes if e["excluded"] == "1"}
    assert {r["episode_excluded"] for r in ratings if r["episode_id"] in excluded} == {"1"}
    div = [e for e in episodes if e["mode"] == "diversion"]
    assert div and all(e["r_div"] == "0.5" and e["mode_info"] for e in div)
    trials = _table(recorded.csv_zip, "trials.csv")
    skipped = [t for t in trials if t["status"] == "skipped"]
    assert len(skipped) == 1 and skipped[0]["skipped_reason"] == "robot fault"
    assert sum(t["status"] == "done" for t in trials) == 16
    sessions = {r["participant"]: r for r in _table(recorded.csv_zip, "sessions.csv")}
    assert len(sessions) == 2
    statuses = sorted(r["status"] for r in sessions.values())
    assert statuses == ["completed", "ended_early"]
    early = next(r for r in sessions.values() if r["status"] == "ended_early")
    assert early["ended_early_reason"] == "participant left"
    done = next(r for r in sessions.values() if r["status"] == "completed")
    assert done["pauses"] == "1" and done["consent_version"] == "v1"
    assert done["planned_order"] == done["actual_order"] and done["order_design"] == "williams"
    assert done["planned_order"].count(" > ") == 11
    # Wide table: one row per participant, a mean per condition x item, excluded run left out.
    wide = {r["participant"]: r for r in _table(recorded.csv_zip, "participants_wide.csv")}
    assert set(wide) == set(sessions)
    for code, row in wide.items():
        for col, cell in row.items():
            if col == "participant" or cell == "":
                continue
            cond, item = col.split("__")
            vals = [int(r["value"]) for r in ratings if r["participant"] == code
                    and r["condition"] == cond and r["item"] == item and r["episode_excluded"] == "0"]  # fmt: skip
            assert float(cell) == pytest.approx(sum(vals) / len(vals))
    # Features: every candidate HBF and RBF per episode, with a status.
    feats = _table(recorded.csv_zip, "features.csv")
    assert len(feats) == 16 * 10
    assert {f["status"] for f in feats} <= {"ok", "censored", "bound", "undefined"}
    assert all(f["reason"] for f in feats if f["status"] == "undefined")
    # No demographics unless an admin asks.
    with zipfile.ZipFile(io.BytesIO(recorded.csv_zip)) as z:
        assert "demographics.csv" not in z.namelist()
        manifest = json.loads(z.read("manifest.json"))
    assert manifest["demographics_included"] is False and manifest["exported_by"] == "exp-a"


def test_published_export_holds_the_outcome_beside_the_trajectories(recorded, tmp_path):
    from app.services.published_reader import read_folder

    with zipfile.ZipFile(io.BytesIO(recorded.published_zip)) as z:
        names = z.namelist()
        z.extractall(tmp_path)
    rating_files = [n for n in names if n.endswith("/ratings.csv")]
    rows = [r for n in rating_files for r in _table(recorded.published_zip, n)]
    assert len(rows) == 17
    q = [n for n in names if n.endswith("/questionnaire.csv")]
    assert len(q) == 1 and len(_table(recorded.published_zip, q[0])) == 5
    # The episode index points into the folder's recording files, which the reader reads
    # without a warning about the outcome files beside them.
    for n in rating_files:
        folder = tmp_path / n.rsplit("/", 1)[0]
        eps, warnings = read_folder(folder, tmp_path, steps=STEPS)
        assert warnings == []
        idx = [int(r["episode_index"]) for r in _table(recorded.published_zip, n)]
        assert idx and all(0 <= i < len(eps) for i in idx)


def test_datapackage_validates_and_codebook_lists_every_column(recorded, tmp_path):
    frictionless = pytest.importorskip("frictionless")
    with zipfile.ZipFile(io.BytesIO(recorded.csv_zip)) as z:
        z.extractall(tmp_path)
    report = frictionless.validate(tmp_path / "datapackage.json")
    assert report.valid, report.flatten(["rowNumber", "fieldName", "type", "note"])[:10]
    package = json.loads((tmp_path / "datapackage.json").read_text())
    codebook = (tmp_path / "CODEBOOK.md").read_text()
    for res in package["resources"]:
        assert f"`{res['path']}`" in codebook
        header = (tmp_path / res["path"]).read_text().splitlines()[0].split(",")
        assert header == [f["name"] for f in res["schema"]["fields"]]
        for f in res["schema"]["fields"]:
            assert f"`{f['name']}`" in codebook


def _strip_ids(x):
    """Results name episodes and the study by id; a fresh database has its own ids."""
    if isinstance(x, dict):
        return {k: _strip_ids(v) for k, v in x.items() if k not in ("episode_id", "id")}
    if isinstance(x, list):
        return [_strip_ids(v) for v in x]
    return x


@pytest.mark.parametrize(
    "backend", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]
)
def test_round_trip_reproduces_the_results(recorded, backend, request, tmp_path):
    from app.services.analyses import study_results
    from app.services.csv_import import CsvImportError, import_csv_export
    from app.services.verify import check_database

    url = (
        f"sqlite:///{tmp_path / 'fresh.db'}"
        if backend == "sqlite"
        else new_pg_database(request.getfixturevalue("pg_server"))
    )
    fresh = _migrated(url)
    try:
        z = tmp_path / "export.zip"
        z.write_bytes(recorded.csv_zip)
        summary = import_csv_export(fresh, z)
        assert (summary.sessions, summary.episodes, summary.ratings, summary.answers) == (
            2,
            16,
            17,
            5,
        )
        again = study_results(fresh, summary.study_id)
        assert _strip_ids(again) == _strip_ids(recorded.results)
        assert again["n_ratings"] == recorded.results["n_ratings"] == 16
        # Re-exported, the outcome tables hold the same rows (ids aside).
        blob = b"".join(
            __import__("app.services.exporter", fromlist=["x"]).export_study(
                fresh, summary.study_id, "csv"
            )
        )
        for name in ("ratings.csv", "questionnaires.csv", "participants_wide.csv"):
            a, b = _table(recorded.csv_zip, name), _table(blob, name)
            drop = {"rating_id", "session_id", "episode_id"}
            assert [{k: v for k, v in r.items() if k not in drop} for r in a] == [
                {k: v for k, v in r.items() if k not in drop} for r in b
            ], name
        assert check_database(fresh).problems == []
        with pytest.raises(CsvImportError, match="already imported"):
            import_csv_export(fresh, z)
    finally:
        fresh.dispose()


def test_bad_exports_are_refused_with_one_line(recorded, tmp_path, db):
    from app.services.csv_import import CsvImportError, import_csv_export

    bad = tmp_path / "bad.zip"
    with zipfile.ZipFile(io.BytesIO(recorded.csv_zip)) as src, zipfile.ZipFile(bad, "w") as dst:
        for name in src.namelist():
            data = src.read(name)
            if name == "ratings.csv":
                data = data.replace(b",5,1,5,", b",4,1,5,", 1)
            dst.writestr(name, data)
    with pytest.raises(CsvImportError, match="ratings.csv: does not match its sha256"):
        import_csv_export(db, bad)
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    with pytest.raises(CsvImportError, match="not a readable zip"):
        import_csv_export(db, tmp_path / "junk.zip")
    with (
        zipfile.ZipFile(io.BytesIO(recorded.published_zip)) as src,
        zipfile.ZipFile(tmp_path / "p.zip", "w") as dst,
    ):
        for name in src.namelist():
            data = src.read(name)
            if name == "manifest.json":
                data = data.replace(b'"format": "published"', b'"format": "parquet"')
            dst.writestr(name, data)
    with pytest.raises(CsvImportError, match="only this platform's csv and published exports"):
        import_csv_export(db, tmp_path / "p.zip")
