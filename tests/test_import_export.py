"""Import of the published data set as it is, and export back to its layout (both backends)."""

from __future__ import annotations

import hashlib
import io
import json
import re
import shutil
import zipfile
from collections import Counter

import numpy as np
import pytest
from sqlalchemy import func, select

from app.cli import main
from app.services.exporter import export_study
from app.services.importer import import_published
from app.storage import repo
from app.storage.models import Episode, Section, Step, Study

COUNTS = {
    ("hbf_collection", "natural"): 60,
    ("hbf_collection", "guided"): 75,
    ("rbf_interpretation", "normal"): 90,
    ("rbf_interpretation", "diversion"): 90,
    ("evaluation", "wizard_of_oz"): 16,
    ("evaluation", "natural_bc"): 16,
    ("evaluation", "guided_bc"): 16,
}


def _counts(db) -> Counter:
    with db.read() as s:
        rows = s.execute(
            select(Study.kind, Section.condition)
            .join(Episode, Episode.study_id == Study.id)
            .join(repo.Trial, Episode.trial_id == repo.Trial.id)
            .join(Section, repo.Trial.section_id == Section.id)
        ).all()
    return Counter((k, c.split(":")[0]) for k, c in rows)


def _orders(db, kind):
    """Per published subject: the conditions in section order."""
    with db.read() as s:
        sid = s.scalar(select(Study.id).where(Study.kind == kind))
        infos, _ = repo.list_episodes(s, sid)
    out: dict[int, list[str]] = {}
    for i in sorted(infos, key=lambda i: (i.subject_number, i.section_position, i.trial_position)):
        out.setdefault(i.subject_number, []).append(i.condition)
    return out


def _arrays_by_key(db):
    out = {}
    with db.read() as s:
        for sid in s.scalars(select(Study.id)):
            for info, arrays in repo.iter_study_episodes(s, sid):
                kind = s.get(Study, info.study_id).kind
                key = (kind, info.subject_number, info.condition, info.trial_position)
                out[key] = {
                    k: arrays[k]
                    for k in ("observation", "human_hand", "joints", "robot_hand", "robot_ori")
                }
    return out


@pytest.mark.slow
def test_import_counts_orders_and_idempotence(any_db, published_dir, published):
    summary = import_published(any_db, published_dir)
    assert dict(summary.created) == COUNTS
    assert _counts(any_db) == Counter(COUNTS)
    # Section order follows the published lists (DATA-FORMAT.md §4): evaluation subject 1 had
    # guided, WoZ, natural; robot-factor subject 1 saw factor 2 first, its runs in mode order.
    ev = _orders(any_db, "evaluation")
    assert ev[1] == ["guided_bc", "wizard_of_oz", "natural_bc"]
    assert len(ev) == 16
    for n, conds in ev.items():
        codes = {"wizard_of_oz": 0, "natural_bc": 1, "guided_bc": 2}
        assert [codes[c] for c in conds] == published.baseline_orders[n - 1]
    rf = _orders(any_db, "rbf_interpretation")
    for n, conds in rf.items():
        factors = [int(c.split("-")[1]) - 1 for c in conds[::2]]
        assert factors == published.factor_orders[n - 1]
        for k in range(6):
            runs = [c.split(":")[0] for c in conds if c.endswith(f"RBF-{k + 1}")]
            modes = published.mode_orders[n - 1][2 * k : 2 * k + 2]
            assert runs == [["normal", "diversion"][m] for m in modes]
    with any_db.read() as s:
        flagged = s.scalars(select(Episode.source).where(Episode.flags.isnot(None))).all()
        n_steps = s.scalar(select(func.count(Step.id)))
        frozen = [e for e in s.scalars(select(Episode)) if "frozen_pose" in (e.flags or [])]
    assert len(flagged) == 363 and n_steps == 363 * 60
    assert [e.source for e in frozen] == ["evaluation_experiment/subject_1/wizard_of_oz#1"]
    again = import_published(any_db, published_dir)
    assert sum(again.created.values()) == 0 and again.unchanged == 363
    with any_db.read() as s:
        assert s.scalar(select(func.count(Step.id))) == 363 * 60


