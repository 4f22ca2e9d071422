"""The behavioural-cloning policy: a Gaussian MLP from the stacked pose window to joint targets.

FRAMEWORK.md "Evaluation study": an MLP maps the state s_t (w = 10 stacked poses, 60 numbers) to
a Gaussian over the action a_t (a mean μ and a standard deviation σ per joint); the robot
executes μ. Choices the paper leaves open, all parameters of :class:`PolicyConfig`:

* **Hidden layers.** The paper does not state the sizes. The default 3 × 256 ReLU is the recipe
  measured in notes/dependencies.md ("60→3×256 Gaussian MLP").
* **Joint limits.** μ is kept inside the task's joint limits (``task.joints``, taken from its
  robot model: Pepper's URDF for fist-bump; :meth:`PolicyConfig.for_task`) by a scaled tanh,
  μ = c + h·tanh(u) with c, h the centre and half-range of each joint's interval. It is smooth,
  so the NLL gradient flows everywhere, and a command can never leave the robot's range.
  Recorded joints can sit slightly outside the limits (DATA-FORMAT.md §3: RShoulderRoll up to
  0.04 > −0.0087, RElbowRoll up to 1.60 > 1.562); for those labels the mean saturates at the
  limit, which is the closest command the robot could execute. ``squash_means=False`` gives an
  unconstrained linear mean.
* **log σ range.** log σ = lo + (hi − lo)·(tanh(v) + 1)/2, a smooth clamp to [lo, hi] =
  [−5, 2] by default: σ ≥ e⁻⁵ ≈ 0.0067 rad (0.4°) stops the likelihood from diverging on the long
  runs of identical joint rows at rest (DATA-FORMAT.md §6), and σ ≤ e² ≈ 7.4 rad is wider than
  any joint's whole range, so the upper bound never binds on sensible data.
* **Input normalisation.** States are standardised with the mean and standard deviation of the
  training states; a feature whose std is below ``min_std`` is only centred (divided by 1) so a
  constant training feature cannot blow up at run time. The statistics are saved with the model.

Weights are held *stacked*: every layer is a (K, in, out) tensor and a bias (K, 1, out), so K
models (datasets × seeds) train as one with batched matmul (see app.bc.train). A saved or served
model is the K = 1 case. One file holds a model: ``torch.save`` of a dict with the tensors and a
JSON-able metadata dict; it is loaded with ``weights_only=True``, so loading cannot run code.
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from app.domain.tasks import FISTBUMP, Task


def task_joint_limits(task: Task) -> tuple[tuple[float, float], ...]:
    """(lower, upper) radians per action joint, from the task's robot (``task.joints``)."""
    return tuple((j.lower, j.upper) for j in task.joints)


# The built-in task's layout; a policy for another task is made with PolicyConfig.for_task.
JOINT_NAMES: tuple[str, ...] = FISTBUMP.joint_names
PEPPER_JOINT_LIMITS: tuple[tuple[float, float], ...] = task_joint_limits(FISTBUMP)
FILE_FORMAT = "pofw-bc-policy/1"


@dataclass(frozen=True)
class PolicyConfig:
    obs_dim: int = FISTBUMP.state_dim
    act_dim: int = FISTBUMP.action_dim
    hidden: tuple[int, ...] = (256, 256, 256)
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    squash_means: bool = True
    joint_limits: tuple[tuple[float, float], ...] = PEPPER_JOINT_LIMITS
    joint_names: tuple[str, ...] = JOINT_NAMES
    min_std: float = 1e-6

    @classmethod
    def for_task(cls, task: Task, **overrides: Any) -> PolicyConfig:
        """The policy layout of ``task``: its state and action sizes, joints and limits."""
        layout: dict[str, Any] = {
            "obs_dim": task.state_dim,
            "act_dim": task.action_dim,
            "joint_limits": task_joint_limits(task),
            "joint_names": task.joint_names,
        }
        return cls(**(layout | overrides))

    def __post_init__(self) -> None:
        if len(self.joint_limits) != self.act_dim or len(self.joint_names) != self.act_dim:
            raise ValueError("joint_limits and joint_names need one entry per action dimension")
        if any(lo >= hi for lo, hi in self.joint_limits):
            raise ValueError("each joint limit must be (low, high) with low < high")
        if not self.log_std_min < self.log_std_max:
            raise ValueError("log_std_min must be below log_std_max")
        if not self.hidden or any(h <= 0 for h in self.hidden):
            raise ValueError("hidden must list at least one positive layer width")

    @property
    def layer_sizes(self) -> list[int]:
        return [self.obs_dim, *self.hidden, 2 * self.act_dim]

    @property
    def n_params(self) -> int:
        sizes = self.layer_sizes
        return sum(i * o + o for i, o in zip(sizes[:-1], sizes[1:], strict=True))

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        d["joint_limits"] = [list(x) for x in self.joint_limits]
        d["joint_names"] = list(self.joint_names)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> PolicyConfig:
        d = dict(d)
        d["hidden"] = tuple(d["hidden"])
        d["joint_limits"] = tuple(tuple(x) for x in d["joint_limits"])
        d["joint_names"] = tuple(d["joint_names"])
        return cls(**d)


