"""The published-layout parser: every delimiter variant, and precise errors on bad rows."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.domain.published import FormatError, format_recording, parse_recording


def _text(rows, sep=" ", eol="\n", final=True):
    body = eol.join(sep.join(str(v) for v in r) for r in rows)
    return body + (eol if final else "")


def _episode(n=3, cols=2, start=0.0):
    return [["inf"] * cols] + [[start + i + 0.5 * j for j in range(cols)] for i in range(n)]


@pytest.mark.parametrize(
    "sep,eol,final",
    [(" ", "\n", True), ("\t", "\r\n", False), (",", "\r\n", False), (" ", "\r\n", False)],
)
def test_every_published_variant_reads_the_same(sep, eol, final):
    rows = _episode(3) + _episode(3, start=10)
    parsed = parse_recording(_text(rows, sep, eol, final), ncols=2, steps=3)
    assert len(parsed.episodes) == 2
    np.testing.assert_array_equal(parsed.episodes[1][0], [10.0, 10.5])
    assert parsed.crlf == (eol == "\r\n")
    assert parsed.final_newline == final


def test_exponent_notation_is_read():
    text = "inf inf\n1.2e-05 -3E+2\n"
    assert parse_recording(text, 2, 1).episodes[0].tolist() == [[1.2e-05, -300.0]]


@pytest.mark.parametrize(
    "text,message",
    [
        ("inf inf\n1 2 3\n", "line 2: expected 2 columns, found 3"),
        ("inf inf\n1 x\n", "line 2: not a number"),
        ("inf inf\n1 nan\n", "line 2: inf or NaN inside a data row"),
        ("1 2\ninf inf\n", "line 1: data before the first inf marker row"),
        (
            "inf inf\n1 2\ninf inf\n1 2\n2 3\n",
            "episode 1 (ending before line 3) has 1 rows, expected 2",
        ),
        ("", "no episodes"),
        ("inf inf\n\n1 2\n", "line 2: empty line"),
    ],
)
def test_malformed_rows_are_refused_with_the_line(text, message):
    with pytest.raises(FormatError) as e:
        parse_recording(text, ncols=2, steps=2, name="x.csv")
    assert message in str(e.value)
    assert str(e.value).startswith("x.csv: ")


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.lists(st.tuples(finite, finite, finite), min_size=4, max_size=4), min_size=1, max_size=4
    )
)
def test_format_then_parse_is_exact(episodes):
    arrays = [np.asarray(e, dtype=np.float64) for e in episodes]
    back = parse_recording(format_recording(arrays), ncols=3, steps=4).episodes
    assert len(back) == len(arrays)
    for a, b in zip(arrays, back, strict=True):
        assert np.array_equal(a, b)


def test_every_published_file_reads(published):
    """DATA-FORMAT.md §1: 60 natural, 75 guided, 180 robot-factor, 48 evaluation episodes."""
    from collections import Counter

    c = Counter((e.experiment, e.condition.split(":")[0]) for e in published.episodes)
    assert c[("human_feature_experiment", "natural")] == 60
    assert c[("human_feature_experiment", "guided")] == 75
    assert (
        c[("robot_factor_experiment", "normal")] + c[("robot_factor_experiment", "diversion")]
        == 180
    )
    assert c[("robot_factor_experiment", "normal")] == 90
    assert sum(v for (exp, _), v in c.items() if exp == "evaluation_experiment") == 48
    assert all(a.shape[0] == 60 for e in published.episodes for a in e.arrays.values())
    frozen = [e for e in published.episodes if "frozen_pose" in e.flags]
    assert [(f.experiment, f.subject, f.condition) for f in frozen] == [
        ("evaluation_experiment", 1, "wizard_of_oz")
    ]
    skipped = [w for w in published.warnings if w.startswith("skipped")]
    assert len(skipped) == 8  # 5 "copy", 2 "_old" observations, 1 "_old" hand file
    assert all("copy" in w or "_old" in w for w in skipped)


def test_tab_file_equals_its_comma_twin(published_dir):
    """The hand-edited tab and comma versions hold the same numbers (DATA-FORMAT.md §5)."""
    folder = published_dir / "human_feature_experiment/random_collect/subject_1"
    tab = parse_recording((folder / "expert_observations.csv").read_text(), 6, 60)
    comma = parse_recording((folder / "expert_observations_old.csv").read_text(), 6, 60)
    assert tab.delimiter == "tab" and comma.delimiter == "comma"
    for a, b in zip(tab.episodes, comma.episodes, strict=True):
        np.testing.assert_array_equal(a, b)


def test_human_hand_is_the_documented_transform(published):
    """X = z + 0.75, Y = −x, Z = −y + 0.9 (DATA-FORMAT.md §3), except the known odd episode."""
    worst = 0.0
    for e in published.episodes:
        if "frozen_pose" in e.flags:
            continue
        o, h = e.arrays["observation"], e.arrays["human_hand"]
        expect = np.column_stack([o[:, 2] + 0.75, -o[:, 0], -o[:, 1] + 0.9])
        worst = max(worst, float(np.abs(expect - h).max()))
    assert worst < 1e-6
