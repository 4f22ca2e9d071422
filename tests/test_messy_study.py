"""Every export, results page, re-import and ``verify`` on studies that went through a real lab
day (tests/harness/messy.py: an edited and cloned design, a changed answer, an e-stop and its
release, a redo, a pause, a controller killed mid-recording and restarted, a re-paired tablet,
a skipped trial, a questionnaire, an excluded episode, an ended-early session and an excluded
participant), for each template; and an export that fails midway."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, text

from app.config import Settings
from app.main import create_app
from app.storage.db import Database
from app.storage.models import AuditEvent, Step
from tests.conftest import _migrated, login, new_pg_database
from tests.harness.messy import MessyStudy, walk_messy_study

KINDS = ("hbf_collection", "rbf_interpretation", "evaluation")
FORMATS = ("csv", "published")
# One walk of the three templates (about two minutes): every test of this module shares it.
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("messy")]


@dataclass
class Day:
    db: Database
    exp: TestClient
    studies: dict[str, MessyStudy]
    exports: dict[tuple[str, str], bytes]
    results: dict[str, dict[str, Any]]


@pytest.fixture(scope="module")
def day(imported_sqlite_template, tmp_path_factory):
    from app.services import bc_jobs

    d = tmp_path_factory.mktemp("messy")
    shutil.copy(imported_sqlite_template, d / "src.db")
    db = Database(f"sqlite:///{d / 'src.db'}")
    settings = Settings(env="test", database_url=db.url, data_dir=d / "var")
    exp = TestClient(create_app(settings, db))
    login(exp, db, username="messy-exp")
    tab = TestClient(create_app(settings, db))
    (d / "bc").mkdir()
    ids = bc_jobs.train_and_store(db, 1, ["natural", "guided"], [0], epochs=1, out_dir=d / "bc")
    studies = {
        k: walk_messy_study(exp, tab, db.url, k, {"natural": ids[0], "guided": ids[1]})
        for k in KINDS
    }
    exports = {}
    for k, m in studies.items():
        for f in FORMATS:
            r = exp.get(f"/api/studies/{m.study_id}/export?format={f}")
            assert r.status_code == 200, r.text
            exports[(k, f)] = r.content
    results = {k: exp.get(f"/api/studies/{m.study_id}/results").json() for k, m in studies.items()}
    yield Day(db, exp, studies, exports, results)
    exp.close()
    tab.close()
    db.dispose()


def _table(blob: bytes, name: str) -> list[dict[str, str]]:
    with zipfile.ZipFile(io.BytesIO(blob)) as z:
        return list(csv.DictReader(io.StringIO(z.read(name).decode())))


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("kind", KINDS)
def test_every_export_is_a_whole_archive_that_verify_passes(day, kind, fmt, tmp_path):
    from app.services.verify import check_database, verify_export

    blob = day.exports[(kind, fmt)]
    with zipfile.ZipFile(io.BytesIO(blob)) as z:
        assert z.testzip() is None
        manifest = json.loads(z.read("manifest.json"))
        listed = {f["path"] for f in manifest["files"]}
        assert listed == set(z.namelist()) - {"manifest.json"}
        for f in manifest["files"]:
            assert hashlib.sha256(z.read(f["path"])).hexdigest() == f["sha256"], f["path"]
    path = tmp_path / "export.zip"
    path.write_bytes(blob)
    assert verify_export(path, day.db) == []
    assert check_database(day.db).problems == []


@pytest.mark.parametrize("kind", KINDS)
def test_the_published_layout_holds_one_recording_per_trial_and_names_what_it_left_out(day, kind):
    from app.domain import published as fmt

    m = day.studies[kind]
    blob = day.exports[(kind, "published")]
    with zipfile.ZipFile(io.BytesIO(blob)) as z:
        manifest = json.loads(z.read("manifest.json"))
        names = z.namelist()
        left = {x["episode_id"]: x["reason"] for x in manifest["left_out"]}
        # The e-stopped, the killed and the redone recordings are named, with why.
        assert left[m.estopped_episode] == "incomplete (estopped)"
        assert left[m.killed_episode].startswith("incomplete (the recording never finished")
        if m.redone_episode is not None and kind != "evaluation":
            assert left[m.redone_episode] == "recorded again (redo: participant sneezed)"
        side = _table(blob, "left_out/episodes.csv")
        assert {int(r["episode_id"]) for r in side} == set(left)
        # Each recording folder: the five files agree on the episode count with episodes.csv,
        # and every trial appears once across the authors' folders.
        trials = set()
        for folder in sorted({n.rsplit("/", 1)[0] for n in names if n.endswith("/episodes.csv")}):
            rows = _table(blob, f"{folder}/episodes.csv")
            for name, (ncols, _) in fmt.RECORDING_FILES.items():
                parsed = fmt.parse_recording(
                    z.read(f"{folder}/{name}").decode(), ncols, None, name, allow_missing=True
                )
                assert [e.shape[0] for e in parsed.episodes] == [int(r["n_steps"]) for r in rows]
            if folder != "left_out":
                for r in rows:
                    key = (r["participant"], r["section_position"], r["trial_position"])
                    assert key not in trials
                    trials.add(key)
                    assert r["incomplete"] == "0" and int(r["n_steps"]) == 60
        # The order lists say the planned design of every subject in the layout.
        if kind == "rbf_interpretation":
            root = fmt.ROBOT_FACTOR
            f_rows = fmt.parse_int_table(z.read(f"{root}/factor_orders_list.csv").decode(), 6)
            m_rows = fmt.parse_int_table(z.read(f"{root}/mode_orders_list.csv").decode(), 12)
            fmt.validate_orders(f_rows, m_rows, 6)
            assert len(f_rows) == 3  # three participants, the ended-early ones included
        if kind == "evaluation":
            b = fmt.parse_int_table(
                z.read(f"{fmt.EVALUATION}/baseline_orders_list.csv").decode(), 3
            )
            assert all(sorted(r) == [0, 1, 2] for r in b) and len(b) == 3


@pytest.mark.parametrize("kind", KINDS)
def test_the_csv_export_tells_the_days_story(day, kind):
    m = day.studies[kind]
    blob = day.exports[(kind, "csv")]
    episodes = {int(r["episode_id"]): r for r in _table(blob, "episodes.csv")}
    assert episodes[m.estopped_episode]["complete"] == "0"
    assert "estopped" in episodes[m.estopped_episode]["flags"]
    assert episodes[m.killed_episode]["complete"] == "0"
    assert episodes[m.redone_episode]["excluded"] == "1"
    assert episodes[m.redone_episode]["excluded_reason"] == "redo: participant sneezed"
    assert episodes[m.excluded_episode]["excluded_reason"] == "tracker lost the arm"
    sessions = {r["session_id"]: r for r in _table(blob, "sessions.csv")}
    assert sessions[str(m.sessions["P1"])]["status"] == "completed"
    assert sessions[str(m.sessions["P2"])]["status"] == "ended_early"
    assert sessions[str(m.sessions["P3"])]["participant_excluded"] == "1"
    # The clone ran under its own edited design: version 2.
    assert {r["design_version"] for r in sessions.values()} == {"2"}
    trials = _table(blob, "trials.csv")
    skipped = [r for r in trials if r["status"] == "skipped"]
    assert [r["skipped_reason"] for r in skipped] == ["robot arm overheated"]
    answers = _table(blob, "questionnaires.csv")
    assert len(answers) == 5 and {r["session_id"] for r in answers} == {str(m.sessions["P1"])}
    if m.changed_rating is not None:
        ratings = _table(blob, "ratings.csv")
        changed = [r for r in ratings if r["supersedes_id"]]
        assert len(changed) == 1 and changed[0]["value"] == str(m.changed_rating[1])
        first = next(r for r in ratings if r["rating_id"] == changed[0]["supersedes_id"])
        assert first["value"] == str(m.changed_rating[0])
        assert first["superseded_by"] == changed[0]["rating_id"]


def _keys(db: Database, study_id: int) -> dict[int, tuple[str, int, int, int]]:
    """Each episode's id -> (participant, section, trial, its take of that trial): the same
    episode in two databases has the same key."""
    from app.storage.repo import list_episodes

    with db.read() as s:
        infos, _ = list_episodes(s, study_id=study_id)
    out: dict[int, tuple[str, int, int, int]] = {}
    seen: dict[tuple[str, int, int], int] = {}
    for i in sorted(infos, key=lambda x: x.id):
        k = (i.participant_code, i.section_position, i.trial_position)
        seen[k] = seen.get(k, -1) + 1
        out[i.id] = (*k, seen[k])
    return out


_ID_LISTS = ("dropped", "episode_ids")
_IDS = ("id", "study_id", "session_id", "rating_id", "supersedes_id", "superseded_by")


def _canon(x: Any, keys: dict[int, tuple[str, int, int, int]]) -> Any:
    """Results with database ids replaced by what they name (episodes) or dropped (others)."""
    if isinstance(x, dict):
        out = {}
        for k, v in x.items():
            if k in _IDS:
                continue
            if k == "episode_id" and isinstance(v, int):
                out[k] = keys[v]
            elif k in _ID_LISTS and isinstance(v, list) and all(isinstance(i, int) for i in v):
                out[k] = sorted(keys[i] for i in v)
            else:
                out[k] = _canon(v, keys)
        return out
    if isinstance(x, list):
        return [_canon(v, keys) for v in x]
    return x


def _diff(a: Any, b: Any, path: str = "") -> str:
    """The first place two results differ, for the failure message."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            if a.get(k) != b.get(k):
                return _diff(a.get(k), b.get(k), f"{path}.{k}")
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (u, v) in enumerate(zip(a, b, strict=True)):
            if u != v:
                return _diff(u, v, f"{path}[{i}]")
    return f"{path}: {a!r:.300} != {b!r:.300}"


