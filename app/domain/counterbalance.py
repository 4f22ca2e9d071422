"""Presentation orders per participant: sections, RBF factor order and normal/diversion order.

The evaluation study shows the sections (WoZ, natural BC, guided BC) in an order chosen per
participant against carry-over effects; Module 2 orders the RBF factors per participant and,
within each factor, the normal and the diversion run. The published study drew these orders at
random for 20 planned participants (``*_orders_list.csv``, DATA-FORMAT.md §4).

Designs (``design``):

* ``"random"``: an independent uniform permutation per participant.
* ``"latin"``: the balanced Latin square of Williams (1949) in Bradley's (1958) construction,
  deterministic (the seed is not used). First row 0, 1, n−1, 2, n−2, …; row r adds r mod n.
  For even n the n rows are balanced for first-order carry-over: every ordered pair of
  distinct conditions is adjacent exactly once. For odd n no single square can be, so the
  square is doubled with its mirror image (each row reversed): 2n rows, each ordered pair
  adjacent exactly twice, each condition twice in every position. Participant i gets row
  i mod (n or 2n), so the balance holds for every complete cycle of participants.
* ``"williams"``: the same Williams design, randomised as recommended for its use: the
  conditions are relabelled by one seeded permutation (for the whole study), and the rows of
  each cycle are handed out in a seeded random order (one permutation per cycle). Balance per
  complete cycle is preserved; which participant gets which sequence is not predictable.

Seeds. Every random draw comes from ``numpy.random.default_rng`` seeded with
``SeedSequence(entropy=seed, spawn_key=(crc32(stream), kind, index))``, where ``stream`` names
the purpose (``"sections"``, ``"factors"``, ``"modes"`` …; distinct streams give independent
orders from one master seed), ``kind`` is 0 for a participant's own draw, 1 for the Williams
relabelling and 2 for the Williams row order of cycle ``index``, and ``index`` is the
participant index (0-based) or the cycle index. An order depends only on (design, n, seed,
stream, participant index), so it can be re-derived at any time and adding participants never
changes earlier participants' orders.

Order lists are read and written in the published format (space-separated integers, one row
per participant, LF) with ``app.domain.published.parse_int_table`` / ``format_int_table``.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from typing import Any, Literal, TypeVar

import numpy as np

from app.domain.published import format_int_table, parse_int_table

Design = Literal["random", "latin", "williams"]
DESIGNS: tuple[str, ...] = ("random", "latin", "williams")
STREAM_SECTIONS = "sections"
STREAM_FACTORS = "factors"
STREAM_MODES = "modes"

_KIND_PARTICIPANT = 0
_KIND_RELABEL = 1
_KIND_CYCLE = 2

T = TypeVar("T")


def _rng(seed: int, stream: str, kind: int, index: int) -> np.random.Generator:
    if seed < 0 or index < 0:
        raise ValueError(f"seed and index must be non-negative (seed={seed}, index={index})")
    key = (zlib.crc32(stream.encode("utf-8")), kind, index)
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=key))


def balanced_latin_square(n: int) -> list[list[int]]:
    """Williams' balanced Latin square: n rows for even n, 2n rows (with mirror) for odd n."""
    if n < 1:
        raise ValueError(f"need at least one condition, not {n}")
    # Zig-zag 0, 1, n-1, 2, n-2, ...: its consecutive differences 1, -2, 3, -4, ... are
    # distinct mod n for even n, which is what makes every adjacent pair appear once.
    first = [0] + [(j + 1) // 2 if j % 2 else n - j // 2 for j in range(1, n)]
    rows = [[(v + r) % n for v in first] for r in range(n)]
    if n % 2 == 1 and n > 1:
        rows += [list(reversed(row)) for row in rows]
    return rows


def cycle_length(design: Design, n: int) -> int:
    """Participants per complete cycle of a design (1 for ``random``: no cycle)."""
    if design == "random":
        return 1
    return n if n % 2 == 0 or n == 1 else 2 * n


def order_indices(
    design: Design, n: int, participant_index: int, seed: int, stream: str = "order"
) -> list[int]:
    """The order (a permutation of 0..n-1) of participant ``participant_index`` (0-based)."""
    if design not in DESIGNS:
        raise ValueError(f"design must be one of {DESIGNS}, not {design!r}")
    if n < 1:
        raise ValueError(f"need at least one condition, not {n}")
    if participant_index < 0:
        raise ValueError(f"participant_index must be >= 0, not {participant_index}")
    if design == "random":
        rng = _rng(seed, stream, _KIND_PARTICIPANT, participant_index)
        return [int(v) for v in rng.permutation(n)]
    square = balanced_latin_square(n)
    m = len(square)
    cycle, pos = divmod(participant_index, m)
    if design == "latin":
        return list(square[pos])
    relabel = _rng(seed, stream, _KIND_RELABEL, 0).permutation(n)
    row_order = _rng(seed, stream, _KIND_CYCLE, cycle).permutation(m)
    return [int(relabel[v]) for v in square[int(row_order[pos])]]


def order_for(
    design: Design,
    conditions: Sequence[T],
    participant_index: int,
    seed: int,
    stream: str = "order",
) -> list[T]:
    """``conditions`` in the order of participant ``participant_index``."""
    idx = order_indices(design, len(conditions), participant_index, seed, stream)
    return [conditions[i] for i in idx]


def design_table(
    design: Design, n_conditions: int, n_participants: int, seed: int, stream: str = "order"
) -> list[list[int]]:
    """Rows of ``order_indices`` for participants 0..n_participants-1."""
    return [order_indices(design, n_conditions, i, seed, stream) for i in range(n_participants)]


def mode_order_for(
    n_factors: int, participant_index: int, seed: int, stream: str = STREAM_MODES
) -> list[int]:
    """2·n_factors ints: pair K holds factor K's run order, 0 = normal, 1 = diversion.

    As in the published mode_orders_list.csv, pair K belongs to factor id K (not to the K-th
    section), and each factor's order is an independent fair draw.
    """
    if n_factors < 1:
        raise ValueError(f"need at least one factor, not {n_factors}")
    rng = _rng(seed, stream, _KIND_PARTICIPANT, participant_index)
    diversion_first = rng.integers(0, 2, size=n_factors)
    out: list[int] = []
    for first in diversion_first:
        out += [1, 0] if first else [0, 1]
    return out


def mode_orders(
    n_factors: int, n_participants: int, seed: int, stream: str = STREAM_MODES
) -> list[list[int]]:
    """``mode_order_for`` rows for participants 0..n_participants-1."""
    return [mode_order_for(n_factors, i, seed, stream) for i in range(n_participants)]


def mode_pairs(row: Sequence[int]) -> list[tuple[int, int]]:
    """A flattened mode-order row as (first run, second run) per factor id."""
    if len(row) % 2:
        raise ValueError(f"a mode-order row has an even length, not {len(row)}")
    return [(int(row[i]), int(row[i + 1])) for i in range(0, len(row), 2)]


def read_orders(text: str, ncols: int, name: str = "<orders>") -> list[list[int]]:
    """Parse a published ``*_orders_list.csv`` (rows = participants)."""
    return parse_int_table(text, ncols, name)


def write_orders(rows: Sequence[Sequence[int]]) -> str:
    """Format order rows exactly like the published ``*_orders_list.csv`` files."""
    return format_int_table([[int(v) for v in row] for row in rows])


def balance_report(table: Sequence[Sequence[int]], n: int) -> dict[str, Any]:
    """How balanced an order table is: counts per position and per adjacent ordered pair.

    ``position_counts[c][p]`` = times condition c is shown at position p;
    ``carryover_counts[a][b]`` = times b directly follows a. ``position_balanced`` /
    ``carryover_balanced`` say whether those counts are all equal (off the diagonal for
    carry-over); useful to describe the published random orders too.
    """
    pos = np.zeros((n, n), dtype=int)
    carry = np.zeros((n, n), dtype=int)
    for row in table:
        if sorted(row) != list(range(n)):
            raise ValueError(f"not a permutation of 0..{n - 1}: {list(row)}")
        for p, c in enumerate(row):
            pos[c, p] += 1
        for x, y in zip(row[:-1], row[1:], strict=True):
            carry[x, y] += 1
    off = carry[~np.eye(n, dtype=bool)]
    return {
        "n_rows": len(table),
        "position_counts": pos.tolist(),
        "carryover_counts": carry.tolist(),
        "position_balanced": bool(np.all(pos == pos.flat[0])) if len(table) else True,
        "carryover_balanced": bool(off.size == 0 or np.all(off == off[0])),
    }
