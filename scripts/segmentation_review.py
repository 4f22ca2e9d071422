"""Review the segmentation against the trajectories: which boundaries every published episode
shows, and a drawing of each episode in which a feature is still undefined.

    python scripts/segmentation_review.py DATA_DIR --out review/

writes ``review/boundaries.txt`` (per experiment and condition: counts of each boundary state
per hand, and each feature's status counts) and ``review/undefined.html`` (one chart per
episode with an undefined feature: distance from rest of both hands with the phase bands, and
the reasons), for the by-eye check the segmentation docstring records.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter, defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.services.analyses import episode_segmentation  # noqa: E402
from app.services.published_reader import read_published  # noqa: E402
from app.web.svg import line_chart  # noqa: E402

COLOURS = {"reach": "#1f77b4", "hold": "#2ca02c", "withdraw": "#ff7f0e", "away": "#d62728"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data_dir")
    ap.add_argument("--out", default="review")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = read_published(args.data_dir)
    states: dict[tuple[str, str], dict[str, Counter]] = defaultdict(lambda: defaultdict(Counter))
    status: dict[tuple[str, str], dict[str, Counter]] = defaultdict(lambda: defaultdict(Counter))
    figures = []
    for e in data.episodes:
        group = (e.experiment, e.condition.split(":")[0])
        seg = episode_segmentation(e.arrays)
        for hand, h in seg["hands"].items():
            for name, b in h["boundaries"].items():
                states[group][f"{hand} {name}"][b["state"]] += 1
        undefined = []
        for f in seg["features"]:
            status[group][f["id"]][f["status"]] += 1
            if f["status"] == "undefined":
                undefined.append(f"{f['id']}: {f['reason']}")
        if undefined:
            t = list(range(len(e.arrays["human_hand"])))
            charts = []
            for hand, h in seg["hands"].items():
                bands = [
                    (b["start"], b["end"], b["phase"], COLOURS[b["phase"]]) for b in h["phases"]
                ]
                charts.append(
                    line_chart([(f"{hand} distance from rest", h["distance_from_rest"])], t,
                               f"{hand} ({h['status']})", "step", "m", width=420, height=180,
                               bands=bands)
                )  # fmt: skip
            figures.append(
                f"<section><h3>{e.folder} #{e.index_in_file + 1} ({e.condition})</h3>"
                + "".join(charts)
                + "<ul>"
                + "".join(f"<li>{u}</li>" for u in undefined)
                + "</ul></section>"
            )
    lines = []
    for group in sorted(states):
        lines.append(f"== {group[0]} / {group[1]}")
        for name, c in sorted(states[group].items()):
            lines.append(f"  {name:22s} " + ", ".join(f"{k} {v}" for k, v in sorted(c.items())))
        for fid, c in sorted(status[group].items()):
            lines.append(f"  {fid:22s} " + ", ".join(f"{k} {v}" for k, v in sorted(c.items())))
    (out / "boundaries.txt").write_text("\n".join(lines) + "\n")
    (out / "undefined.html").write_text(
        "<!doctype html><meta charset='utf-8'><title>Undefined features</title>"
        f"<h1>{len(figures)} episodes with an undefined feature</h1>" + "".join(figures)
    )
    print("\n".join(lines))
    print(f"wrote {out / 'boundaries.txt'} and {out / 'undefined.html'} ({len(figures)} episodes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