def _steps(db: Database, study_id: int) -> dict[tuple[str, int, int, int], list[tuple]]:
    keys = _keys(db, study_id)
    fields = ("observation", "human_hand", "joints", "robot_hand", "robot_ori", "command",
              "performer_joints")  # fmt: skip
    with db.read() as s:
        rows = s.execute(
            select(Step.episode_id, Step.t, *(getattr(Step, f) for f in fields)).where(
                Step.episode_id.in_(list(keys))
            )
        ).all()
    out: dict[tuple[str, int, int, int], list[tuple]] = {}
    for r in sorted(rows, key=lambda r: (r[0], r[1])):
        out.setdefault(keys[r[0]], []).append(tuple(r[1:]))
    return out


@pytest.mark.parametrize(
    "backend", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]
)
@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("kind", KINDS)
def test_every_export_reimports_as_the_same_study(day, kind, fmt, backend, request, tmp_path):
    from app.services.analyses import study_results
    from app.services.csv_import import CsvImportError, import_csv_export
    from app.services.verify import check_database

    m = day.studies[kind]
    url = (
        f"sqlite:///{tmp_path / 'fresh.db'}"
        if backend == "sqlite"
        else new_pg_database(request.getfixturevalue("pg_server"))
    )
    fresh = _migrated(url)
    try:
        z = tmp_path / "export.zip"
        z.write_bytes(day.exports[(kind, fmt)])
        summary = import_csv_export(fresh, z)
        assert summary.sessions == 3
        # The same results, episode for episode (ids aside).
        before = _canon(day.results[kind], _keys(day.db, m.study_id))
        after = _canon(study_results(fresh, summary.study_id), _keys(fresh, summary.study_id))
        assert after == before, _diff(before, after)
        # Every step of every episode, the ones the analyses leave out included, with the
        # steps whose pose was lost kept as steps without it.
        a, b = _steps(day.db, m.study_id), _steps(fresh, summary.study_id)
        assert a.keys() == b.keys()
        for key in a:
            assert len(a[key]) == len(b[key]), key
            for ra, rb in zip(a[key], b[key], strict=True):
                for va, vb in zip(ra, rb, strict=True):
                    assert (va is None) == (vb is None), (key, ra[0])
                    if va is not None:
                        assert np.allclose(va, vb, rtol=0, atol=1e-12), (key, ra[0])
        assert check_database(fresh).problems == []
        with pytest.raises(CsvImportError, match="already imported"):
            import_csv_export(fresh, z)
    finally:
        fresh.dispose()


