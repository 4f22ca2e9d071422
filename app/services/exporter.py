"""Export a study as a zip, streamed: the published layout or one tidy long CSV table.

The zip is produced piece by piece (``zipfile`` writes data descriptors on a non-seekable
stream), so a whole study is never held in memory. ``manifest.json`` comes last, with the row
count and sha256 of every file.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import tempfile
import zipfile
from collections import defaultdict
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any, cast

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.domain import published as fmt
from app.domain.robots import pepper
from app.domain.tasks.base import Arrays, FeatureDef
from app.domain.timing import STEP_TIMINGS
from app.services import export_schema as xs
from app.services import incidents, outcomes
from app.services.errors import Failed, Invalid, NotFound
from app.storage import audit, repo
from app.storage.db import Database
from app.storage.models import (
    Demographics,
    Episode,
    Participant,
    Section,
    Step,
    Study,
    StudySession,
    Trial,
)
from app.storage.repo import EpisodeInfo, iter_study_episodes, list_episodes, load_step_arrays

log = logging.getLogger(__name__)

FORMATS = ("published", "csv")
# Published folder names per condition of an HBF or evaluation study.
_HBF_FOLDER = {"natural": "random_collect", "guided": "guided_collect"}
_EVAL_FOLDER = {v: k for k, v in fmt.EVALUATION_SECTIONS.items()}
_EXPERIMENT = {
    "hbf_collection": fmt.HUMAN_FEATURE,
    "rbf_interpretation": fmt.ROBOT_FACTOR,
    "evaluation": fmt.EVALUATION,
}
COLUMN_NAMES = {
    "observation": ["wrist_x", "wrist_y", "wrist_z", "elbow_x", "elbow_y", "elbow_z"],
    "human_hand": ["human_hand_x", "human_hand_y", "human_hand_z"],
    "joints": list(pepper.JOINT_NAMES),
    "robot_hand": ["robot_hand_x", "robot_hand_y", "robot_hand_z"],
    "robot_ori": ["robot_hand_wx", "robot_hand_wy", "robot_hand_wz"],
}
OPTIONAL_JOINT_ARRAYS = ("command", "performer_joints")
# The published layout's outcome files (README: "The published export").
# ``supersedes_request_id``: the client request id of the answer a changed answer replaced;
# the replaced answers themselves are in the ``*_replaced.csv`` file beside (fmt.REPLACED).
PUBLISHED_RATING_COLUMNS = [
    "episode_index", "condition", "item", "value", "scale_min", "scale_max", "submitted_at",
    "source", "source_ref", "client_request_id", "episode_excluded", "participant",
    "supersedes_request_id",
]  # fmt: skip
PUBLISHED_ANSWER_COLUMNS = [
    "block", "item", "item_version", "reversed", "value", "scale_min", "scale_max",
    "submitted_at", "source", "source_ref", "client_request_id", "participant",
    "supersedes_request_id",
]  # fmt: skip


class ExportError(Invalid):
    pass


class ExportFailed(Failed):
    """The export could not be built: nothing was sent or written, ``export_failed`` audited."""


# An export is built whole before its first byte leaves (a failure midway must answer an
# error, never a 200 with a truncated zip); up to this size in memory, beyond it on disk.
SPOOL_BYTES = 32 * 1024 * 1024
CHUNK_BYTES = 256 * 1024


class _Sink(io.RawIOBase):
    """A write-only stream whose bytes are taken out by the generator after each write."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.pos = 0

    def writable(self) -> bool:
        return True

    def write(self, b: bytes) -> int:  # type: ignore[override]  # zipfile writes bytes only
        self.buf.extend(b)
        self.pos += len(b)
        return len(b)

    def tell(self) -> int:
        return self.pos

    def take(self) -> bytes:
        out = bytes(self.buf)
        self.buf.clear()
        return out


def neutralise(cell: str) -> str:
    """Stop a spreadsheet from running a text cell as a formula (OWASP CSV injection)."""
    return "'" + cell if cell[:1] in ("=", "+", "-", "@", "\t", "\r") else cell


class _Zip:
    def __init__(self) -> None:
        self.sink = _Sink()
        self.zf = zipfile.ZipFile(self.sink, "w", compression=zipfile.ZIP_DEFLATED)
        self.manifest: list[dict[str, Any]] = []
        # Recorded episodes a layout has no place for (the published one), named in the
        # manifest with why.
        self.left_out: list[dict[str, Any]] = []

    def add(self, name: str, data: bytes, rows: int) -> bytes:
        self.zf.writestr(name, data)
        self.manifest.append(
            {
                "path": name,
                "rows": rows,
                "bytes": len(data),
                "sha256": hashlib.sha256(data).hexdigest(),
            }
        )
        return self.sink.take()

    def finish(self, meta: dict[str, Any]) -> bytes:
        manifest = {**meta, "files": self.manifest}
        self.zf.writestr("manifest.json", json.dumps(manifest, indent=2))
        self.zf.close()
        return self.sink.take()


