"""Segmentation of a 3-D hand trajectory into rest -> reach -> hold -> withdraw -> rest.

Every HBF and RBF of the fist-bump task is defined on these phases (FRAMEWORK.md, Module 1:
"how that segmentation is done must be explicit, configurable and tested"), so every choice
below is a field of :class:`SegmentationParams`, and every :class:`Segmentation` carries the
parameters that produced it (``to_dict()``).

Algorithm (every step is invariant to a constant offset of the trajectory, and symmetric under
time reversal once the preferred rest end is swapped too, so reversing a trajectory and
``rest_from`` swaps reach and withdraw exactly):

1. Smooth each coordinate with a centred median filter (``smooth_window`` steps, mirrored at
   the ends). A median, not a mean, because MediaPipe produces single-frame outliers of 10-50 cm
   (e.g. the first row of human-feature subject 1 trial 1); a median of 5 removes outliers up to
   2 frames long and, unlike a moving average, does not shift the onset of a monotone movement.
2. Speed per step = norm of the central difference of the smoothed positions (m/step).
3. Rest pose = median of the first or last ``rest_steps`` raw positions (``rest_from``; raw, because
   the mirrored smoothing window at an end already sees the first steps of a movement).
   If that end lies farther than ``away_threshold`` along ``approach_direction`` (rest -> partner)
   than the other end, the hand is holding out there, so the other end is used. Defaults: the
   human hand prefers the *end*, because the human is the initiator and recordings often begin
   with the hand already out (DATA-FORMAT.md §2: the interaction fills the first 15-35 steps; in
   the data the start and end poses of the human hand differ by a median of 12 cm); the robot
   prefers the *start* (the home pose after the reset), falling back to the end for arms that
   start raised (evaluation subject 3, guided_collect). Approach: -X (toward the robot) for the
   human hand in the robot base frame, +z (raised) for the robot hand in any frame.
4. An *excursion* is a maximal run of steps farther than ``away_threshold`` from rest. A *still*
   step has its distance from rest changing by less than ``still_speed`` per step
   (``still_measure="radial"``, both hands; "speed" compares the full speed instead). A hold is
   a run of at least ``min_hold_steps`` still steps inside an excursion, not wholly within half
   a smoothing window of either end (there the mirrored median repeats samples and a moving
   hand looks still), and - with ``hold_near_peak`` set - within that distance of the farthest
   point at which the hand is held still. The excursion used is the longest one with a hold.
5. hold_start = first step of the hold; hold_end (= withdraw_start) = one past its last step.
   The hold is the run holding the farthest still point, joined by neighbouring hold runs
   across at most ``hold_gap_steps`` moving steps (a brief movement at the bump stays inside
   the hold; a later pause does not join it). reach_start = walking back from the excursion's
   first step over moving steps (speed at least ``still_speed``); withdraw_end = walking forward
   from its last step over moving steps (both exclusive ends).

Phase intervals are half-open: reach = [reach_start, hold_start), hold = [hold_start, hold_end),
withdraw = [hold_end, withdraw_end). Each boundary has a state (``boundaries()``): *observed*,
*censored_start* (it happened before the recording began), *censored_end* (after it ended) or
*absent* (no hold, so no phases). A hand already away from rest at step 0 gives reach_start None
(censored_start, issue "starts_away_from_rest"; hold_start is None too if it is already
holding); a walk back that reaches step 0 while the hand moves there, already off its rest pose,
is censored_start as well (reach_start 0). Symmetrically at the end ("never_withdraws"). The
features use the states (app.domain.tasks.fistbump): a velocity is measured over the observed
part of its phase and flagged, a duration or delay with a censored boundary is a bound, and a
value is undefined only when its phase is not in the recording.

Why radial stillness at the farthest point (reviewed against every published episode with
``scripts/segmentation_review.py``, which lists each episode's boundary states and draws each
one with an undefined feature). With the earlier rule (full speed below 0.02 m/step for 3 steps,
the first such run in the excursion) 13 of the 60 natural demonstrations had "no hold". Drawn,
most of them plainly hold: the distance from rest stays on a plateau for 5-11 steps while the
tracked wrist jitters sideways at 3-7 cm/step (MediaPipe), or the bump is a turn-around at the
farthest point lasting 1-2 steps (the contact itself). What the definitions need is that the
fist stops *approaching* the partner, which the radial rate measures and sideways jitter does
not; a turn-around at the apex is a hold of one step (a brief bump has a short HBF-2, not an
undefined one), so ``min_hold_steps`` = 1 once only still runs near the farthest held point
count. That condition also fixes the other failure the drawings showed: the first still run
was often a pause part-way out (or the mirrored-median plateau at step 0), which ended the reach
too early and made "already holding at step 0" out of a visible reach. The robot arm needs the
same radial measure: the wizard's hold creeps sideways at 1-3 cm/step, which the full speed
called moving ("no_hold" in 8 natural sessions), while a diverted slow reach (RBF-2, 0.013-0.04
m/step, nearly all of it radial) still moves.

What stays undefined, checked by eye (natural demonstrations): HBF-2, HBF-3 and HBF-4 are
defined in all 60 (9 hold durations are lower bounds, 1 withdrawal velocity censored at the
end). HBF-1 is undefined in 11: in 9 the hand is already held out at step 0 (a plateau from the
first row on), so there is no reach in the recording, and in 2 it barely leaves the away zone
(it hovers 0.08-0.17 m from rest and creeps out without one moving step before its plateau). So
all four HBFs are defined in 49 of the 60. Re-checked one by one (2026-12-16, subject/trial):
7 are held out from the first row with at most 3 cm of further approach (5/2, 6/2, 13/3, 13/4,
15/3, 15/4) or hover 0.07-0.12 m from rest without a reach (3/1): no reach is in the recording,
so HBF-1 is undefined there under any rule, and the issue's target of 55/60 is out of reach of
the data (at most 53). In 4 the rule is the limit: 1/1 and 9/3 start 0.15-0.25 m out and
approach 5-6 cm more, and 4/3 and 6/3 approach slowly, 0.07 -> 0.18 m and 0.11 -> 0.21 m over
16-20 steps (about 5 mm/step, inside the per-step rest jitter of 13 mm/step at the 95th
percentile), so every step of the approach is "still" and joins the hold. Separating a slow
approach from a hold needs the net displacement over a window, not a per-step rate; narrowing
``hold_near_peak`` (tried: 0.02-0.05 m) recovers only 1/1. Left as it is, and visible: these
episodes are drawn by the review script and flagged on their pages. The robot hand of one evaluation guided-BC run never leaves
home (no reach). These are the recordings, not the rules.

Threshold defaults, from the published data (speeds of the median-5 smoothed trajectories) and
first principles; speeds are in m/step because the true sampling period is unknown
(DATA-FORMAT.md §2) and a per-step threshold does not depend on it:

* Human hand (MediaPipe world wrist): at rest the smoothed speed has median 1.6 mm/step and 95th
  percentile 13 mm/step; reaching moves 0.05-0.15 m/step. ``still_speed`` = 0.02 m/step sits above
  rest jitter and well below reaching. The hold is 0.14-0.6 m from rest (5th-95th percentile of
  the peak displacement 0.14 m) while rest jitter is 1-2 cm, so ``away_threshold`` = 0.08 m.
* Robot hand (encoder-based, long runs of identical rows): rest speed 95th percentile 1.7 mm/step,
  reaching 0.05-0.13 m/step, and the diverted slow reach of RBF-2 only 0.013-0.04 m/step, so
  ``still_speed`` = 0.01 m/step: a higher threshold would call the slowed reach a hold and bias
  RBF-2 exactly where it is diverted. The price: in the human-feature sessions the wizard's hold
  creeps at 1-3 cm/step and some of those robot holds are reported as "no_hold" (robot-side
  features of those sessions are not used by any HBF). The hold is 0.34-0.6 m from home (5th
  percentile of the peak displacement 0.34 m) but the wizard leaves the arm up to ~0.13 m from
  home after the withdrawal (90th percentile of the start-end distance), so ``away_threshold`` =
  0.15 m. There is no tracking noise to remove, and the robot often starts moving at step 1, so it
  is not smoothed and its rest pose is the first row (``rest_steps`` = 1).
* ``min_hold_steps`` = 1 for both hands, with ``hold_near_peak`` = ``away_threshold`` (0.08 m
  human, 0.15 m robot): a still step at the farthest held point is the bump (see above); a pause
  farther than that below it belongs to the reach or the withdrawal.
* ``jitter_floor``: a step that moves less than this is tracking jitter and adds no time to a
  phase's mean speed: 5 mm/step for the human (about 3x the smoothed rest median of 1.6 mm/step),
  2.5 mm/step for the robot (its rest 95th percentile is 1.7 mm/step). With it a boundary placed a
  step early or late does not change a velocity (a plain mean over a 6-step reach would change
  by 14 %).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy.ndimage import median_filter, uniform_filter1d

PHASES = ("rest", "reach", "hold", "withdraw", "away")  # "away": an excursion with no hold

OK = "ok"
NO_REACH = "no_reach"
NO_HOLD = "no_hold"
STARTS_AWAY = "starts_away_from_rest"
NEVER_WITHDRAWS = "never_withdraws"
# States of a phase boundary.
OBSERVED = "observed"
CENSORED_START = "censored_start"
CENSORED_END = "censored_end"
ABSENT = "absent"


@dataclass(frozen=True)
class SegmentationParams:
    """Every choice of the segmentation; stored with each result."""

    smooth_method: str = "median"  # "median" | "mean" | "none"
    # What "still" measures: "speed" (the hand's speed) or "radial" (the rate of change of its
    # distance from rest: the hand has stopped approaching or leaving the partner, whatever it
    # does sideways or however the tracker jitters across the line of approach).
    still_measure: str = "speed"
    smooth_window: int = 5  # steps, odd
    still_speed: float = 0.02  # m/step; below it a step is "still"
    away_threshold: float = 0.08  # m from the rest pose; beyond it the hand is "away"
    min_hold_steps: int = 3  # consecutive still steps that make a hold
    # Only still runs within this distance (m) of the excursion's farthest point make the hold;
    # None: any still run inside the excursion.
    hold_near_peak: float | None = None
    # A step moving less than this (m/step) is tracking jitter, not movement: it adds no time
    # to a phase's mean speed (path_speed's moving_above).
    jitter_floor: float = 0.005
    # Hold runs near the farthest one join the hold across at most this many moving steps.
    hold_gap_steps: int = 2
    rest_from: str = "end"  # "start" | "end": the end of the episode whose pose is rest
    rest_steps: int = 5  # steps at that end whose median is the rest pose
    # Direction from rest toward the partner. When given and the preferred end lies farther
    # than away_threshold along it than the other end, the other end is taken as rest.
    approach_direction: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.still_measure not in ("speed", "radial"):
            raise ValueError(f"still_measure must be speed or radial: {self.still_measure}")
        if self.smooth_method not in ("median", "mean", "none"):
            raise ValueError(f"smooth_method must be median, mean or none: {self.smooth_method}")
        if self.smooth_window < 1 or self.smooth_window % 2 == 0:
            raise ValueError("smooth_window must be a positive odd number of steps")
        if self.rest_from not in ("start", "end"):
            raise ValueError(f"rest_from must be start or end: {self.rest_from}")
        if self.approach_direction is not None and not np.any(self.approach_direction):
            raise ValueError("approach_direction must be a non-zero vector")
        if self.still_speed <= 0 or self.away_threshold <= 0:
            raise ValueError("thresholds must be positive")
        if self.min_hold_steps < 1 or self.rest_steps < 1:
            raise ValueError("min_hold_steps and rest_steps must be at least 1")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if d["approach_direction"] is not None:
            d["approach_direction"] = list(d["approach_direction"])
        return d


HUMAN_HAND_PARAMS = SegmentationParams(
    approach_direction=(-1.0, 0.0, 0.0),
    still_measure="radial",
    min_hold_steps=1,
    hold_near_peak=0.08,
)
ROBOT_HAND_PARAMS = SegmentationParams(
    smooth_method="none",
    still_measure="radial",
    jitter_floor=0.0025,
    still_speed=0.01,
    away_threshold=0.15,
    min_hold_steps=1,
    hold_near_peak=0.15,
    rest_from="start",
    rest_steps=1,
    approach_direction=(0.0, 0.0, 1.0),
)


@dataclass(frozen=True)
class Segmentation:
    """Phase boundaries (step indices, half-open intervals) of one hand trajectory."""

    params: SegmentationParams
    status: str  # "ok" or the first of ``issues``
    issues: tuple[str, ...]
    reach_start: int | None
    hold_start: int | None
    hold_end: int | None  # = withdraw_start
    withdraw_end: int | None
    labels: np.ndarray = field(repr=False)  # (T,) phase name per step
    rest_pose: np.ndarray = field(repr=False)  # (3,)
    smoothed: np.ndarray = field(repr=False)  # (T, 3)
    speed: np.ndarray = field(repr=False)  # (T,) m/step
    rest_end: str = "start"  # the end of the episode that gave the rest pose
    # The reach began before the first step (the hand was away, or already moving at step 0):
    # ``reach_start`` is then None or 0 and only the observed part of the reach is known.
    reach_censored: bool = False
    # The withdrawal had not ended by the last step (``withdraw_end`` None or T).
    withdraw_censored: bool = False

    @property
    def withdraw_start(self) -> int | None:
        return self.hold_end

    def boundaries(self) -> dict[str, dict[str, Any]]:
        """Each phase boundary with its state: observed, censored_start (it happened before
        the recording began), censored_end (after it ended) or absent (no such phase)."""
        T = len(self.labels)
        hold = self.has_hold

        def b(step: int | None, state: str) -> dict[str, Any]:
            return {"step": step, "state": state}

        if not hold:
            absent = b(None, ABSENT)
            return {k: absent for k in ("reach_start", "hold_start", "hold_end", "withdraw_end")}
        return {
            "reach_start": b(self.reach_start, CENSORED_START)
            if self.reach_censored
            else b(self.reach_start, OBSERVED),
            "hold_start": b(0, CENSORED_START)
            if self.hold_start is None
            else b(self.hold_start, OBSERVED),
            "hold_end": b(T, CENSORED_END) if self.hold_end is None else b(self.hold_end, OBSERVED),
            "withdraw_end": b(self.withdraw_end, CENSORED_END)
            if self.withdraw_censored
            else b(self.withdraw_end, OBSERVED),
        }

    @property
    def has_hold(self) -> bool:
        return "hold" in set(self.labels.tolist())

    def hold_steps(self) -> np.ndarray:
        """Indices of the observed hold steps (also when a hold boundary is unobserved)."""
        return np.flatnonzero(self.labels == "hold")

    def to_dict(self) -> dict[str, Any]:
        return {
            "status": self.status,
            "issues": list(self.issues),
            "reach_start": self.reach_start,
            "hold_start": self.hold_start,
            "hold_end": self.hold_end,
            "withdraw_start": self.hold_end,
            "withdraw_end": self.withdraw_end,
            "labels": self.labels.tolist(),
            "rest_pose": self.rest_pose.tolist(),
            "rest_end": self.rest_end,
            "boundaries": self.boundaries(),
            "params": self.params.to_dict(),
        }


def smooth(positions: np.ndarray, method: str, window: int) -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64)
    if method == "none" or window == 1:
        return p.copy()
    # scipy.ndimage is untyped: its filters return the filtered array.
    out: np.ndarray
    if method == "median":
        out = median_filter(p, size=(window, 1), mode="mirror")
    else:
        out = uniform_filter1d(p, size=window, axis=0, mode="mirror")
    return out


def step_speed(positions: np.ndarray) -> np.ndarray:
    """Central-difference speed per step (m/step); one-sided at the ends."""
    p = np.asarray(positions, dtype=np.float64)
    if len(p) < 2:
        return np.zeros(len(p))
    speed: np.ndarray = np.linalg.norm(np.gradient(p, axis=0), axis=1)
    return speed


def still_steps(smoothed: np.ndarray, rest: np.ndarray, params: SegmentationParams) -> np.ndarray:
    """Per step, whether the hand is still by ``params.still_measure`` (central differences)."""
    p = np.asarray(smoothed, dtype=np.float64)
    if params.still_measure == "radial":
        dist = np.linalg.norm(p - np.asarray(rest, dtype=np.float64), axis=1)
        rate = np.abs(np.gradient(dist)) if len(p) > 1 else np.zeros(len(p))
    else:
        rate = step_speed(p)
    return rate < params.still_speed


def path_speed(
    positions: np.ndarray,
    start: int,
    end: int,
    step_period: float,
    moving_above: float | None = None,
) -> float:
    """Mean speed over [start, end): path length of the steps start..end divided by its time.

    ``moving_above``: count only the steps that move at least this far (m/step), length and
    time alike: the mean speed *while moving*. A phase boundary found a step early or late then
    adds or drops a still step without changing the speed (over a 6-step reach, one still step
    more would lower a plain mean by 14 %).
    """
    p = np.asarray(positions, dtype=np.float64)[start : end + 1]
    n = len(p) - 1
    if n < 1:
        raise ValueError("a speed needs at least one step")
    d = np.linalg.norm(np.diff(p, axis=0), axis=1)
    if moving_above is not None:
        moving = d >= moving_above
        if moving.any():
            return float(d[moving].sum() / (int(moving.sum()) * step_period))
    return float(d.sum() / (n * step_period))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of True as (first, last) inclusive."""
    out: list[tuple[int, int]] = []
    start = None
    for i, m in enumerate(mask.tolist()):
        if m and start is None:
            start = i
        elif not m and start is not None:
            out.append((start, i - 1))
            start = None
    if start is not None:
        out.append((start, len(mask) - 1))
    return out


