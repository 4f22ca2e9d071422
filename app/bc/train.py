"""Training behavioural-cloning policies: the paper's recipe, K models at once.

Recipe (FRAMEWORK.md "Evaluation study"; defaults of :class:`TrainConfig`): loss
L = −(1/N) Σ log N(a_i | μ_i, σ_i) over each mini-batch (the diagonal Gaussian's log-density,
summed over the 6 joints), Adam with a constant learning rate 0.001, L2 regularisation 0.001
applied as Adam's (coupled) ``weight_decay`` as in the measured recipe of notes/dependencies.md,
500 epochs, batch size 60, the training set reshuffled every epoch; the last batch of an epoch
holds the remainder (N mod 60 samples) when N is not a multiple of 60.

Reproducibility: a model's seed is split by ``numpy.random.SeedSequence(seed)`` into an init
seed and a shuffle seed, each driving its own ``torch.Generator``, so a model's initial weights
and its batch order depend on its seed alone — not on which other models train beside it. Two
datasets trained with the same seed start from the same weights (common random numbers for
the natural-vs-guided comparison).

Speed (notes/dependencies.md: at this size per-update overhead dominates, ~80 s per model with a
plain loop). :func:`train_policies` trains every (dataset, seed) combination as ONE stacked model
without changing any model's mathematics:

* layer l of all K models is one (K, in + 1, out) tensor, W with its bias as the last row, and
  every layer's input carries a ones column, so the forward pass is one ``torch.bmm`` per layer
  over the model dimension and the bias gradient comes out of the weight-gradient matmul; the
  whole training data sits in one tensor and each model draws its own batches by index;
* the backward pass is written out by hand (it is a 4-layer MLP), which avoids autograd's
  per-op bookkeeping; :func:`train_reference` is the plain autograd + ``torch.optim.Adam`` loop,
  and the tests show both give the same weights;
* one fused Adam call per step (``torch._fused_adam_``, the kernel behind
  ``torch.optim.Adam(fused=True)``) updates every model. Adam and its weight decay are
  elementwise and each model keeps its own step counter, so this is K independent Adam
  optimisers. Each model's loss is its own batch mean and its gradient touches only its own
  slice, so gradients never mix;
* datasets of different sizes: model k has ceil(N_k / B) batches per epoch. A step in which a
  model has a short batch pads it with rows of weight 0 (their gradient is exactly 0, and the
  mean divides by the real count), and a step in which a model has no batch left leaves it out
  of the Adam call, so its moments and bias correction do not move;
* an epoch's steps run inside one TorchScript function (:func:`_epoch_steps`) on preallocated
  buffers: no Python, no allocation of note and no GIL between the kernels of a step;
* ``workers`` threads each train a share of the models (each share is itself stacked); with the
  GIL released for the whole epoch they run truly side by side, one per core. Every worker
  thread uses one intra-op thread and flushes denormals to zero: without that the weight decay
  drives weights into denormal floats and updates get several times slower (measured:
  docs/measurements.md).

The matmuls are float32 (or float64 for the tests); bf16 matmuls are not used, since their
rounding (8 bits of mantissa) is far outside the tolerance of the proof against the textbook
loop.
"""

from __future__ import annotations

import math
import os
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from app.bc.dataset import BCDataset
from app.bc.policy import (
    HeadConstants,
    LoadedPolicy,
    PolicyConfig,
    StackedGaussianMLP,
    heads,
    init_layers,
    normalisation_stats,
    save_policy,
)

