"""Control modes: what the puppet is commanded to do at each step.

* ``wizard_of_oz`` / ``normal`` (and ``normal:RBF-k``): the puppet command is the performer's
  measured joints (FRAMEWORK.md: the puppet replays the performer).
* ``diversion:RBF-k``: the performer stream changed along RBF-k only, by
  :mod:`app.domain.diversion` sized from the study's r_div; the hand pose it needs comes from
  the controller's forward kinematics.
* ``bc:MODEL_ID``: the behavioural-cloning policy's μ for the state built from the last w poses.
  Until w poses have arrived the puppet holds the rest pose: a state padded with copies of the
  first pose is a state the person never showed, and the robot should not act on it. A model
  whose metadata asks for a run-time reach time-scale (a refined model, app.bc.refine) has its
  μ played back through :class:`app.bc.refine.ReachTimeScale` here, so a live run and a
  screening (the same loop) execute the same commands.

A mode returns None when it cannot produce a command this step (no pose for a pose-driven mode,
no performer for a performer-driven one); the loop then holds the puppet where it is, so a mode
never acts on stale numbers.
"""

from __future__ import annotations

import abc
import re
from collections.abc import Callable
from typing import Any

import numpy as np

from app.domain.diversion import Diversion, DiversionParams, make_diversion
from app.domain.robots import pepper as kin

_MODE = re.compile(r"^(wizard_of_oz|normal(:RBF-\d+)?|diversion:RBF-\d+|bc:\d+)$")


class Mode(abc.ABC):
    name: str = ""
    needs_pose: bool = False
    needs_performer: bool = False

    def reset(self) -> None:  # noqa: B027 - stateless modes need nothing
        """Forget everything from the last episode."""

    @abc.abstractmethod
    def command(
        self,
        observation: np.ndarray | None,
        human_hand: np.ndarray | None,
        performer: np.ndarray | None,
    ) -> np.ndarray | None:
        """Joint targets for this step, or None to hold."""

    def info(self) -> dict[str, Any]:
        return {"mode": self.name}


class FollowMode(Mode):
    needs_performer = True

    def __init__(self, name: str = "wizard_of_oz") -> None:
        self.name = name

    def command(
        self,
        observation: np.ndarray | None,
        human_hand: np.ndarray | None,
        performer: np.ndarray | None,
    ) -> np.ndarray | None:
        return None if performer is None else np.asarray(performer, dtype=np.float64)


def kinematic_hand(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return kin.hand_pose(q)


class DiversionMode(Mode):
    needs_performer = True

    def __init__(self, rbf: str, params: DiversionParams | None = None) -> None:
        self.name = f"diversion:{rbf}"
        self.diversion: Diversion = make_diversion(rbf, kinematic_hand, params)
        # Transforms that compare with the human hand need a pose; the others do not.
        self.uses_human = rbf in ("RBF-1", "RBF-3", "RBF-6")

    def reset(self) -> None:
        self.diversion.reset()

    def command(
        self,
        observation: np.ndarray | None,
        human_hand: np.ndarray | None,
        performer: np.ndarray | None,
    ) -> np.ndarray | None:
        if performer is None:
            return None
        return self.diversion.step(performer, human_hand)

    def info(self) -> dict[str, Any]:
        return {"mode": self.name, "diversion": self.diversion.info()}


class PolicyMode(Mode):
    needs_pose = True

    def __init__(self, policy: Any, model_id: int | None = None, rest: np.ndarray | None = None):
        self.name = f"bc:{model_id}" if model_id is not None else "bc"
        self.policy = policy
        self.rest = kin.HOME_POSE.copy() if rest is None else np.asarray(rest, float)
        self.window = policy.state_window()
        # Here, not at the top: app.bc imports torch, which a controller without a BC mode
        # never needs (a PolicyMode exists only once a model, and so torch, is loaded).
        from app.bc.refine import ReachTimeScale, reach_time_scale, run_time_period

        meta = getattr(policy, "metadata", None)
        scale = reach_time_scale(meta)
        self.time_scale: Any = (
            None if scale is None else ReachTimeScale(scale, self.rest, run_time_period(meta))
        )
        self.reset()

    def reset(self) -> None:
        self.window.reset()
        self.poses = 0
        if self.time_scale is not None:
            self.time_scale.reset()

    def command(
        self,
        observation: np.ndarray | None,
        human_hand: np.ndarray | None,
        performer: np.ndarray | None,
    ) -> np.ndarray | None:
        if observation is None:
            return None
        state = self.window.push(observation)
        self.poses += 1
        # The state window pads the first w-1 steps exactly as training did (repeat_first or
        # zeros), so the policy acts from the first pose, as in the published BC runs (robot
        # reach onset at step 0); holding rest until the window fills would play a trajectory
        # the policy never learnt and that e_imit does not score. Only "drop" has no state yet.
        if state is None:
            return self.rest.copy()
        mu = np.asarray(self.policy.act(state), dtype=np.float64)
        return mu if self.time_scale is None else self.time_scale.step(mu)

    def info(self) -> dict[str, Any]:
        out: dict[str, Any] = {"mode": self.name, "window": self.window.window, "poses": self.poses}
        if self.time_scale is not None:
            out["reach_time_scale"] = self.time_scale.scale
        return out


def validate_mode(spec: str) -> str:
    if not _MODE.match(spec):
        raise ValueError(
            f"unknown mode {spec!r}: wizard_of_oz, normal, normal:RBF-k, diversion:RBF-k or "
            "bc:MODEL_ID"
        )
    return spec


def make_mode(
    spec: str,
    r_div: float = 0.5,
    policy_loader: Callable[[int], Any] | None = None,
    diversion_params: DiversionParams | None = None,
) -> Mode:
    """The mode named by ``spec``; ``policy_loader(model_id)`` loads BC models."""
    validate_mode(spec)
    kind, _, arg = spec.partition(":")
    if kind in ("wizard_of_oz", "normal"):
        return FollowMode(spec)
    if kind == "diversion":
        params = diversion_params or DiversionParams(r_div=r_div)
        return DiversionMode(arg, params)
    if policy_loader is None:
        raise ValueError("a bc mode needs a policy loader")
    return PolicyMode(policy_loader(int(arg)), int(arg))
