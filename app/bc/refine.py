"""Run-time refinement of a BC policy: a time-scaling of its reach phase (issue #16, item 3c).

A time-scaled model is the same weights with ``metadata["run_time"] = {"reach_time_scale": s,
"step_period": dt}`` (0 < s ≤ 1). The live BC mode (:class:`app.controller.modes.PolicyMode`),
and so screening, which runs the same loop, passes the policy's mean μ_t through
:class:`ReachTimeScale`:

* the policy's outputs are kept as a timeline (the rest pose, then μ_0 … μ_t) and the robot is
  commanded the timeline at a *playback time* τ ≤ t (linear interpolation between steps);
* during the episode's first reach — the first run of timeline steps that each take the hand
  (forward kinematics) ``OUTWARD_M`` farther from rest — τ advances by s per control step *and*
  the joints move at most s times their speed limit per step. Both are needed: where μ moves
  slower than the arm can, the playback sets the speed; where μ jumps (its first output is
  often well into the reach, because the person began before the recording), the arm's speed
  limit sets it, and only a scaled limit slows that part. So the executed reach takes about 1/s
  as many steps and its speed (RBF-2) drops by about s. The reach lasts until the commanded arm
  has caught up with the timeline's reach. Later outward moves run at normal speed: slowing
  them would stretch the hold and delay the withdraw;
* elsewhere τ advances by 1/s per step until it has caught up with t (then by 1): the steps the
  slowed reach cost are won back right after it, in the hold, where μ barely moves; and as soon
  as the played-back hand is within ``CATCH_UP_M`` of the hand the policy commands now, τ jumps
  to t. A hold shorter than the lag leaves some of the fast-forward to the withdraw.

With s = 1 every command is μ_t itself (τ = t at every step): the unrefined policy. Time-scaling
can only slow a reach, so it moves a reach velocity down toward a slower target and never up.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from app.domain.robots import pepper as kin
from app.domain.segmentation import ROBOT_HAND_PARAMS

RUN_TIME = "run_time"
REACH_TIME_SCALE = "reach_time_scale"
STEP_PERIOD = "step_period"
# Hand within 1 cm of where the policy commands it now: the played-back arm has arrived, so the
# lag can be dropped without a visible jump (1 cm is below the RBF-3 errors of the frame, which
# are several cm: app.domain.tasks.fistbump).
CATCH_UP_M = 0.01
# A timeline step that takes the hand less than 1 cm farther from rest is not reaching: the
# robot hand's ``still_speed`` of the segmentation (app.domain.segmentation ROBOT_HAND_PARAMS,
# radial), below which the RBFs call a step still. A smaller threshold takes μ's jitter in the
# hold for reaching and slows the hold as well.
OUTWARD_M = 0.01
# The robot hand is out of its rest zone beyond the segmentation's away threshold.
AWAY_M = float(ROBOT_HAND_PARAMS.away_threshold)


def reach_time_scale(metadata: Mapping[str, Any] | None) -> float | None:
    """The run-time reach time-scale a model's metadata asks for (None: none, run as trained)."""
    rt = (metadata or {}).get(RUN_TIME) or {}
    s = rt.get(REACH_TIME_SCALE)
    if s is None:
        return None
    s = float(s)
    if not 0.0 < s <= 1.0:
        raise ValueError(f"reach_time_scale must be in (0, 1], got {s}")
    return s


def run_time_period(metadata: Mapping[str, Any] | None) -> float:
    """The control period a time-scaled model was calibrated at (the fist-bump task's for a
    model stored without one)."""
    rt = (metadata or {}).get(RUN_TIME) or {}
    if rt.get(STEP_PERIOD) is not None:
        return float(rt[STEP_PERIOD])
    from app.domain.tasks import FISTBUMP

    return float(FISTBUMP.step_period)


