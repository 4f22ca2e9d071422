"""Server-side SVG charts: no JavaScript and no network needed to see a result.

Layout rules every chart keeps: the title wraps to the chart's width (never cut), the legend
sits below the plot area in rows that wrap (never over a line), and a long legend entry gets a
row of its own, widening the chart if even that is too narrow. Text widths are estimated from
the character count (no font metrics on the server), with a per-character width generous
enough for the sans-serif fonts browsers pick, so the estimate errs on the wide side.

A condition has one colour in every chart (``condition_colour``), so normal and diversion, or
the three evaluation policies, never share a colour and read the same on every page. A chart
with nothing to draw is a sentence, not an empty frame (``empty_state``).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from html import escape

# Series without a condition (joints, hand axes) take these in order.
PALETTE = [
    "#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#17becf",
    "#e377c2", "#7f7f7f", "#bcbd22", "#393b79", "#637939", "#8c6d31", "#843c39",
    "#7b4173", "#3182bd", "#31a354",
]  # fmt: skip

# Okabe–Ito colours (distinguishable with the common colour-vision deficiencies), one per
# condition name of app.domain.study.CONDITIONS_BY_KIND.
CONDITION_COLOURS = {
    "normal": "#0072B2",
    "diversion": "#D55E00",
    "wizard_of_oz": "#009E73",
    "natural_bc": "#CC79A7",
    "guided_bc": "#E69F00",
    "natural": "#56B4E9",
    "guided": "#7F3C8D",
}
CONDITION_LABELS = {
    "wizard_of_oz": "Wizard-of-Oz",
    "natural_bc": "natural BC",
    "guided_bc": "guided BC",
}
HIGHLIGHT = "#d62728"
PLAIN = "#1f77b4"

# Average advance of a character as a fraction of the font size. Arial/DejaVu Sans average
# about 0.5–0.55 for mixed-case text; 0.62 covers capitals-heavy names such as "RShoulderPitch".
CHAR_WIDTH = 0.62
LINE_GAP = 1.3  # line height as a multiple of the font size
TITLE_SIZE = 13
LABEL_SIZE = 10
LEGEND_SIZE = 10
SWATCH = 12  # legend swatch width plus its gap to the text


def text_width(text: str, size: float) -> float:
    """Estimated rendered width of ``text`` at ``size`` px (see CHAR_WIDTH)."""
    return len(text) * size * CHAR_WIDTH


def wrap(text: str, size: float, max_width: float) -> list[str]:
    """Words of ``text`` in lines no wider than ``max_width`` (a single longer word keeps a line
    of its own: it is never cut)."""
    lines: list[str] = []
    line = ""
    for word in text.split():
        candidate = f"{line} {word}" if line else word
        if line and text_width(candidate, size) > max_width:
            lines.append(line)
            line = word
        else:
            line = candidate
    if line:
        lines.append(line)
    return lines or [""]


def condition_colour(condition: str) -> str:
    """The colour of a condition everywhere ("diversion:RBF-2" is diversion's)."""
    return CONDITION_COLOURS.get(condition.split(":")[0], PLAIN)


def condition_label(condition: str) -> str:
    return CONDITION_LABELS.get(condition, condition)


def empty_state(title: str, message: str) -> str:
    """What a chart with nothing to draw shows instead: its title and why, in words."""
    return (
        f'<p class="chart-empty" role="note"><strong>{escape(title)}</strong>: '
        f"{escape(message)}</p>"
    )


def _ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if hi <= lo:
        return [lo]
    raw = (hi - lo) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 5, 10) if m * mag >= raw), default=raw)
    start = math.ceil(lo / step) * step
    out = []
    v = start
    while v <= hi + 1e-12:
        out.append(round(v, 10))
        v += step
    return out


def _title(title: str, x: float, width: float) -> tuple[str, float]:
    """The title's <text> (one <tspan> per wrapped line) and the height it takes."""
    lines = wrap(title, TITLE_SIZE, width)
    lh = TITLE_SIZE * LINE_GAP
    spans = "".join(
        f'<tspan x="{x}" dy="{0 if i == 0 else lh:.1f}">{escape(line)}</tspan>'
        for i, line in enumerate(lines)
    )
    svg = f'<text class="title" x="{x}" y="{TITLE_SIZE + 3}" font-size="{TITLE_SIZE}" font-weight="bold">{spans}</text>'
    return svg, 6 + lh * len(lines)


def _legend_rows(
    items: Sequence[tuple[str, str]], max_width: float
) -> tuple[list[list[tuple[str, str, float]]], float]:
    """Legend items packed into rows of at most ``max_width``; each item with its x offset.
    Returns the rows and the widest row's width (wider than max_width only for an item that
    alone does not fit)."""
    rows: list[list[tuple[str, str, float]]] = [[]]
    x = 0.0
    widest = 0.0
    for name, colour in items:
        w = SWATCH + text_width(name, LEGEND_SIZE)
        if rows[-1] and x + w > max_width:
            rows.append([])
            x = 0.0
        rows[-1].append((name, colour, x))
        x += w + 14
        widest = max(widest, x - 14)
    return [r for r in rows if r], widest


