"""The control loop's per-step timings: what each one measures, and their summary.

Every step the live loop (app.controller.loop) records, beside the step arrays, how long each
stage took and how late the step began, in milliseconds. They are stored with the step
(``step.timings``), drawn and summarised on the episode page, given by its JSON twin and
written to the csv export (``timing_<key>_ms`` columns of steps.csv), so a lab can check the
loop of every recorded episode, not only the one running now.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

STAGES = ("capture", "pose", "policy", "send", "total")
# Recorded per step beside the stages; ``age`` only when the input says when its frame was taken.
DERIVED = ("frame_to_command", "age")
# Every timing key, in the order of the pages and the export.
STEP_TIMINGS = ("capture", "pose", "policy", "send", "total", "late", "frame_to_command", "age")
DESCRIPTIONS = {
    "capture": "taking the newest camera frame or pose sample",
    "pose": "pose estimation inside the step (near 0 when a pose thread estimates)",
    "policy": "the mode's command (wizard, diversion, BC policy)",
    "send": "sending the command to the robot",
    "total": "the whole step, from capture to the stored row",
    "late": "how late the step began against its schedule",
    "frame_to_command": "from the used pose's camera frame to this step's command",
    "age": "how old the used pose's frame was when the step began",
}


def timing_summary(timings: Iterable[Mapping[str, float] | None]) -> dict[str, dict[str, float]]:
    """Per key present in any step: steps with it, p50, p99 and max (ms)."""
    rows = [t for t in timings if t]
    out: dict[str, dict[str, float]] = {}
    for key in STEP_TIMINGS:
        v = np.array([t[key] for t in rows if t.get(key) is not None], dtype=np.float64)
        if len(v):
            out[key] = {
                "n": int(len(v)),
                "p50": float(np.percentile(v, 50)),
                "p99": float(np.percentile(v, 99)),
                "max": float(v.max()),
            }
    return out
