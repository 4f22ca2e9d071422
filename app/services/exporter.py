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
import zipfile
from collections import defaultdict
from collections.abc import Iterator
from datetime import UTC, datetime

import numpy as np

from app.domain import published as fmt
from app.storage.db import Database
from app.storage.models import Study
from app.storage.repo import EpisodeInfo, iter_study_episodes, list_episodes, load_step_arrays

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
    "joints": [
        "RShoulderPitch",
        "RShoulderRoll",
        "RElbowYaw",
        "RElbowRoll",
        "RWristYaw",
        "HipRoll",
    ],
    "robot_hand": ["robot_hand_x", "robot_hand_y", "robot_hand_z"],
    "robot_ori": ["robot_hand_wx", "robot_hand_wy", "robot_hand_wz"],
}
OPTIONAL_JOINT_ARRAYS = ("command", "performer_joints")


class ExportError(ValueError):
    pass


class _Sink(io.RawIOBase):
    """A write-only stream whose bytes are taken out by the generator after each write."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.pos = 0

    def writable(self) -> bool:
        return True

    def write(self, b) -> int:  # type: ignore[override]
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
        self.manifest: list[dict] = []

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

    def finish(self, meta: dict) -> bytes:
        manifest = {**meta, "files": self.manifest}
        self.zf.writestr("manifest.json", json.dumps(manifest, indent=2))
        self.zf.close()
        return self.sink.take()


def export_study(db: Database, study_id: int, format: str) -> Iterator[bytes]:
    """Yields the zip's bytes. Raises ExportError before the first byte if it cannot start."""
    if format not in FORMATS:
        raise ExportError(f"unknown export format {format!r}; use one of {', '.join(FORMATS)}")
    with db.read() as s:
        study = s.get(Study, study_id)
        if study is None:
            raise ExportError(f"study {study_id} not found")
        meta = {
            "study": {"id": study.id, "name": study.name, "kind": study.kind, "task": study.task},
            "format": format,
            "exported_at": datetime.now(UTC).isoformat(),
        }
        config = dict(study.config or {})
        kind = study.kind
    gen = (
        _published(db, study_id, kind, config)
        if format == "published"
        else _csv(db, study_id, kind)
    )
    return _with_meta(gen, meta)


def _with_meta(gen: Iterator[bytes | _Zip], meta: dict) -> Iterator[bytes]:
    z = None
    for item in gen:
        if isinstance(item, _Zip):
            z = item
        elif item:
            yield item
    assert z is not None
    yield z.finish(meta)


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


def _published(db: Database, study_id: int, kind: str, config: dict) -> Iterator[bytes | _Zip]:
    z = _Zip()
    yield z
    root = _EXPERIMENT[kind]
    with db.read() as s:
        infos = [i for i in list_episodes(s, study_id=study_id)[0] if not i.incomplete]
    numbers = _subject_numbers(infos)
    # Group episode ids by recording folder; one folder's arrays are in memory at a time.
    folders: dict[str, list[EpisodeInfo]] = defaultdict(list)
    for info in infos:
        folders[_folder(root, kind, info, numbers[info.participant_id])].append(info)
    for folder, eps in sorted(folders.items()):
        eps.sort(key=lambda x: (x.section_position, x.trial_position, x.id))
        with db.read() as s:
            arrays = load_step_arrays(s, [e.id for e in eps])
        for name, (_, field) in fmt.RECORDING_FILES.items():
            text = fmt.format_recording([arrays[e.id][field] for e in eps]).encode()
            yield z.add(f"{folder}/{name}", text, rows=text.count(b"\n"))
    for name, rows in _order_lists(kind, infos, numbers, config).items():
        text = fmt.format_int_table(rows).encode()
        yield z.add(f"{root}/{name}.csv", text, rows=len(rows))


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