@dataclass(frozen=True)
class HeadConstants:
    """Per-joint constants of the output heads, as (act_dim,) tensors of the model's dtype."""

    centre: torch.Tensor
    half_range: torch.Tensor
    log_std_lo: float
    log_std_half: float  # (hi - lo) / 2
    squash: bool

    @classmethod
    def of(cls, config: PolicyConfig, dtype: torch.dtype = torch.float32) -> HeadConstants:
        lim = torch.tensor(config.joint_limits, dtype=dtype)
        return cls(
            centre=(lim[:, 0] + lim[:, 1]) / 2,
            half_range=(lim[:, 1] - lim[:, 0]) / 2,
            log_std_lo=config.log_std_min,
            log_std_half=(config.log_std_max - config.log_std_min) / 2,
            squash=config.squash_means,
        )


def heads(out: torch.Tensor, hc: HeadConstants) -> tuple[torch.Tensor, torch.Tensor]:
    """Split the last layer's output (..., 2·act_dim) into the mean μ and log σ."""
    n = out.shape[-1] // 2
    u, v = out[..., :n], out[..., n:]
    mu = hc.centre + hc.half_range * torch.tanh(u) if hc.squash else u
    log_std = hc.log_std_lo + hc.log_std_half * (torch.tanh(v) + 1.0)
    return mu, log_std