def _legend(rows: list[list[tuple[str, str, float]]], x0: float, y0: float) -> str:
    lh = LEGEND_SIZE * 1.6
    parts = ['<g class="legend">']
    for r, row in enumerate(rows):
        y = y0 + r * lh
        for name, colour, dx in row:
            parts.append(
                f'<g class="legend-item"><rect x="{x0 + dx:.1f}" y="{y - 6:.1f}" width="9" '
                f'height="9" fill="{colour}"/><text x="{x0 + dx + SWATCH:.1f}" y="{y + 2:.1f}" '
                f'font-size="{LEGEND_SIZE}">{escape(name)}</text></g>'
            )
    parts.append("</g>")
    return "".join(parts)


def line_chart(
    series: Sequence[tuple[str, Sequence[float | None]]],
    x: Sequence[float] | None = None,
    title: str = "",
    x_label: str = "",
    y_label: str = "",
    width: int = 560,
    height: int = 260,
    bands: Sequence[tuple[float, float, str, str]] = (),
    colours: Sequence[str] | None = None,
    empty: str = "no data recorded",
) -> str:
    """Lines with gaps where a value is None; returns an <svg> element (or ``empty_state``
    when no series has a value). ``bands`` are shaded x intervals (start, end, label, colour)
    drawn behind the lines, e.g. a segmentation's phases. ``height`` sizes the plot, axes and
    title; the legend below adds its own rows."""
    pad_l, pad_r, pad_b = 56, 12, 40
    values = [v for _, ys in series for v in ys if v is not None and math.isfinite(v)]
    n = max((len(ys) for _, ys in series), default=0)
    xs = list(x) if x is not None else list(range(n))
    if not values or not xs:
        return empty_state(title, empty)
    colours = list(colours) if colours else [PALETTE[i % len(PALETTE)] for i in range(len(series))]
    rows, widest = _legend_rows(
        [(name, colours[i]) for i, (name, _) in enumerate(series)], width - pad_l - pad_r
    )
    width = max(width, math.ceil(pad_l + widest + pad_r))
    title_svg, pad_t = _title(title, pad_l, width - pad_l - pad_r)
    ph = height - 26 - pad_b  # the plot's height, as before titles could wrap
    pw = width - pad_l - pad_r
    legend_top = pad_t + ph + pad_b + 2
    total_h = math.ceil(legend_top + len(rows) * LEGEND_SIZE * 1.6)
    y_lo, y_hi = min(values), max(values)
    if y_hi - y_lo < 1e-12:
        y_lo, y_hi = y_lo - 0.5, y_hi + 0.5
    x_lo, x_hi = min(xs), max(xs) if max(xs) > min(xs) else min(xs) + 1

    def px(v: float) -> float:
        return pad_l + (v - x_lo) / (x_hi - x_lo) * pw

    def py(v: float) -> float:
        return pad_t + (1 - (v - y_lo) / (y_hi - y_lo)) * ph

    parts = [
        f'<svg class="chart" viewBox="0 0 {width} {total_h}" width="{width}" height="{total_h}" '
        f'role="img" aria-label="{escape(title)}" xmlns="http://www.w3.org/2000/svg">',
        title_svg,
        f'<rect class="plot" x="{pad_l}" y="{pad_t:.1f}" width="{pw}" height="{ph}" fill="none" stroke="#bbb"/>',
    ]
    for b0, b1, label, color in bands:
        x0, x1 = px(max(b0, x_lo)), px(min(b1, x_hi))
        if x1 <= x0:
            continue
        parts.append(
            f'<rect class="band" x="{x0:.1f}" y="{pad_t:.1f}" width="{x1 - x0:.1f}" height="{ph}" '
            f'fill="{color}" fill-opacity="0.18"><title>{escape(label)}</title></rect>'
            f'<text x="{(x0 + x1) / 2:.1f}" y="{pad_t + ph - 4:.1f}" font-size="9" '
            f'text-anchor="middle" fill="#555">{escape(label)}</text>'
        )
    for tv in _ticks(y_lo, y_hi):
        parts.append(
            f'<line x1="{pad_l}" x2="{pad_l + pw}" y1="{py(tv):.1f}" y2="{py(tv):.1f}" stroke="#eee"/>'
            f'<text x="{pad_l - 4}" y="{py(tv) + 4:.1f}" font-size="{LABEL_SIZE}" text-anchor="end">{tv:g}</text>'
        )
    for tv in _ticks(x_lo, x_hi):
        parts.append(
            f'<text x="{px(tv):.1f}" y="{pad_t + ph + 14:.1f}" font-size="{LABEL_SIZE}" text-anchor="middle">{tv:g}</text>'
        )
    parts.append(
        f'<text x="{pad_l + pw / 2}" y="{pad_t + ph + 30:.1f}" font-size="11" text-anchor="middle">{escape(x_label)}</text>'
        f'<text x="12" y="{pad_t + ph / 2:.1f}" font-size="11" text-anchor="middle" '
        f'transform="rotate(-90 12 {pad_t + ph / 2:.1f})">{escape(y_label)}</text>'
    )
    for i, (name, ys) in enumerate(series):
        path: list[str] = []
        pen_up = True
        for xv, yv in zip(xs, ys, strict=False):
            if yv is None or not math.isfinite(yv):
                pen_up = True
                continue
            path.append(f"{'M' if pen_up else 'L'}{px(xv):.1f},{py(yv):.1f}")
            pen_up = False
        parts.append(
            f'<path class="series" d="{" ".join(path)}" fill="none" stroke="{colours[i]}" '
            f'stroke-width="1.6"><title>{escape(name)}</title></path>'
        )
    parts.append(_legend(rows, pad_l, legend_top + LEGEND_SIZE))
    parts.append("</svg>")
    return "".join(parts)