@dataclass
class ExportOptions:
    actor: str = "cli"
    # Demographics stay out unless an admin asks; the manifest records the choice.
    include_demographics: bool = False
    # Where the audit head is written down outside the database (see services.verify).
    heads_log: Path | None = None


def export_study(
    db: Database, study_id: int, format: str, options: ExportOptions | None = None
) -> Iterator[bytes]:
    """The zip's bytes. Raises ExportError if it cannot start (a bad request), ExportFailed
    if building it failed; either before any byte is given out, since the whole zip is built
    (in memory, or on disk beyond ``SPOOL_BYTES``) before this returns.

    The export itself is an audit event (who took which participant data out, with or
    without demographics), recorded once its files are built; the manifest records the chain
    head that event made. A failed export records ``export_failed`` with the error instead.
    """
    opts = options or ExportOptions()
    if format not in FORMATS:
        raise ExportError(f"unknown export format {format!r}; use one of {', '.join(FORMATS)}")
    with db.read() as s:
        study = s.get(Study, study_id)
        if study is None:
            raise NotFound(f"study {study_id} not found")
        n_sessions = s.scalar(
            select(func.count(StudySession.id)).where(StudySession.study_id == study_id)
        )
        n_complete = s.scalar(
            select(func.count(Episode.id)).where(
                Episode.study_id == study_id, Episode.incomplete.is_(False)
            )
        )
        if not n_sessions:
            raise ExportError(f"study {study_id} is empty: no participant has a session yet")
        if format == "published" and not n_complete:
            raise ExportError(
                f"study {study_id} has no complete episode: the published layout holds "
                "recordings only (use format csv)"
            )
        study_meta: dict[str, Any] = {
            "id": study.id,
            "name": study.name,
            "kind": study.kind,
            "task": study.task,
            "source": study.source,
            "config": dict(study.config or {}),
            "design_version": study.design_version,
            "archived": study.archived,
        }
    gen = _published(db, study_meta) if format == "published" else _csv(db, study_meta, opts)
    spool = tempfile.SpooledTemporaryFile(max_size=SPOOL_BYTES)  # noqa: SIM115  # closed by _chunks
    try:
        z = None
        for item in gen:
            if isinstance(item, _Zip):
                z = item
            elif item:
                spool.write(item)
        assert z is not None
        meta = _audit_export(db, study_id, study_meta, format, opts, z)
        spool.write(z.finish(meta))
    except Exception as e:
        spool.close()
        why = f"{type(e).__name__}: {e}"
        # One line (a command's stderr stays one line); the traceback at debug level.
        log.error(
            "export of study %s (%s) by %s failed: %s", study_id, format, opts.actor, why,
            exc_info=log.isEnabledFor(logging.DEBUG),
        )  # fmt: skip
        with db.write() as s:
            audit.record(
                s, opts.actor, "export_failed", f"study:{study_id}",
                {"format": format, "demographics": opts.include_demographics, "error": why[:500]},
            )  # fmt: skip
        raise ExportFailed(
            f"export of study {study_id} ({format}) failed: {why}; nothing was written"
        ) from e
    spool.seek(0)
    return _chunks(spool)


def _audit_export(
    db: Database,
    study_id: int,
    study_meta: dict[str, Any],
    format: str,
    opts: ExportOptions,
    z: _Zip,
) -> dict[str, Any]:
    """Record the export (once its files are built) and the manifest's fields for it."""
    with db.write() as s:
        audit.record(
            s,
            opts.actor,
            "export",
            f"study:{study_id}",
            {"format": format, "demographics": opts.include_demographics},
        )
    log.info(
        "export of study %s (%s) by %s, demographics %s", study_id, format, opts.actor,
        "included" if opts.include_demographics else "left out",
    )  # fmt: skip
    with db.read() as s:
        # Not None: the export event was just recorded.
        head = cast(tuple[int, str], audit.head(s))
        chain = audit.chain_id(s)
    from app.services.verify import write_head

    write_head(opts.heads_log, head, f"export of study {study_id} ({format})", chain)
    meta = {
        "study": {k: study_meta[k] for k in ("id", "name", "kind", "task")},
        "format": format,
        "exported_at": datetime.now(UTC).isoformat(),
        "exported_by": opts.actor,
        "demographics_included": opts.include_demographics,
        "audit": {"chain_id": chain, "head_event_id": head[0], "head_hash": head[1]},
    }
    if z.left_out:
        meta["left_out"] = z.left_out
    return meta


