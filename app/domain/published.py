"""The published fist-bump data layout (DATA-FORMAT.md): parsing and writing, no file I/O.

Every recording folder holds five files with the same episodes; each episode starts with a
row of ``inf`` and has exactly ``T`` data rows. Files come with space, tab or comma
delimiters and LF or CRLF line endings, so the reader splits on ``[\\s,]+``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

# File name -> (column count, the step field it fills).
RECORDING_FILES: dict[str, tuple[int, str]] = {
    "expert_observations.csv": (6, "observation"),
    "human_hand_position_trajectories.csv": (3, "human_hand"),
    "expert_actions.csv": (6, "joints"),
    "robot_hand_position_trajectories.csv": (3, "robot_hand"),
    "robot_hand_ori_trajectories.csv": (3, "robot_ori"),
}
# Outcome files the platform's published export adds beside the trajectories (not in the
# authors' release): one row per rating of an episode in that folder, and per subject one row
# per questionnaire answer.
RATINGS_FILE = "ratings.csv"
QUESTIONNAIRE_FILE = "questionnaire.csv"
# Also the platform's own: per recording folder, what each episode in its files is (trial,
# condition, exclusion), so that a study with redos, skips or an early end reads back as it
# was; the authors' order lists alone cannot say which run of a factor a lone episode is.
EPISODES_FILE = "episodes.csv"
# At the root of the platform's published export: the recordings the authors' folders have no
# place for (a redo's earlier take, e-stopped and cut-off episodes), and each participant's row.
LEFT_OUT_FOLDER = "left_out"
PARTICIPANTS_FILE = "participants.csv"
# The platform's recordings hold two joint arrays the authors' files do not: what the puppet
# was commanded, and the performer's joints when the puppet diverged from them (diversion runs).
EXTRA_RECORDING_FILES: dict[str, tuple[int, str]] = {
    "puppet_commands.csv": (6, "command"),
    "performer_actions.csv": (6, "performer_joints"),
}
# The answers a participant changed (replaced by a later row), beside the ones that count.
REPLACED = {RATINGS_FILE: "ratings_replaced.csv", QUESTIONNAIRE_FILE: "questionnaire_replaced.csv"}
OUTCOME_FILES = (
    RATINGS_FILE, QUESTIONNAIRE_FILE, EPISODES_FILE, *REPLACED.values(), *EXTRA_RECORDING_FILES,
)  # fmt: skip
# A step at which a measurement was not taken (the pose tracker lost the person) is a row of
# ``nan``: the published data has none, but a recording made here can.
MISSING_ROW_FIELDS = ("observation", "human_hand")
FIELD_TO_FILE = {
    field: name for name, (_, field) in (RECORDING_FILES | EXTRA_RECORDING_FILES).items()
}

HUMAN_FEATURE = "human_feature_experiment"
ROBOT_FACTOR = "robot_factor_experiment"
EVALUATION = "evaluation_experiment"

# Folder names of the evaluation sections -> our section conditions.
EVALUATION_SECTIONS = {
    "wizard_of_oz": "wizard_of_oz",
    "random_collect": "natural_bc",
    "guided_collect": "guided_bc",
}
# baseline_orders_list.csv codes (DATA-FORMAT.md §4).
BASELINE_CODE_TO_CONDITION = {0: "wizard_of_oz", 1: "natural_bc", 2: "guided_bc"}
CONDITION_TO_BASELINE_CODE = {v: k for k, v in BASELINE_CODE_TO_CONDITION.items()}
# mode_orders_list.csv codes.
MODE_CODE_TO_NAME = {0: "normal", 1: "diversion"}
MODE_NAME_TO_CODE = {v: k for k, v in MODE_CODE_TO_NAME.items()}

_SPLIT = re.compile(r"[\s,]+")
# Python's float() and int() also take "1_000" and non-ASCII digits such as "١٢"; the
# published files are plain ASCII decimal numbers, so anything else is refused as not a number.
_FLOAT = re.compile(
    r"[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|inf|infinity|nan)", re.I
)
_INT = re.compile(r"[+-]?[0-9]+")
_MARKER = re.compile(r"\+?inf(?:inity)?", re.I)
_INF_TEXT = re.compile(r"[+-]?inf(?:inity)?", re.I)


class FormatError(ValueError):
    """A published-layout file that cannot be read; the message names the problem."""


@dataclass(frozen=True)
class ParsedFile:
    episodes: list[np.ndarray]  # each (T, ncols) float64
    delimiter: str  # "space" | "tab" | "comma"
    crlf: bool
    final_newline: bool


def factor_folder_to_rbf(factor_id: int) -> str:
    """``factor_K`` holds RBF-(K+1) (DATA-FORMAT.md §4)."""
    return f"RBF-{factor_id + 1}"


def rbf_to_factor_folder(rbf: str) -> int:
    return int(rbf.split("-")[1]) - 1


def parse_recording(
    text: str, ncols: int, steps: int | None, name: str = "<file>", allow_missing: bool = False
) -> ParsedFile:
    """Split a recording file into episodes of ``steps`` rows of ``ncols`` numbers.

    Raises FormatError naming the line and the problem on any deviation: a wrong column
    count, a value that is not a plain ASCII decimal number, NaN or inf inside a data row, a
    value beyond the float range, a data row before the first ``inf`` marker, or an episode
    that is not exactly ``steps`` rows long (any length when ``steps`` is None: the platform's
    own files say each episode's length beside them). With ``allow_missing`` a row of ``nan`` in every
    column (a step not measured) is read as a NaN row; a partial one is still refused.
    """
    crlf = "\r\n" in text
    final_newline = text.endswith("\n")
    delimiter = "comma" if "," in text else ("tab" if "\t" in text else "space")
    episodes: list[np.ndarray] = []
    current: list[list[float]] | None = None
    lines = text.splitlines()
    for lineno, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line:
            if lineno == len(lines):
                continue
            raise FormatError(f"{name}: line {lineno}: empty line")
        cells = [c for c in _SPLIT.split(line) if c]
        if len(cells) != ncols:
            raise FormatError(
                f"{name}: line {lineno}: expected {ncols} columns, found {len(cells)}"
            )
        if not all(_FLOAT.fullmatch(c) for c in cells):
            raise FormatError(f"{name}: line {lineno}: not a number in {line[:60]!r}")
        # The marker row is written as ``inf``; a number too large for a float (1e400) also
        # reads as inf but is a data value out of range, never a marker.
        if all(_MARKER.fullmatch(c) for c in cells):
            if current is not None:
                _close(episodes, current, steps, name, lineno, ncols)
            current = []
            continue
        values = [float(c) for c in cells]
        if allow_missing and all(math.isnan(v) for v in values):
            if current is None:
                raise FormatError(f"{name}: line {lineno}: data before the first inf marker row")
            current.append(values)
            continue
        if any(math.isnan(v) for v in values) or any(_INF_TEXT.fullmatch(c) for c in cells):
            raise FormatError(f"{name}: line {lineno}: inf or NaN inside a data row")
        if any(math.isinf(v) for v in values):
            raise FormatError(
                f"{name}: line {lineno}: a value beyond the float range in {line[:60]!r}"
            )
        if current is None:
            raise FormatError(f"{name}: line {lineno}: data before the first inf marker row")
        current.append(values)
    if current is None:
        raise FormatError(f"{name}: no episodes (no inf marker row)")
    _close(episodes, current, steps, name, len(lines) + 1, ncols)
    return ParsedFile(episodes, delimiter, crlf, final_newline)


def _close(
    episodes: list[np.ndarray],
    rows: list[list[float]],
    steps: int | None,
    name: str,
    lineno: int,
    ncols: int = 0,
) -> None:
    if steps is not None and len(rows) != steps:
        raise FormatError(
            f"{name}: episode {len(episodes) + 1} (ending before line {lineno}) has "
            f"{len(rows)} rows, expected {steps}"
        )
    # An episode cut off before its first step (a controller killed at once) has no rows.
    episodes.append(np.asarray(rows, dtype=np.float64) if rows else np.empty((0, ncols)))


def format_recording(episodes: list[np.ndarray]) -> str:
    """Write episodes in the default published style: space-separated, LF, final newline.

    Values are written with Python's ``repr`` so that a re-import gives the same floats; a
    step that was not measured (a row of NaN) is written as ``nan`` in every column.
    """
    out: list[str] = []
    for ep in episodes:
        arr = np.asarray(ep, dtype=np.float64)
        if arr.ndim != 2:
            raise ValueError(f"an episode's array must be 2-D (steps x columns), got {arr.shape}")
        out.append(" ".join(["inf"] * arr.shape[1]))
        out.extend(" ".join(repr(float(v)) for v in row) for row in arr)
    return "\n".join(out) + "\n"


def parse_int_table(text: str, ncols: int, name: str = "<file>") -> list[list[int]]:
    """Read an order list: whitespace-separated integers, one row per planned participant."""
    rows: list[list[int]] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        cells = [c for c in _SPLIT.split(line) if c]
        if len(cells) != ncols:
            raise FormatError(
                f"{name}: line {lineno}: expected {ncols} columns, found {len(cells)}"
            )
        if not all(_INT.fullmatch(c) and len(c) <= 18 for c in cells):
            raise FormatError(f"{name}: line {lineno}: not an integer in {line[:60]!r}")
        rows.append([int(c) for c in cells])
    if not rows:
        raise FormatError(f"{name}: empty order list")
    return rows


def format_int_table(rows: list[list[int]]) -> str:
    return "".join(" ".join(str(v) for v in row) + "\n" for row in rows)


def validate_orders(
    factor_orders: list[list[int]], mode_orders: list[list[int]], n_factors: int
) -> None:
    """Each factor row must be a permutation of 0..n-1; mode pairs must be {0, 1}."""
    for i, row in enumerate(factor_orders, start=1):
        if sorted(row) != list(range(n_factors)):
            raise FormatError(f"factor_orders_list.csv: row {i} is not a permutation: {row}")
    for i, row in enumerate(mode_orders, start=1):
        for k in range(n_factors):
            pair = row[2 * k : 2 * k + 2]
            if sorted(pair) != [0, 1]:
                raise FormatError(
                    f"mode_orders_list.csv: row {i}, factor {k}: expected one normal (0) and "
                    f"one diversion (1), found {pair}"
                )


def is_frozen(observation: np.ndarray, tol: float = 1e-9) -> bool:
    """A pose track with the same pose on every row (tracker froze, DATA-FORMAT.md §6)."""
    obs = np.asarray(observation)
    return bool(obs.shape[0] > 1 and np.all(np.abs(obs - obs[0]) <= tol))