def bar_chart(
    bars: Sequence[tuple[str, float | None]],
    title: str = "",
    y_label: str = "",
    highlight: set[str] | None = None,
    width: int = 480,
    height: int = 240,
    colours: Sequence[str] | None = None,
    legend: Sequence[tuple[str, str]] = (),
    empty: str = "no values to show",
) -> str:
    """Vertical bars (None drawn as an empty slot labelled n/a; ``empty_state`` when no bar
    has a value). ``colours`` gives each bar's colour (default: red for ``highlight``, else
    blue); ``legend`` (name, colour) is drawn below the axis labels."""
    pad_l, pad_r = 56, 12
    vals = [v for _, v in bars if v is not None and math.isfinite(v)]
    if not vals:
        return empty_state(title, empty)
    lo = min([0.0, *vals])
    hi = max([0.0, *vals]) or 1.0
    # Each bar's label wraps inside its slot; a slot narrower than its longest word widens the chart.
    longest_word = max(
        (text_width(w, LABEL_SIZE) for name, _ in bars for w in name.split()), default=0
    )
    width = max(width, math.ceil(pad_l + pad_r + len(bars) * (longest_word + 6)))
    pw = width - pad_l - pad_r
    bw = pw / max(len(bars), 1)
    labels = [wrap(name, LABEL_SIZE, bw - 6) for name, _ in bars]
    label_lines = max((len(x) for x in labels), default=1)
    title_svg, pad_t = _title(title, pad_l, pw)
    ph = height - 66
    pad_b = 10 + label_lines * LABEL_SIZE * LINE_GAP
    rows, widest = _legend_rows(legend, pw)
    legend_top = pad_t + ph + pad_b + 4
    total_h = math.ceil(legend_top + len(rows) * LEGEND_SIZE * 1.6)

    def py(v: float) -> float:
        return pad_t + (1 - (v - lo) / (hi - lo)) * ph

    parts = [
        f'<svg class="chart" viewBox="0 0 {width} {total_h}" width="{width}" height="{total_h}" '
        f'role="img" aria-label="{escape(title)}" xmlns="http://www.w3.org/2000/svg">',
        title_svg,
        f'<rect class="plot" x="{pad_l}" y="{pad_t:.1f}" width="{pw}" height="{ph}" fill="none" stroke="none"/>',
        f'<line x1="{pad_l}" x2="{pad_l + pw}" y1="{py(0):.1f}" y2="{py(0):.1f}" stroke="#888"/>',
    ]
    for tv in _ticks(lo, hi):
        parts.append(
            f'<text x="{pad_l - 4}" y="{py(tv) + 4:.1f}" font-size="{LABEL_SIZE}" text-anchor="end">{tv:g}</text>'
        )
    for i, (name, v) in enumerate(bars):
        x0 = pad_l + i * bw + bw * 0.15
        cx = pad_l + i * bw + bw / 2
        if colours is not None:
            color = colours[i]
        else:
            color = HIGHLIGHT if highlight and name in highlight else PLAIN
        if v is None or not math.isfinite(v):
            parts.append(
                f'<text x="{cx:.1f}" y="{py(0) - 4:.1f}" font-size="{LABEL_SIZE}" text-anchor="middle">n/a</text>'
            )
        else:
            y0, y1 = sorted((py(0), py(v)))
            parts.append(
                f'<rect class="bar" x="{x0:.1f}" y="{y0:.1f}" width="{bw * 0.7:.1f}" height="{max(y1 - y0, 0.5):.1f}" fill="{color}">'
                f"<title>{escape(name)}: {v:.4g}</title></rect>"
            )
        spans = "".join(
            f'<tspan x="{cx:.1f}" dy="{0 if k == 0 else LABEL_SIZE * LINE_GAP:.1f}">{escape(line)}</tspan>'
            for k, line in enumerate(labels[i])
        )
        parts.append(
            f'<text class="bar-label" x="{cx:.1f}" y="{pad_t + ph + 14:.1f}" font-size="{LABEL_SIZE}" text-anchor="middle">{spans}</text>'
        )
    parts.append(
        f'<text x="12" y="{pad_t + ph / 2:.1f}" font-size="11" text-anchor="middle" '
        f'transform="rotate(-90 12 {pad_t + ph / 2:.1f})">{escape(y_label)}</text>'
    )
    if rows:
        parts.append(_legend(rows, pad_l, legend_top + LEGEND_SIZE))
    parts.append("</svg>")
    return "".join(parts)