def _chunks(f: IO[bytes]) -> Iterator[bytes]:
    try:
        while chunk := f.read(CHUNK_BYTES):
            yield chunk
    finally:
        f.close()


def _subject_numbers(infos: list[EpisodeInfo]) -> dict[int, int]:
    """Published subjects keep their number; others are numbered after them in arrival order."""
    numbers: dict[int, int] = {}
    for info in infos:
        if info.participant_id not in numbers and info.subject_number is not None:
            numbers[info.participant_id] = info.subject_number
    nxt = max(numbers.values(), default=0) + 1
    for info in infos:
        if info.participant_id not in numbers:
            numbers[info.participant_id] = nxt
            nxt += 1
    return numbers


# The platform's sidecar in each recording folder of the published layout (fmt.EPISODES_FILE).
PUBLISHED_EPISODE_COLUMNS = [
    "episode_index", "episode_id", "participant", "section_position", "trial_position",
    "condition", "block", "n_steps", "step_period", "incomplete", "excluded",
    "excluded_reason", "participant_excluded", "flags", "content_sha256", "left_out_reason",
    "mode_info", "source",
]  # fmt: skip
PUBLISHED_PARTICIPANT_COLUMNS = [
    "participant", "participant_excluded", "participant_excluded_reason", "session_status",
    "participant_index", "consent_version",
]  # fmt: skip
LEFT_OUT_FOLDER = fmt.LEFT_OUT_FOLDER
PARTICIPANTS_FILE = fmt.PARTICIPANTS_FILE


def _one_per_trial(
    infos: list[EpisodeInfo],
) -> tuple[list[EpisodeInfo], list[tuple[EpisodeInfo, str]]]:
    """The published layout has one recording per trial: each trial's latest complete episode.

    An earlier complete recording of the same trial (a redo) and an incomplete one (an e-stop,
    a stop, a controller that died) have no place in the authors' folders; they are returned
    with why, for the platform's ``left_out/`` folder and the manifest."""
    latest: dict[int, EpisodeInfo] = {}
    left_out: list[tuple[EpisodeInfo, str]] = []
    for i in sorted(infos, key=lambda x: x.id):
        if i.incomplete:
            why = [f for f in i.flags if not f.startswith(("mode:", "pose:"))]
            left_out.append(
                (i, f"incomplete ({', '.join(why)})" if why else
                 "incomplete (the recording never finished: the controller stopped mid-episode)")
            )  # fmt: skip
            continue
        prev = latest.get(i.trial_id)
        if prev is not None:
            left_out.append((prev, f"recorded again ({prev.excluded_reason or 'a later take'})"))
        latest[i.trial_id] = i
    return sorted(latest.values(), key=lambda x: x.id), sorted(left_out, key=lambda x: x[0].id)


def _planned_sections(s: Session, study_id: int) -> dict[int, list[str]]:
    """Each participant's section conditions in presentation order, as planned: the order
    lists describe the design a participant ran under, skipped or unreached runs included."""
    q = (
        select(StudySession.participant_id, Section.condition)
        .join(Section, Section.session_id == StudySession.id)
        .where(StudySession.study_id == study_id)
        .order_by(StudySession.participant_id, Section.position)
    )
    plans: dict[int, list[str]] = defaultdict(list)
    for pid, condition in s.execute(q):
        plans[pid].append(condition)
    return plans


def _published_array(
    s: Session, info: EpisodeInfo, field: str, arr: np.ndarray | None, n: int
) -> np.ndarray:
    """One episode's ``n`` rows for a recording file; a step without the measurement (the pose
    tracker lost the person) is a row of NaN, which the file holds as ``nan``."""
    if arr is not None:
        return arr
    ncols = (fmt.RECORDING_FILES | fmt.EXTRA_RECORDING_FILES)[fmt.FIELD_TO_FILE[field]][0]
    out = np.full((n, ncols), np.nan)
    for t, cell in s.execute(
        select(Step.t, getattr(Step, field)).where(Step.episode_id == info.id).order_by(Step.t)
    ):
        if cell is not None and 0 <= t < n:
            out[t] = np.asarray(cell, dtype=np.float64)
    return out


