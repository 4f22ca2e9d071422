"""`python -m app verify` finds tampering: the audit chain, episode steps, export files."""

from __future__ import annotations

import zipfile

from sqlalchemy import select

from app.cli import main
from app.config import get_settings
from app.storage.models import AuditEvent, Step


def _run(monkeypatch, db, capsys, *args):
    monkeypatch.setenv("APP_DATABASE_URL", db.url)
    get_settings.cache_clear()
    try:
        rc = main(["verify", *args])
    finally:
        get_settings.cache_clear()
    out = capsys.readouterr()
    return rc, out.out, out.err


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
