"""`python -m app verify` finds tampering: the audit chain, episode steps, export files."""

from __future__ import annotations

import contextlib
import os
import tempfile
import zipfile

import pytest
from sqlalchemy import select

from app.cli import main
from app.config import get_settings
from app.storage.models import AuditEvent, Step


def _run(monkeypatch, db, capsys, *args):
    monkeypatch.setenv("APP_DATABASE_URL", db.url)
    if "APP_DATA_DIR" not in os.environ:
        # verify reads the heads written down in the data folder: the repository's var/ holds
        # heads that other tests' exports wrote for copies of the same imported template (one
        # chain id), with events this copy never had. A fresh folder holds none.
        monkeypatch.setenv("APP_DATA_DIR", tempfile.mkdtemp(prefix="verify-var-"))
    get_settings.cache_clear()
    try:
        rc = main(["verify", *args])
    finally:
        get_settings.cache_clear()
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.mark.slow
def test_verify_passes_then_names_the_first_broken_link(imported_db, monkeypatch, capsys, tmp_path):
    rc, out, _ = _run(monkeypatch, imported_db, capsys)
    assert rc == 0 and "audit chain intact" in out
    with imported_db.write() as s:
        st = s.scalars(select(Step).order_by(Step.id).offset(100)).first()
        st.joints = [v + 0.01 for v in st.joints]
        eid = st.episode_id
    rc, _, err = _run(monkeypatch, imported_db, capsys)
    assert rc == 2 and f"episode {eid}: steps do not match its content hash" in err
    with imported_db.write() as s:
        s.scalars(select(AuditEvent)).first().action = "something else"
    rc, _, err = _run(monkeypatch, imported_db, capsys)
    assert rc == 2 and err.startswith("error: audit event 1: content does not match its hash")


@pytest.mark.slow
def test_verify_checks_export_manifests(imported_db, monkeypatch, capsys, tmp_path):
    from app.services.exporter import export_study

    z = tmp_path / "e.zip"
    z.write_bytes(b"".join(export_study(imported_db, 3, "published")))
    rc, out, _ = _run(monkeypatch, imported_db, capsys, str(z))
    assert rc == 0 and "1 export manifest(s) match" in out
    bad = tmp_path / "bad.zip"
    with zipfile.ZipFile(z) as src, zipfile.ZipFile(bad, "w") as dst:
        for name in src.namelist():
            data = src.read(name)
            if name.endswith("subject_2/wizard_of_oz/expert_actions.csv"):
                data = data.replace(b"1", b"2", 1)
            dst.writestr(name, data)
    rc, _, err = _run(monkeypatch, imported_db, capsys, str(bad))
    assert rc == 2 and "subject_2/wizard_of_oz/expert_actions.csv does not match its sha256" in err


# -- every row a result depends on, under the chain ---------------------------------------------


def _rated_db(imported_db, client_for):
    """The published data plus ratings entered by an experimenter for two episodes of the
    evaluation study (made the lab's own: published data is read-only), one of them then
    excluded: rows of every tracked kind to tamper with."""
    from app.storage.repo import list_episodes
    from tests.harness.members import own_copy_of_published

    exp = client_for(imported_db)
    own_copy_of_published(imported_db, 3)  # published data takes no ratings or exclusions
    with imported_db.read() as s:
        infos = list_episodes(s, 3)[0][:2]
    for i, info in enumerate(infos):
        body = {"value": 2 + i, "client_request_id": f"tamper-{i:04d}", "episode_id": info.id}
        r = exp.post(f"/api/sessions/{info.session_id}/ratings", json=body)
        assert r.status_code == 201, r.text
    exp.post(f"/api/episodes/{infos[1].id}/exclude", json={"reason": "noise"})
    return exp, infos


def _sql(db, *statements):
    """Tamper as an attacker with the database file would: raw SQL, no app code."""
    import sqlite3

    path = db.url.removeprefix("sqlite:///")
    con = sqlite3.connect(path)
    try:
        for st in statements:
            con.execute(st)
        con.commit()
    finally:
        con.close()