def init_layers(
    seed: int, sizes: Sequence[int], dtype: torch.dtype = torch.float32
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Initial (W (in, out), b (out,)) per layer for one model, drawn from ``seed`` alone.

    The distribution is torch.nn.Linear's default (U(−1/√in, 1/√in) for weights and biases), drawn
    from a private generator, so a model's start depends only on its seed and the stacked and the
    reference trainer start from the same weights.
    """
    g = torch.Generator().manual_seed(int(seed))
    layers = []
    for n_in, n_out in zip(sizes[:-1], sizes[1:], strict=True):
        bound = 1.0 / math.sqrt(n_in)
        w = (torch.rand(n_in, n_out, generator=g, dtype=dtype) * 2 - 1) * bound
        b = (torch.rand(n_out, generator=g, dtype=dtype) * 2 - 1) * bound
        layers.append((w, b))
    return layers


class StackedGaussianMLP:
    """K Gaussian MLPs held in one set of stacked tensors (the K = 1 case is one model).

    ``flat`` (K, P) holds every parameter of model k in row k; ``weights[l]`` (K, in, out) and
    ``biases[l]`` (K, 1, out) are views of it, so one optimizer call updates all models and row k
    is model k's whole parameter vector. ``obs_mean`` / ``obs_std`` are (K, obs_dim).
    """

    def __init__(
        self,
        config: PolicyConfig,
        flat: torch.Tensor,
        obs_mean: torch.Tensor,
        obs_std: torch.Tensor,
    ) -> None:
        self.config = config
        sizes = config.layer_sizes
        self.shapes = list(zip(sizes[:-1], sizes[1:], strict=True))
        n_params = config.n_params
        if not flat.is_floating_point():
            raise ValueError("parameters must be a floating-point tensor")
        flat = flat.reshape(-1, n_params)
        self.k = flat.shape[0]
        self.dtype = flat.dtype
        self.flat = flat.clone().contiguous()
        self.weights, self.biases = self.views(self.flat)
        self.obs_mean = obs_mean.to(self.dtype).reshape(self.k, config.obs_dim).clone()
        self.obs_std = obs_std.to(self.dtype).reshape(self.k, config.obs_dim).clone()
        self.hc = HeadConstants.of(config, self.dtype)

    @classmethod
    def from_layers(
        cls,
        config: PolicyConfig,
        layers_per_model: Sequence[list[tuple[torch.Tensor, torch.Tensor]]],
        obs_mean: torch.Tensor,
        obs_std: torch.Tensor,
    ) -> StackedGaussianMLP:
        """Stack per-model (W (in, out), b (out,)) lists into one K-model set of tensors."""
        rows = []
        for layers in layers_per_model:
            if len(layers) != len(config.layer_sizes) - 1:
                raise ValueError("every model needs one (W, b) per layer")
            rows.append(torch.cat([t.reshape(-1) for wb in layers for t in wb]))
        return cls(config, torch.stack(rows), obs_mean, obs_std)

    def views(self, flat: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """(K, in, out) weight and (K, 1, out) bias views of a (K, P) buffer laid out as flat."""
        ws, bs, off = [], [], 0
        for n_in, n_out in self.shapes:
            ws.append(flat[:, off : off + n_in * n_out].view(self.k, n_in, n_out))
            off += n_in * n_out
            bs.append(flat[:, off : off + n_out].view(self.k, 1, n_out))
            off += n_out
        return ws, bs

    def normalise(self, states: torch.Tensor) -> torch.Tensor:
        """(K, B, obs_dim) raw states → standardised with each model's own statistics."""
        return (states - self.obs_mean[:, None, :]) / self.obs_std[:, None, :]

    def forward_normalised(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """μ and log σ, each (K, B, act_dim), for standardised inputs x (K, B, obs_dim)."""
        h = x
        last = len(self.weights) - 1
        for li, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(b, h, w)
            if li < last:
                h = torch.relu(h)
        return heads(h, self.hc)

    def forward(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.forward_normalised(self.normalise(states))

    def select(self, m: int) -> StackedGaussianMLP:
        """A K = 1 copy of model m."""
        return StackedGaussianMLP(
            self.config, self.flat[m : m + 1], self.obs_mean[m : m + 1], self.obs_std[m : m + 1]
        )


def normalisation_stats(
    states: torch.Tensor, min_std: float, dtype: torch.dtype = torch.float32
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-feature mean and std (population, ddof 0) of training states (N, obs_dim)."""
    x = states.to(torch.float64)
    mean = x.mean(0)
    std = x.std(0, unbiased=False)
    std = torch.where(std < min_std, torch.ones_like(std), std)
    return mean.to(dtype), std.to(dtype)


class StateWindow:
    """Builds the run-time state s_t from a stream of poses with the training padding rule.

    ``push(pose)`` returns the stacked window [P_{t-w+1} … P_t] (oldest first) as a flat array,
    or None while ``pad == "drop"`` and fewer than w poses have arrived.
    """

    def __init__(self, window: int, pad: str, pose_dim: int = 6) -> None:
        if pad not in ("repeat_first", "zeros", "drop"):
            raise ValueError(f"unknown pad rule {pad!r}")
        self.window, self.pad, self.pose_dim = window, pad, pose_dim
        self._rows: deque[np.ndarray] = deque(maxlen=window)

    def reset(self) -> None:
        self._rows.clear()

    def push(self, pose: Sequence[float] | np.ndarray) -> np.ndarray | None:
        row = np.asarray(pose, dtype=np.float64).reshape(self.pose_dim)
        self._rows.append(row)
        missing = self.window - len(self._rows)
        if missing == 0:
            return np.concatenate(list(self._rows))
        if self.pad == "drop":
            return None
        fill = self._rows[0] if self.pad == "repeat_first" else np.zeros_like(row)
        return np.concatenate([fill] * missing + list(self._rows))


@dataclass
class LoadedPolicy:
    """A single trained model, ready to serve (``act``) or to evaluate (``act_batch``)."""

    model: StackedGaussianMLP
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.model.k != 1:
            raise ValueError("a LoadedPolicy holds exactly one model")
        # 2-D copies for the batch-1 path: plain addmm avoids bmm's batching overhead.
        self._w = [w[0].contiguous() for w in self.model.weights]
        self._b = [b[0, 0].contiguous() for b in self.model.biases]
        self._mean = self.model.obs_mean[0].contiguous()
        self._inv_std = (1.0 / self.model.obs_std[0]).contiguous()
        lim = np.asarray(self.config.joint_limits, dtype=np.float64)
        self._lo, self._hi = lim[:, 0], lim[:, 1]

    def _to_radians(self, mu: torch.Tensor) -> np.ndarray:
        out = mu.numpy().astype(np.float64)
        # A saturated tanh gives the float32 limit, which can lie 1e-8 rad beyond the exact one.
        return np.clip(out, self._lo, self._hi) if self.config.squash_means else out

    @property
    def config(self) -> PolicyConfig:
        return self.model.config

    @property
    def window(self) -> int:
        return int(self.metadata.get("window", self.config.obs_dim // 6))

    @property
    def pad(self) -> str:
        return str(self.metadata.get("pad", "repeat_first"))

    def state_window(self) -> StateWindow:
        return StateWindow(self.window, self.pad, self.config.obs_dim // self.window)

    def _forward(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = (states - self._mean) * self._inv_std
        last = len(self._w) - 1
        for li, (w, b) in enumerate(zip(self._w, self._b, strict=True)):
            h = torch.addmm(b, h, w)
            if li < last:
                h = torch.relu(h)
        return heads(h, self.model.hc)

    def act(self, state: Sequence[float] | np.ndarray) -> np.ndarray:
        """μ for one state (obs_dim numbers) → (act_dim,) joint targets in radians.

        Runs on one intra-op thread: on this 2-core machine two threads make batch-1 latency
        spiky (notes/dependencies.md), and the control loop needs the other core.
        """
        if torch.get_num_threads() != 1:
            torch.set_num_threads(1)
        x = torch.tensor(np.asarray(state, dtype=np.float64).reshape(1, -1), dtype=self.model.dtype)
        with torch.inference_mode():
            mu, _ = self._forward(x)
        return self._to_radians(mu[0])

    def act_batch(self, states: np.ndarray | torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """μ and σ for many states (N, obs_dim) → two (N, act_dim) float64 arrays."""
        arr = np.asarray(states, dtype=np.float64).reshape(-1, self.config.obs_dim)
        x = torch.tensor(arr, dtype=self.model.dtype)
        with torch.inference_mode():
            mu, log_std = self._forward(x)
        return self._to_radians(mu), torch.exp(log_std).numpy().astype(np.float64)


def policy_file_payload(model: StackedGaussianMLP, metadata: dict[str, Any]) -> dict[str, Any]:
    if model.k != 1:
        raise ValueError("a policy file holds exactly one model")
    # Round-trip through JSON: plain types only, so weights_only loading accepts the file, and
    # metadata that would not survive a JSON export fails here rather than at load time.
    metadata = json.loads(json.dumps(metadata))
    return {
        "format": FILE_FORMAT,
        "tensors": {
            "flat": model.flat[0].clone(),
            "obs_mean": model.obs_mean[0].clone(),
            "obs_std": model.obs_std[0].clone(),
        },
        "config": model.config.to_json(),
        "metadata": metadata,
    }


def save_policy(path: Path | str, policy: LoadedPolicy) -> Path:
    """Write one model to one file (torch.save of tensors + JSON-able metadata)."""
    p = Path(path)
    torch.save(policy_file_payload(policy.model, policy.metadata), p)
    return p


def load_policy(path: Path | str) -> LoadedPolicy:
    payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != FILE_FORMAT:
        raise ValueError(f"{path}: not a {FILE_FORMAT} file")
    config = PolicyConfig.from_json(payload["config"])
    t = payload["tensors"]
    if t["flat"].numel() != config.n_params:
        raise ValueError(f"{path}: parameter vector does not match the stored layer sizes")
    model = StackedGaussianMLP(config, t["flat"], t["obs_mean"], t["obs_std"])
    return LoadedPolicy(model, dict(payload["metadata"]))
