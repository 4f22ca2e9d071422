"""Diversion transforms of the RBF interpreter (FRAMEWORK.md Module 2), one per fist-bump RBF.

In diversion mode the puppet diverges from the performer along one RBF only, so that the
divergence ratio r_div = |φ_nor − φ_div| / |φ_nor| takes the study's value. Each transform is a
small stateful object fed one step at a time (``step(performer_joints, human_hand)`` → the
puppet's joint targets). It is *causal*: a step only uses the performer and human streams up to
and including that step, so the same object runs in the live control loop and offline over a
recorded episode.

Sizes and how they follow from r_div (r below; "steps" are control steps). Phase events are found
by running the task's own offline segmentation (:func:`app.domain.segmentation.segment`, with the
task's parameters) on the part of each stream seen so far, so the online estimate of φ_nor uses the
same definition as the RBF itself.

* **RBF-1, reach delay.** φ = robot reach onset − human reach onset. The performer's reach is
  *triggered* at the first step at which its hand is ``robot_onset_distance`` from home and moved
  at least the robot's ``still_speed`` since the step before; its onset is walked back over moving
  steps as the segmentation does. From then the puppet holds the pose of the step before and,
  after D steps, replays the performer delayed by D (the puppet stream is the performer stream
  with that pose repeated), so the puppet's onset moves by D (plus the ``pre`` moving steps sent
  before the trigger, see ``_hold_for``). The wanted shift is round(r · |φ̂_nor|), ties up, with
  φ̂_nor = performer onset − human onset, the human onset seen online as soon as the hand has
  left rest by ``human_onset_distance`` (the offline segmentation needs the hold before it places
  a reach: far too late for delays of 1-4 steps). Once the delayed replay has shown the
  performer's hold, the puppet catches up inside it, so the withdrawal (RBF-6) is not delayed.
* **RBF-1 and RBF-6 when the robot leads.** If the performer's event comes before the human's has
  been seen, φ_nor does not exist yet. The puppet then holds for round(r · prior) steps, the prior
  being the expected |φ_nor| in exactly that state: the median |φ_nor| of the study's earlier
  normal-mode episodes in which the transform would have waited (:func:`phi_prior_steps`,
  computed by ``app.controller.diversion_prior`` from the recorded streams). If the human's event
  appears during the hold, the episode's own φ̂ sizes it instead (a longer hold only, never a
  shorter one: an overshoot is reported in ``info()``). Without a prior (a study's first episodes)
  the hold ends after ``max_pending_steps``, a safety bound, not a size.
* **RBF-2, reach velocity.** The puppet replays the performer time-warped from the reach trigger
  (joint targets interpolated linearly between recorded steps): at rate ρ = 1 − r until the
  performer's reach is complete (its hold has begun, so φ_nor is known), then the rest of the
  path over the number of steps whose simulated measurement gives the puppet a mean reach speed
  nearest (1 − r) φ_nor (``_replan``: a uniformly slowed reach would lose its slowest steps at
  either end under the robot's still speed, and measure too fast). Only slowing is possible
  online (a faster replay would need future performer steps). Once the replay reaches the
  performer's hold it catches up: if the performer still holds, the puppet follows it live
  again; if it has already withdrawn, the puppet replays the withdrawal delayed from its last
  hold pose.
* **RBF-3, bump position offset.** φ = distance between where the human fist is held (the
  mean over the human's hold) and where the robot fist is held (the mean over its hold). While the performer's hand is away from home (beyond the robot's
  ``away_threshold``, the segmentation's excursion, which contains every hold step) and a human
  hand is known, joint offsets δ on ``offset_joints`` (default RShoulderPitch, RElbowRoll, as in the
  authors' diversion) are solved each step so that the puppet hand lies at (1 + r) (or 1 − r)
  times the performer's distance to the human's hold position (the mean of the human hold the
  stream shows so far; the current human position before it): the minimum-norm δ for that scalar
  constraint, by Gauss-Newton on a numerical gradient of the distance. Per step
  d_div = (1 ± r) d_nor about the human's hold, so a compact robot hold keeps ratio r. Distances are taken in the frame the RBF uses
  (``robot_hand_in_base_frame``: heading of the first step, re-anchored at ``anchor``).
* **RBF-4, torso movement.** HipRoll is scaled about its first value h0: h0 + k (h − h0) with
  k = 1 − r (``direction`` −1, default: the published diverted runs show less hip motion,
  DATA-FORMAT.md §4) or 1 + r. The RBF (mean absolute deviation from the episode mean, or from
  the first value) is homogeneous under this affine map, so φ_div = k φ_nor exactly.
* **RBF-5, fist orientation.** φ = mean RWristYaw over the robot's hold steps. While the
  performer's hand is away from home, RWristYaw becomes yaw + direction · r · |yaw|; when yaw keeps
  one sign over the hold (it does in the published holds), the mean moves by exactly r |φ_nor|.
  The hand point lies on the wrist-yaw axis, so the hand position and the segmentation do not
  change.
* **RBF-6, withdraw delay.** φ = robot withdraw onset − human withdraw onset. The trigger is the
  first step at which the segmentation of the performer stream so far shows its hold ended (the
  robot hand has no tracking noise, so that is the step it first moves); the puppet then holds the
  pose of the step before for D steps and replays the performer delayed by D, with D sized as for
  RBF-1 from φ̂_nor = performer hold end − the first human hold end the segmentation of the
  human stream so far shows (or from the prior, above).

Shifts are whole control steps, and the RBFs are measured on the step grid with central-difference
speeds, so a single episode's realised ratio is a multiple of 1/|φ_nor|: with the published
|φ_nor| of 1-4 steps, r = 0.5 cannot be met exactly by any transform in most episodes. The
transform chooses the nearest realisable shift; tests/test_diversion.py checks that choice per
episode and the median ratio over the published WoZ streams. Every choice is a field of
:class:`DiversionParams`.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any, cast

import numpy as np

from app.domain.robots import pepper
from app.domain.segmentation import (
    Segmentation,
    SegmentationParams,
    path_speed,
    robot_hand_in_base_frame,
    segment,
    smooth,
    step_speed,
)
from app.domain.tasks.fistbump import FISTBUMP, HIPROLL, RWRISTYAW, FistBumpParams

# joints (6,) -> (hand position (3,), hand orientation wx, wy, wz (3,)); the controller passes
# its forward kinematics, so this module stays free of robot code. Rows (n, 6) -> (n, 3) where the
# function is vectorised (the kinematic model is); otherwise it is called row by row.
HandFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]

RBF_IDS = tuple(f.id for f in FISTBUMP.rbfs)
_LOWER = np.array([j.lower for j in FISTBUMP.joints])
_UPPER = np.array([j.upper for j in FISTBUMP.joints])


@dataclass(frozen=True)
class DiversionParams:
    r_div: float = 0.5
    # +1: the RBF's value grows (farther, later, more rotated); -1: it shrinks. None: the
    # transform's default (RBF-2 and RBF-4: -1, the others: +1).
    direction: int | None = None
    features: FistBumpParams = field(default_factory=FistBumpParams)
    # RBF-1/RBF-6: |φ_nor| (steps) expected when the robot's event comes before the human's has
    # been seen: the median |φ_nor| of the study's earlier normal-mode episodes in which the
    # transform would have waited (:func:`phi_prior_steps`). None: no such episodes yet.
    phi_prior_steps: float | None = None
    # RBF-1/RBF-6, safety bound: with no prior, release the hold after this many steps without a
    # human event, so a human who never reaches cannot freeze the robot.
    max_pending_steps: int = 3
    # RBF-1: the human reach is seen online once the smoothed hand is this far (m) from rest;
    # its onset is then walked back over moving steps as the segmentation does.
    human_onset_distance: float = 0.03
    # RBF-1: the performer's reach is triggered once its hand is this far (m) from home and
    # moving; small wizard adjustments near home do not trigger it.
    robot_onset_distance: float = 0.05
    # RBF-3: joints offset to move the fist (indices in the action order) and the solver.
    offset_joints: tuple[int, ...] = (pepper.R_SHOULDER_PITCH, pepper.R_ELBOW_ROLL)
    ik_iterations: int = 12
    ik_tolerance: float = 1e-4  # m
    ik_epsilon: float = 1e-5  # rad, finite-difference step

    def __post_init__(self) -> None:
        if not (self.r_div > 0.0):
            raise ValueError("r_div must be > 0")
        if self.direction not in (None, -1, 1):
            raise ValueError("direction must be -1, +1 or None")
        if self.max_pending_steps < 0 or self.ik_iterations < 1:
            raise ValueError("max_pending_steps must be >= 0 and ik_iterations >= 1")
        if self.phi_prior_steps is not None and not (self.phi_prior_steps >= 0):
            raise ValueError("phi_prior_steps must be >= 0")

    def to_dict(self) -> dict[str, Any]:
        return {
            "r_div": self.r_div,
            "direction": self.direction,
            "features": self.features.to_dict(),
            "phi_prior_steps": self.phi_prior_steps,
            "max_pending_steps": self.max_pending_steps,
            "human_onset_distance": self.human_onset_distance,
            "robot_onset_distance": self.robot_onset_distance,
            "offset_joints": list(self.offset_joints),
            "ik_iterations": self.ik_iterations,
            "ik_tolerance": self.ik_tolerance,
            "ik_epsilon": self.ik_epsilon,
        }


def clamp_joints(q: np.ndarray) -> np.ndarray:
    clamped: np.ndarray = np.clip(q, _LOWER, _UPPER)
    return clamped


class Diversion(abc.ABC):
    """One RBF's transform of the performer stream into puppet targets."""

    rbf: str = ""
    default_direction: int = 1
    # What the transform does, for the experimenter's instructions (default direction).
    summary: str = ""

    def __init__(self, hand: HandFn, params: DiversionParams | None = None) -> None:
        self.hand = hand
        self.params = params or DiversionParams()
        self.direction = self.params.direction or self.default_direction
        self.reset()

    def reset(self) -> None:
        self.t = -1
        self._perf: list[np.ndarray] = []
        self._hand: list[np.ndarray] = []
        self._ori: list[np.ndarray] = []
        self._human: list[np.ndarray] = []  # gaps filled with the last known hand
        self._human_seen = False
        self._human_start = 0  # the step of self._human[0]
        self.events: dict[str, Any] = {}

    @property
    def r(self) -> float:
        return self.params.r_div

    def step(self, performer: np.ndarray, human_hand: np.ndarray | None = None) -> np.ndarray:
        """Puppet targets for this step, from the performer's joints and the human hand."""
        # The reference is the performer as normal mode would command it: clamped into the
        # joint limits (some recorded joints lie just outside them, DATA-FORMAT.md §3), so the
        # diverted stream differs from the normal one only by the transform.
        q = clamp_joints(np.asarray(performer, dtype=np.float64).reshape(6))
        self.t += 1
        pos, ori = self.hand(q)
        self._perf.append(q)
        self._hand.append(np.asarray(pos, dtype=np.float64))
        self._ori.append(np.asarray(ori, dtype=np.float64))
        if human_hand is not None and np.all(np.isfinite(human_hand)):
            if not self._human:
                self._human_start = self.t
            self._human.append(np.asarray(human_hand, dtype=np.float64).reshape(3))
            self._human_seen = True
        elif self._human:
            self._human.append(self._human[-1])
        return clamp_joints(self._command(q))

    @abc.abstractmethod
    def _command(self, q: np.ndarray) -> np.ndarray: ...

    def info(self) -> dict[str, Any]:
        """The sizes chosen and the events seen (for the episode's record)."""
        return {"rbf": self.rbf, "direction": self.direction, **self.params.to_dict(),
                **self.events}  # fmt: skip

    # -- shared online estimates ---------------------------------------------------------------
    def _robot_seg(self) -> Segmentation:
        return segment(np.asarray(self._hand), self.params.features.robot)

    def _human_seg(self) -> Segmentation | None:
        """The human stream's segmentation so far (indices from ``self._human_start``)."""
        if len(self._human) < 2:
            return None
        return segment(np.asarray(self._human), self.params.features.human)

    def _moved(self) -> bool:
        """The performer hand moved at least still_speed since the previous step."""
        if self.t < 1:
            return False
        d = np.linalg.norm(self._hand[-1] - self._hand[-2])
        return bool(d >= self.params.features.robot.still_speed)

    def _onset_walked_back(self) -> int:
        """The robot's movement onset as the segmentation would place it, seen from this step."""
        return _walk_back(np.asarray(self._hand), self.t, self.params.features.robot)

    def _away(self) -> bool:
        away = self.params.features.robot.away_threshold
        return bool(np.linalg.norm(self._hand[-1] - self._hand[0]) > away)