@pytest.mark.slow
def test_published_export_reimports_to_the_same_numbers(any_db, published_dir, tmp_path, db):
    import_published(any_db, published_dir)
    out = tmp_path / "export"
    with any_db.read() as s:
        study_ids = list(s.scalars(select(Study.id)))
    for sid in study_ids:
        blob = b"".join(export_study(any_db, sid, "published"))
        with zipfile.ZipFile(io.BytesIO(blob)) as z:
            manifest = json.loads(z.read("manifest.json"))
            for f in manifest["files"]:
                assert hashlib.sha256(z.read(f["path"])).hexdigest() == f["sha256"]
            z.extractall(out)
    # Order lists come back byte-identical; re-importing the export gives the same arrays.
    for name in (
        "robot_factor_experiment/factor_orders_list.csv",
        "robot_factor_experiment/mode_orders_list.csv",
        "evaluation_experiment/baseline_orders_list.csv",
    ):
        assert (out / name).read_bytes() == (published_dir / name).read_bytes()
    import_published(db, out)
    a, b = _arrays_by_key(any_db), _arrays_by_key(db)
    assert a.keys() == b.keys() and len(a) == 363
    for key in a:
        for field in a[key]:
            assert np.abs(a[key][field] - b[key][field]).max() <= 1e-9, (key, field)
    for kind in ("hbf_collection", "rbf_interpretation", "evaluation"):
        assert _orders(any_db, kind) == _orders(db, kind)


def test_csv_export_is_one_tidy_table(imported_db):
    with imported_db.read() as s:
        sid = s.scalar(select(Study.id).where(Study.kind == "evaluation"))
    blob = b"".join(export_study(imported_db, sid, "csv"))
    with zipfile.ZipFile(io.BytesIO(blob)) as z:
        text = z.read("steps.csv").decode()
        episodes_raw = z.read("episodes.json")
        manifest = json.loads(z.read("manifest.json"))
    episodes = json.loads(episodes_raw)
    assert len(episodes) == 48
    assert {"episode_id", "condition", "flags", "mode_info"} <= set(episodes[0])
    assert all(e["mode_info"] is None for e in episodes)  # imported, not recorded here
    files = {f["path"]: f for f in manifest["files"]}
    assert files["episodes.json"] == {
        "path": "episodes.json",
        "rows": 48,
        "bytes": len(episodes_raw),
        "sha256": hashlib.sha256(episodes_raw).hexdigest(),
    }
    lines = text.splitlines()
    header = lines[0].split(",")
    assert header[:12] == [
        "study_id",
        "study_kind",
        "participant",
        "session_id",
        "section_position",
        "condition",
        "block",
        "trial",
        "episode_id",
        "episode_excluded",
        "episode_incomplete",
        "t",
    ]
    assert len(lines) - 1 == 48 * 60
    assert files["steps.csv"] == {
        "path": "steps.csv",
        "rows": 48 * 60,
        "bytes": len(text.encode()),
        "sha256": hashlib.sha256(text.encode()).hexdigest(),
    }
    first = dict(zip(header, lines[1].split(","), strict=True))
    assert first["t"] == "0" and first["study_kind"] == "evaluation"
    assert float(first["RShoulderPitch"]) == pytest.approx(float(first["RShoulderPitch"]))


def test_csv_cells_that_look_like_formulas_are_neutralised(imported_db):
    from app.services.exporter import neutralise
    from app.storage.models import Participant

    assert neutralise("=cmd|' /C calc'!A0") == "'=cmd|' /C calc'!A0"
    assert [neutralise(x) for x in ("+1", "-1", "@SUM(A1)", "ok")] == [
        "'+1",
        "'-1",
        "'@SUM(A1)",
        "ok",
    ]
    with imported_db.write() as s:
        p = s.scalars(select(Participant).order_by(Participant.id)).first()
        p.code = "=HYPERLINK(1)"
        sid = s.scalar(select(Study.id).where(Study.kind == "hbf_collection"))
    blob = b"".join(export_study(imported_db, sid, "csv"))
    text = zipfile.ZipFile(io.BytesIO(blob)).read("steps.csv").decode()
    assert ",'=HYPERLINK(1)," in text and ",=HYPERLINK" not in text


