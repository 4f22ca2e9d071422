"""Read the published data set folder into memory, as it is (DATA-FORMAT.md §1-§6).

Nothing here touches the database: the importer writes what this returns in one
transaction, and the analyses' tests read the published data through it directly.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.domain import published as fmt
from app.domain.tasks import FISTBUMP

STEPS = FISTBUMP.steps  # the published data set is the fist-bump task's
N_FACTORS = 6
# Subjects count from 1 and factors from 0, without leading zeros: "subject_01" beside
# "subject_1" (or "subject_0", which would pick the last order row) is refused, not merged.
_SUBJECT = re.compile(r"^subject_([1-9][0-9]*)$")
_SUBJECT_LIKE = re.compile(r"^subject_", re.I)
_FACTOR = re.compile(r"^factor_(0|[1-9][0-9]*)$")


@dataclass
class PublishedEpisode:
    experiment: str  # human_feature_experiment | robot_factor_experiment | evaluation_experiment
    subject: int
    condition: str  # natural | guided | normal:RBF-k | diversion:RBF-k | wizard_of_oz | ...
    position: int  # presentation position of the section within the session (1-based)
    trial: int  # trial index within the section (1-based)
    index_in_file: int  # 0-based episode index in its folder's files
    folder: str  # path relative to DATA_DIR
    arrays: dict[str, np.ndarray]  # observation, human_hand, joints, robot_hand, robot_ori
    flags: list[str] = field(default_factory=list)
    block: int | None = None  # the RBF trial (factor block) a run belongs to


@dataclass
class PublishedDataset:
    episodes: list[PublishedEpisode]
    factor_orders: list[list[int]]
    mode_orders: list[list[int]]
    baseline_orders: list[list[int]]
    warnings: list[str]

    def by_experiment(self, experiment: str) -> list[PublishedEpisode]:
        return [e for e in self.episodes if e.experiment == experiment]


class PublishedDataError(ValueError):
    """The folder does not hold the published layout; message names the path and problem."""


def _read_text(path: Path, name: str) -> str:
    try:
        return path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise PublishedDataError(f"{name}: not UTF-8 text (byte {e.start})") from None


def read_folder(
    folder: Path, root: Path, steps: int = STEPS
) -> tuple[list[dict[str, np.ndarray]], list[str]]:
    """Read the five recording files of one folder; returns per-episode array dicts."""
    warnings: list[str] = []
    rel = folder.relative_to(root).as_posix()
    parsed: dict[str, list[np.ndarray]] = {}
    for name, (ncols, fieldname) in fmt.RECORDING_FILES.items():
        path = folder / name
        if not path.is_file():
            raise PublishedDataError(f"{rel}/{name}: missing")
        try:
            parsed[fieldname] = fmt.parse_recording(
                _read_text(path, f"{rel}/{name}"), ncols, steps, f"{rel}/{name}"
            ).episodes
        except fmt.FormatError as e:
            raise PublishedDataError(str(e)) from None
    counts = {k: len(v) for k, v in parsed.items()}
    if len(set(counts.values())) != 1:
        raise PublishedDataError(f"{rel}: files disagree on the episode count: {counts}")
    for extra in sorted(folder.iterdir()):
        if (
            extra.is_file()
            and extra.name not in fmt.RECORDING_FILES
            and extra.name not in fmt.OUTCOME_FILES
        ):
            warnings.append(f"skipped {rel}/{extra.name}: a duplicate or older copy, not imported")
    n = next(iter(counts.values()))
    return [{k: parsed[k][i] for k in parsed} for i in range(n)], warnings


def _subjects(folder: Path, root: Path) -> list[tuple[int, Path]]:
    rel = folder.relative_to(root).as_posix()
    if not folder.is_dir():
        raise PublishedDataError(f"{rel}: missing folder")
    out = []
    for p in folder.iterdir():
        m = _SUBJECT.match(p.name)
        if p.is_dir() and m:
            out.append((int(m.group(1)), p))
        elif p.is_dir() and _SUBJECT_LIKE.match(p.name):
            raise PublishedDataError(
                f"{rel}/{p.name}: unexpected folder (subjects are subject_1, subject_2, ...)"
            )
    if not out:
        raise PublishedDataError(f"{rel}: no subject_N folders")
    return sorted(out)


def read_published(data_dir: Path | str, steps: int = STEPS) -> PublishedDataset:
    root = Path(data_dir)
    if not root.is_dir():
        raise PublishedDataError(f"{root}: not a folder")
    episodes: list[PublishedEpisode] = []
    warnings: list[str] = []

    def add(folder: Path, **kw: object) -> list[dict[str, np.ndarray]]:
        eps, w = read_folder(folder, root, steps)
        warnings.extend(w)
        return eps

    # Module 1: natural ("random_collect") then guided trials.
    hf = root / fmt.HUMAN_FEATURE
    for sub_folder, condition, position in (
        ("random_collect", "natural", 1),
        ("guided_collect", "guided", 2),
    ):
        for subject, folder in _subjects(hf / sub_folder, root):
            for i, arrays in enumerate(add(folder)):
                episodes.append(
                    PublishedEpisode(
                        fmt.HUMAN_FEATURE,
                        subject,
                        condition,
                        position,
                        i + 1,
                        i,
                        folder.relative_to(root).as_posix(),
                        arrays,
                    )
                )

    # Module 2: orders decide the presentation positions and the mode of each run.
    rf = root / fmt.ROBOT_FACTOR
    factor_orders = _orders(rf / "factor_orders_list.csv", N_FACTORS)
    mode_orders = _orders(rf / "mode_orders_list.csv", 2 * N_FACTORS)
    try:
        fmt.validate_orders(factor_orders, mode_orders, N_FACTORS)
    except fmt.FormatError as e:
        raise PublishedDataError(f"{rf.name}/{e}") from None
    for subject, sfolder in _subjects(rf, root):
        if subject > len(factor_orders) or subject > len(mode_orders):
            raise PublishedDataError(f"{rf.name}: no order row for subject_{subject}")
        forder = factor_orders[subject - 1]
        for factor_folder in sorted(p for p in sfolder.iterdir() if p.is_dir()):
            m = _FACTOR.match(factor_folder.name)
            if not m or int(m.group(1)) >= N_FACTORS:
                raise PublishedDataError(f"{factor_folder.relative_to(root)}: unexpected folder")
            factor = int(m.group(1))
            eps = add(factor_folder)
            if len(eps) != 2:
                raise PublishedDataError(
                    f"{factor_folder.relative_to(root)}: expected 2 episodes (normal and "
                    f"diversion), found {len(eps)}"
                )
            block = forder.index(factor) + 1
            modes = mode_orders[subject - 1][2 * factor : 2 * factor + 2]
            for i, arrays in enumerate(eps):
                mode = fmt.MODE_CODE_TO_NAME[modes[i]]
                episodes.append(
                    PublishedEpisode(
                        fmt.ROBOT_FACTOR,
                        subject,
                        f"{mode}:{fmt.factor_folder_to_rbf(factor)}",
                        2 * (block - 1) + i + 1,
                        1,
                        i,
                        factor_folder.relative_to(root).as_posix(),
                        arrays,
                        block=block,
                    )
                )

    # Evaluation: one episode per section; baseline_orders gives the section order.
    ev = root / fmt.EVALUATION
    baseline_orders = _orders(ev / "baseline_orders_list.csv", 3)
    # Every row, like the factor and mode orders: a broken row is a broken file even when its
    # subject's folder is not part of this copy.
    for i, row in enumerate(baseline_orders, start=1):
        if sorted(row) != sorted(fmt.BASELINE_CODE_TO_CONDITION):
            raise PublishedDataError(
                f"{ev.name}/baseline_orders_list.csv: row {i} is not a permutation of 0,1,2"
            )
    for subject, sfolder in _subjects(ev, root):
        if subject > len(baseline_orders):
            raise PublishedDataError(f"{ev.name}: no order row for subject_{subject}")
        order = [fmt.BASELINE_CODE_TO_CONDITION.get(c) for c in baseline_orders[subject - 1]]
        if sorted(filter(None, order)) != sorted(fmt.EVALUATION_SECTIONS.values()):
            raise PublishedDataError(
                f"{ev.name}/baseline_orders_list.csv: row {subject} is not a permutation of 0,1,2"
            )
        for folder_name, condition in fmt.EVALUATION_SECTIONS.items():
            section = add(sfolder / folder_name) if (sfolder / folder_name).is_dir() else None
            if section is None:
                raise PublishedDataError(f"{(sfolder / folder_name).relative_to(root)}: missing")
            for i, arrays in enumerate(section):
                episodes.append(
                    PublishedEpisode(
                        fmt.EVALUATION,
                        subject,
                        condition,
                        order.index(condition) + 1,
                        i + 1,
                        i,
                        (sfolder / folder_name).relative_to(root).as_posix(),
                        arrays,
                    )
                )

    for ep in episodes:
        if fmt.is_frozen(ep.arrays["observation"]):
            ep.flags.append("frozen_pose")
            warnings.append(
                f"{ep.folder} episode {ep.index_in_file + 1}: frozen pose track (flagged)"
            )
    return PublishedDataset(episodes, factor_orders, mode_orders, baseline_orders, warnings)


def _orders(path: Path, ncols: int) -> list[list[int]]:
    if not path.is_file():
        raise PublishedDataError(f"{path.parent.name}/{path.name}: missing")
    try:
        name = f"{path.parent.name}/{path.name}"
        return fmt.parse_int_table(_read_text(path, name), ncols, name)
    except fmt.FormatError as e:
        raise PublishedDataError(str(e)) from None