class _HoldThenDelay(Diversion):
    """Shared by RBF-1 and RBF-6: hold the pose before a trigger for D steps, then delay by D."""

    def reset(self) -> None:
        super().reset()
        self.trigger: int | None = None
        self.robot_event: int | None = None
        self.delay: int | None = None
        self.pre = 0

    @abc.abstractmethod
    def _detect_trigger(self) -> int | None:
        """The performer's event step (as the RBF defines it) when triggered now, else None."""

    @abc.abstractmethod
    def _human_event(self) -> int | None: ...

    def _command(self, q: np.ndarray) -> np.ndarray:
        if self.trigger is None:
            event = self._detect_trigger()
            if event is None:
                return q
            self.trigger, self.robot_event = self.t, event
            # Puppet steps already sent after the event moved it: they count as delay, because
            # the puppet's own event is placed where it resumes moving after the hold.
            self.pre = max(0, self.trigger - 1 - event)
            self.events.update(trigger_step=self.t, robot_event_step=event, pre_steps=self.pre)
        held = self.t - self.trigger  # steps held so far, this one excluded
        if self.delay is None:
            human = self._human_event()
            p = self.params
            if human is not None:
                # robot_event is set with the trigger, above.
                phi = cast(int, self.robot_event) - human
                wanted = self._hold_for(_round_half_up(self.r * abs(phi)), held)
                self.delay = max(wanted, held)
                self.events.update(
                    phi_nor_estimate_steps=phi, delay_wanted_steps=wanted, sized_from="episode",
                    sized_step=self.t,
                    delay_steps=self.delay, overshoot_steps=self.delay - wanted,
                )  # fmt: skip
            elif p.phi_prior_steps is not None:
                wanted = self._hold_for(_round_half_up(self.r * p.phi_prior_steps), held)
                if held >= wanted:
                    self.delay = held
                    self.events.update(
                        delay_wanted_steps=wanted, delay_steps=held, sized_from="prior",
                        sized_step=self.t,
                        overshoot_steps=held - wanted,
                    )  # fmt: skip
            elif held >= p.max_pending_steps:
                self.delay = held
                self.events.update(delay_steps=held, released="no human event seen, no prior")
        if self.delay is None or self.t < self.trigger + self.delay:
            return self._perf[self.trigger - 1]
        return self._perf[self.t - self._lag()]

    def _hold_for(self, shift: int, held: int) -> int:
        """The hold length D whose measured shift of the puppet's event is nearest ``shift``.

        The shift a hold produces is what the RBF's own measurement makes of it, and that
        depends on the speeds around the hold: moving steps already sent before the hold become
        part of the delayed movement (the puppet's event is where it resumes after the hold),
        and a held step is only "still" if its central-difference speed is. So the candidate
        holds are simulated: the puppet stream they would give (the stream so far with D copies
        of the held pose, then the performer steps seen since) is measured with the event
        definition (:meth:`_event_of`) against the performer's own stream. The nearest shift is
        taken, ties to the larger (a diversion rather than none). Once a step has been held, a
        hold is under way and only its length is chosen.
        """
        if shift <= 0 and held == 0:
            return 0
        h = np.asarray(self._hand)
        base = self._event_of(h)
        k = cast(int, self.trigger)  # a hold is sized only once triggered
        best: tuple[tuple[int, int], int, int] | None = None
        first = max(1, held)
        for d in ([0] if held == 0 else []) + list(range(first, first + shift + 4)):
            hyp = np.concatenate([h[:k], np.repeat(h[k - 1 : k], d, axis=0), h[k:]])
            event = self._event_of(hyp)
            if event is None or base is None:
                continue
            sim = event - base
            key = (abs(sim - shift), -sim)
            if best is None or key < best[0]:
                best = (key, d, sim)
        if best is None:  # the measurement cannot place the event yet: the shift is the hold
            return max(first, shift)
        self.events.update(shift_wanted_steps=shift, shift_expected_steps=best[2])
        return best[1]

    @abc.abstractmethod
    def _event_of(self, hand: np.ndarray) -> int | None:
        """The performer's event (as the RBF measures it) in a robot hand stream seen so far."""

    def _lag(self) -> int:
        """How far behind the performer the puppet replays once the hold is over."""
        return cast(int, self.delay)  # called only once the delay is sized


