"""Counterbalancing designs: permutations, Latin and carry-over balance, re-derivation, I/O."""

from __future__ import annotations

from collections import Counter
from itertools import pairwise, permutations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs

from app.domain.counterbalance import (
    DESIGNS,
    STREAM_FACTORS,
    STREAM_SECTIONS,
    balance_report,
    balanced_latin_square,
    cycle_length,
    design_table,
    mode_order_for,
    mode_orders,
    mode_pairs,
    order_for,
    read_orders,
    write_orders,
)
from app.domain.published import validate_orders


def _positions(rows: list[list[int]], n: int) -> Counter:
    return Counter((c, p) for row in rows for p, c in enumerate(row))


def _adjacent(rows: list[list[int]]) -> Counter:
    return Counter(pair for row in rows for pair in pairwise(row))


@pytest.mark.parametrize("design", DESIGNS)
@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 6, 7])
def test_every_row_is_a_permutation(design: str, n: int) -> None:
    for row in design_table(design, n, 30, seed=11):
        assert sorted(row) == list(range(n))


@pytest.mark.parametrize("design", ["latin", "williams"])
@pytest.mark.parametrize("n", [2, 3, 4, 5, 6, 7, 8])
def test_latin_position_balance_per_cycle(design: str, n: int) -> None:
    m = cycle_length(design, n)
    assert m == (n if n % 2 == 0 else 2 * n)
    rows = design_table(design, n, 3 * m, seed=5)
    for c in range(3):
        counts = _positions(rows[c * m : (c + 1) * m], n)
        # Once per position per n rows: n rows for even n, twice in the 2n rows for odd n.
        assert set(counts.values()) == {m // n} and len(counts) == n * n


@pytest.mark.parametrize("design", ["latin", "williams"])
@pytest.mark.parametrize("n", [2, 3, 4, 5, 6, 7, 8])
def test_carryover_balance_per_cycle(design: str, n: int) -> None:
    m = cycle_length(design, n)
    rows = design_table(design, n, 2 * m, seed=17)
    for c in range(2):
        pairs = _adjacent(rows[c * m : (c + 1) * m])
        expected = {(x, y) for x, y in permutations(range(n), 2)}
        assert set(pairs) == expected
        assert set(pairs.values()) == ({1} if n % 2 == 0 else {2})


def test_balance_report_agrees_with_counting() -> None:
    rows = design_table("williams", 5, 10, seed=3)
    rep = balance_report(rows, 5)
    assert rep["position_balanced"] and rep["carryover_balanced"]
    pairs = _adjacent(rows)
    assert all(rep["carryover_counts"][x][y] == pairs[(x, y)] for x in range(5) for y in range(5))
    not_balanced = balance_report([[0, 1, 2], [0, 1, 2]], 3)
    assert not not_balanced["position_balanced"] and not not_balanced["carryover_balanced"]


def test_square_first_row_is_the_zigzag() -> None:
    assert balanced_latin_square(6)[0] == [0, 1, 5, 2, 4, 3]
    assert balanced_latin_square(5)[5] == list(reversed(balanced_latin_square(5)[0]))


@settings(max_examples=30, deadline=None)
@given(
    hs.sampled_from(DESIGNS),
    hs.integers(1, 7),
    hs.integers(0, 2**63 - 1),
    hs.integers(1, 40),
    hs.integers(1, 40),
)
def test_rederivation_and_adding_participants(
    design: str, n: int, seed: int, first: int, more: int
) -> None:
    short = design_table(design, n, first, seed, stream=STREAM_SECTIONS)
    long = design_table(design, n, first + more, seed, stream=STREAM_SECTIONS)
    assert long[:first] == short
    conditions = [f"c{i}" for i in range(n)]
    i = first - 1
    assert order_for(design, conditions, i, seed, STREAM_SECTIONS) == [
        conditions[j] for j in short[i]
    ]
    assert mode_orders(n, first + more, seed)[:first] == mode_orders(n, first, seed)


def test_streams_and_seeds_give_different_random_orders() -> None:
    a = design_table("random", 6, 20, seed=1, stream=STREAM_SECTIONS)
    b = design_table("random", 6, 20, seed=1, stream=STREAM_FACTORS)
    c = design_table("random", 6, 20, seed=2, stream=STREAM_SECTIONS)
    assert a != b and a != c
    assert len({tuple(r) for r in a}) > 10  # not one order repeated
    w1 = design_table("williams", 4, 8, seed=1)
    w2 = design_table("williams", 4, 8, seed=2)
    assert w1 != w2
    assert design_table("latin", 4, 8, seed=1) == design_table("latin", 4, 8, seed=2)


def test_random_design_is_roughly_uniform() -> None:
    rows = design_table("random", 3, 6000, seed=99)
    counts = Counter(tuple(r) for r in rows)
    assert len(counts) == 6
    # Each of the 6 orders has probability 1/6: SD of a count is sqrt(6000·(1/6)(5/6)) ≈ 29.
    assert all(abs(v - 1000) < 5 * 29 for v in counts.values())


def test_mode_orders_format() -> None:
    rows = mode_orders(6, 20, seed=4)
    assert all(len(r) == 12 for r in rows)
    validate_orders([list(range(6))] * 20, rows, 6)
    pairs = [p for r in rows for p in mode_pairs(r)]
    assert set(pairs) == {(0, 1), (1, 0)}
    assert mode_order_for(6, 3, seed=4) == rows[3]
    firsts = Counter(p[0] for r in mode_orders(6, 1000, seed=8) for p in mode_pairs(r))
    assert abs(firsts[1] - 3000) < 5 * 39  # fair coin per factor


@pytest.mark.parametrize(
    ("path", "ncols", "n"),
    [
        ("robot_factor_experiment/factor_orders_list.csv", 6, 6),
        ("evaluation_experiment/baseline_orders_list.csv", 3, 3),
        ("robot_factor_experiment/mode_orders_list.csv", 12, None),
    ],
)
def test_published_order_lists_round_trip_byte_identically(
    published_dir, path: str, ncols: int, n: int | None
) -> None:
    raw = (published_dir / path).read_bytes()
    rows = read_orders(raw.decode("ascii"), ncols, path)
    assert len(rows) == 20
    assert write_orders(rows).encode("ascii") == raw
    if n is not None:
        rep = balance_report(rows, n)
        assert rep["n_rows"] == 20
        assert sum(map(sum, rep["position_counts"])) == 20 * n


def test_generated_tables_round_trip() -> None:
    rows = design_table("williams", 6, 20, seed=1, stream=STREAM_FACTORS)
    assert read_orders(write_orders(rows), 6) == rows


def test_bad_arguments() -> None:
    with pytest.raises(ValueError):
        design_table("sequential", 3, 2, 0)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        order_for("random", ["a"], -1, 0)
    with pytest.raises(ValueError):
        design_table("random", 3, 2, -5)
