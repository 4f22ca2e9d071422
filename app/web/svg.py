"""Server-side SVG charts: no JavaScript and no network needed to see a result."""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from html import escape

PALETTE = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#17becf"]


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


def line_chart(
    series: Sequence[tuple[str, Sequence[float | None]]],
    x: Sequence[float] | None = None,
    title: str = "",
    x_label: str = "",
    y_label: str = "",
    width: int = 560,
    height: int = 260,
    bands: Sequence[tuple[float, float, str, str]] = (),
) -> str:
    """Lines with gaps where a value is None; returns an <svg> element. ``bands`` are shaded
    x intervals (start, end, label, colour) drawn behind the lines, e.g. a segmentation's
    phases."""
    pad_l, pad_r, pad_t, pad_b = 56, 12, 26, 40
    values = [v for _, ys in series for v in ys if v is not None and math.isfinite(v)]
    n = max((len(ys) for _, ys in series), default=0)
    xs = list(x) if x is not None else list(range(n))
    if not values or not xs:
        return f'<svg class="chart" width="{width}" height="{height}" role="img"><text x="10" y="20">{escape(title)}: no data</text></svg>'
    y_lo, y_hi = min(values), max(values)
    if y_hi - y_lo < 1e-12:
        y_lo, y_hi = y_lo - 0.5, y_hi + 0.5
    x_lo, x_hi = min(xs), max(xs) if max(xs) > min(xs) else min(xs) + 1
    pw, ph = width - pad_l - pad_r, height - pad_t - pad_b

    def px(v: float) -> float:
        return pad_l + (v - x_lo) / (x_hi - x_lo) * pw

    def py(v: float) -> float:
        return pad_t + (1 - (v - y_lo) / (y_hi - y_lo)) * ph

    parts = [
        f'<svg class="chart" viewBox="0 0 {width} {height}" width="{width}" height="{height}" '
        f'role="img" aria-label="{escape(title)}" xmlns="http://www.w3.org/2000/svg">',
        f'<text x="{pad_l}" y="16" font-size="13" font-weight="bold">{escape(title)}</text>',
        f'<rect x="{pad_l}" y="{pad_t}" width="{pw}" height="{ph}" fill="none" stroke="#bbb"/>',
    ]
    for b0, b1, label, color in bands:
        x0, x1 = px(max(b0, x_lo)), px(min(b1, x_hi))
        if x1 <= x0:
            continue
        parts.append(
            f'<rect class="band" x="{x0:.1f}" y="{pad_t}" width="{x1 - x0:.1f}" height="{ph}" '
            f'fill="{color}" fill-opacity="0.18"><title>{escape(label)}</title></rect>'
            f'<text x="{(x0 + x1) / 2:.1f}" y="{pad_t + ph - 4}" font-size="9" '
            f'text-anchor="middle" fill="#555">{escape(label)}</text>'
        )
    for tv in _ticks(y_lo, y_hi):
        parts.append(
            f'<line x1="{pad_l}" x2="{pad_l + pw}" y1="{py(tv):.1f}" y2="{py(tv):.1f}" stroke="#eee"/>'
            f'<text x="{pad_l - 4}" y="{py(tv) + 4:.1f}" font-size="10" text-anchor="end">{tv:g}</text>'
        )
    for tv in _ticks(x_lo, x_hi):
        parts.append(
            f'<text x="{px(tv):.1f}" y="{pad_t + ph + 14}" font-size="10" text-anchor="middle">{tv:g}</text>'
        )
    parts.append(
        f'<text x="{pad_l + pw / 2}" y="{height - 6}" font-size="11" text-anchor="middle">{escape(x_label)}</text>'
        f'<text x="12" y="{pad_t + ph / 2}" font-size="11" text-anchor="middle" '
        f'transform="rotate(-90 12 {pad_t + ph / 2})">{escape(y_label)}</text>'
    )
    for i, (name, ys) in enumerate(series):
        color = PALETTE[i % len(PALETTE)]
        path: list[str] = []
        pen_up = True
        for xv, yv in zip(xs, ys, strict=False):
            if yv is None or not math.isfinite(yv):
                pen_up = True
                continue
            path.append(f"{'M' if pen_up else 'L'}{px(xv):.1f},{py(yv):.1f}")
            pen_up = False
        parts.append(
            f'<path d="{" ".join(path)}" fill="none" stroke="{color}" stroke-width="1.6"/>'
        )
        lx = pad_l + 8 + i * 110
        parts.append(
            f'<rect x="{lx}" y="{pad_t + 6}" width="10" height="3" fill="{color}"/>'
            f'<text x="{lx + 14}" y="{pad_t + 11}" font-size="10">{escape(name)}</text>'
        )
    parts.append("</svg>")
    return "".join(parts)