def _recording_folder(
    db: Database,
    z: _Zip,
    folder: str,
    eps: list[EpisodeInfo],
    ratings: Mapping[int, list[outcomes.RatingRow]],
    crids: Mapping[int | None, str],
    reasons: Mapping[int, str] | None = None,
) -> Iterator[bytes]:
    """The five recording files of ``eps``, the platform's episodes.csv naming each episode,
    and the ratings of those episodes (by their index in the files)."""
    with db.read() as s:
        arrays = load_step_arrays(s, [e.id for e in eps])
        lengths = [len(cast(np.ndarray, arrays[e.id]["t"])) for e in eps]
        files = {
            name: [
                _published_array(s, e, field, arrays[e.id][field], n)
                for e, n in zip(eps, lengths, strict=True)
            ]
            for name, (_, field) in (fmt.RECORDING_FILES | fmt.EXTRA_RECORDING_FILES).items()
        }
    for name, recorded in files.items():
        if name in fmt.EXTRA_RECORDING_FILES and all(np.isnan(a).all() for a in recorded):
            continue  # never recorded in this folder (the published data's own episodes)
        text = fmt.format_recording(recorded).encode()
        yield z.add(f"{folder}/{name}", text, rows=text.count(b"\n"))
    sidecar = [
        {"episode_index": i, "episode_id": e.id, "participant": e.participant_code,
         "section_position": e.section_position, "trial_position": e.trial_position,
         "condition": e.condition, "block": e.block, "n_steps": n,
         "step_period": e.step_period, "incomplete": e.incomplete, "excluded": e.excluded,
         "excluded_reason": e.excluded_reason, "participant_excluded": e.participant_excluded,
         "flags": ";".join(e.flags), "content_sha256": e.content_hash,
         "left_out_reason": (reasons or {}).get(e.id), "mode_info": e.mode_info,
         "source": e.source}
        for i, (e, n) in enumerate(zip(eps, lengths, strict=True))
    ]  # fmt: skip
    yield z.add(
        f"{folder}/{fmt.EPISODES_FILE}",
        _table_bytes(PUBLISHED_EPISODE_COLUMNS, sidecar),
        rows=len(sidecar),
    )
    rows = [
        {**r.to_dict(), "episode_index": i, "supersedes_request_id": crids.get(r.supersedes_id)}
        for i, e in enumerate(eps)
        for r in ratings.get(e.id, [])
    ]
    yield from _outcome_files(z, folder, fmt.RATINGS_FILE, PUBLISHED_RATING_COLUMNS, rows)


def _outcome_files(
    z: _Zip, folder: str, name: str, columns: list[str], rows: list[dict[str, Any]]
) -> Iterator[bytes]:
    """The answers that count in ``name`` (one per rating, as the layout has it) and the ones
    a changed answer replaced in its ``*_replaced.csv`` twin."""
    for file, part in (
        (name, [r for r in rows if r["superseded_by"] is None]),
        (fmt.REPLACED[name], [r for r in rows if r["superseded_by"] is not None]),
    ):
        if part:
            yield z.add(f"{folder}/{file}", _table_bytes(columns, part), rows=len(part))


def _participant_rows(s: Session, study_id: int) -> list[dict[str, Any]]:
    q = (
        select(Participant, StudySession)
        .join(StudySession, StudySession.participant_id == Participant.id)
        .where(StudySession.study_id == study_id)
        .order_by(StudySession.id)
    )
    return [
        {"participant": p.code, "participant_excluded": p.excluded,
         "participant_excluded_reason": p.excluded_reason, "session_status": sess.status,
         "participant_index": sess.participant_index, "consent_version": sess.consent_version}
        for p, sess in s.execute(q)
    ]  # fmt: skip