@pytest.mark.parametrize("kind", KINDS)
def test_the_results_and_study_pages_of_a_messy_study_render(day, kind):
    m = day.studies[kind]
    for url in (f"/studies/{m.study_id}/results", f"/studies/{m.study_id}"):
        r = day.exp.get(url)
        assert r.status_code == 200, (url, r.text[:300])
    for sid in m.sessions.values():
        assert day.exp.get(f"/sessions/{sid}").status_code == 200
        assert day.exp.get(f"/sessions/{sid}/timeline").status_code == 200
    res = day.results[kind]
    left = {x["episode_id"] for x in res["left_out"]}
    assert {m.estopped_episode, m.killed_episode, m.redone_episode, m.excluded_episode} <= left


def _break_a_step(db: Database, episode_id: int) -> None:
    """A stored step whose observation lost a number: the kind of damage an export meets."""
    with db.engine.begin() as c:
        c.execute(
            text("UPDATE step SET observation = '[1.0, 2.0]' WHERE episode_id = :e AND t = 3"),
            {"e": episode_id},
        )


@pytest.fixture
def broken(day, tmp_path):
    """A copy of the day's database with one damaged step in the RBF study."""
    shutil.copy(Path(day.db.url.removeprefix("sqlite:///")), tmp_path / "broken.db")
    db = Database(f"sqlite:///{tmp_path / 'broken.db'}")
    m = day.studies["rbf_interpretation"]
    with db.read() as s:
        from app.storage.models import Episode

        eid = s.scalar(
            select(Episode.id)
            .where(Episode.study_id == m.study_id, Episode.incomplete.is_(False))
            .order_by(Episode.id.desc())
        )
    _break_a_step(db, eid)
    yield db, m.study_id
    db.dispose()


