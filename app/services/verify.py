"""`python -m app verify`: the audit chain, every episode's content hash, export manifests."""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path

from sqlalchemy import select

from app.domain.study import episode_hash
from app.storage import audit, repo
from app.storage.db import Database
from app.storage.models import STEP_ARRAYS, Episode

# Every step array; arrays an episode never recorded (None) are left out of the hash, as the
# importer and the recorder do.
HASHED_FIELDS = STEP_ARRAYS


def verify_database(db: Database) -> list[str]:
    """Problems found, first broken link first; empty when everything holds."""
    problems: list[str] = []
    with db.read() as s:
        ok, msg = audit.verify_chain(s)
        if not ok:
            problems.append(msg)
        ids = list(
            s.scalars(
                select(Episode.id).where(Episode.content_hash.is_not(None)).order_by(Episode.id)
            )
        )
        for eid in ids:
            ep = s.get(Episode, eid)
            arrays = repo.episode_arrays(s, eid, HASHED_FIELDS)
            got = episode_hash({k: arrays[k] for k in HASHED_FIELDS})
            if got != ep.content_hash:
                problems.append(f"episode {eid}: steps do not match its content hash")
            s.expunge_all()
    return problems


def verify_export(path: Path) -> list[str]:
    problems: list[str] = []
    try:
        zf = zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile) as e:
        return [f"{path}: not a readable zip ({e})"]
    with zf:
        try:
            manifest = json.loads(zf.read("manifest.json"))
        except KeyError:
            return [f"{path}: no manifest.json"]
        listed = {f["path"] for f in manifest["files"]}
        for f in manifest["files"]:
            try:
                data = zf.read(f["path"])
            except KeyError:
                problems.append(f"{path}: {f['path']} listed in the manifest but missing")
                continue
            if hashlib.sha256(data).hexdigest() != f["sha256"]:
                problems.append(f"{path}: {f['path']} does not match its sha256")
        extra = set(zf.namelist()) - listed - {"manifest.json"}
        problems += [f"{path}: {name} is not in the manifest" for name in sorted(extra)]
    return problems
