"""Re-import a study from the platform's own ``published`` export into another database.

The published layout is the authors' (DATA-FORMAT.md): five recording files per folder, one
recording per trial, order lists. What it cannot say, the export adds beside it and this module
reads back: per folder ``episodes.csv`` (each episode's participant, section, trial, condition,
exclusion, flags), the ratings of those episodes, the questionnaire answers, ``left_out/`` (the
redone and incomplete recordings the authors' folders have no place for), ``participants.csv``
and ``study.json``. So the study comes back with the same results; what the layout does not
carry at all stays behind (step timestamps and timings, the commands and the performer's joints,
a changed answer's earlier rows, skipped trials' reasons): the csv export carries everything.

A step whose measurement was not taken is a row of ``nan`` in the files and comes back as a step
without that array. Every file is checked against the manifest's sha256 before anything is
written, and the import is one transaction. Episode ids are new; participant codes and client
request ids are kept, so the same export is refused a second time.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import zipfile
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import insert, select

from app.domain import published as fmt
from app.domain.study import episode_hash
from app.services.errors import Invalid
from app.storage import audit
from app.storage.db import Database
from app.storage.models import (
    STEP_ARRAYS,
    Episode,
    Participant,
    Rating,
    Section,
    Step,
    Study,
    StudySession,
    Trial,
)

log = logging.getLogger(__name__)

LEFT_OUT_FOLDER = fmt.LEFT_OUT_FOLDER
PARTICIPANTS_FILE = fmt.PARTICIPANTS_FILE


class ReimportError(Invalid):
    """The published export cannot be read back, or it clashes with this database."""


def _rows(zf: zipfile.ZipFile, name: str) -> list[dict[str, str]]:
    try:
        data = zf.read(name).decode("utf-8")
    except KeyError:
        raise ReimportError(f"{name}: missing from the export") from None
    except UnicodeDecodeError as e:
        raise ReimportError(f"{name}: not UTF-8 text (byte {e.start})") from None
    return list(csv.DictReader(io.StringIO(data)))


def _text(v: str | None) -> str | None:
    return None if v in (None, "") else v


def _int(v: str | None) -> int | None:
    return None if v in (None, "") else int(v)


def _dt(v: str | None) -> datetime | None:
    return None if v in (None, "") else datetime.fromisoformat(str(v).replace("Z", "+00:00"))


def _cell(v: str) -> str:
    """Undo the export's neutralising quote of a text cell that looked like a formula."""
    return v[1:] if v[:1] == "'" and v[1:2] in ("=", "+", "-", "@", "\t", "\r") else v


def _folder(zf: zipfile.ZipFile, folder: str) -> tuple[list[dict[str, str]], list[dict[str, Any]]]:
    """The sidecar rows of one recording folder and each episode's arrays (NaN rows: None)."""
    side = _rows(zf, f"{folder}/{fmt.EPISODES_FILE}")
    arrays: list[dict[str, Any]] = [{} for _ in side]
    names = set(zf.namelist())
    for name, (ncols, field) in (fmt.RECORDING_FILES | fmt.EXTRA_RECORDING_FILES).items():
        path = f"{folder}/{name}"
        if name in fmt.EXTRA_RECORDING_FILES and path not in names:
            continue
        try:
            text = zf.read(path).decode("utf-8")
            eps = fmt.parse_recording(text, ncols, None, path, allow_missing=True).episodes
        except KeyError:
            raise ReimportError(f"{path}: missing from the export") from None
        except (UnicodeDecodeError, fmt.FormatError) as e:
            raise ReimportError(f"{path}: {e}") from None
        if len(eps) != len(side):
            raise ReimportError(
                f"{path}: {len(eps)} episodes, but {folder}/{fmt.EPISODES_FILE} lists {len(side)}"
            )
        for i, (row, arr) in enumerate(zip(side, eps, strict=True)):
            if arr.shape[0] != int(row["n_steps"]):
                raise ReimportError(
                    f"{path}: episode {i + 1} has {arr.shape[0]} rows, its row in "
                    f"{fmt.EPISODES_FILE} says {row['n_steps']}"
                )
            arrays[i][field] = arr
    return side, arrays