def _events(db: Database, study_id: int) -> list[tuple[str, dict]]:
    with db.read() as s:
        rows = s.execute(
            select(AuditEvent.action, AuditEvent.details).where(
                AuditEvent.target == f"study:{study_id}",
                AuditEvent.action.in_(("export", "export_failed")),
            )
        ).all()
    return [(a, d or {}) for a, d in rows]


@pytest.mark.parametrize("fmt", FORMATS)
def test_an_export_that_fails_midway_answers_an_error_and_is_audited_as_failed(
    broken, fmt, tmp_path
):
    db, study_id = broken
    exp = TestClient(create_app(Settings(env="test", database_url=db.url, data_dir=tmp_path), db))
    login(exp, db, username="messy-exp")  # the study's owner
    before = len(_events(db, study_id))
    r = exp.get(f"/api/studies/{study_id}/export?format={fmt}")
    assert r.status_code == 500
    assert r.headers["content-type"].startswith("application/json")
    detail = r.json()["detail"]
    assert detail.startswith(f"export of study {study_id} ({fmt}) failed:")
    assert "nothing was written" in detail
    events = _events(db, study_id)[before:]
    assert [a for a, _ in events] == ["export_failed"]
    assert events[0][1]["format"] == fmt and events[0][1]["error"]


def test_a_failed_export_on_the_command_line_exits_2_and_leaves_no_file(
    broken, monkeypatch, capsys, tmp_path
):
    from app.cli import main

    db, study_id = broken
    monkeypatch.setenv("APP_DATABASE_URL", db.url)
    monkeypatch.setenv("APP_ENV", "test")
    monkeypatch.setenv("APP_DATA_DIR", str(tmp_path / "var"))
    from app.config import get_settings

    get_settings.cache_clear()
    out = tmp_path / "out" / "study.zip"
    out.parent.mkdir()
    try:
        assert main(["export", str(study_id), "--format", "published", "--out", str(out)]) == 2
    finally:
        get_settings.cache_clear()
    err = capsys.readouterr().err
    # One line in words (beside the log's own line), no traceback.
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and f"export of study {study_id} (published) failed:" in errors[0]
    assert "Traceback" not in err
    assert list(out.parent.iterdir()) == []
    assert [a for a, _ in _events(db, study_id)][-1:] == ["export_failed"]