def bar_chart(
    bars: Sequence[tuple[str, float | None]],
    title: str = "",
    y_label: str = "",
    highlight: set[str] | None = None,
    width: int = 480,
    height: int = 240,
) -> str:
    """Vertical bars (None drawn as an empty slot labelled n/a)."""
    pad_l, pad_r, pad_t, pad_b = 56, 12, 26, 40
    vals = [v for _, v in bars if v is not None and math.isfinite(v)]
    lo = min([0.0, *vals])
    hi = max([0.0, *vals]) or 1.0
    pw, ph = width - pad_l - pad_r, height - pad_t - pad_b
    bw = pw / max(len(bars), 1)

    def py(v: float) -> float:
        return pad_t + (1 - (v - lo) / (hi - lo)) * ph

    parts = [
        f'<svg class="chart" viewBox="0 0 {width} {height}" width="{width}" height="{height}" '
        f'role="img" aria-label="{escape(title)}" xmlns="http://www.w3.org/2000/svg">',
        f'<text x="{pad_l}" y="16" font-size="13" font-weight="bold">{escape(title)}</text>',
        f'<line x1="{pad_l}" x2="{pad_l + pw}" y1="{py(0):.1f}" y2="{py(0):.1f}" stroke="#888"/>',
    ]
    for tv in _ticks(lo, hi):
        parts.append(
            f'<text x="{pad_l - 4}" y="{py(tv) + 4:.1f}" font-size="10" text-anchor="end">{tv:g}</text>'
        )
    for i, (name, v) in enumerate(bars):
        x0 = pad_l + i * bw + bw * 0.15
        color = "#d62728" if highlight and name in highlight else "#1f77b4"
        if v is None or not math.isfinite(v):
            parts.append(
                f'<text x="{x0 + bw * 0.35:.1f}" y="{py(0) - 4:.1f}" font-size="10" text-anchor="middle">n/a</text>'
            )
        else:
            y0, y1 = sorted((py(0), py(v)))
            parts.append(
                f'<rect x="{x0:.1f}" y="{y0:.1f}" width="{bw * 0.7:.1f}" height="{max(y1 - y0, 0.5):.1f}" fill="{color}">'
                f"<title>{escape(name)}: {v:.4g}</title></rect>"
            )
        parts.append(
            f'<text x="{x0 + bw * 0.35:.1f}" y="{pad_t + ph + 14}" font-size="10" text-anchor="middle">{escape(name)}</text>'
        )
    parts.append(
        f'<text x="12" y="{pad_t + ph / 2}" font-size="11" text-anchor="middle" '
        f'transform="rotate(-90 12 {pad_t + ph / 2})">{escape(y_label)}</text></svg>'
    )
    return "".join(parts)


def strip_chart(
    title: str,
    points: list[tuple[str, float]],
    lo: int,
    hi: int,
    width: int = 260,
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
    axis_y = 44 + tallest * step
    height = axis_y + 22
    span = max(hi - lo, 1)

    def px(v: float) -> float:
        return pad_l + (v - lo) / span * (width - pad_l - pad_r)

    mean = sum(v for _, v in points) / len(points) if points else None
    parts = [
        f'<svg class="chart" viewBox="0 0 {width} {height}" width="{width}" height="{height}" '
        f'role="img" aria-label="{escape(title)}" xmlns="http://www.w3.org/2000/svg">',
        f'<text x="{pad_l}" y="14" font-size="12" font-weight="bold">{escape(title)}</text>',
        f'<line x1="{pad_l}" x2="{width - pad_r}" y1="{axis_y}" y2="{axis_y}" stroke="#888"/>',
    ]
    for tv in range(lo, hi + 1):
        parts.append(
            f'<line x1="{px(tv):.1f}" x2="{px(tv):.1f}" y1="{axis_y}" y2="{axis_y + 4}" '
            f'stroke="#888"/><text x="{px(tv):.1f}" y="{axis_y + 15}" font-size="10" '
            f'text-anchor="middle">{tv}</text>'
        )
    if mean is not None:
        parts.append(
            f'<text x="{pad_l}" y="29" font-size="10" fill="#d62728">'
            f"mean {mean:.3g} (n={len(points)})</text>"
            f'<line class="mean" x1="{px(mean):.1f}" x2="{px(mean):.1f}" y1="34" '
            f'y2="{axis_y}" stroke="#d62728" stroke-width="2"><title>mean {mean:.3g}</title></line>'
        )
    for name, v, level in placed:
        parts.append(
            f'<circle class="dot" cx="{px(v):.1f}" cy="{axis_y - 6 - level * step}" r="4" '
            f'fill="#1f77b4" fill-opacity="0.8" stroke="#fff" stroke-width="0.8">'
            f"<title>{escape(name)}: {v:.3g}</title></circle>"
        )
    parts.append("</svg>")
    return "".join(parts)