def _run(capsys, *argv):
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.mark.slow
def test_cli_import_and_export(monkeypatch, sqlite_url, published_dir, tmp_path, capsys):
    from app.config import get_settings

    monkeypatch.setenv("APP_DATABASE_URL", sqlite_url)
    get_settings.cache_clear()
    try:
        assert _run(capsys, "migrate")[0] == 0
        rc, out, _ = _run(capsys, "import-published", str(published_dir))
        assert rc == 0
        assert re.search(r"hbf_collection\s+natural\s+60 episodes imported", out)
        assert (
            "skipped human_feature_experiment/random_collect/subject_2/expert_actions copy.csv"
            in out
        )
        assert out.strip().endswith("363 episodes imported, 0 unchanged")
        rc, out, _ = _run(capsys, "import-published", str(published_dir))
        assert out.strip().endswith("0 episodes imported, 363 unchanged")
        zpath = tmp_path / "e.zip"
        rc, out, _ = _run(capsys, "export", "3", "--format", "published", "--out", str(zpath))
        assert rc == 0 and zipfile.is_zipfile(zpath)
        rc, _, err = _run(capsys, "export", "99", "--out", str(zpath))
        assert rc == 2 and err.strip() == "error: study 99 not found"
    finally:
        get_settings.cache_clear()


def _copy_data(published_dir, tmp_path):
    dst = tmp_path / "data"
    shutil.copytree(published_dir, dst)
    return dst


@pytest.mark.parametrize(
    "mangle,message",
    [
        (
            lambda d: (
                d / "human_feature_experiment/guided_collect/subject_4/expert_actions.csv"
            ).write_text("inf inf inf inf inf inf\n1 2 3\n"),
            "human_feature_experiment/guided_collect/subject_4/expert_actions.csv: line 2: expected 6 columns, found 3",
        ),
        (
            lambda d: (
                d / "robot_factor_experiment/subject_3/factor_2/robot_hand_ori_trajectories.csv"
            ).unlink(),
            "robot_factor_experiment/subject_3/factor_2/robot_hand_ori_trajectories.csv: missing",
        ),
        (
            lambda d: (d / "evaluation_experiment/baseline_orders_list.csv").write_text("0 1\n"),
            "evaluation_experiment/baseline_orders_list.csv: line 1: expected 3 columns, found 2",
        ),
        (
            lambda d: (
                d / "evaluation_experiment/subject_5/wizard_of_oz/expert_observations.csv"
            ).write_bytes(b"inf \xff\n"),
            "evaluation_experiment/subject_5/wizard_of_oz/expert_observations.csv: not UTF-8 text",
        ),
    ],
)
@pytest.mark.slow
def test_malformed_data_exits_2_with_one_line_and_writes_nothing(
    monkeypatch, sqlite_url, published_dir, tmp_path, capsys, mangle, message
):
    from app.config import get_settings
    from app.storage.db import Database

    data = _copy_data(published_dir, tmp_path)
    mangle(data)
    monkeypatch.setenv("APP_DATABASE_URL", sqlite_url)
    get_settings.cache_clear()
    try:
        _run(capsys, "migrate")
        rc, out, err = _run(capsys, "import-published", str(data))
    finally:
        get_settings.cache_clear()
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and message in err
    d = Database(sqlite_url)
    with d.read() as s:
        assert s.scalar(select(func.count(Study.id))) == 0
        assert s.scalar(select(func.count(Episode.id))) == 0
    d.dispose()


def test_empty_folder_is_refused(db, tmp_path):
    from app.services.published_reader import PublishedDataError

    (tmp_path / "empty").mkdir()
    with pytest.raises(
        PublishedDataError, match="human_feature_experiment/random_collect: missing folder"
    ):
        import_published(db, tmp_path / "empty")
