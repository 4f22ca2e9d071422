"""`python -m app verify`: the audit chain, the rows it vouches for, every episode's content
hash, export manifests, and chain heads written down earlier.

The chain alone cannot see its own tail cut off: a chain with its last events deleted is a
valid, shorter chain. So the head is written down outside the database (every export records
it in its manifest, every export and every verify run appends it to ``audit-heads.log`` in the
data folder, and verify prints it for a lab notebook), and ``verify`` checks that every head
written down earlier is still in the chain (``--expect HEAD`` for one noted by hand).
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, cast

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.domain.study import episode_hash
from app.storage import audit, ledger, repo
from app.storage.db import Database
from app.storage.models import STEP_ARRAYS, Episode

# Every step array; arrays an episode never recorded (None) are left out of the hash, as the
# importer and the recorder do.
HASHED_FIELDS = STEP_ARRAYS
HEADS_LOG = "audit-heads.log"


@dataclass
class Report:
    problems: list[str] = field(default_factory=list)
    head: tuple[int, str] | None = None
    chain_id: str | None = None
    events: int = 0
    rows: int = 0


def check_database(
    db: Database, expect: Sequence[str] = (), heads_log: Path | None = None
) -> Report:
    """Problems found, first broken link first; empty when everything holds."""
    rep = Report()
    with db.read() as s:
        ok, msg = audit.verify_chain(s)
        if not ok:
            rep.problems.append(msg)
        rep.head = audit.head(s)
        rep.chain_id = audit.chain_id(s)
        rep.events = rep.head[0] if rep.head else 0
        rep.problems += ledger.check(s)
        rep.rows = len(ledger.recorded_rows(s)[0])
        for h in expect:
            if audit.find(s, h) is None:
                rep.problems.append(
                    f"expected head {h} is not in the audit chain: events were deleted or "
                    "rewritten after it was written down"
                )
        for entry in read_heads(heads_log):
            # The log may hold heads of other databases served from the same data folder.
            if entry.get("chain_id") != rep.chain_id:
                continue
            if audit.find(s, entry["hash"]) is None:
                rep.problems.append(
                    f"head of audit event {entry['event_id']} ({entry['hash'][:16]}…, written "
                    f"down at {entry['at']} by {entry['why']}) is no longer in the chain: "
                    "events were deleted or rewritten"
                )
        rep.problems += _episodes(s)
    return rep


# Episodes are checked in chunks: one query per chunk instead of two per episode (verify ran
# one round trip per episode, seconds on the published data), memory bounded by the chunk.
_CHUNK = 100


def _episodes(s: Session) -> list[str]:
    problems: list[str] = []
    rows = list(
        s.execute(
            select(Episode.id, Episode.content_hash, Episode.n_steps)
            .where(Episode.content_hash.is_not(None))
            .order_by(Episode.id)
        )
    )
    for i in range(0, len(rows), _CHUNK):
        chunk = rows[i : i + _CHUNK]
        arrays = repo.load_step_arrays(s, [r.id for r in chunk], HASHED_FIELDS)
        for r in chunk:
            a = arrays[r.id]
            got = episode_hash({k: a[k] for k in HASHED_FIELDS})
            if got != r.content_hash:
                problems.append(f"episode {r.id}: steps do not match its content hash")
            n = len(cast(np.ndarray, a["t"]))
            if n != r.n_steps:
                problems.append(f"episode {r.id}: n_steps {r.n_steps} but {n} steps stored")
    return problems


def verify_database(db: Database) -> list[str]:
    return check_database(db).problems


def read_heads(path: Path | None) -> list[dict[str, Any]]:
    if path is None or not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def write_head(
    path: Path | None, head: tuple[int, str] | None, why: str, chain: str | None
) -> None:
    """Append a head to the log outside the database (a later verify checks it is kept)."""
    if path is None or head is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    entry = {"at": datetime.now(UTC).isoformat(timespec="seconds"), "event_id": head[0],
             "hash": head[1], "why": why, "chain_id": chain}  # fmt: skip
    with path.open("a") as f:
        f.write(json.dumps(entry) + "\n")


def verify_export(path: Path, db: Database | None = None) -> list[str]:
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
    head = manifest.get("audit") or {}
    if db is not None and head.get("head_hash"):
        with db.read() as s:
            # Only an export of this database's chain can be checked against it.
            if (
                head.get("chain_id") == audit.chain_id(s)
                and audit.find(s, head["head_hash"]) is None
            ):
                problems.append(
                    f"{path}: its audit head (event {head.get('head_event_id')}) is not in this "
                    "database's chain: events were deleted or rewritten since the export"
                )
    return problems
