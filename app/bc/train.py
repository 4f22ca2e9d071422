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

* every layer is a (K, in, out) tensor and the forward pass is ``torch.baddbmm`` over the
  leading model dimension; the whole training data sits in one tensor and each model draws its
  own batches by index (one ``index_select`` per step);
* the backward pass is written out by hand (it is a 4-layer MLP), which avoids autograd's
  per-op bookkeeping; :func:`train_reference` is the plain autograd + ``torch.optim.Adam`` loop,
  and the tests show both give the same weights;
* all parameters of model k are row k of one (K, P) buffer, so one fused Adam call
  (``torch._fused_adam_``, the kernel behind ``torch.optim.Adam(fused=True)``) updates every
  model. Adam and its weight decay are elementwise and each model keeps its own step
  counter, so this is K independent Adam optimisers. Each model's loss is its own batch mean
  and its gradient touches only its own row, so gradients never mix;
* datasets of different sizes: model k has ceil(N_k / B) batches per epoch. A step in which a
  model has a short batch pads it with rows of weight 0 (their gradient is exactly 0, and the
  mean divides by the real count), and a step in which a model has no batch left leaves it out
  of the Adam call, so its moments and bias correction do not move;
* ``workers`` threads each train a share of the models (each share is itself stacked); torch
  releases the GIL inside its kernels, so on this 2-core machine two shares run side by side.
  Every worker thread uses one intra-op thread and flushes denormals to zero: without that the
  weight decay drives weights into denormal floats and updates get several times slower
  (measured: docs/measurements.md).