def _published(
    db: Database, study: dict[str, Any], include_demographics: bool = False
) -> Iterator[bytes | _Zip]:
    """The authors' layout for the study's experiment, with the platform's additions: per
    folder episodes.csv and the ratings, per subject the questionnaire answers, at the root
    ``left_out/`` (the recordings the layout has no place for), participants.csv and
    study.json, so that the export re-imports as the study it was."""
    z = _Zip()
    yield z
    study_id, kind, config = study["id"], study["kind"], study["config"]
    root = _EXPERIMENT[kind]
    with db.read() as s:
        infos, left = _one_per_trial(list_episodes(s, study_id=study_id)[0])
        plans = _planned_sections(s, study_id)
        participants = _participant_rows(s, study_id)
    z.left_out = [
        {"episode_id": i.id, "participant": i.participant_code, "condition": i.condition,
         "section_position": i.section_position, "trial_position": i.trial_position,
         "reason": why, "folder": LEFT_OUT_FOLDER}
        for i, why in left
    ]  # fmt: skip
    numbers = _subject_numbers(infos)
    # Group episode ids by recording folder; one folder's arrays are in memory at a time.
    folders: dict[str, list[EpisodeInfo]] = defaultdict(list)
    for info in infos:
        folders[_folder(root, kind, info, numbers[info.participant_id])].append(info)
    with db.read() as s:
        ratings: dict[int, list[outcomes.RatingRow]] = defaultdict(list)
        # The published layout has one answer per rating, a changed answer's latest row; the
        # rows it replaced go beside it (_outcome_files).
        crids: dict[int | None, str] = {}
        for r in outcomes.rating_rows(s, study_id):
            ratings[r.episode_id].append(r)
            crids[r.rating_id] = r.client_request_id
        answers: dict[str, list[outcomes.AnswerRow]] = defaultdict(list)
        for a in outcomes.answer_rows(s, study_id):
            answers[a.participant].append(a)
            crids[a.rating_id] = a.client_request_id
    subject_folder: dict[str, str] = {}
    for folder, eps in sorted(folders.items()):
        eps.sort(key=lambda x: (x.section_position, x.trial_position, x.id))
        yield from _recording_folder(db, z, folder, eps, ratings, crids)
        code = eps[0].participant_code
        # RBF and evaluation folders sit in the subject's folder; HBF ones are the subject's.
        subject_folder.setdefault(
            code, folder if kind == "hbf_collection" else folder.rsplit("/", 1)[0]
        )
    if left:
        reasons = {i.id: why for i, why in left}
        yield from _recording_folder(
            db, z, LEFT_OUT_FOLDER, [i for i, _ in left], ratings, crids, reasons
        )
    for code, code_answers in sorted(answers.items()):
        # A participant with no recording in the layout keeps the answers at the root.
        where = subject_folder.get(code, f"{LEFT_OUT_FOLDER}/{code}")
        rows = [
            {**a.to_dict(), "supersedes_request_id": crids.get(a.supersedes_id)}
            for a in code_answers
        ]
        yield from _outcome_files(z, where, fmt.QUESTIONNAIRE_FILE, PUBLISHED_ANSWER_COLUMNS, rows)
    for name, order_rows in _order_lists(kind, plans, numbers, config).items():
        text = fmt.format_int_table(order_rows).encode()
        yield z.add(f"{root}/{name}.csv", text, rows=len(order_rows))
    yield z.add(
        PARTICIPANTS_FILE, _table_bytes(PUBLISHED_PARTICIPANT_COLUMNS, participants),
        rows=len(participants),
    )  # fmt: skip
    yield z.add("study.json", json.dumps(study, indent=2, sort_keys=True).encode(), rows=1)


def _folder(root: str, kind: str, info: EpisodeInfo, number: int | None) -> str:
    subject = f"subject_{number if number is not None else info.participant_id}"
    cond = info.condition
    if kind == "hbf_collection":
        base = cond.split(":")[0]
        return f"{root}/{_HBF_FOLDER[base]}/{subject}"
    if kind == "rbf_interpretation":
        rbf = cond.split(":")[1]
        return f"{root}/{subject}/factor_{fmt.rbf_to_factor_folder(rbf)}"
    return f"{root}/{subject}/{_EVAL_FOLDER[cond]}"


N_FACTORS = 6  # factor folders of the published layout (RBF-1..RBF-6)


def _order_lists(
    kind: str, plans: dict[int, list[str]], numbers: dict[int, int], config: dict[str, Any]
) -> dict[str, list[list[int]]]:
    """Orders of the planned sections of every participant in the layout (a skipped or
    unreached run keeps its place); rows of planned but absent participants are kept from the
    study's published order lists so that the files stay as they were.

    A study with fewer candidate RBFs has no run of the others: their factors follow in id
    order with the pair (normal, diversion), as the layout needs a full row."""
    published = config.get("published_orders") or {}
    if kind == "rbf_interpretation":
        factor_rows: dict[int, list[int]] = {}
        mode_rows: dict[int, list[int]] = {}
        for pid, conditions in plans.items():
            if pid not in numbers:
                continue
            runs: dict[int, list[int]] = {}
            for cond in conditions:
                mode, rbf = cond.split(":")
                runs.setdefault(fmt.rbf_to_factor_folder(rbf), []).append(
                    fmt.MODE_NAME_TO_CODE[mode]
                )
            factors = [*runs, *(k for k in range(N_FACTORS) if k not in runs)]
            modes: list[int] = []
            for k in range(N_FACTORS):
                pair = runs.get(k, [0, 1])
                if sorted(pair) != [0, 1]:
                    raise ValueError(
                        f"participant {pid}: factor {k} has the runs {pair}, not one normal "
                        "and one diversion run: the published layout cannot hold it"
                    )
                modes += pair
            factor_rows[numbers[pid]], mode_rows[numbers[pid]] = factors, modes
        return {
            "factor_orders_list": _merge(published.get("factor_orders_list"), factor_rows),
            "mode_orders_list": _merge(published.get("mode_orders_list"), mode_rows),
        }
    if kind == "evaluation":
        rows: dict[int, list[int]] = {}
        for pid, conditions in plans.items():
            if pid not in numbers:
                continue
            codes = [fmt.CONDITION_TO_BASELINE_CODE[c] for c in conditions]
            rows[numbers[pid]] = codes + [
                c for c in sorted(fmt.BASELINE_CODE_TO_CONDITION) if c not in codes
            ]
        return {"baseline_orders_list": _merge(published.get("baseline_orders_list"), rows)}
    return {}


