"""Bounded requests (issue #14, item 5) and crash-safe upload folders (item 9)."""

from __future__ import annotations

import os
import subprocess
import sys

from app.services import archive


def _chunks(total: int, size: int = 256 * 1024):
    sent = 0
    while sent < total:
        n = min(size, total - sent)
        sent += n
        yield b"x" * n


def test_a_declared_huge_body_is_refused_before_it_is_read(client_for, db):
    c = client_for(db, role=None)
    # The declared length alone answers: nothing of the 300 MB is sent or read.
    r = c.post(
        "/api/tablet/nosuchtoken/ratings",
        content=b"{}",
        headers={"Content-Length": str(300 * 1024 * 1024), "Content-Type": "application/json"},
    )
    assert r.status_code == 413 and "larger than the limit of 1048576 bytes" in r.json()["detail"]


def test_a_body_without_a_length_stops_at_the_limit(client_for, db):
    c = client_for(db)
    r = c.post(
        "/api/studies",
        content=_chunks(5 * 1024 * 1024),
        headers={"Content-Type": "application/json"},
    )
    assert r.status_code == 413 and r.json()["detail"] == (
        "request body larger than the limit of 1048576 bytes for this route"
    )
    # An anonymous client with a wrong tablet token is answered before its body is read.
    anon = client_for(db, role=None)
    r = anon.post(
        "/api/tablet/nosuchtoken/ratings",
        content=_chunks(5 * 1024 * 1024),
        headers={"Content-Type": "application/json"},
    )
    assert r.status_code == 404


def test_small_bodies_and_uploads_keep_their_own_limits(client_for, db):
    c = client_for(db, role=None)
    r = c.post("/api/tablet/nosuchtoken/ratings", json={"trial_id": 1, "value": 4})
    assert r.status_code in (404, 422) and r.status_code != 413  # read and answered
    exp = client_for(db)
    # The import route takes up to the archive limit: 2 MB is not refused for its size.
    r = exp.post("/api/import", files={"archive": ("x.zip", b"x" * (2 * 1024 * 1024))})
    assert r.status_code not in (413, 500) and "larger" not in r.text


def test_folders_of_a_killed_upload_are_removed_at_start(tmp_path):
    # A process that dies inside work_dir leaves its folder behind, as a kill -9 would.
    code = (
        "import os, sys; from pathlib import Path; from app.services import archive\n"
        "with archive.work_dir(Path(sys.argv[1])) as p:\n"
        "    (p / 'half.txt').write_text('x'); print(p, flush=True); os._exit(9)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, cwd=os.getcwd()
    )
    left = tmp_path / os.path.basename(out.stdout.strip())
    assert out.returncode == 9 and left.is_dir()
    with archive.work_dir(tmp_path) as live:  # this process is alive: its folder stays
        (tmp_path / "pofw-import-legacy").mkdir()  # the old unnamed layout
        removed = archive.clean_stale_work_dirs(tmp_path)
        assert sorted(removed) == sorted([left, tmp_path / "pofw-import-legacy"])
        assert live.is_dir()
    assert not live.exists()
    assert list(tmp_path.iterdir()) == []


def test_the_tablet_token_is_checked_before_the_body_is_parsed(client_for, db):
    c = client_for(db, role=None)
    # Not JSON at all: a route that parsed first would answer 422; the token answers first.
    for path in ("/api/tablet/nosuchtoken/ratings", "/api/tablet/nosuchtoken/answers"):
        r = c.post(path, content=b"{" * 500_000, headers={"Content-Type": "application/json"})
        assert r.status_code == 404 and "tablet link" in r.json()["detail"], path
