"""Exports refuse bad requests with a precise message, and keep demographics out unless an
admin asks for them."""

from __future__ import annotations

import io
import json
import zipfile

import pytest

from app.cli import main
from app.config import get_settings


def test_export_errors_over_http(imported_db, client_for):
    exp = client_for(imported_db)
    r = exp.get("/api/studies/1/export?format=xlsx")
    assert r.status_code == 422 and r.json()["detail"].startswith("unknown export format 'xlsx'")
    r = exp.get("/api/studies/999/export?format=csv")
    assert r.status_code == 404 and r.json() == {"detail": "study 999 not found"}
    empty = exp.post("/api/studies", json={"name": "empty", "kind": "evaluation"}).json()["id"]
    r = exp.get(f"/api/studies/{empty}/export?format=csv")
    assert r.status_code == 422
    assert r.json()["detail"] == f"study {empty} is empty: no participant has a session yet"
    # A study with a session but nothing recorded exports as csv, not in the published layout.
    exp.post(f"/api/studies/{empty}/participants", json={"gender": "f"})
    r = exp.get(f"/api/studies/{empty}/export?format=published")
    assert r.status_code == 422 and "no complete episode" in r.json()["detail"]
    assert exp.get(f"/api/studies/{empty}/export?format=csv").status_code == 200
    r = exp.get(f"/api/studies/{empty}/export?format=csv&demographics=true")
    assert r.status_code == 403 and r.json()["detail"] == "only an admin may export demographics"


def test_admin_may_include_demographics_and_the_manifest_says_so(imported_db, client_for):
    exp = client_for(imported_db)
    st = exp.post("/api/studies", json={"name": "d", "kind": "evaluation"}).json()["id"]
    code = exp.post(
        f"/api/studies/{st}/participants", json={"age_band": "25-34", "gender": "f"}
    ).json()["code"]
    admin = client_for(imported_db, role="admin")
    page = admin.get("/")
    assert 'name="demographics"' in page.text  # the admin's checkbox on the study list
    assert 'name="demographics"' not in exp.get("/").text
    plain = zipfile.ZipFile(io.BytesIO(exp.get(f"/api/studies/{st}/export?format=csv").content))
    assert "demographics.csv" not in plain.namelist()
    assert json.loads(plain.read("manifest.json"))["demographics_included"] is False
    blob = admin.get(f"/api/studies/{st}/export?format=csv&demographics=true").content
    z = zipfile.ZipFile(io.BytesIO(blob))
    assert z.read("demographics.csv").decode().splitlines() == [
        "participant,age_band,gender,robot_experience",
        f"{code},25-34,f,",
    ]
    manifest = json.loads(z.read("manifest.json"))
    assert manifest["demographics_included"] is True and manifest["exported_by"] == "test-admin"
    # Nowhere else: no other file names the age band.
    for name in z.namelist():
        if name not in ("demographics.csv", "manifest.json", "datapackage.json", "CODEBOOK.md"):
            assert b"25-34" not in z.read(name), name


def _cli(monkeypatch, capsys, url, *argv):
    monkeypatch.setenv("APP_DATABASE_URL", url)
    get_settings.cache_clear()
    try:
        rc = main(list(argv))
    finally:
        get_settings.cache_clear()
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_export_errors_on_the_command_line(imported_db, monkeypatch, capsys, tmp_path):
    monkeypatch.setenv("APP_DATA_DIR", str(tmp_path / "var"))
    out = str(tmp_path / "x.zip")
    cases = [
        (["export", "1", "--format", "xlsx", "--out", out], "error: unknown export format 'xlsx'"),
        (["export", "999", "--format", "csv", "--out", out], "error: study 999 not found"),
        (["export", "one", "--format", "csv", "--out", out], "error: study: expected a study id"),
        (
            ["export", "1", "--format", "published", "--demographics", "--out", out],
            "error: --demographics: only the csv format",
        ),
        (["import-export", str(tmp_path / "missing.zip")], "error: "),
    ]
    for argv, want in cases:
        rc, _, err = _cli(monkeypatch, capsys, imported_db.url, *argv)
        assert rc == 2 and err.startswith(want) and err.count("\n") == 1, (argv, err)
    rc, stdout, _ = _cli(
        monkeypatch, capsys, imported_db.url, "export", "3", "--format", "csv", "--out", out
    )
    assert rc == 0 and "wrote" in stdout
    manifest = json.loads(zipfile.ZipFile(out).read("manifest.json"))
    assert manifest["exported_by"].startswith("cli:")


@pytest.mark.slow
def test_estop_release_and_stop_through_the_web_app_are_audited(imported_db, client_for):
    from sqlalchemy import select

    from app.storage.models import AuditEvent
    from tests.conftest import start_controller

    exp = client_for(imported_db)
    with start_controller(imported_db.url) as ctl:
        exp.app.state.settings.controller_url = ctl
        assert exp.post("/api/controller/estop").status_code == 200
        assert exp.get("/api/controller/state").json()["estop"] is True
        assert exp.post("/api/controller/estop/release").status_code == 200
        assert exp.post("/api/controller/stop").status_code == 200
    with imported_db.read() as s:
        evs = [
            (e.actor, e.action)
            for e in s.scalars(
                select(AuditEvent).where(AuditEvent.action.in_(["estop", "estop_release", "stop"]))
            )
        ]
    assert evs == [
        ("test-experimenter", "estop"),
        ("test-experimenter", "estop_release"),
        ("test-experimenter", "stop"),
    ]


def test_commands_log_one_line_per_event(imported_db, monkeypatch, capsys, caplog, tmp_path):
    import logging

    monkeypatch.setenv("APP_DATA_DIR", str(tmp_path / "var"))
    rc, _, err = _cli(monkeypatch, capsys, imported_db.url, "--log-level", "loud", "verify")
    assert rc == 2 and err.startswith("error: log level must be one of") and err.count("\n") == 1
    with caplog.at_level(logging.INFO, logger="app"):
        rc, _, _ = _cli(
            monkeypatch, capsys, imported_db.url, "export", "3", "--format", "csv",
            "--out", str(tmp_path / "e.zip"),
        )  # fmt: skip
    assert rc == 0
    lines = [r.getMessage() for r in caplog.records if r.name == "app.services.exporter"]
    assert lines and lines[0].startswith("export of study 3 (csv) by cli:")