class ReachTimeScale:
    """Plays a policy's commands back with its reach slowed by ``scale`` (module docstring)."""

    def __init__(
        self, scale: float, rest: np.ndarray | None = None, period_s: float | None = None
    ) -> None:
        if not 0.0 < scale <= 1.0:
            raise ValueError(f"reach_time_scale must be in (0, 1], got {scale}")
        self.scale = float(scale)
        self.rest = (kin.HOME_POSE if rest is None else np.asarray(rest, dtype=np.float64)).copy()
        self.home = kin.hand_pose(self.rest)[0]
        period = run_time_period(None) if period_s is None else float(period_s)
        # The arm's per-step joint limit during the slowed reach: s times the live loop's.
        self.reach_limit = self.scale * kin.SPEED * period
        self.reset()

    def reset(self) -> None:
        # The timeline starts at the rest pose, where the robot is when the episode starts: the
        # policy's first μ is often well into the reach already (the person began before the
        # recording), and the move from rest to it is part of the reach.
        self._q: list[np.ndarray] = [self.rest.copy()]
        self._d: list[float] = [0.0]
        self.tau = 0.0
        self.reached = False  # the episode's reach has started
        self.reach_over = False  # ... and ended: nothing is slowed any more
        self._last = self.rest.copy()  # the previous command

    def _at(self, tau: float) -> np.ndarray:
        i = int(tau)
        f = tau - i
        if i + 1 >= len(self._q) or f == 0.0:
            return self._q[i].copy()
        return (1.0 - f) * self._q[i] + f * self._q[i + 1]

    def step(self, mu: np.ndarray) -> np.ndarray:
        """The command for this step, given the policy's μ_t."""
        q = np.asarray(mu, dtype=np.float64)
        hand = kin.hand_pose(q)[0]
        self._q.append(q)
        self._d.append(float(np.linalg.norm(hand - self.home)))
        now = len(self._q) - 1
        i = min(int(self.tau), now - 1)
        outward = not self.reach_over and self._d[i + 1] > self._d[i] + OUTWARD_M
        self.reached |= outward
        self.tau = min(float(now), self.tau + (self.scale if outward else 1.0 / self.scale))
        cmd = self._at(self.tau)
        if self.reached and not self.reach_over:
            if self.scale < 1.0:
                # The arm still catching up with the timeline's reach is reaching too.
                target = cmd
                cmd = np.clip(target, self._last - self.reach_limit, self._last + self.reach_limit)
                gap = float(np.linalg.norm(kin.hand_pose(cmd)[0] - kin.hand_pose(target)[0]))
            else:
                gap = 0.0
            # The reach is over once the arm is out (beyond the away threshold the RBFs segment
            # the robot hand with), no longer going outward and caught up: a wiggle of μ near
            # rest before the real reach does not end it.
            away = float(np.linalg.norm(kin.hand_pose(cmd)[0] - self.home)) > AWAY_M
            if away and not outward and gap < CATCH_UP_M:
                self.reach_over = True
        if (
            self.reach_over
            and self.tau < now
            and np.linalg.norm(kin.hand_pose(cmd)[0] - hand) < CATCH_UP_M
        ):
            self.tau = float(now)
            cmd = q.copy()
        self._last = cmd
        return cmd


def apply_reach_time_scale(
    mus: np.ndarray, scale: float, rest: np.ndarray | None = None, period_s: float | None = None
) -> np.ndarray:
    """(T, joints) μ of one episode's consecutive states → the commands a time-scaled model
    sends for them."""
    ts = ReachTimeScale(scale, rest, period_s)
    return np.asarray([ts.step(m) for m in np.asarray(mus, dtype=np.float64)])


class ExecutedPolicy:
    """A policy as the robot executes it, for the imitation error: with a run-time reach
    time-scale, ``act_batch`` takes its states as ONE episode's consecutive states (as
    :func:`app.bc.evaluate.episode_imitation_error` passes them) and returns the commands the
    live mode would send for them, not μ alone.

    Without a run-time parameter it is the policy itself (``executed`` returns it unchanged).
    """

    def __init__(self, policy: Any, scale: float) -> None:
        self.policy = policy
        self.scale = scale

    @property
    def metadata(self) -> dict[str, Any]:
        return dict(self.policy.metadata)

    @property
    def config(self) -> Any:
        return self.policy.config

    @property
    def window(self) -> int:
        return int(self.policy.window)

    @property
    def pad(self) -> str:
        return str(self.policy.pad)

    def state_window(self) -> Any:
        return self.policy.state_window()

    def act(self, state: Any) -> np.ndarray:
        return np.asarray(self.policy.act(state))

    def act_batch(self, states: Any) -> tuple[np.ndarray, np.ndarray]:
        mu, sd = self.policy.act_batch(states)
        period = run_time_period(self.policy.metadata)
        return apply_reach_time_scale(mu, self.scale, period_s=period), sd


def executed(policy: Any) -> Any:
    """``policy`` wrapped so that its imitation error is that of the commands it executes."""
    s = reach_time_scale(getattr(policy, "metadata", None))
    return policy if s is None or s == 1.0 else ExecutedPolicy(policy, s)