TAMPER = [
    (
        "rating changed",
        ["UPDATE rating SET value = 5 WHERE client_request_id = 'tamper-0000'"],
        "rating {r0}: changed outside the app",
    ),
    (
        "rating deleted",
        ["DELETE FROM rating WHERE client_request_id = 'tamper-0001'"],
        "rating {r1}: deleted outside the app",
    ),
    (
        "rating inserted",
        [
            "INSERT INTO rating (session_id, episode_id, item, value, scale_min, scale_max, client_request_id, created_at, source) SELECT session_id, episode_id, 'forged', 5, 1, 5, 'forged-0001', created_at, 'tablet' FROM rating WHERE client_request_id = 'tamper-0000'"
        ],
        "not in the audit trail",
    ),
    (
        "exclusion undone",
        ["UPDATE episode SET excluded = 0, excluded_reason = NULL WHERE id = {e1}"],
        "episode {e1}: changed outside the app",
    ),
    (
        "flag removed",
        ["UPDATE episode SET flags = '[]' WHERE flags LIKE '%frozen_pose%'"],
        "changed outside the app",
    ),
    (
        "study config",
        ["UPDATE study SET config = '{{}}' WHERE id = 1"],
        "study 1: changed outside the app",
    ),
    (
        "episode deleted",
        [
            "DELETE FROM step WHERE episode_id = {e0}",
            "DELETE FROM rating WHERE episode_id = {e0}",
            "DELETE FROM episode WHERE id = {e0}",
        ],
        "episode {e0}: deleted outside the app",
    ),
    (
        "section condition",
        [
            "UPDATE section SET condition = CASE condition WHEN 'guided_bc' THEN 'natural_bc' ELSE 'guided_bc' END WHERE id = (SELECT section_id FROM trial WHERE id = (SELECT trial_id FROM episode WHERE id = {e0}))"
        ],
        "changed outside the app",
    ),
    (
        "participant exclusion",
        [
            "UPDATE participant SET excluded = 1 WHERE id = (SELECT participant_id FROM session WHERE id = {s0})"
        ],
        "changed outside the app",
    ),
]


@pytest.fixture(scope="module")
def rated_and_verified(imported_sqlite_template, tmp_path_factory):
    """Each tampering case's starting point, made once: the rated database, verified intact
    (so its head is written down in its data folder), then closed. A case copies the database
    file and the data folder (the same bytes each time) and tampers with its copy; making and
    verifying this state again per case was most of these tests' time. (folder, ids)"""
    import io
    import shutil

    from app.storage.db import Database
    from app.storage.models import Rating

    d = tmp_path_factory.mktemp("rated")
    shutil.copyfile(imported_sqlite_template, d / "published.db")
    database = Database(f"sqlite:///{d / 'published.db'}")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("APP_DATA_DIR", str(d / "var"))
        mp.setenv("APP_DATABASE_URL", database.url)
        get_settings.cache_clear()
        try:
            with _client_for(d) as client_for:
                _, infos = _rated_db(database, client_for)
            with database.read() as s:
                ids = dict(s.execute(select(Rating.client_request_id, Rating.id)).all())
            out = io.StringIO()
            with contextlib.redirect_stdout(out):
                rc = main(["verify"])
            assert rc == 0 and "audit chain intact" in out.getvalue(), out.getvalue()
        finally:
            get_settings.cache_clear()
    database.dispose()
    # The verify's own engine may still hold an idle connection: write the WAL into the file
    # so that a copy of the file alone is the whole database.
    import sqlite3

    con = sqlite3.connect(d / "published.db")
    try:
        busy, _, _ = con.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
    finally:
        con.close()
    assert busy == 0
    fmt = {
        "r0": ids["tamper-0000"],
        "r1": ids["tamper-0001"],
        "e0": infos[0].id,
        "e1": infos[1].id,
        "s0": infos[0].session_id,
    }
    return d, fmt


@contextlib.contextmanager
def _client_for(folder):
    """conftest's client_for, outside a test (for a module fixture)."""
    from fastapi.testclient import TestClient

    from app.config import Settings
    from app.main import create_app
    from tests.conftest import login

    clients = []

    def make(database, role="experimenter"):
        settings = Settings(env="test", database_url=database.url, data_dir=folder / "var")
        c = TestClient(create_app(settings, database))
        login(c, database, username=f"test-{role}", role=role)
        clients.append(c)
        return c

    try:
        yield make
    finally:
        for c in clients:
            c.close()


@pytest.mark.parametrize("case", TAMPER, ids=[c[0] for c in TAMPER])
@pytest.mark.slow
def test_verify_names_each_kind_of_tampered_row(
    rated_and_verified, monkeypatch, capsys, tmp_path, case
):
    """From the rated database, verified intact (rated_and_verified), one kind of tampering
    with its rows is named by the next verify."""
    import shutil

    from app.storage.db import Database

    _, statements, expected = case
    folder, fmt = rated_and_verified
    shutil.copyfile(folder / "published.db", tmp_path / "published.db")
    shutil.copytree(folder / "var", tmp_path / "var")
    monkeypatch.setenv("APP_DATA_DIR", str(tmp_path / "var"))
    database = Database(f"sqlite:///{tmp_path / 'published.db'}")
    try:
        _sql(database, *(st.format(**fmt) for st in statements))
        rc, _, err = _run(monkeypatch, database, capsys)
    finally:
        database.dispose()
    assert rc == 2 and expected.format(**fmt) in err, err