"""

from __future__ import annotations

import math
import os
import time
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


class _StackedGroup:
    """K models trained in lock-step: one stacked forward/backward and one Adam call per step."""

    def __init__(
        self,
        datasets: Sequence[BCDataset],
        members: Sequence[tuple[int, int]],  # (dataset index, seed) per model
        config: TrainConfig,
    ) -> None:
        pc = config.policy
        dt = config.torch_dtype
        self.config = config
        self.members = list(members)
        self.k = k = len(members)
        b = config.batch_size
        used = sorted({d for d, _ in members})
        # One tensor with each used dataset once, standardised by its own statistics.
        xs, acts, self.offset, self.stats = [], [], {}, {}
        row = 0
        for d in used:
            ds = datasets[d]
            mean, std = normalisation_stats(ds.states, pc.min_std, dt)
            self.stats[d] = (mean, std)
            xs.append((ds.states.to(dt) - mean) / std)
            acts.append(ds.actions.to(dt))
            self.offset[d] = row
            row += len(ds)
        self.x_all = torch.cat(xs).contiguous()
        self.a_all = torch.cat(acts).contiguous()
        self.n = [len(datasets[d]) for d, _ in members]
        self.n_batches = [math.ceil(n / b) for n in self.n]
        self.steps_per_epoch = max(self.n_batches)
        self.shufflers = [torch.Generator().manual_seed(split_seed(s)[1]) for _, s in members]
        layers = [init_layers(split_seed(s)[0], pc.layer_sizes, dt) for _, s in members]
        means = torch.stack([self.stats[d][0] for d, _ in members])
        stds = torch.stack([self.stats[d][1] for d, _ in members])
        self.model = StackedGaussianMLP.from_layers(pc, layers, means, stds)
        m = self.model
        self.grad = torch.zeros_like(m.flat)
        self.gw, self.gb = m.views(self.grad)
        self.exp_avg = torch.zeros_like(m.flat)
        self.exp_avg_sq = torch.zeros_like(m.flat)
        self.adam_steps = [torch.tensor(0.0, dtype=dt) for _ in range(k)]
        self.rows = [m.flat[i] for i in range(k)]
        self.grad_rows = [self.grad[i] for i in range(k)]
        self.avg_rows = [self.exp_avg[i] for i in range(k)]
        self.sq_rows = [self.exp_avg_sq[i] for i in range(k)]
        # Preallocated activations: the step allocates almost nothing.
        self.xb = torch.empty(k, b, pc.obs_dim, dtype=dt)
        self.ab = torch.empty(k, b, pc.act_dim, dtype=dt)
        self.hs = [torch.empty(k, b, h, dtype=dt) for h in pc.hidden]
        self.out = torch.empty(k, b, 2 * pc.act_dim, dtype=dt)
        self.ones_out = torch.ones(k, b, 2 * pc.act_dim, dtype=dt)
        self.loss_acc = torch.zeros(k, b, pc.act_dim, dtype=dt)
        hc = self.model.hc
        self.head_scale = torch.cat(
            [
                hc.half_range if hc.squash else torch.ones(pc.act_dim, dtype=dt),
                torch.full((pc.act_dim,), hc.log_std_half, dtype=dt),
            ]
        )
        self.losses: list[list[float]] = [[] for _ in range(k)]

    def _epoch_plan(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[list[int]]]:
        """This epoch's batches: row indices (S, K·B), gradient scales (S, K, B, 2·act_dim),
        real-row masks (S, K, B, 1) and the models that have a batch at each step."""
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
        active = [[i for i in range(k) if j < self.n_batches[i]] for j in range(s)]
        # The batch-mean weight times the heads' constant chain-rule factors, per output.
        return idx.view(s, k * b), w * self.head_scale, (w > 0).to(w.dtype), active

    def _step(
        self, ix: torch.Tensor, scale: torch.Tensor, mask: torch.Tensor, active: list[int]
    ) -> None:
        m, hc = self.model, self.model.hc
        k, b = self.k, self.config.batch_size
        na = self.config.policy.act_dim
        torch.index_select(self.x_all, 0, ix, out=self.xb.view(k * b, -1))
        torch.index_select(self.a_all, 0, ix, out=self.ab.view(k * b, -1))
        h = self.xb
        for li, hbuf in enumerate(self.hs):
            torch.baddbmm(m.biases[li], h, m.weights[li], out=hbuf)
            hbuf.relu_()
            h = hbuf
        torch.baddbmm(m.biases[-1], h, m.weights[-1], out=self.out)
        t = torch.tanh(self.out)
        mu = (
            torch.addcmul(hc.centre, t[..., :na], hc.half_range)
            if hc.squash
            else self.out[..., :na]
        )
        log_std = t[..., na:].mul(hc.log_std_half).add_(hc.log_std_lo + hc.log_std_half)
        inv_std = log_std.neg().exp_()
        r = (mu - self.ab).mul_(inv_std)  # r = (μ − a)/σ
        r2 = r * r
        # Per-sample NLL (without its constant) summed over the epoch's real rows, for the curve.
        self.loss_acc.addcmul_(torch.add(log_std, r2, alpha=0.5), mask)
        # ∂nll/∂μ = r/σ and ∂nll/∂logσ = 1 − r²; then through the tanh heads.
        g = torch.cat([r.mul_(inv_std), r2.neg_().add_(1.0)], dim=-1)
        dtanh = torch.addcmul(self.ones_out, t, t, value=-1.0)
        if not hc.squash:
            dtanh[..., :na] = 1.0
        g.mul_(dtanh).mul_(scale)
        last = len(self.hs)
        for li in range(last, -1, -1):
            h_in = self.hs[li - 1] if li > 0 else self.xb
            torch.bmm(h_in.transpose(1, 2), g, out=self.gw[li])
            torch.sum(g, dim=1, keepdim=True, out=self.gb[li])
            if li > 0:
                dh = torch.bmm(g, m.weights[li].transpose(1, 2))
                # ReLU′: h_in = relu(z) is > 0 exactly where z > 0.
                g = torch.ops.aten.threshold_backward(dh, h_in, 0.0)
        self._adam(active)

    def _adam(self, active: list[int]) -> None:
        c = self.config
        sel: tuple[list[torch.Tensor], ...]
        if len(active) == self.k:
            sel = (self.rows, self.grad_rows, self.avg_rows, self.sq_rows, self.adam_steps)
        else:
            sel = tuple(
                [lst[i] for i in active]
                for lst in (self.rows, self.grad_rows, self.avg_rows, self.sq_rows, self.adam_steps)
            )
        if not sel[0]:
            return
        # The kernel of torch.optim.Adam(fused=True), called directly: the functional wrapper's
        # per-call grouping costs more than the update itself at this size.
        torch._foreach_add_(sel[4], 1)
        torch._fused_adam_(
            sel[0],
            sel[1],
            sel[2],
            sel[3],
            [],
            sel[4],
            lr=c.lr,
            beta1=c.betas[0],
            beta2=c.betas[1],
            weight_decay=c.weight_decay,
            eps=c.eps,
            amsgrad=False,
            maximize=False,
        )

    def run_epoch(self) -> list[float]:
        idx, scale, mask, active = self._epoch_plan()
        k = self.k
        self.loss_acc.zero_()
        with torch.no_grad():
            for j in range(self.steps_per_epoch):
                self._step(idx[j], scale[j], mask[j], active[j])
        total = self.loss_acc.double().sum((1, 2))
        const = 0.5 * math.log(2 * math.pi) * self.config.policy.act_dim
        epoch = [float(total[i]) / self.n[i] + const for i in range(k)]
        for i in range(k):
            self.losses[i].append(epoch[i])
        return epoch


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
                LoadedPolicy(grp.model.select(pos), meta),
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