def _cluster(runs: list[tuple[int, int]], dist: np.ndarray, gap: int) -> list[tuple[int, int]]:
    """The run holding the farthest point and its neighbours closer than ``gap`` moving steps:
    a brief movement at the bump stays inside the hold, a later pause does not join it."""
    best = max(range(len(runs)), key=lambda i: float(dist[runs[i][0] : runs[i][1] + 1].max()))
    lo = hi = best
    while lo > 0 and runs[lo][0] - runs[lo - 1][1] - 1 <= gap:
        lo -= 1
    while hi < len(runs) - 1 and runs[hi + 1][0] - runs[hi][1] - 1 <= gap:
        hi += 1
    return runs[lo : hi + 1]


def _rest_pose(p: np.ndarray, params: SegmentationParams) -> tuple[np.ndarray, str]:
    k = min(params.rest_steps, len(p))
    ends = {"start": np.median(p[:k], axis=0), "end": np.median(p[-k:], axis=0)}
    chosen = params.rest_from
    other = "end" if chosen == "start" else "start"
    if params.approach_direction is not None:
        u = np.asarray(params.approach_direction, dtype=np.float64)
        u = u / np.linalg.norm(u)
        # The preferred end is out toward the partner: the hand is holding there, not resting.
        if float((ends[chosen] - ends[other]) @ u) > params.away_threshold:
            chosen = other
    return ends[chosen], chosen