def condition_bars(
    groups: Sequence[tuple[str, Sequence[tuple[str, float | None]]]],
    title: str,
    y_label: str = "",
    width: int = 480,
    height: int = 240,
    empty: str = "no values to show",
) -> str:
    """Bars per group (e.g. an RBF) and condition, each condition in its own colour with a
    legend; a group of one has its bars labelled by condition."""
    conditions: list[str] = []
    for _, by in groups:
        for c, _v in by:
            if c not in conditions:
                conditions.append(c)
    bars: list[tuple[str, float | None]] = []
    colours: list[str] = []
    for g, by in groups:
        for c, v in by:
            bars.append((f"{g} {condition_label(c)}".strip() if g else condition_label(c), v))
            colours.append(condition_colour(c))
    legend = [(condition_label(c), condition_colour(c)) for c in conditions]
    return bar_chart(
        bars, title, y_label, width=width, height=height, colours=colours, legend=legend,
        empty=empty,
    )  # fmt: skip


def strip_chart(
    title: str,
    points: list[tuple[str, float]],
    lo: int,
    hi: int,
    width: int = 260,
    colour: str = PLAIN,
) -> str:
    """One dot per participant (their mean) on the rating scale, and a line at the mean."""
    pad_l, pad_r, step = 16, 16, 9
    stacks: dict[float, int] = defaultdict(int)
    placed = []
    for name, v in points:
        k = round(v, 2)
        placed.append((name, v, stacks[k]))
        stacks[k] += 1
    tallest = max(stacks.values(), default=1)
    title_svg, top = _title(title, pad_l, width - pad_l - pad_r)
    shift = top - (6 + TITLE_SIZE * LINE_GAP)  # extra lines of a wrapped title
    axis_y = 44 + shift + tallest * step
    height = math.ceil(axis_y + 22)
    span = max(hi - lo, 1)

    def px(v: float) -> float:
        return pad_l + (v - lo) / span * (width - pad_l - pad_r)

    mean = sum(v for _, v in points) / len(points) if points else None
    parts = [
        f'<svg class="chart" viewBox="0 0 {width} {height}" width="{width}" height="{height}" '
        f'role="img" aria-label="{escape(title)}" xmlns="http://www.w3.org/2000/svg">',
        title_svg,
        f'<line x1="{pad_l}" x2="{width - pad_r}" y1="{axis_y:.1f}" y2="{axis_y:.1f}" stroke="#888"/>',
    ]
    for tv in range(lo, hi + 1):
        parts.append(
            f'<line x1="{px(tv):.1f}" x2="{px(tv):.1f}" y1="{axis_y:.1f}" y2="{axis_y + 4:.1f}" '
            f'stroke="#888"/><text x="{px(tv):.1f}" y="{axis_y + 15:.1f}" font-size="10" '
            f'text-anchor="middle">{tv}</text>'
        )
    if mean is not None:
        parts.append(
            f'<text x="{pad_l}" y="{29 + shift:.1f}" font-size="10" fill="{HIGHLIGHT}">'
            f"mean {mean:.3g} (n={len(points)})</text>"
            f'<line class="mean" x1="{px(mean):.1f}" x2="{px(mean):.1f}" y1="{34 + shift:.1f}" '
            f'y2="{axis_y:.1f}" stroke="{HIGHLIGHT}" stroke-width="2"><title>mean {mean:.3g}</title></line>'
        )
    for name, v, level in placed:
        parts.append(
            f'<circle class="dot" cx="{px(v):.1f}" cy="{axis_y - 6 - level * step:.1f}" r="4" '
            f'fill="{colour}" fill-opacity="0.8" stroke="#fff" stroke-width="0.8">'
            f"<title>{escape(name)}: {v:.3g}</title></circle>"
        )
    parts.append("</svg>")
    return "".join(parts)