@pytest.mark.slow
def test_verify_notices_a_truncated_chain_tail(
    imported_db, client_for, monkeypatch, capsys, tmp_path
):
    """Deleting the last events leaves a valid, shorter chain: the head written down at the
    last verify (and any head passed with --expect) names it."""
    monkeypatch.setenv("APP_DATA_DIR", str(tmp_path / "var"))
    exp, _ = _rated_db(imported_db, client_for)
    rc, out, _ = _run(monkeypatch, imported_db, capsys)
    assert rc == 0
    head = out.split("audit head: event ")[1].split()[1]
    assert (tmp_path / "var" / "audit-heads.log").read_text().count(head) == 1
    # Events after the head (an e-stop's, a login's) cut off too.
    exp.post("/api/episodes/1/exclude", json={"reason": "late"})
    _sql(
        imported_db,
        f"DELETE FROM audit_event WHERE id >= (SELECT id FROM audit_event WHERE hash = '{head}')",
    )
    rc, _, err = _run(monkeypatch, imported_db, capsys)
    assert rc == 2 and "is no longer in the chain" in err
    # Without the log, --expect with the noted head says the same.
    (tmp_path / "var" / "audit-heads.log").unlink()
    rc, _, err = _run(monkeypatch, imported_db, capsys, "--expect", head)
    assert rc == 2 and f"expected head {head} is not in the audit chain" in err


@pytest.mark.slow
def test_an_export_records_the_head_and_verify_checks_it(
    imported_db, client_for, monkeypatch, capsys, tmp_path
):
    import json

    monkeypatch.setenv("APP_DATA_DIR", str(tmp_path / "var"))
    exp, _ = _rated_db(imported_db, client_for)
    blob = exp.get("/api/studies/3/export?format=csv").content
    z = tmp_path / "e.zip"
    z.write_bytes(blob)
    manifest = json.loads(zipfile.ZipFile(z).read("manifest.json"))
    head = manifest["audit"]["head_hash"]
    with imported_db.read() as s:
        ev = s.scalars(select(AuditEvent).where(AuditEvent.hash == head)).one()
    assert (ev.action, ev.actor, ev.target) == ("export", "test-experimenter", "study:3")
    rc, out, _ = _run(monkeypatch, imported_db, capsys, str(z))
    assert rc == 0 and "1 export manifest(s) match" in out
    (tmp_path / "var" / "audit-heads.log").unlink()
    _sql(imported_db, f"DELETE FROM audit_event WHERE id >= {ev.id}")
    rc, _, err = _run(monkeypatch, imported_db, capsys, str(z))
    assert rc == 2 and "its audit head (event" in err


def test_experimenter_ratings_exports_and_exclusions_are_attributed(imported_db, client_for):
    from app.storage.models import Rating

    exp, infos = _rated_db(imported_db, client_for)
    exp.delete(f"/api/episodes/{infos[1].id}/exclude")
    exp.get("/api/studies/3/export?format=published")
    with imported_db.read() as s:
        rs = list(s.scalars(select(Rating).where(Rating.client_request_id.like("tamper-%"))))
        evs = [(e.actor, e.action) for e in s.scalars(select(AuditEvent).order_by(AuditEvent.id))]
    assert {(r.source, r.source_ref) for r in rs} == {("experimenter", "test-experimenter")}
    for action in ("rating", "episode_excluded", "episode_included", "export"):
        assert ("test-experimenter", action) in evs, action
    assert ("tablet", "rating") not in evs


@pytest.mark.slow
def test_migrate_records_a_database_written_before_the_ledger(sqlite_url, published_dir):
    """An existing database gets its rows vouched for once, at the upgrade; never again."""
    from app.services.importer import import_published
    from app.services.verify import check_database
    from app.storage import ledger
    from app.storage.db import Database, migrate

    migrate(sqlite_url)
    db = Database(sqlite_url)
    import_published(db, published_dir)
    _sql(db, "DELETE FROM audit_event WHERE action = 'rows'")
    assert any("not in the audit trail" in p for p in check_database(db).problems)
    # The first migrate after the upgrade records every row (the chain gets a baseline).
    _sql(db, "DELETE FROM audit_event")
    migrate(sqlite_url)
    assert check_database(db).problems == []
    _sql(db, "UPDATE episode SET excluded = 1 WHERE id = 5")
    migrate(sqlite_url)  # a second migrate vouches for nothing new
    problems = check_database(db).problems
    assert len(problems) == 1 and problems[0].startswith("episode 5: changed outside the app")
    with db.write() as s:
        assert ledger.baseline(s) == 0
    db.dispose()