# segment()'s results inside a ``memoised()`` block: (the positions object, its result) by
# (id of the positions, params). None outside such a block.
_MEMO: ContextVar[dict[tuple[int, SegmentationParams], tuple[Any, Segmentation]] | None] = (
    ContextVar("segment_memo", default=None)
)


@contextmanager
def memoised() -> Iterator[None]:
    """Inside the block, :func:`segment` computes once per (positions object, params).

    For a caller that computes many features of the same recorded arrays, as the analyses of a
    study do (every RBF segments both hands again, at each point of the sensitivity grid): the
    results are the same objects, computed once. The arrays passed in must not change inside
    the block; the memo holds them, so an object's id cannot be reused while it lasts, and it
    ends with the block (one per thread or task: a context variable).
    """
    token = _MEMO.set({})
    try:
        yield
    finally:
        _MEMO.reset(token)


def segment(positions: np.ndarray, params: SegmentationParams = HUMAN_HAND_PARAMS) -> Segmentation:
    """Segment a (T, 3) hand trajectory into rest / reach / hold / withdraw / rest."""
    memo = _MEMO.get()
    if memo is None:
        return _segment(positions, params)
    key = (id(positions), params)
    hit = memo.get(key)
    if hit is not None and hit[0] is positions:
        return hit[1]
    seg = _segment(positions, params)
    memo[key] = (positions, seg)
    return seg