def hand_poses(hand: HandFn, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hand positions and orientations (n, 3) each of joint rows (n, 6).

    Vectorised where ``hand`` is (the kinematic model is), else called row by row.
    """
    q = np.asarray(joints, dtype=np.float64)
    pos: np.ndarray | None
    ori: np.ndarray | None
    try:
        pos, ori = (np.asarray(x, dtype=np.float64) for x in hand(q))
    except (ValueError, IndexError, TypeError):
        pos = ori = None
    if pos is not None and ori is not None and pos.shape == ori.shape == (len(q), 3):
        return pos, ori
    rows = [hand(row) for row in q]
    return np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows])


def robot_stream_arrays(
    joints: np.ndarray, human_hand: np.ndarray, hand: HandFn
) -> dict[str, np.ndarray]:
    """The arrays an RBF is computed from, for a robot joint stream with its forward kinematics."""
    q = np.asarray(joints, dtype=np.float64)
    pos, ori = hand_poses(hand, q)
    return {"human_hand": np.asarray(human_hand, dtype=np.float64), "joints": q,
            "robot_hand": pos, "robot_ori": ori}  # fmt: skip


def _walk_back(hand: np.ndarray, start: int, seg: SegmentationParams) -> int:
    """From ``start``, back over steps the segmentation would call moving (central-difference
    speed at least its still speed), as it places a reach onset."""
    speed = step_speed(hand) if len(hand) > 1 else np.zeros(1)
    rs = start
    while rs > 0 and speed[rs - 1] >= seg.still_speed:
        rs -= 1
    return rs


def _round_half_up(x: float) -> int:
    # Ties go up: with |φ_nor| of one step and r = 0.5, rounding down would send no diversion at
    # all, while one step is the smallest diversion the control grid can make.
    return int(math.floor(x + 0.5))


class DelayReach(_HoldThenDelay):
    rbf = "RBF-1"
    summary = "the puppet starts its reach later, by r_div times the delay it would have had"

    def reset(self) -> None:
        super().reset()
        self.caught_up_lag: int | None = None

    def _detect_trigger(self) -> int | None:
        far = np.linalg.norm(self._hand[-1] - self._hand[0]) >= self.params.robot_onset_distance
        return self._onset_walked_back() if far and self._moved() else None

    def _human_event(self) -> int | None:
        return self._human_reach_onset()

    def _event_of(self, hand: np.ndarray) -> int | None:
        # The reach onset as the segmentation places it, walking back over moving steps from
        # the newest step (at the trigger the excursion the segmentation needs is not there yet).
        return _walk_back(hand, len(hand) - 1, self.params.features.robot)

    def _human_reach_onset(self) -> int | None:
        """The human reach onset (step index), as soon as the hand has left rest.

        The offline segmentation needs the hold to have begun before it places the reach, which
        is many steps too late for a delay of 1-4 steps. Online the episode starts with the hand
        at rest, so rest is the median of the first three positions (robust to one MediaPipe
        outlier); the reach is seen once the smoothed hand (the segmentation's own smoothing) is
        ``human_onset_distance`` from rest, and its onset is found by walking back over moving
        steps with the segmentation's still speed, as the offline segmentation does.
        """
        if len(self._human) < 3:
            return None
        h = np.asarray(self._human)
        seg = self.params.features.human
        rest = np.median(h[:3], axis=0)
        p = smooth(h, seg.smooth_method, seg.smooth_window)
        far = np.flatnonzero(np.linalg.norm(p - rest, axis=1) >= self.params.human_onset_distance)
        if far.size == 0:
            return None
        speed = step_speed(p)
        rs = int(far[0])
        while rs > 0 and speed[rs - 1] >= seg.still_speed:
            rs -= 1
        return rs + self._human_start

    def _lag(self) -> int:
        # Along RBF-1 only: once the delayed replay reaches the performer's hold, the puppet
        # catches up inside the hold (hold poses differ by millimetres), so the withdrawal is not
        # delayed too. If the performer has withdrawn already, the puppet replays the withdrawal
        # from the last hold pose, delayed as little as it can be.
        if self.caught_up_lag is not None:
            return self.caught_up_lag
        seg = self._robot_seg()
        delay = cast(int, self.delay)  # called only once the delay is sized
        # Only once the puppet has shown a hold of its own (min_hold_steps replayed hold steps),
        # or a short performer hold would vanish from the puppet's stream.
        shown = self.t - delay - (seg.hold_start if seg.hold_start is not None else self.t)
        if seg.hold_start is not None and shown >= self.params.features.robot.min_hold_steps:
            self.caught_up_lag = 0 if seg.hold_end is None else self.t - (seg.hold_end - 1)
            self.events.update(caught_up_step=self.t, withdraw_lag_steps=self.caught_up_lag)
            return self.caught_up_lag
        return delay


class DelayWithdraw(_HoldThenDelay):
    rbf = "RBF-6"
    summary = "the puppet starts its withdrawal later, by r_div times the delay it would have had"

    def _detect_trigger(self) -> int | None:
        # The robot hand carries no tracking noise, so the segmentation of the stream so far
        # ends its hold at the first step it moves: no lag, and nothing already sent has moved.
        if self.t < 2:
            return None
        return self._robot_seg().hold_end

    def _event_of(self, hand: np.ndarray) -> int | None:
        return segment(hand, self.params.features.robot).hold_end

    def _human_event(self) -> int | None:
        # The first hold end the segmentation of the human stream so far shows. Checked against
        # the offline hold end on the published WoZ streams: it agrees within a step in 60 of 96
        # episodes, a "left the hold by human_onset_distance" detector in only 44, at the same
        # median detection lag of 3 steps (tests/test_diversion.py).
        seg = self._human_seg()
        if seg is None or seg.hold_end is None:
            return None
        # The stream so far cannot know that a farther hold is still to come, so a pause on the
        # way out would look like the hold: only a hold end after which the hand is heading
        # back toward rest counts.
        dist = np.linalg.norm(seg.smoothed - seg.rest_pose, axis=1)
        if dist[-1] > dist[seg.hold_end - 1] - self.params.features.human.still_speed:
            return None
        return seg.hold_end + self._human_start


class SlowReach(Diversion):
    rbf = "RBF-2"
    summary = "the puppet replays the reach at 1 - r_div of its speed"
    default_direction = -1

    def __init__(self, hand: HandFn, params: DiversionParams | None = None) -> None:
        super().__init__(hand, params)
        if self.direction != -1:
            raise ValueError(
                "RBF-2 can only slow the reach online (a faster replay needs the future)"
            )
        self.rate = 1.0 - self.r
        if not self.rate > 0:
            raise ValueError("RBF-2 needs r_div < 1 (rate 1 - r_div must be positive)")

    def reset(self) -> None:
        super().reset()
        self.trigger: int | None = None
        self.s = 0.0  # the performer step the puppet replays now (fractional)
        self.plan: tuple[float, float, int, int] | None = None  # (s0, s_end, steps, from step)
        self.lag: int | None = None  # after catching up: None = live, else replay lag
        self.caught_up = False
        self._out_hand: list[np.ndarray] = []  # the puppet's hand, step by step

    def step(self, performer: np.ndarray, human_hand: np.ndarray | None = None) -> np.ndarray:
        out = super().step(performer, human_hand)
        self._out_hand.append(np.asarray(self.hand(out)[0], dtype=np.float64))
        return out

    def _interp(self, s: float) -> np.ndarray:
        i = int(math.floor(s))
        f = s - i
        j = min(i + 1, self.t)
        return (1.0 - f) * self._perf[i] + f * self._perf[j]

    def _command(self, q: np.ndarray) -> np.ndarray:
        if self.trigger is None:
            if not self._moved():
                return q
            self.trigger = self.t
            self.s = float(self.t - 1)
            self.events.update(trigger_step=self.t, rate=self.rate)
        if self.caught_up:
            return q if self.lag is None else self._perf[self.t - self.lag]
        seg = self._robot_seg()
        if self.plan is None and seg.reach_start is not None and seg.hold_start is not None:
            self._replan(seg)
        if self.plan is not None:
            s0, s_end, n, t0 = self.plan
            self.s = min(s_end, s0 + (s_end - s0) * (self.t - t0 + 1) / n)
        else:
            self.s += self.rate
        if seg.hold_start is not None and self.s >= seg.hold_start:
            self.caught_up = True
            self.events.update(caught_up_step=self.t)
            if seg.hold_end is None:
                return q
            self.lag = self.t - (seg.hold_end - 1)
            self.events.update(withdraw_lag_steps=self.lag)
            return self._perf[self.t - self.lag]
        return self._interp(self.s)

    def _replan(self, seg: Segmentation) -> None:
        """Once the performer's reach is complete, time the rest of the puppet's to hit r.

        The performer's reach speed v_nor is known now, and so is the puppet's stream so far.
        The RBF measures the mean speed over the reach *as the segmentation finds it*, and a
        uniformly slowed reach loses its slowest steps at either end under the still speed, which
        makes the measured speed too high. So the remaining path is replayed over the number of
        steps n whose simulated puppet stream (the stream so far, the rest of the path at a
        uniform rate over n steps, then the hold) the segmentation measures nearest to
        (1 − r) v_nor.
        """
        p = self.params.features
        # The caller replans only once both are known.
        reach_start, hold_start = cast(int, seg.reach_start), cast(int, seg.hold_start)
        v_nor = path_speed(
            seg.smoothed, reach_start, hold_start, p.step_period, p.robot.jitter_floor
        )
        target = (1.0 - self.r) * v_nor
        s0, s_end = self.s, float(hold_start)
        perf = np.asarray(self._perf)
        past = np.asarray(self._out_hand)
        hold = np.repeat(np.asarray(self._hand)[hold_start : hold_start + 1],
                         p.robot.min_hold_steps + 2, axis=0)  # fmt: skip
        best: tuple[float, int, float] | None = None
        longest = int(math.ceil(2.0 * max(s_end - s0, 0.0) / self.rate)) + 3
        counts = np.arange(1, longest + 1)
        # Every candidate's replay points, through the forward kinematics in one call.
        ss = np.concatenate([s0 + (s_end - s0) * np.arange(1, n + 1) / n for n in counts])
        i = np.floor(ss).astype(int)
        f = (ss - i)[:, None]
        qs = clamp_joints((1.0 - f) * perf[i] + f * perf[np.minimum(i + 1, self.t)])
        points = np.split(hand_poses(self.hand, qs)[0], np.cumsum(counts)[:-1])
        for n, path in zip(counts.tolist(), points, strict=True):
            hyp = np.concatenate([past, path, hold])
            sim = segment(hyp, p.robot)
            if sim.reach_start is None or sim.hold_start is None:
                continue
            if sim.hold_start <= sim.reach_start:
                continue
            v = path_speed(
                sim.smoothed, sim.reach_start, sim.hold_start, p.step_period, p.robot.jitter_floor
            )
            if best is None or abs(v - target) < best[0]:
                best = (abs(v - target), n, v)
        if best is None:
            return  # keep the uniform rate
        self.plan = (s0, s_end, best[1], self.t)
        self.events.update(replan_step=self.t, planned_steps=best[1],
                           expected_ratio=1.0 - best[2] / v_nor if v_nor > 0 else None)  # fmt: skip


class OffsetPosition(Diversion):
    rbf = "RBF-3"
    summary = "the puppet holds its fist 1 + r_div times as far from the human's"

    def reset(self) -> None:
        super().reset()
        self.offset = np.zeros(6)
        self.offset_steps = 0
        self.unsolved_steps = 0

    def _base(self, pos: np.ndarray) -> np.ndarray:
        """A hand position in the frame RBF-3 compares it in (home = step 0)."""
        track = np.stack([self._hand[0], pos])
        ori = np.stack([self._ori[0], self._ori[0]])
        based: np.ndarray = robot_hand_in_base_frame(track, ori, self.params.features.anchor, 0)[1]
        return based

    def _human_reference(self) -> np.ndarray:
        """Where the human fist is offered: RBF-3 compares the robot's hold position with the
        mean of the human's hold, so once the stream so far shows a human hold, that mean;
        before it, the current position."""
        seg = self._human_seg()
        if seg is not None and seg.has_hold:
            mean: np.ndarray = np.asarray(self._human)[seg.hold_steps()].mean(axis=0)
            return mean
        return self._human[-1]

    def _distance(self, q: np.ndarray, human: np.ndarray) -> float:
        return float(np.linalg.norm(self._base(self.hand(q)[0]) - human))

    def _command(self, q: np.ndarray) -> np.ndarray:
        if not (self._away() and self._human_seen):
            self.offset = np.zeros(6)
            return q
        human = self._human_reference()
        p = self.params
        d_nor = float(np.linalg.norm(self._base(self._hand[-1]) - human))
        target = d_nor * (1.0 + self.direction * self.r)
        idx = list(p.offset_joints)
        delta = np.zeros(6)
        d = d_nor
        for _ in range(p.ik_iterations):
            if abs(d - target) < p.ik_tolerance:
                break
            grad = np.zeros(len(idx))
            for k, j in enumerate(idx):
                e = np.zeros(6)
                e[j] = p.ik_epsilon
                grad[k] = (self._distance(clamp_joints(q + delta + e), human) - d) / p.ik_epsilon
            norm2 = float(grad @ grad)
            if norm2 < 1e-12:
                break
            delta[idx] += grad * (target - d) / norm2
            delta = clamp_joints(q + delta) - q
            d = self._distance(q + delta, human)
        if abs(d - target) >= p.ik_tolerance * 10:
            self.unsolved_steps += 1
        self.offset = delta
        self.offset_steps += 1
        self.events.update(offset_steps=self.offset_steps, unsolved_steps=self.unsolved_steps)
        return q + delta


class ScaleTorso(Diversion):
    rbf = "RBF-4"
    summary = "the puppet's hip motion is scaled by 1 - r_div"
    default_direction = -1

    def _command(self, q: np.ndarray) -> np.ndarray:
        k = 1.0 + self.direction * self.r
        h0 = self._perf[0][HIPROLL]
        out = q.copy()
        out[HIPROLL] = h0 + k * (q[HIPROLL] - h0)
        self.events.update(scale=k, hip_reference=float(h0))
        return out


class RotateWrist(Diversion):
    rbf = "RBF-5"
    summary = "the puppet's wrist rotation while away from home grows by r_div of its size"

    def _command(self, q: np.ndarray) -> np.ndarray:
        if not self._away():
            return q
        out = q.copy()
        out[RWRISTYAW] = q[RWRISTYAW] + self.direction * self.r * abs(q[RWRISTYAW])
        return out


DIVERSIONS: dict[str, type[Diversion]] = {
    c.rbf: c
    for c in (DelayReach, SlowReach, OffsetPosition, ScaleTorso, RotateWrist, DelayWithdraw)
}


def make_diversion(rbf: str, hand: HandFn, params: DiversionParams | None = None) -> Diversion:
    """The transform for ``rbf`` ("RBF-1" … "RBF-6")."""
    try:
        cls = DIVERSIONS[rbf]
    except KeyError:
        raise ValueError(f"no diversion for {rbf!r}; known: {sorted(DIVERSIONS)}") from None
    return cls(hand, params)


def pending_at_trigger(
    rbf: str,
    performer: np.ndarray,
    human_hand: np.ndarray | None,
    hand: HandFn,
    params: DiversionParams | None = None,
) -> bool | None:
    """Whether RBF-1/RBF-6's transform would wait for the human on this recorded stream.

    Replays the transform with no prior up to the performer's event: True when that event came
    before the human's could be seen, False when the delay could be sized at once, None when the
    performer's event never came.
    """
    p = replace(params or DiversionParams(), phi_prior_steps=None,
                max_pending_steps=len(performer) + 1)  # fmt: skip
    div = make_diversion(rbf, hand, p)
    if not isinstance(div, _HoldThenDelay):
        raise ValueError(f"{rbf} does not wait for the human")
    perf = np.asarray(performer, dtype=np.float64)
    for t in range(len(perf)):
        div.step(perf[t], None if human_hand is None else human_hand[t])
        if div.trigger is not None:
            return div.delay is None
    return None


def reference_phi(
    rbf: str,
    performer: np.ndarray,
    human_hand: np.ndarray,
    hand: HandFn,
    params: DiversionParams | None = None,
) -> tuple[bool | None, float | None]:
    """One normal-mode episode's entry for :func:`phi_prior_steps`: (pending, φ_nor in steps).

    φ_nor is the RBF as the analyses compute it, on the performer clamped into the joint limits
    (what normal mode commands) with its hand from ``hand``.
    """
    from app.domain.features import compute_features  # the features import the task registry

    p = params or DiversionParams()
    q = clamp_joints(np.asarray(performer, dtype=np.float64))
    arrays = robot_stream_arrays(q, human_hand, hand)
    value = compute_features("fistbump", arrays, [rbf], p.features)[rbf].value
    phi = None if value is None else round(value / p.features.step_period, 6)
    return pending_at_trigger(rbf, q, human_hand, hand, p), phi


def phi_prior_steps(reference: Iterable[tuple[bool | None, float | None]]) -> float | None:
    """``DiversionParams.phi_prior_steps`` from the study's earlier normal-mode episodes.

    ``reference`` holds, per episode, :func:`pending_at_trigger` and the RBF's value φ_nor in
    steps. The prior is only consulted while the transform waits for the human, so it is the
    expected |φ_nor| *given* that state: the median |φ_nor| over the reference episodes in which
    the transform would have waited (a median because a few recordings have a human event
    seconds late). None when there is no such episode.
    """
    waited = [abs(float(phi)) for pending, phi in reference if pending and phi is not None]
    return float(np.median(waited)) if waited else None


def divert_episode(
    rbf: str,
    performer: np.ndarray,
    human_hand: np.ndarray | None,
    hand: HandFn,
    params: DiversionParams | None = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Run a transform over a whole recorded stream, step by step: (T, 6) targets and info."""
    div = make_diversion(rbf, hand, params)
    perf = np.asarray(performer, dtype=np.float64)
    out = np.stack(
        [div.step(perf[t], None if human_hand is None else human_hand[t]) for t in range(len(perf))]
    )
    return out, div.info()