def _order_lists(
    kind: str, infos: list[EpisodeInfo], numbers: dict[int, int], config: dict
) -> dict[str, list[list[int]]]:
    """Orders derived from the stored sections; rows of planned but absent participants are
    kept from the study's published order lists so that the files stay as they were."""
    published = config.get("published_orders") or {}
    by_participant: dict[int, list[EpisodeInfo]] = defaultdict(list)
    for info in infos:
        by_participant[numbers[info.participant_id]].append(info)
    if kind == "rbf_interpretation":
        factor_rows: dict[int, list[int]] = {}
        mode_rows: dict[int, list[int]] = {}
        for number, eps in by_participant.items():
            eps = sorted(eps, key=lambda e: e.section_position)
            factors: list[int] = []
            modes = [0] * 12
            seen: dict[int, int] = {}
            for e in eps:
                mode, rbf = e.condition.split(":")
                k = fmt.rbf_to_factor_folder(rbf)
                if k not in seen:
                    factors.append(k)
                    seen[k] = 0
                modes[2 * k + seen[k]] = fmt.MODE_NAME_TO_CODE[mode]
                seen[k] += 1
            factor_rows[number], mode_rows[number] = factors, modes
        return {
            "factor_orders_list": _merge(published.get("factor_orders_list"), factor_rows),
            "mode_orders_list": _merge(published.get("mode_orders_list"), mode_rows),
        }
    if kind == "evaluation":
        rows = {}
        for number, eps in by_participant.items():
            eps = sorted(eps, key=lambda e: e.section_position)
            rows[number] = [fmt.CONDITION_TO_BASELINE_CODE[e.condition] for e in eps]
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


def _csv(db: Database, study_id: int, kind: str) -> Iterator[bytes | _Zip]:
    z = _Zip()
    yield z
    header = [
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
        "timestamp",
    ]
    for f in ("observation", "human_hand", "joints", "robot_hand", "robot_ori"):
        header += COLUMN_NAMES[f]
    for f in OPTIONAL_JOINT_ARRAYS:
        header += [f"{f}_{j}" for j in COLUMN_NAMES["joints"]]
    name = "steps.csv"
    digest = hashlib.sha256()
    rows = 0
    size = 0
    with db.read() as s, z.zf.open(name, "w", force_zip64=True) as out:

        def emit(cells: list) -> None:
            nonlocal rows, size
            line_buf = io.StringIO()
            csv.writer(line_buf, lineterminator="\n").writerow(cells)
            data = line_buf.getvalue().encode()
            digest.update(data)
            size += len(data)
            out.write(data)
            rows += 1

        emit(header)
        episodes: list[dict] = []
        for info, arrays in iter_study_episodes(s, study_id):
            episodes.append({
                "episode_id": info.id, "participant": info.participant_code,
                "condition": info.condition, "n_steps": info.n_steps,
                "step_period": info.step_period, "content_hash": info.content_hash,
                "incomplete": info.incomplete, "excluded": info.excluded,
                "excluded_reason": info.excluded_reason, "flags": info.flags,
                "source": info.source, "mode_info": info.mode_info,
            })  # fmt: skip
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
            n = len(arrays["t"])
            for i in range(n):
                cells = [*meta, int(arrays["t"][i])]
                ts = arrays["timestamp"]
                cells.append("" if ts is None else repr(float(ts[i])))
                for f in ("observation", "human_hand", "joints", "robot_hand", "robot_ori"):
                    cells += _cells(arrays[f], i, len(COLUMN_NAMES[f]))
                for f in OPTIONAL_JOINT_ARRAYS:
                    cells += _cells(arrays[f], i, 6)
                emit(cells)
            yield z.sink.take()
    z.manifest.append({"path": name, "rows": rows - 1, "bytes": size, "sha256": digest.hexdigest()})
    # Per-episode facts the step table cannot hold: flags, exclusion reasons, and what the
    # controller's mode chose (a diversion's sizes and prior), for the manipulation check.
    data = json.dumps(episodes, indent=1).encode()
    z.zf.writestr("episodes.json", data)
    z.manifest.append({"path": "episodes.json", "rows": len(episodes), "bytes": len(data),
                       "sha256": hashlib.sha256(data).hexdigest()})  # fmt: skip
    yield z.sink.take()


def _cells(arr: np.ndarray | None, i: int, width: int) -> list[str]:
    if arr is None:
        return [""] * width
    return [repr(float(v)) for v in arr[i]]