def _segment(positions: np.ndarray, params: SegmentationParams) -> Segmentation:
    raw = np.asarray(positions, dtype=np.float64)
    if raw.ndim != 2 or raw.shape[1] != 3 or len(raw) < 2:
        raise ValueError(f"expected a (T, 3) trajectory with T >= 2, got {raw.shape}")
    if not np.all(np.isfinite(raw)):
        raise ValueError("trajectory holds NaN or inf")
    T = len(raw)
    p = smooth(raw, params.smooth_method, params.smooth_window)
    speed = step_speed(p)
    rest, rest_end = _rest_pose(raw, params)
    dist = np.linalg.norm(p - rest, axis=1)
    away = dist > params.away_threshold
    still = still_steps(p, rest, params)
    # Where a reach begins and a withdrawal ends is where the hand starts or stops moving at
    # all (its speed), whatever the still measure that finds the hold.
    moving = speed >= params.still_speed
    labels = np.full(T, "rest", dtype="<U8")

    def result(
        status: str,
        issues: tuple[str, ...] = (),
        censored: tuple[bool, bool] = (False, False),
        **b: int | None,
    ) -> Segmentation:
        return Segmentation(
            params, status, issues or ((status,) if status != OK else ()),
            b.get("reach_start"), b.get("hold_start"), b.get("hold_end"), b.get("withdraw_end"),
            labels, rest, p, speed, rest_end, censored[0], censored[1],
        )  # fmt: skip

    # Within half a smoothing window of either end the mirrored median repeats samples, so a
    # moving hand looks still there: a still run lying wholly in that edge cannot be a hold.
    edge = params.smooth_window // 2 if params.smooth_method != "none" else 0
    excursions = _runs(away)
    if not excursions:
        return result(NO_REACH)
    candidates = []
    for a, b in excursions:
        holds = [
            (s + a, e + a)
            for s, e in _runs(still[a : b + 1])
            if e - s + 1 >= params.min_hold_steps and e + a >= edge and s + a <= T - 1 - edge
        ]
        if params.hold_near_peak is not None and holds:
            # The hold is where the hand waits for the bump: the farthest from rest that it is
            # held still. A pause part-way out (or back) is part of the reach (withdrawal); a
            # far point the hand only passes through (or a tracking glitch) is not a hold.
            peak = max(float(dist[s : e + 1].max()) for s, e in holds)
            holds = [
                (s, e) for s, e in holds if dist[s : e + 1].max() >= peak - params.hold_near_peak
            ]
            holds = _cluster(holds, dist, params.hold_gap_steps)
        if holds:
            candidates.append((b - a, a, b, holds))
    if not candidates:
        a, b = max(excursions, key=lambda r: r[1] - r[0])
        labels[a : b + 1] = "away"
        return result(NO_HOLD)
    # Longest excursion; on a tie the one nearer the middle of the episode, for reversal symmetry.
    _, a, b, holds = max(candidates, key=lambda c: (c[0], -abs(c[1] + c[2] - (T - 1))))

    hold_start: int | None = holds[0][0]
    hold_end: int | None = holds[-1][1] + 1
    rs = a
    while rs > 0 and moving[rs - 1]:
        rs -= 1
    we = b + 1
    while we < T and moving[we]:
        we += 1
    reach_start: int | None = rs
    withdraw_end: int | None = we
    issues: list[str] = []
    if a == 0:
        # Already away from rest at the first step: the reach began before the recording.
        reach_start = None
        issues.append(STARTS_AWAY)
        if hold_start == 0:
            hold_start = None
    if b == T - 1:
        withdraw_end = None
        issues.append(NEVER_WITHDRAWS)
        if hold_end == T:
            hold_end = None

    hs = 0 if hold_start is None else hold_start
    he = T if hold_end is None else hold_end
    labels[rs:hs] = "reach"
    labels[hs:he] = "hold"
    labels[he:we] = "withdraw"

    # A walk that reached the first (last) step while the hand was moving there, already off
    # its rest pose, means the movement began before the recording (ended after it): the
    # boundary is censored. A hand at rest at step 0 (the robot's home is its first row) that
    # moves from there starts its reach in the recording.
    def off_rest(i: int) -> bool:
        return bool(moving[i]) and float(dist[i]) > params.still_speed

    reach_censored = reach_start is None or (rs == 0 and off_rest(0))
    withdraw_censored = withdraw_end is None or (we == T and off_rest(T - 1))
    return result(
        issues[0] if issues else OK, tuple(issues), (reach_censored, withdraw_censored),
        reach_start=reach_start, hold_start=hold_start, hold_end=hold_end, withdraw_end=withdraw_end,
    )  # fmt: skip


