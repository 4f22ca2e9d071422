"""Re-import a study from the platform's own ``csv`` export into another database.

The round trip a lab needs for archiving, moving to a new server, or handing a study to a
collaborator: sessions, sections, trials (skips included), episodes (exclusions, flags, what the
mode chose), every step, ratings and questionnaire answers with their source, and the
participants' exclusions come back as they were, so the study's results are the same numbers.
Ids are new (the target database has its own); participant codes, client request ids and
content hashes are kept. The study comes back read-only (``source`` set), like an imported
published study: it is a record, and new sessions belong in a new study.

Everything is checked before anything is written (the manifest's sha256 of every file, each
complete episode's content hash against its steps), and the whole import is one transaction.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import zipfile
from collections import defaultdict
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from sqlalchemy import insert, select

from app.domain.study import episode_hash
from app.domain.timing import STEP_TIMINGS
from app.services import export_schema as xs
from app.services.exporter import COLUMN_NAMES
from app.storage import audit
from app.storage.db import Database
from app.storage.models import (
    STEP_ARRAYS,
    Demographics,
    Episode,
    Participant,
    Rating,
    Section,
    Step,
    Study,
    StudySession,
    Trial,
)

# The export's column names per step array (app.services.exporter.COLUMN_NAMES).

log = logging.getLogger(__name__)

_ARRAY_COLUMNS = {k: list(v) for k, v in COLUMN_NAMES.items()}
for _f in ("command", "performer_joints"):
    _ARRAY_COLUMNS[_f] = [f"{_f}_{j}" for j in _ARRAY_COLUMNS["joints"]]


class CsvImportError(ValueError):
    """The file is not a readable, intact csv export, or it clashes with this database."""


@dataclass
class CsvImportSummary:
    study_id: int
    sessions: int
    episodes: int
    steps: int
    ratings: int
    answers: int

    def line(self) -> str:
        return (
            f"imported study {self.study_id}: {self.sessions} sessions, {self.episodes} episodes "
            f"({self.steps} steps), {self.ratings} ratings, {self.answers} questionnaire answers"
        )


def _text(v: str) -> str | None:
    if v == "":
        return None
    # Undo the export's formula neutralisation (a leading ' before = + - @ tab CR).
    if len(v) > 1 and v[0] == "'" and v[1] in "=+-@\t\r":
        return v[1:]
    return v


def _int(v: str) -> int | None:
    return None if v == "" else int(v)


def _float(v: str) -> float | None:
    return None if v == "" else float(v)


def _bool(v: str) -> bool:
    return v == "1"


def _dt(v: str) -> datetime | None:
    return None if v == "" else datetime.fromisoformat(v.replace("Z", "+00:00"))


def _rows(zf: zipfile.ZipFile, name: str) -> list[dict[str, str]]:
    try:
        data = zf.read(name).decode("utf-8")
    except KeyError:
        raise CsvImportError(f"{name}: missing from the export") from None
    return list(csv.DictReader(io.StringIO(data)))


def _check_manifest(zf: zipfile.ZipFile) -> dict[str, Any]:
    try:
        manifest: dict[str, Any] = json.loads(zf.read("manifest.json"))
    except KeyError:
        raise CsvImportError("manifest.json: missing (not an export of this platform)") from None
    except json.JSONDecodeError as e:
        raise CsvImportError(f"manifest.json: not JSON ({e})") from None
    if manifest.get("format") not in ("csv", "published"):
        raise CsvImportError(
            f"manifest.json: format {manifest.get('format')!r}; only this platform's csv and "
            "published exports re-import here"
        )
    for f in manifest.get("files", []):
        try:
            data = zf.read(f["path"])
        except KeyError:
            raise CsvImportError(f"{f['path']}: listed in the manifest but missing") from None
        if hashlib.sha256(data).hexdigest() != f["sha256"]:
            raise CsvImportError(f"{f['path']}: does not match its sha256 in the manifest")
    return manifest


def import_csv_export(db: Database, path: Path | str, actor: str = "cli") -> CsvImportSummary:
    path = Path(path)
    try:
        zf = zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile) as e:
        raise CsvImportError(f"{path}: not a readable zip ({e})") from None
    with zf:
        manifest = _check_manifest(zf)
        if manifest["format"] == "published":
            from app.services.published_reimport import ReimportError, import_published_export

            try:
                return CsvImportSummary(
                    *import_published_export(db, zf, manifest, path.name, actor)
                )
            except ReimportError as e:
                raise CsvImportError(str(e)) from None
        try:
            study = json.loads(zf.read("study.json"))
        except KeyError:
            raise CsvImportError(
                "study.json: missing (an export made before it was added)"
            ) from None
        tables = {
            t.name: _rows(zf, t.path)
            for t in xs.TABLES
            if t.name not in ("steps", "features", "participants_wide", "demographics")
        }
        demographics = _rows(zf, "demographics.csv") if "demographics.csv" in zf.namelist() else []
        steps = _steps(zf)
    source = study.get("source") or (
        f"export:{manifest['study']['id']}:{manifest['audit']['head_hash'][:16]}"
    )
    for ep_row in tables["episodes"]:
        if ep_row["complete"] == "1":
            arrays = steps.get(int(ep_row["episode_id"]), {})
            got = episode_hash({k: arrays.get(k) for k in STEP_ARRAYS})
            if got != ep_row["content_sha256"]:
                raise CsvImportError(
                    f"episodes.csv: episode {ep_row['episode_id']} does not match its steps' hash"
                )
    with db.write() as s:
        if s.scalar(select(Study.id).where(Study.source == source)) is not None:
            raise CsvImportError(f"this export is already imported (study source {source!r})")
        st = Study(
            name=study["name"], kind=study["kind"], task=study["task"],
            config=study.get("config") or {}, source=source,
        )  # fmt: skip
        s.add(st)
        s.flush()
        sessions: dict[int, StudySession] = {}
        participants: dict[str | None, Participant] = {}
        for r in tables["sessions"]:
            code = _text(r["participant"])
            if s.scalar(select(Participant.id).where(Participant.code == code)) is not None:
                raise CsvImportError(f"sessions.csv: participant {code} already exists here")
            p = Participant(
                code=code, external_ref=_text(r["participant_ref"]),
                excluded=_bool(r["participant_excluded"]),
                excluded_reason=_text(r["participant_excluded_reason"]),
            )  # fmt: skip
            s.add(p)
            s.flush()
            participants[code] = p
            state: dict[str, Any] = {}
            if _text(r["ended_early_reason"]):
                state["ended_reason"] = _text(r["ended_early_reason"])
            sess = StudySession(
                study_id=st.id, participant_id=p.id, status=r["status"],
                consent_version=_text(r["consent_version"]), consented_at=_dt(r["consented_at"]),
                started_at=_dt(r["started_at"]), ended_at=_dt(r["ended_at"]),
                participant_index=_int(r["participant_index"]), state=state,
            )  # fmt: skip
            s.add(sess)
            s.flush()
            sessions[int(r["session_id"])] = sess
        trials: dict[tuple[int, int, int], Trial] = {}
        section_rows: dict[tuple[int, int], Section] = {}
        for r in tables["trials"]:
            old_sess = int(r["session_id"])
            key = (old_sess, int(r["section_position"]))
            if key not in section_rows:
                sec = Section(
                    session_id=sessions[old_sess].id, position=key[1],
                    condition=_text(r["condition"]), block=_int(r["block"]),
                )  # fmt: skip
                s.add(sec)
                s.flush()
                section_rows[key] = sec
            status = {"skipped": "skipped", "planned": "planned"}.get(r["status"], "done")
            tr = Trial(
                section_id=section_rows[key].id, position=int(r["trial"]), status=status,
                skipped_reason=_text(r["skipped_reason"]),
            )  # fmt: skip
            s.add(tr)
            trials[(*key, int(r["trial"]))] = tr
        s.flush()
        episodes: dict[int, Episode] = {}
        n_steps = 0
        for r in tables["episodes"]:
            old = int(r["episode_id"])
            tr = trials[(int(r["session_id"]), int(r["section_position"]), int(r["trial"]))]
            mode_info = _text(r["mode_info"])
            ep = Episode(
                trial_id=tr.id, study_id=st.id, n_steps=int(r["n_steps"]),
                step_period=float(r["step_period"]), content_hash=_text(r["content_sha256"]),
                incomplete=not _bool(r["complete"]), excluded=_bool(r["excluded"]),
                excluded_reason=_text(r["excluded_reason"]),
                flags=[f for f in (_text(r["flags"]) or "").split(";") if f],
                source=_text(r["source"]), mode_info=json.loads(mode_info) if mode_info else None,
                created_at=_dt(r["started_at"]), ended_at=_dt(r["ended_at"]),
            )  # fmt: skip
            s.add(ep)
            s.flush()
            episodes[old] = ep
            rows = steps.get(old, {}).get("_rows", [])
            if rows:
                s.execute(insert(Step), [{"episode_id": ep.id, **row} for row in rows])
                n_steps += len(rows)
        n_ratings = 0
        new_ratings: dict[int, int] = {}  # exported rating id -> the new row's id
        for name in ("ratings", "questionnaires"):
            for r in tables[name]:
                crid = r["client_request_id"]
                if s.scalar(select(Rating.id).where(Rating.client_request_id == crid)):
                    raise CsvImportError(
                        f"{name}.csv: client request id {crid} already exists here"
                    )
                old_ep = _int(r.get("episode_id", ""))
                # A changed answer keeps naming the row it superseded (exports list the
                # superseded row first); files from before superseding have no such column.
                old_sup = _int(r.get("supersedes_id", "") or "")
                rating = Rating(
                    session_id=sessions[int(r["session_id"])].id,
                    episode_id=episodes[old_ep].id if old_ep is not None else None,
                    item=r["item"], value=int(r["value"]), scale_min=int(r["scale_min"]),
                    scale_max=int(r["scale_max"]), client_request_id=crid,
                    created_at=_dt(r["submitted_at"]), source=r["source"] or "import",
                    source_ref=_text(r["source_ref"]),
                    supersedes_id=new_ratings.get(old_sup) if old_sup is not None else None,
                )  # fmt: skip
                s.add(rating)
                s.flush()
                new_ratings[int(r["rating_id"])] = rating.id
                n_ratings += name == "ratings"
        for r in demographics:
            part = participants.get(_text(r["participant"]))
            if part is not None:
                s.add(
                    Demographics(
                        participant_id=part.id, age_band=_text(r["age_band"]),
                        gender=_text(r["gender"]), robot_experience=_text(r["robot_experience"]),
                    )
                )  # fmt: skip
        audit.record(
            s,
            actor,
            "import_csv_export",
            f"study:{st.id}",
            {"file": path.name, "from_study": manifest["study"]["id"],
             "from_head": manifest.get("audit", {}).get("head_hash")},
        )  # fmt: skip
        log.info("csv export %s imported as study %s by %s", path.name, st.id, actor)
        return CsvImportSummary(
            st.id, len(sessions), len(episodes), n_steps, n_ratings,
            len(tables["questionnaires"]),
        )  # fmt: skip


def _steps(zf: zipfile.ZipFile) -> dict[int, dict[str, Any]]:
    """episode id -> its step arrays (as the content hash sees them) and the rows to insert."""
    by_ep: dict[int, list[dict[str, str]]] = defaultdict(list)
    try:
        with zf.open("steps.csv") as raw:
            for r in csv.DictReader(io.TextIOWrapper(raw, encoding="utf-8")):
                by_ep[int(r["episode_id"])].append(r)
    except KeyError:
        raise CsvImportError("steps.csv: missing from the export") from None
    out: dict[int, dict[str, Any]] = {}
    for eid, rs in by_ep.items():
        rs.sort(key=lambda r: int(r["t"]))
        arrays: dict[str, Any] = {}
        rows: list[dict[str, Any]] = [
            {"t": int(r["t"]), "timestamp": _float(r["timestamp"])} for r in rs
        ]
        for field in STEP_ARRAYS:
            cols = _ARRAY_COLUMNS[field]
            values = [[_float(r[c]) for c in cols] for r in rs]
            # A step without the array (a pose lost at that step) has empty cells: that step
            # stores none, the others keep theirs; the content hash sees the array as absent.
            missing = [any(v is None for v in row) for row in values]
            arrays[field] = None if any(missing) else values
            for row, v, gone in zip(rows, values, missing, strict=True):
                row[field] = None if gone else v
        # The control loop's timings (exports made before they were written have no columns).
        for row, r in zip(rows, rs, strict=True):
            timing: dict[str, float] = {}
            for k in STEP_TIMINGS:
                cell = _float(r.get(xs.timing_column(k)) or "")
                if cell is not None:
                    timing[k] = cell
            row["timings"] = timing or None
        out[eid] = {**arrays, "_rows": rows}
    return out
