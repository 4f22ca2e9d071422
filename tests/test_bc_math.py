"""The BC recipe's mathematics against hand computations."""

from __future__ import annotations

import math

import numpy as np
import torch

from app.bc.dataset import build_dataset
from app.bc.policy import PolicyConfig
from app.bc.train import TrainConfig, train_policies

SMALL = PolicyConfig(hidden=(32, 32))


def _forward_numpy(policy, states):
    """Mean and log-std heads written out: μ = c + h·tanh(u), log σ = lo + (hi−lo)/2·(tanh(v)+1)."""
    cfg = policy.config
    flat = policy.model.flat[0].double().numpy()
    x = (states - policy.model.obs_mean[0].double().numpy()) / policy.model.obs_std[
        0
    ].double().numpy()
    off, sizes = 0, cfg.layer_sizes
    for li, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        w = flat[off : off + n_in * n_out].reshape(n_in, n_out)
        off += n_in * n_out
        b = flat[off : off + n_out]
        off += n_out
        x = x @ w + b
        if li < len(sizes) - 2:
            x = np.maximum(x, 0)
    lim = np.array(cfg.joint_limits)
    mu = lim.mean(1) + (lim[:, 1] - lim[:, 0]) / 2 * np.tanh(x[:, :6])
    log_std = cfg.log_std_min + (cfg.log_std_max - cfg.log_std_min) / 2 * (np.tanh(x[:, 6:]) + 1)
    return mu, log_std


def _episodes(n, seed, fn):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        obs = np.cumsum(rng.normal(scale=0.03, size=(60, 6)), axis=0) + rng.normal(size=6) * 0.1
        out.append({"observation": obs, "joints": fn(obs)})
    return out


def test_nll_and_gaussian_head_equal_a_hand_computation():
    """With lr = 0 the first epoch's loss is the initial model's NLL over the whole data set:
    L = −(1/N) Σ_i Σ_j log N(a_ij | μ_ij, σ_ij), computed here from the formula."""
    rng = np.random.default_rng(0)
    ds = build_dataset(
        _episodes(2, 1, lambda o: rng.uniform(-0.3, 0.3, size=(60, 6)) + [0, -0.5, 0, 0.8, 0, 0]),
        label_offset=0,
    )
    cfg = TrainConfig(
        epochs=1, lr=0.0, weight_decay=0.0, policy=SMALL, dtype="float64", batch_size=60
    )
    (tp,) = train_policies([ds], [3], cfg)
    states, actions = ds.states.double().numpy(), ds.actions.double().numpy()
    mu, log_std = _forward_numpy(tp.policy, states)
    nll = 0.5 * math.log(2 * math.pi) + log_std + (actions - mu) ** 2 / (2 * np.exp(2 * log_std))
    assert abs(tp.loss_curve[0] - nll.sum(1).mean()) < 1e-9
    # and the served mean is the head's μ
    mu_served, _ = tp.policy.act_batch(states[:5])
    np.testing.assert_allclose(mu_served, mu[:5], atol=1e-5)
    # torch's own Normal log-density agrees with the formula
    ref = -torch.distributions.Normal(torch.tensor(mu), torch.tensor(np.exp(log_std))).log_prob(
        torch.tensor(actions)
    )
    np.testing.assert_allclose(ref.numpy(), nll, rtol=1e-12)


def test_a_planted_linear_map_is_learnt():
    W = np.random.default_rng(5).normal(scale=0.4, size=(6, 6))
    centre = np.array([0.5, -0.6, 0.5, 0.7, 0.0, 0.0])

    def fn(o):
        return centre + o @ W

    train = build_dataset(_episodes(20, 2, fn), label_offset=0)
    (tp,) = train_policies([train], [0], TrainConfig(epochs=40, policy=SMALL))
    test = _episodes(5, 77, fn)
    from app.bc.evaluate import episode_imitation_error

    e_model = np.mean([episode_imitation_error(tp.policy, ep, label_offset=0)[0] for ep in test])
    mean_action = train.actions.numpy().mean(0)
    e_const = np.mean([np.linalg.norm(ep["joints"] - mean_action, axis=1).mean() for ep in test])
    assert e_model < 0.2 * e_const, (e_model, e_const)