def robot_hand_in_base_frame(
    robot_hand: np.ndarray,
    robot_ori: np.ndarray,
    anchor: tuple[float, float, float] = (0.016, -0.156, 0.59),
    home_step: int = 0,
) -> np.ndarray:
    """Map the robot hand from its session-dependent world frame into the robot base frame.

    DATA-FORMAT.md §3: x, y are in an odometry frame whose heading is the yaw ``wz`` of the hand
    orientation at the home pose. The displacement from the home step is rotated by -wz(home)
    about the vertical and re-anchored at the median home position of the near-origin sessions.
    Heights (z) are kept as displacements from home added to the anchor's height. ``home_step``
    is the step taken as the home pose (0 unless the arm starts away from home).
    """
    pos = np.asarray(robot_hand, dtype=np.float64)
    ori = np.asarray(robot_ori, dtype=np.float64)
    if pos.shape != ori.shape or pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"robot_hand and robot_ori must both be (T, 3): {pos.shape}, {ori.shape}")
    yaw = float(ori[home_step, 2])
    c, s = np.cos(-yaw), np.sin(-yaw)
    d = pos - pos[home_step]
    out = np.empty_like(d)
    out[:, 0] = c * d[:, 0] - s * d[:, 1]
    out[:, 1] = s * d[:, 0] + c * d[:, 1]
    out[:, 2] = d[:, 2]
    corrected: np.ndarray = out + np.asarray(anchor, dtype=np.float64)
    return corrected