ProgressFn = Callable[[int, list[float]], None]
StopFn = Callable[[], bool]


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 500
    batch_size: int = 60
    lr: float = 1e-3
    weight_decay: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    # Threads that each train a share of the models; None: one per CPU core, at most one per
    # model. The result does not depend on it beyond float rounding in the batched matmul.
    workers: int | None = None
    flush_denormal: bool = True
    # float32 is the product; float64 exists so that tests can compare trainers without float32
    # rounding being amplified by Adam's normalisation of near-zero gradients.
    dtype: str = "float32"

    def __post_init__(self) -> None:
        if self.epochs < 0 or self.batch_size < 1:
            raise ValueError("epochs must be >= 0 and batch_size >= 1")
        if self.workers is not None and self.workers < 1:
            raise ValueError("workers must be >= 1")
        if self.dtype not in ("float32", "float64"):
            raise ValueError("dtype must be 'float32' or 'float64'")

    @property
    def torch_dtype(self) -> torch.dtype:
        return getattr(torch, self.dtype)

    def hyperparameters(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("policy")
        d["betas"] = list(self.betas)
        return d


@dataclass
class TrainedPolicy:
    policy: LoadedPolicy
    dataset_name: str
    seed: int
    loss_curve: list[float]  # mean training NLL over each epoch, in nats per sample
    epochs_completed: int
    cancelled: bool
    train_seconds: float  # wall time of the (stacked) run that produced this model

    @property
    def metadata(self) -> dict[str, Any]:
        return self.policy.metadata

    def save(self, path: Path | str) -> Path:
        return save_policy(path, self.policy)


def split_seed(seed: int) -> tuple[int, int]:
    """A model's seed → (init seed, shuffle seed), independent streams."""
    a, b = np.random.SeedSequence(int(seed)).generate_state(2)
    return int(a), int(b)


def configure_thread(flush_denormal: bool = True) -> None:
    """One intra-op thread and flush-to-zero for the calling thread (both are per thread)."""
    torch.set_num_threads(1)
    if flush_denormal:
        torch.set_flush_denormal(True)


def _metadata(
    config: TrainConfig,
    dataset: BCDataset,
    seed: int,
    mean: torch.Tensor,
    std: torch.Tensor,
    loss_curve: list[float],
    epochs_completed: int,
    cancelled: bool,
    seconds: float,
    trainer: str,
    n_stacked: int,
    threads: int,
) -> dict[str, Any]:
    init_seed, shuffle_seed = split_seed(seed)
    return {
        "kind": "behavioural_cloning_gaussian_mlp",
        "trainer": trainer,
        "models_trained_together": n_stacked,
        "worker_threads": threads,
        "hyperparameters": config.hyperparameters(),
        "policy_config": config.policy.to_json(),
        "seed": int(seed),
        "init_seed": init_seed,
        "shuffle_seed": shuffle_seed,
        "normalisation": {"mean": mean.tolist(), "std": std.tolist()},
        "joint_names": list(config.policy.joint_names),
        "window": dataset.window,
        "pad": dataset.pad,
        "label_offset": dataset.label_offset,
        "dataset": dataset.describe(),
        "loss_curve": [float(x) for x in loss_curve],
        "epochs_completed": epochs_completed,
        "cancelled": cancelled,
        "train_seconds": float(seconds),
        "torch_version": str(torch.__version__),
    }


def _check_dataset(ds: BCDataset, config: TrainConfig) -> None:
    if ds.state_dim != config.policy.obs_dim or ds.actions.shape[1] != config.policy.act_dim:
        raise ValueError(
            f"dataset {ds.name!r}: states {ds.state_dim}-D / actions {ds.actions.shape[1]}-D do "
            f"not match the policy ({config.policy.obs_dim} → {config.policy.act_dim})"
        )
    if len(ds) == 0:
        raise ValueError(f"dataset {ds.name!r} is empty")


def _epoch_steps(
    x_all: torch.Tensor,
    a_all: torch.Tensor,
    idx: list[torch.Tensor],
    scale: list[torch.Tensor],
    mask: list[torch.Tensor],
    pattern: list[int],
    weights: list[torch.Tensor],
    weights_t: list[torch.Tensor],
    grads: list[torch.Tensor],
    inputs: list[torch.Tensor],
    inputs_t: list[torch.Tensor],
    relu_out: list[torch.Tensor],
    pre: list[torch.Tensor],
    dh: list[torch.Tensor],
    bufs: list[torch.Tensor],
    head_a: torch.Tensor,
    head_c: torch.Tensor,
    squash: bool,
    set_params: list[list[torch.Tensor]],
    set_grads: list[list[torch.Tensor]],
    set_avgs: list[list[torch.Tensor]],
    set_sqs: list[list[torch.Tensor]],
    set_steps: list[list[torch.Tensor]],
    set_increments: list[torch.Tensor],
    step_counts: torch.Tensor,
    lr: float,
    beta1: float,
    beta2: float,
    weight_decay: float,
    eps: float,
) -> None:
    """One epoch of K stacked models: every step's forward, backward and Adam update.

    Compiled with TorchScript (:func:`_compiled_epoch`): the loop then runs without the GIL, so
    worker threads train side by side, and without Python's per-op argument parsing. Every
    tensor it writes is a preallocated buffer or a view made once by :class:`_StackedGroup`, so
    a step is kernels only. ``bufs``: x rows, action rows and their (K, B, ·) view, last-layer
    output, tanh, heads (μ | log σ), their μ and log σ views, 1/σ, residual r, output gradient
    and its μ and log σ views, tanh′, ones (act_dim), per-row loss accumulator.
    """
    xb, ab_rows, ab, out, t, y, mu, log_std, inv_std, r, g, g_mu, g_ls, dtanh, ones, loss_acc = bufs
    n_layers = len(weights)
    for j in range(len(idx)):
        ix = idx[j]
        sc = scale[j]
        torch.index_select(x_all, 0, ix, out=xb)
        torch.index_select(a_all, 0, ix, out=ab_rows)
        # Inputs carry a ones column and weights their bias as the last row: z = [h, 1] @ [W; b].
        for li in range(n_layers - 1):
            torch.bmm(inputs[li], weights[li], out=pre[li])
            torch.clamp_min(pre[li], 0.0, out=relu_out[li])
        torch.bmm(inputs[n_layers - 1], weights[n_layers - 1], out=out)
        torch.tanh(out, out=t)
        torch.addcmul(head_c, t, head_a, out=y)  # squashed μ | log σ
        if not squash:
            mu.copy_(out[:, :, : mu.shape[2]])
        torch.neg(log_std, out=inv_std).exp_()
        torch.sub(mu, ab, out=r).mul_(inv_std)  # r = (μ − a)/σ
        torch.mul(r, r, out=g_ls)
        # Per-sample NLL without its constant, summed over the epoch's real rows (the curve).
        loss_acc.addcmul_(torch.add(log_std, g_ls, alpha=0.5), mask[j])
        # ∂nll/∂μ = r/σ, ∂nll/∂log σ = 1 − r², then through the tanh heads (tanh′ = 1 − t²) and
        # the heads' constant factors times the batch-mean weight (scale).
        torch.mul(r, inv_std, out=g_mu)
        torch.sub(ones, g_ls, out=g_ls)
        torch.addcmul(sc, sc, t * t, value=-1.0, out=dtanh)
        if not squash:
            dtanh[:, :, : mu.shape[2]] = sc[:, :, : mu.shape[2]]
        grad = g.mul_(dtanh)
        for li in range(n_layers - 1, -1, -1):
            torch.bmm(inputs_t[li], grad, out=grads[li])
            if li > 0:
                torch.bmm(grad, weights_t[li], out=dh[li - 1])
                # ReLU′: 1 where the pre-activation is > 0.
                grad = torch.ops.aten.threshold_backward(
                    dh[li - 1], pre[li - 1], 0.0, grad_input=dh[li - 1]
                )
        q = pattern[j]
        step_counts.add_(set_increments[q])
        torch._fused_adam_(
            set_params[q],
            set_grads[q],
            set_avgs[q],
            set_sqs[q],
            [],
            set_steps[q],
            lr=lr,
            beta1=beta1,
            beta2=beta2,
            weight_decay=weight_decay,
            eps=eps,
            amsgrad=False,
            maximize=False,
        )


_COMPILED: Any = None
_COMPILE_LOCK = threading.Lock()


def _compiled_epoch() -> Any:
    """:func:`_epoch_steps` compiled once per process (TorchScript; torch warns that it is
    deprecated in favour of torch.compile, which needs a C++ toolchain at run time)."""
    global _COMPILED
    with _COMPILE_LOCK:
        if _COMPILED is None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                _COMPILED = torch.jit.script(_epoch_steps)
    return _COMPILED


class _StackedGroup:
    """K models trained in lock-step: one stacked forward/backward and one Adam call per step."""

    def __init__(
        self,
        datasets: Sequence[BCDataset],
        members: Sequence[tuple[int, int]],  # (dataset index, seed) per model
        config: TrainConfig,
        compiled: bool = True,
    ) -> None:
        pc = config.policy
        dt = config.torch_dtype
        self.config = config
        self.members = list(members)
        self.k = k = len(members)
        b = config.batch_size
        used = sorted({d for d, _ in members})
        # One tensor with each used dataset once, standardised by its own statistics, plus the
        # ones column that multiplies the first layer's bias.
        xs, acts, self.offset, self.stats = [], [], {}, {}
        row = 0
        for d in used:
            ds = datasets[d]
            mean, std = normalisation_stats(ds.states, pc.min_std, dt)
            self.stats[d] = (mean, std)
            xs.append(
                torch.cat([(ds.states.to(dt) - mean) / std, torch.ones(len(ds), 1, dtype=dt)], 1)
            )
            acts.append(ds.actions.to(dt))
            self.offset[d] = row
            row += len(ds)
        self.x_all = torch.cat(xs).contiguous()
        self.a_all = torch.cat(acts).contiguous()
        self.n = [len(datasets[d]) for d, _ in members]
        self.n_batches = [math.ceil(n / b) for n in self.n]
        self.steps_per_epoch = max(self.n_batches)
        self.shufflers = [torch.Generator().manual_seed(split_seed(s)[1]) for _, s in members]
        sizes = pc.layer_sizes
        shapes = list(zip(sizes[:-1], sizes[1:], strict=True))
        n_layers = len(shapes)
        per_model = [init_layers(split_seed(s)[0], sizes, dt) for _, s in members]
        # Layer-major: layer l of all K models is one (K, in + 1, out) tensor, W with the bias as
        # its last row, which is also the layout of that layer's block in a model's flat vector.
        self.weights = [
            torch.stack([torch.cat([pm[li][0], pm[li][1][None]]) for pm in per_model])
            for li in range(n_layers)
        ]
        self.grads = [torch.zeros_like(w) for w in self.weights]
        exp_avg = [torch.zeros_like(w) for w in self.weights]
        exp_avg_sq = [torch.zeros_like(w) for w in self.weights]
        self.step_counts = torch.zeros(k, dtype=dt)
        self.weights_t = [w[:, :-1, :].transpose(1, 2) for w in self.weights]
        self.inputs = [torch.ones(k, b, n_in + 1, dtype=dt) for n_in, _ in shapes]
        self.inputs_t = [h.transpose(1, 2) for h in self.inputs]
        self.relu_out = [self.inputs[li + 1][:, :, :-1] for li in range(n_layers - 1)]
        self.pre = [torch.empty(k, b, n_out, dtype=dt) for _, n_out in shapes[:-1]]
        self.dh = [torch.empty(k, b, n_out, dtype=dt) for _, n_out in shapes[:-1]]
        na = pc.act_dim
        y = torch.empty(k, b, 2 * na, dtype=dt)
        g = torch.empty(k, b, 2 * na, dtype=dt)
        self.loss_acc = torch.zeros(k, b, na, dtype=dt)
        ab = torch.empty(k, b, na, dtype=dt)
        self.bufs = [
            self.inputs[0].view(k * b, -1),
            ab.view(k * b, na),
            ab,
            torch.empty(k, b, 2 * na, dtype=dt),
            torch.empty(k, b, 2 * na, dtype=dt),
            y,
            y[:, :, :na],
            y[:, :, na:],
            torch.empty(k, b, na, dtype=dt),
            torch.empty(k, b, na, dtype=dt),
            g,
            g[:, :, :na],
            g[:, :, na:],
            torch.empty(k, b, 2 * na, dtype=dt),
            torch.ones(k, b, na, dtype=dt),
            self.loss_acc,
        ]
        self.hc = hc = HeadConstants.of(pc, dt)
        lsh = torch.full((na,), hc.log_std_half, dtype=dt)
        self.head_a = torch.cat([hc.half_range, lsh])
        self.head_c = torch.cat(
            [hc.centre, torch.full((na,), hc.log_std_lo + hc.log_std_half, dtype=dt)]
        )
        # The heads' constant chain-rule factors (∂μ/∂tanh, ∂log σ/∂tanh), per output.
        self.head_scale = torch.cat([hc.half_range if hc.squash else torch.ones(na, dtype=dt), lsh])
        # One Adam call per step over the models that have a batch in it. The distinct sets of
        # such models (all of them; at the end of an epoch only those of the larger data sets)
        # and their tensor lists are built here, once: TorchScript drops in-place foreach/fused
        # calls on a list built inside the compiled function (seen with torch 2.13), while
        # lists passed in are updated.
        sets: list[tuple[int, ...]] = []
        self.pattern: list[int] = []
        for j in range(self.steps_per_epoch):
            act = tuple(i for i in range(k) if j < self.n_batches[i])
            if act not in sets:
                sets.append(act)
            self.pattern.append(sets.index(act))

        def per_set(layers: list[torch.Tensor]) -> list[list[torch.Tensor]]:
            return [[t[m] for m in act for t in layers] for act in sets]

        self.set_params = per_set(self.weights)
        self.set_grads = per_set(self.grads)
        self.set_avgs = per_set(exp_avg)
        self.set_sqs = per_set(exp_avg_sq)
        # Adam reads each tensor's step count; model m's count is element m of step_counts.
        self.set_steps = [
            [self.step_counts[m] for m in act for _ in range(n_layers)] for act in sets
        ]
        self.set_increments = [
            torch.tensor([1.0 if m in act else 0.0 for m in range(k)], dtype=dt) for act in sets
        ]
        means = torch.stack([self.stats[d][0] for d, _ in members])
        stds = torch.stack([self.stats[d][1] for d, _ in members])
        self.obs_mean, self.obs_std = means, stds
        self.losses: list[list[float]] = [[] for _ in range(k)]
        self.epoch_fn: Callable[..., None] = _compiled_epoch() if compiled else _epoch_steps

    def _epoch_plan(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """This epoch's batches: row indices (S, K·B), gradient scales (S, K, B, 2·act_dim) and
        real-row masks (S, K, B, 1)."""
        b, k, s = self.config.batch_size, self.k, self.steps_per_epoch
        idx = torch.zeros(s, k, b, dtype=torch.int64)
        w = torch.zeros(s, k, b, 1, dtype=self.config.torch_dtype)
        for i, (d, _) in enumerate(self.members):
            n = self.n[i]
            perm = torch.randperm(n, generator=self.shufflers[i]) + self.offset[d]
            full = (n // b) * b
            idx[: n // b, i] = perm[:full].view(-1, b)
            w[: n // b, i] = 1.0 / b
            if n > full:
                rest = n - full
                idx[n // b, i, :rest] = perm[full:]
                idx[n // b, i, rest:] = perm[0]  # any valid row; its weight is 0
                w[n // b, i, :rest] = 1.0 / rest
        # The batch-mean weight times the heads' constant chain-rule factors, per output.
        return idx.view(s, k * b), w * self.head_scale, (w > 0).to(w.dtype)

    def run_epoch(self) -> list[float]:
        c = self.config
        idx, scale, mask = self._epoch_plan()
        self.loss_acc.zero_()
        with torch.no_grad():
            self.epoch_fn(
                self.x_all,
                self.a_all,
                # Per-step tensors as lists: indexing a list in the compiled loop costs nothing,
                # selecting from a tensor is an operator call.
                idx.unbind(0),
                scale.unbind(0),
                mask.unbind(0),
                self.pattern,
                self.weights,
                self.weights_t,
                self.grads,
                self.inputs,
                self.inputs_t,
                self.relu_out,
                self.pre,
                self.dh,
                self.bufs,
                self.head_a,
                self.head_c,
                self.hc.squash,
                self.set_params,
                self.set_grads,
                self.set_avgs,
                self.set_sqs,
                self.set_steps,
                self.set_increments,
                self.step_counts,
                c.lr,
                c.betas[0],
                c.betas[1],
                c.weight_decay,
                c.eps,
            )
        total = self.loss_acc.double().sum((1, 2))
        const = 0.5 * math.log(2 * math.pi) * c.policy.act_dim
        epoch = [float(total[i]) / self.n[i] + const for i in range(self.k)]
        for i in range(self.k):
            self.losses[i].append(epoch[i])
        return epoch

    def model(self, m: int) -> StackedGaussianMLP:
        """Model m as it stands, as a K = 1 policy model."""
        flat = torch.cat([w[m].reshape(-1) for w in self.weights])
        return StackedGaussianMLP(
            self.config.policy, flat[None], self.obs_mean[m : m + 1], self.obs_std[m : m + 1]
        )


def _assign(members: list[tuple[int, int]], sizes: list[int], workers: int) -> list[list[int]]:
    """Split model indices over workers, balancing the number of samples each worker trains."""
    loads = [0] * workers
    groups: list[list[int]] = [[] for _ in range(workers)]
    for i in sorted(range(len(members)), key=lambda i: -sizes[members[i][0]]):
        g = loads.index(min(loads))
        groups[g].append(i)
        loads[g] += sizes[members[i][0]]
    return [sorted(g) for g in groups if g]


def train_policies(
    datasets: Sequence[BCDataset],
    seeds: Sequence[int],
    config: TrainConfig | None = None,
    progress: ProgressFn | None = None,
    should_stop: StopFn | None = None,
) -> list[TrainedPolicy]:
    """Train every (dataset, seed) combination, stacked; results in dataset-major order.

    ``progress(epoch, losses)`` is called after every epoch (1-based) with each model's mean
    training NLL of that epoch, in the order of the result. ``should_stop()`` is asked after every
    epoch; when it returns True training stops and the models are returned as they are, marked
    ``cancelled``. Both are called in the caller's thread.
    """
    config = config or TrainConfig()
    if not datasets or not seeds:
        raise ValueError("need at least one dataset and one seed")
    for ds in datasets:
        _check_dataset(ds, config)
    members = [(d, int(s)) for d in range(len(datasets)) for s in seeds]
    sizes = [len(ds) for ds in datasets]
    workers = config.workers or min(len(members), os.cpu_count() or 1)
    plan = _assign(members, sizes, max(1, min(workers, len(members))))
    t0 = time.perf_counter()
    cancelled = False
    epochs_done = 0
    with ThreadPoolExecutor(
        max_workers=len(plan), initializer=configure_thread, initargs=(config.flush_denormal,)
    ) as pool:
        groups = list(
            pool.map(
                lambda g: _StackedGroup(datasets, [members[i] for i in g], config),
                plan,
            )
        )
        for epoch in range(1, config.epochs + 1):
            if should_stop is not None and should_stop():
                cancelled = True
                break
            results = list(pool.map(lambda grp: grp.run_epoch(), groups))
            epochs_done = epoch
            if progress is not None:
                losses = [0.0] * len(members)
                for g, res in zip(plan, results, strict=True):
                    for i, loss in zip(g, res, strict=True):
                        losses[i] = loss
                progress(epoch, losses)
    seconds = time.perf_counter() - t0
    out: list[TrainedPolicy | None] = [None] * len(members)
    for g, grp in zip(plan, groups, strict=True):
        for pos, i in enumerate(g):
            d, seed = members[i]
            mean, std = grp.stats[d]
            meta = _metadata(
                config,
                datasets[d],
                seed,
                mean,
                std,
                grp.losses[pos],
                epochs_done,
                cancelled,
                seconds,
                "stacked",
                len(members),
                len(plan),
            )
            out[i] = TrainedPolicy(
                LoadedPolicy(grp.model(pos), meta),
                datasets[d].name,
                seed,
                list(grp.losses[pos]),
                epochs_done,
                cancelled,
                seconds,
            )
    return [p for p in out if p is not None]


def train_reference(
    dataset: BCDataset,
    seed: int,
    config: TrainConfig | None = None,
    progress: ProgressFn | None = None,
    should_stop: StopFn | None = None,
) -> TrainedPolicy:
    """The textbook loop for one model: nn.Linear layers, autograd, ``torch.optim.Adam``.

    Same recipe, same seed-derived initial weights and batch order as :func:`train_policies`,
    and the NLL comes from ``torch.distributions.Normal`` rather than the hand-written formula,
    so agreement between the two is evidence that the stacked trainer's maths is unchanged.
    It is also the single-model speed baseline. Runs in the calling thread, configured as
    :func:`configure_thread` does for the duration of the call, then restored: flush-to-zero is
    per-thread CPU state and would otherwise leak into whatever the caller runs next.
    """
    threads = torch.get_num_threads()
    configure_thread((config or TrainConfig()).flush_denormal)
    try:
        return _train_reference(dataset, seed, config, progress, should_stop)
    finally:
        torch.set_flush_denormal(False)
        torch.set_num_threads(threads)


def _train_reference(
    dataset: BCDataset,
    seed: int,
    config: TrainConfig | None,
    progress: ProgressFn | None,
    should_stop: StopFn | None,
) -> TrainedPolicy:
    config = config or TrainConfig()
    _check_dataset(dataset, config)
    pc = config.policy
    init_seed, shuffle_seed = split_seed(seed)
    dt = config.torch_dtype
    mean, std = normalisation_stats(dataset.states, pc.min_std, dt)
    x = (dataset.states.to(dt) - mean) / std
    a = dataset.actions.to(dt)
    layers: list[torch.nn.Module] = []
    for li, (w, b) in enumerate(init_layers(init_seed, pc.layer_sizes, dt)):
        lin = torch.nn.Linear(w.shape[0], w.shape[1], dtype=dt)
        with torch.no_grad():
            lin.weight.copy_(w.T)
            lin.bias.copy_(b)
        layers.append(lin)
        if li < len(pc.hidden):
            layers.append(torch.nn.ReLU())
    net = torch.nn.Sequential(*layers)
    opt = torch.optim.Adam(
        net.parameters(),
        lr=config.lr,
        betas=config.betas,
        eps=config.eps,
        weight_decay=config.weight_decay,
    )
    hc = HeadConstants.of(pc, dt)
    gen = torch.Generator().manual_seed(shuffle_seed)
    n, bsz = len(dataset), config.batch_size
    curve: list[float] = []
    cancelled = False
    t0 = time.perf_counter()
    for epoch in range(1, config.epochs + 1):
        if should_stop is not None and should_stop():
            cancelled = True
            break
        perm = torch.randperm(n, generator=gen)
        total = 0.0
        for start in range(0, n, bsz):
            idx = perm[start : start + bsz]
            mu, log_std = heads(net(x[idx]), hc)
            logp = torch.distributions.Normal(mu, torch.exp(log_std)).log_prob(a[idx]).sum(-1)
            loss = -logp.mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        curve.append(total / n)
        if progress is not None:
            progress(epoch, [curve[-1]])
    seconds = time.perf_counter() - t0
    flat = torch.cat(
        [
            t.detach().reshape(-1)
            for lin in net
            if isinstance(lin, torch.nn.Linear)
            for t in (lin.weight.T.contiguous(), lin.bias)
        ]
    )
    model = StackedGaussianMLP(pc, flat[None], mean, std)
    meta = _metadata(
        config, dataset, seed, mean, std, curve, len(curve), cancelled, seconds, "reference", 1, 1
    )
    return TrainedPolicy(
        LoadedPolicy(model, meta), dataset.name, int(seed), curve, len(curve), cancelled, seconds
    )