def _merge(planned: list[list[int]] | None, actual: dict[int, list[int]]) -> list[list[int]]:
    rows = [list(r) for r in (planned or [])]
    n = max([len(rows), *actual.keys()]) if actual else len(rows)
    width = len(next(iter(actual.values()))) if actual else (len(rows[0]) if rows else 0)
    while len(rows) < n:
        rows.append([0] * width)
    for number, row in actual.items():
        if len(row) == width:
            rows[number - 1] = row
    return rows


def _cell(v: object) -> str:
    """One CSV cell in the export's conventions (export_schema's docstring)."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float | np.floating):
        return repr(float(v)) if np.isfinite(v) else ""
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, datetime):
        return audit.as_utc(v).replace(microsecond=0).strftime("%Y-%m-%dT%H:%M:%SZ")
    if isinstance(v, dict | list):
        return neutralise(json.dumps(v, sort_keys=True, separators=(",", ":")))
    return neutralise(str(v))


def _iso_cell(at: str | None) -> datetime | None:
    return datetime.fromisoformat(at) if at else None


def _table_bytes(header: list[str], rows: list[dict[str, Any]]) -> bytes:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow([_cell(r.get(h)) for h in header])
    return buf.getvalue().encode()


def _mode(condition: str) -> tuple[str, str | None]:
    mode, _, rest = condition.partition(":")
    return mode, (rest if rest.startswith("RBF-") else None)


def _csv(db: Database, study: dict[str, Any], opts: ExportOptions) -> Iterator[bytes | _Zip]:
    from app.services.analyses import AnalysisSettings, _task_params

    z = _Zip()
    yield z
    study_id, kind, config = study["id"], study["kind"], study["config"]
    task, params = _task_params(study["task"], AnalysisSettings())
    settings_json = json.dumps(
        params.to_dict() if hasattr(params, "to_dict") else {}, sort_keys=True
    )
    features = task.hbfs + task.rbfs
    steps_t = xs.BY_NAME["steps"]
    header = steps_t.header
    name = steps_t.path
    digest = hashlib.sha256()
    rows = 0
    size = 0
    infos: list[EpisodeInfo] = []
    feature_rows: list[dict[str, Any]] = []
    with db.read() as s, z.zf.open(name, "w", force_zip64=True) as out:

        def emit(cells: list[Any]) -> None:
            nonlocal rows, size
            line_buf = io.StringIO()
            csv.writer(line_buf, lineterminator="\n").writerow(cells)
            data = line_buf.getvalue().encode()
            digest.update(data)
            size += len(data)
            out.write(data)
            rows += 1

        emit(header)
        for info, arrays in iter_study_episodes(s, study_id):
            infos.append(info)
            meta = [
                info.study_id,
                kind,
                neutralise(info.participant_code),
                info.session_id,
                info.section_position,
                neutralise(info.condition),
                "" if info.block is None else info.block,
                info.trial_position,
                info.id,
                int(info.excluded),
                int(info.incomplete),
            ]
            t = cast(np.ndarray, arrays["t"])  # every step has its index
            n = len(t)
            timings = repo.load_step_timings(s, [info.id])[info.id]
            # An array missing at some step is absent as a whole for the analyses; its
            # steps that have it keep their cells here (empty where it is missing).
            by_step = _per_step(s, info, arrays, n)
            for i in range(n):
                cells = [*meta, int(t[i])]
                ts = arrays["timestamp"]
                cells.append("" if ts is None else repr(float(ts[i])))
                for f in ("observation", "human_hand", "joints", "robot_hand", "robot_ori"):
                    cells += _cells(by_step[f], i, len(COLUMN_NAMES[f]))
                for f in OPTIONAL_JOINT_ARRAYS:
                    cells += _cells(by_step[f], i, 6)
                row_timing = timings[i] if i < len(timings) else None
                cells += [
                    ""
                    if not row_timing or row_timing.get(k) is None
                    else repr(float(row_timing[k]))
                    for k in STEP_TIMINGS
                ]
                emit(cells)
            feature_rows += _feature_rows(info, arrays, features, params, settings_json)
            yield z.sink.take()
    z.manifest.append({"path": name, "rows": rows - 1, "bytes": size, "sha256": digest.hexdigest()})

    with db.read() as s:
        sessions, trials = _sessions_and_trials(s, study_id, config, infos)
        ratings = outcomes.rating_rows(s, study_id)
        answers = outcomes.answer_rows(s, study_id)
        demographics = _demographics(s, study_id) if opts.include_demographics else None
    r_div = config.get("r_div")
    episodes = [
        {
            **info.to_dict(),
            "episode_id": info.id,
            "participant": info.participant_code,
            "trial": info.trial_position,
            "mode": _mode(info.condition)[0],
            "rbf": _mode(info.condition)[1],
            "r_div": r_div if info.condition.startswith("diversion:") else None,
            "started_at": info.created_at,
            "complete": not info.incomplete,
            "flags": ";".join(info.flags),
            "content_sha256": info.content_hash,
        }
        for info in infos
    ]
    wide = outcomes.participant_condition_means(ratings)
    wide_cols = xs.wide_columns(wide["columns"])
    wide_rows = [{"participant": p, **cells} for p, cells in wide["rows"].items()]
    tables: list[tuple[xs.Table, tuple[xs.Col, ...] | None, list[dict[str, Any]]]] = [
        (xs.BY_NAME["episodes"], None, episodes),
        (xs.BY_NAME["ratings"], None, [r.to_dict() for r in ratings]),
        (xs.BY_NAME["questionnaires"], None, [a.to_dict() for a in answers]),
        (xs.BY_NAME["sessions"], None, sessions),
        (xs.BY_NAME["trials"], None, trials),
        (xs.BY_NAME["features"], None, feature_rows),
        (xs.BY_NAME["participants_wide"], wide_cols, wide_rows),
    ]
    if demographics is not None:
        tables.append((xs.BY_NAME["demographics"], None, demographics))
    for table, cols, trows in tables:
        head = [c.name for c in (cols or table.columns)]
        yield z.add(table.path, _table_bytes(head, trows), rows=len(trows))
    package = xs.datapackage(
        study,
        [(steps_t, None)] + [(t, c) for t, c, _ in tables],
        datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    )
    yield z.add(
        "datapackage.json", json.dumps(package, indent=2).encode(), rows=len(package["resources"])
    )
    yield z.add("CODEBOOK.md", xs.codebook(package).encode(), rows=0)
    study_json = json.dumps(study, indent=2, sort_keys=True).encode()
    yield z.add("study.json", study_json, rows=1)
    # Per-episode facts with mode_info as nested JSON (kept for readers of earlier exports).
    data = json.dumps(
        [{k: e[k] for k in ("episode_id", "participant", "condition", "n_steps", "step_period",
                           "content_hash", "incomplete", "excluded", "excluded_reason",
                           "source", "mode_info")} | {"flags": info.flags}
         for e, info in zip(episodes, infos, strict=True)],
        indent=1,
    ).encode()  # fmt: skip
    yield z.add("episodes.json", data, rows=len(episodes))


def _feature_rows(
    info: EpisodeInfo,
    arrays: Mapping[str, np.ndarray | None],
    features: Sequence[FeatureDef],
    params: Any,
    settings_json: str,
) -> list[dict[str, Any]]:
    out = []
    for f in features:
        try:
            # A feature raises on an array that is None (never recorded): caught below.
            fv = f.compute(cast(Arrays, arrays), params)
            value, unit, reason, bound = fv.value, fv.unit, fv.reason, fv.bound
            censored, status = fv.censored, fv.status
        except (KeyError, TypeError, ValueError, IndexError) as e:
            # An array the feature needs was never recorded (e.g. no robot in a demonstration).
            value, unit, reason, bound = None, f.unit, f"cannot be computed: {e}", None
            censored, status = None, "undefined"
        out.append(
            {
                "episode_id": info.id, "participant": info.participant_code,
                "condition": info.condition, "feature": f.id, "kind": f.kind, "name": f.name,
                "value": value, "unit": unit, "status": status, "bound": bound, "censored": censored,
                "reason": reason, "settings": settings_json,
            }
        )  # fmt: skip
    return out


def _sessions_and_trials(
    s: Session, study_id: int, config: dict[str, Any], infos: list[EpisodeInfo]
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    by_trial: dict[int, list[EpisodeInfo]] = defaultdict(list)
    first_episode: dict[int, int] = {}
    for info in infos:
        by_trial[info.trial_id].append(info)
        first_episode[info.section_id] = min(first_episode.get(info.section_id, info.id), info.id)
    sessions: list[dict[str, Any]] = []
    trials: list[dict[str, Any]] = []
    q = (
        select(StudySession, Participant)
        .join(Participant, Participant.id == StudySession.participant_id)
        .where(StudySession.study_id == study_id)
        .order_by(StudySession.id)
    )
    rows = s.execute(q).all()
    # The e-stops, releases and controller losses each session went through (its audit).
    told = incidents.session_incidents(s, [sess.id for sess, _ in rows])
    for sess, p in rows:
        sections = list(
            s.scalars(
                select(Section).where(Section.session_id == sess.id).order_by(Section.position)
            )
        )
        state = sess.state or {}
        pauses = state.get("pauses") or []
        paused = sum(
            (datetime.fromisoformat(b) - datetime.fromisoformat(a)).total_seconds()
            for a, b in pauses
            if a and b
        )
        actual = sorted(
            (sec for sec in sections if sec.id in first_episode), key=lambda x: first_episode[x.id]
        )
        sessions.append(
            {
                "session_id": sess.id, "participant": p.code, "participant_ref": p.external_ref,
                "participant_index": sess.participant_index, "status": sess.status,
                "consent_version": sess.consent_version, "design_version": sess.design_version,
                "consented_at": sess.consented_at,
                "started_at": sess.started_at, "ended_at": sess.ended_at,
                "pauses": len(pauses), "paused_seconds": float(paused) if pauses else 0.0,
                "ended_early_reason": state.get("ended_reason"),
                "order_design": config.get("order_design"),
                "master_seed": config.get("master_seed"),
                "planned_order": " > ".join(sec.condition for sec in sections),
                "actual_order": " > ".join(sec.condition for sec in actual),
                "participant_excluded": p.excluded,
                "participant_excluded_reason": p.excluded_reason,
                **told[sess.id],
                "questionnaire_skipped_reason": state.get("finish_reason"),
            }
        )  # fmt: skip
        for sec in sections:
            for tr in s.scalars(
                select(Trial).where(Trial.section_id == sec.id).order_by(Trial.position)
            ):
                eps = by_trial.get(tr.id, [])
                redos = [e for e in eps if (e.excluded_reason or "").startswith("redo:")]
                complete = [e for e in eps if not e.incomplete]
                kept = [e for e in complete if not e.excluded]
                # An episode excluded for its data (not by a redo) still means the trial ran.
                if tr.status == "skipped":
                    status = "skipped"
                elif len(complete) > len(redos):
                    status = "redone" if redos else "done"
                else:
                    status = "planned"
                trials.append(
                    {
                        "trial_id": tr.id, "session_id": sess.id, "participant": p.code, "participant_ref": p.external_ref,
                        "section_position": sec.position, "condition": sec.condition,
                        "block": sec.block, "trial": tr.position, "status": status,
                        "skipped_reason": tr.skipped_reason, "episodes": len(eps),
                        "redos": len(redos), "kept_episode_id": kept[-1].id if kept else None,
                    }
                )  # fmt: skip
    return sessions, trials


def _demographics(s: Session, study_id: int) -> list[dict[str, Any]]:
    q = (
        select(Participant.code, Demographics)
        .join(StudySession, StudySession.participant_id == Participant.id)
        .join(Demographics, Demographics.participant_id == Participant.id)
        .where(StudySession.study_id == study_id)
        .order_by(Participant.id)
    )
    return [
        {"participant": code, "age_band": d.age_band, "gender": d.gender,
         "robot_experience": d.robot_experience}
        for code, d in s.execute(q)
    ]  # fmt: skip


def _cells(arr: np.ndarray | None, i: int, width: int) -> list[str]:
    if arr is None or np.isnan(arr[i]).all():
        return [""] * width
    return [repr(float(v)) for v in arr[i]]


_CSV_ARRAYS = ("observation", "human_hand", "joints", "robot_hand", "robot_ori",
               *OPTIONAL_JOINT_ARRAYS)  # fmt: skip


def _per_step(
    s: Session, info: EpisodeInfo, arrays: Mapping[str, np.ndarray | None], n: int
) -> dict[str, np.ndarray | None]:
    """Each array with a row per step, NaN where a step lacks it; None if no step has it."""
    out = {f: arrays[f] for f in _CSV_ARRAYS}
    absent = [f for f in _CSV_ARRAYS if out[f] is None]
    if not absent or n == 0:
        return out
    rows = s.execute(
        select(Step.t, *(getattr(Step, f) for f in absent))
        .where(Step.episode_id == info.id)
        .order_by(Step.t)
    ).all()
    for j, f in enumerate(absent, start=1):
        cells = [(r[0], r[j]) for r in rows if r[j] is not None]
        if not cells:
            continue  # never recorded (an imported episode's commands): empty cells
        width = len(cells[0][1])
        arr = np.full((n, width), np.nan)
        for t, cell in cells:
            if 0 <= t < n:
                arr[t] = np.asarray(cell, dtype=np.float64)
        out[f] = arr
    return out