def _step_rows(episode_id: int, arrays: dict[str, Any], n: int) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for t in range(n):
        row: dict[str, Any] = {"episode_id": episode_id, "t": t}
        for field, arr in arrays.items():
            v = arr[t]
            row[field] = None if np.isnan(v).all() else v.tolist()
        rows.append(row)
    return rows


def _hash(arrays: dict[str, Any]) -> str:
    """The content hash as the stored steps give it (a field missing at any step is absent)."""
    whole = {
        k: (None if k not in arrays or np.isnan(arrays[k]).any() else arrays[k])
        for k in STEP_ARRAYS
    }
    return episode_hash(whole)


def import_published_export(
    db: Database, zf: zipfile.ZipFile, manifest: dict[str, Any], name: str, actor: str = "cli"
) -> tuple[int, int, int, int, int, int]:
    """(study id, sessions, episodes, steps, ratings, answers) of the imported study; the
    manifest's files were checked by the caller."""
    try:
        study = json.loads(zf.read("study.json"))
    except KeyError:
        raise ReimportError(
            "study.json: missing (a published export made before it was added re-imports "
            "with import-published)"
        ) from None
    names = zf.namelist()
    folders = sorted(
        {n.rsplit("/", 1)[0] for n in names if n.endswith("/" + fmt.EPISODES_FILE)},
        key=lambda f: (f == LEFT_OUT_FOLDER, f),
    )
    read = [(f, *_folder(zf, f)) for f in folders]
    # (folder, file, row): a changed answer's replaced rows first, as they were given.
    outcome: list[tuple[str | None, str, dict[str, str]]] = []
    for base in (fmt.REPLACED[fmt.RATINGS_FILE], fmt.RATINGS_FILE):
        outcome += [(f, base, r) for f in folders if f"{f}/{base}" in names
                    for r in _rows(zf, f"{f}/{base}")]  # fmt: skip
    for base in (fmt.REPLACED[fmt.QUESTIONNAIRE_FILE], fmt.QUESTIONNAIRE_FILE):
        outcome += [(None, base, r) for n in names if n.endswith("/" + base)
                    for r in _rows(zf, n)]  # fmt: skip
    participants = _rows(zf, PARTICIPANTS_FILE)
    source = study.get("source") or (
        f"export:{manifest['study']['id']}:{manifest['audit']['head_hash'][:16]}"
    )
    n_steps = 0
    with db.write() as s:
        if s.scalar(select(Study.id).where(Study.source == source)) is not None:
            raise ReimportError(f"this export is already imported (study source {source!r})")
        st = Study(
            name=study["name"], kind=study["kind"], task=study["task"],
            config=study.get("config") or {}, source=source,
        )  # fmt: skip
        s.add(st)
        s.flush()
        sessions: dict[str, StudySession] = {}
        for r in participants:
            code = _cell(r["participant"])
            if s.scalar(select(Participant.id).where(Participant.code == code)) is not None:
                raise ReimportError(f"{PARTICIPANTS_FILE}: participant {code} already exists here")
            p = Participant(
                code=code, excluded=r["participant_excluded"] == "1",
                excluded_reason=_text(_cell(r["participant_excluded_reason"])),
            )  # fmt: skip
            s.add(p)
            s.flush()
            sess = StudySession(
                study_id=st.id, participant_id=p.id, status=r["session_status"],
                consent_version=_text(r["consent_version"]),
                participant_index=_int(r["participant_index"]), state={},
            )  # fmt: skip
            s.add(sess)
            s.flush()
            sessions[code] = sess
        sections: dict[tuple[str, int], Section] = {}
        trials: dict[tuple[str, int, int], Trial] = {}
        by_folder: dict[tuple[str, int], Episode] = {}
        n_episodes = 0
        # In the order they were recorded (a redo's first take before the take kept).
        entries = sorted(
            ((folder, row, arr) for folder, side, arrays in read
             for row, arr in zip(side, arrays, strict=True)),
            key=lambda x: int(x[1]["episode_id"]),
        )  # fmt: skip
        for folder, row, arr in entries:
            code = _cell(row["participant"])
            if code not in sessions:
                raise ReimportError(
                    f"{folder}/{fmt.EPISODES_FILE}: participant {code} is not in "
                    f"{PARTICIPANTS_FILE}"
                )
            key = (code, int(row["section_position"]))
            if key not in sections:
                sections[key] = Section(
                    session_id=sessions[code].id, position=key[1],
                    condition=_cell(row["condition"]), block=_int(row["block"]),
                )  # fmt: skip
                s.add(sections[key])
                s.flush()
            tkey = (*key, int(row["trial_position"]))
            if tkey not in trials:
                trials[tkey] = Trial(section_id=sections[key].id, position=tkey[2], status="done")
                s.add(trials[tkey])
                s.flush()
            incomplete = row["incomplete"] == "1"
            n = int(row["n_steps"])
            ep = Episode(
                trial_id=trials[tkey].id, study_id=st.id, n_steps=n,
                step_period=float(row["step_period"]),
                content_hash=None if incomplete else _hash(arr), incomplete=incomplete,
                excluded=row["excluded"] == "1",
                excluded_reason=_text(_cell(row["excluded_reason"])),
                flags=[f for f in _cell(row["flags"]).split(";") if f],
                # Where it was recorded (the controller, a published file) as it was.
                source=_text(_cell(row.get("source") or ""))
                or f"{folder}#{int(row['episode_index']) + 1}",
                mode_info=json.loads(_cell(mi)) if (mi := row.get("mode_info")) else None,
            )  # fmt: skip
            s.add(ep)
            s.flush()
            by_folder[(folder, int(row["episode_index"]))] = ep
            n_episodes += 1
            if n:
                s.execute(insert(Step), _step_rows(ep.id, arr, n))
                n_steps += n
        added: dict[str, tuple[Rating, str | None]] = {}
        for where_folder, base, r in outcome:
            where = f"{where_folder}/{base}" if where_folder else base
            ep_id = (
                None
                if where_folder is None
                else by_folder[(where_folder, int(r["episode_index"]))].id
            )
            added[r["client_request_id"]] = (
                _add_rating(s, sessions, r, ep_id, where),
                _text(r.get("supersedes_request_id")),
            )
        for crid, (rating, replaced) in added.items():
            if replaced is not None:
                if replaced not in added:
                    raise ReimportError(
                        f"answer {crid} replaced {replaced}, which is not in the export"
                    )
                rating.supersedes_id = added[replaced][0].id
        n_ratings = sum(f is not None for f, _, _ in outcome)
        n_answers = len(outcome) - n_ratings
        audit.record(
            s,
            actor,
            "import_published_export",
            f"study:{st.id}",
            {"file": name, "from_study": manifest["study"]["id"],
             "from_head": manifest.get("audit", {}).get("head_hash")},
        )  # fmt: skip
        log.info("published export %s imported as study %s by %s", name, st.id, actor)
        return st.id, len(sessions), n_episodes, n_steps, n_ratings, n_answers


def _add_rating(
    s: Any, sessions: dict[str, StudySession], r: dict[str, str], episode_id: int | None, where: str
) -> Rating:
    crid = r["client_request_id"]
    if s.scalar(select(Rating.id).where(Rating.client_request_id == crid)):
        raise ReimportError(f"{where}: client request id {crid} already exists here")
    code = _cell(r["participant"])
    if code not in sessions:
        raise ReimportError(f"{where}: participant {code} is not in {PARTICIPANTS_FILE}")
    rating = Rating(
        session_id=sessions[code].id, episode_id=episode_id, item=_cell(r["item"]),
        value=int(r["value"]), scale_min=int(r["scale_min"]), scale_max=int(r["scale_max"]),
        client_request_id=crid, created_at=_dt(r["submitted_at"]),
        source=r["source"] or "import", source_ref=_text(_cell(r["source_ref"])),
    )  # fmt: skip
    s.add(rating)
    s.flush()
    return rating
