"""Behavioural cloning: dataset, policy, stacked training, evaluation (app.bc)."""

from __future__ import annotations

import json
import math

import numpy as np
import pingouin
import pytest
import torch

from app.bc import (
    JOINT_NAMES,
    PEPPER_JOINT_LIMITS,
    LoadedPolicy,
    PolicyConfig,
    StateWindow,
    TrainConfig,
    build_dataset,
    compare_models,
    episode_imitation_error,
    episode_pairs,
    imitation_errors,
    load_policy,
    paired_test,
    per_participant,
    stack_windows,
    train_policies,
    train_reference,
)
from app.bc.policy import StackedGaussianMLP, init_layers
from app.bc.train import split_seed
from tests.harness.episodes import make_episode

LIMITS = np.array(PEPPER_JOINT_LIMITS)
SMALL = PolicyConfig(hidden=(32, 32))


def synthetic_episodes(n: int, seed: int, steps: int = 60) -> list[dict[str, np.ndarray]]:
    """Smooth random pose tracks; joints a fixed function of the current pose (learnable)."""
    rng = np.random.default_rng(seed)
    mix = np.random.default_rng(1234).normal(size=(6, 6))
    centre = LIMITS.mean(1)
    half = (LIMITS[:, 1] - LIMITS[:, 0]) / 2
    out = []
    for _ in range(n):
        obs = np.cumsum(rng.normal(scale=0.03, size=(steps, 6)), axis=0) + rng.normal(size=6) * 0.1
        joints = centre + 0.5 * half * np.tanh(obs @ mix)
        out.append({"observation": obs, "joints": joints})
    return out


def random_policy(seed: int = 0, config: PolicyConfig = SMALL, scale: float = 1.0) -> LoadedPolicy:
    layers = [(w * scale, b * scale) for w, b in init_layers(seed, config.layer_sizes)]
    mean = torch.zeros(config.obs_dim)
    std = torch.ones(config.obs_dim)
    model = StackedGaussianMLP.from_layers(config, [layers], mean, std)
    return LoadedPolicy(model, {"window": 10, "pad": "repeat_first", "label_offset": 0})


# --- dataset -------------------------------------------------------------------------------


def test_state_windows_hand_checked():
    obs = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0], [4.0, 40.0]])
    rep = stack_windows(obs, 3, "repeat_first")
    assert rep.tolist() == [
        [1, 10, 1, 10, 1, 10],
        [1, 10, 1, 10, 2, 20],
        [1, 10, 2, 20, 3, 30],
        [2, 20, 3, 30, 4, 40],
    ]
    zeros = stack_windows(obs, 3, "zeros")
    assert zeros.tolist()[:2] == [[0, 0, 0, 0, 1, 10], [0, 0, 1, 10, 2, 20]]
    assert zeros.tolist()[2:] == rep.tolist()[2:]
    assert stack_windows(obs, 3, "drop").tolist() == rep.tolist()[2:]
    with pytest.raises(ValueError):
        stack_windows(obs, 3, "mirror")


def test_label_offset_and_single_tensor():
    ep = synthetic_episodes(1, 0, steps=12)[0]
    s0, a0, t0 = episode_pairs(ep, window=4, label_offset=0)
    s1, a1, t1 = episode_pairs(ep, window=4, label_offset=1)
    assert len(a0) == 12 and len(a1) == 11  # offset 1: the last step has no label
    np.testing.assert_array_equal(a0, ep["joints"])
    np.testing.assert_array_equal(a1, ep["joints"][1:])
    np.testing.assert_array_equal(s1, s0[:11])
    np.testing.assert_array_equal(t1, np.arange(11))
    sd, ad, td = episode_pairs(ep, window=4, label_offset=1, pad="drop")
    np.testing.assert_array_equal(td, np.arange(3, 11))
    np.testing.assert_array_equal(ad, ep["joints"][4:12])
    np.testing.assert_array_equal(sd[0], ep["observation"][0:4].reshape(-1))

    eps = synthetic_episodes(3, 1)
    ds = build_dataset(eps, label_offset=1, name="x")
    assert ds.data.dtype == torch.float32 and ds.data.shape == (3 * 59, 66)
    assert ds.states.data_ptr() == ds.data.data_ptr()  # views of the one tensor
    assert ds.episode.tolist() == [0] * 59 + [1] * 59 + [2] * 59
    np.testing.assert_allclose(ds.actions[59:118].numpy(), eps[1]["joints"][1:], rtol=1e-6)


def test_published_natural_dataset(published):
    natural = [
        e
        for e in published.episodes
        if e.experiment == "human_feature_experiment" and e.condition == "natural"
    ]
    assert len(natural) == 60
    ds = build_dataset([e.arrays for e in natural], label_offset=1)
    assert len(ds) == 60 * 59 and ds.state_dim == 60
    first = natural[0].arrays["observation"]
    # Step 0 of an episode: the first pose repeated w = 10 times; step 9: poses 0..9.
    np.testing.assert_allclose(ds.states[0].numpy(), np.tile(first[0], 10), rtol=1e-6)
    np.testing.assert_allclose(ds.states[9].numpy(), first[:10].reshape(-1), rtol=1e-6)
    np.testing.assert_allclose(ds.actions[0].numpy(), natural[0].arrays["joints"][1], rtol=1e-6)


def test_state_window_matches_training_states():
    ep = synthetic_episodes(1, 2)[0]
    for pad in ("repeat_first", "zeros", "drop"):
        expected = stack_windows(ep["observation"], 10, pad)
        sw = StateWindow(10, pad)
        got = [sw.push(row) for row in ep["observation"]]
        got = [g for g in got if g is not None]
        np.testing.assert_allclose(np.array(got), expected)


# --- policy --------------------------------------------------------------------------------


def test_means_within_joint_limits_for_extreme_inputs():
    pol = random_policy(scale=20.0)
    rng = np.random.default_rng(0)
    states = np.concatenate([rng.normal(size=(500, 60)) * 1e6, np.full((1, 60), -1e30)])
    mu, sigma = pol.act_batch(states)
    assert np.all(mu >= LIMITS[:, 0]) and np.all(mu <= LIMITS[:, 1])
    # Large inputs reach both ends of every joint's range.
    assert np.allclose(mu.min(0), LIMITS[:, 0], atol=1e-3)
    assert np.allclose(mu.max(0), LIMITS[:, 1], atol=1e-3)
    assert np.all(sigma >= math.exp(-5.0) * (1 - 1e-6)) and np.all(sigma <= math.exp(2.0) * 1.0001)
    unsquashed = random_policy(scale=20.0, config=PolicyConfig(hidden=(32, 32), squash_means=False))
    assert np.abs(unsquashed.act_batch(states)[0]).max() > 10  # the squash is what bounds μ


def test_act_is_batch_one_mean():
    pol = random_policy()
    states = stack_windows(make_episode(noise=0.003)["observation"], 10, "repeat_first")
    mu, _ = pol.act_batch(states)
    single = np.array([pol.act(s) for s in states])
    np.testing.assert_allclose(single, mu, rtol=1e-6, atol=1e-7)
    assert single.shape == (60, 6) and torch.get_num_threads() == 1


def test_save_load_gives_identical_outputs(tmp_path):
    ds = build_dataset(synthetic_episodes(4, 3), name="syn")
    (tp,) = train_policies([ds], [5], TrainConfig(epochs=2, policy=SMALL))
    path = tp.save(tmp_path / "m.pt")
    loaded = load_policy(path)
    states = ds.states.numpy()
    np.testing.assert_array_equal(loaded.act_batch(states)[0], tp.policy.act_batch(states)[0])
    np.testing.assert_array_equal(loaded.act(states[7]), tp.policy.act(states[7]))
    meta = loaded.metadata
    assert meta == json.loads(json.dumps(tp.metadata))
    for key in (
        "hyperparameters",
        "seed",
        "normalisation",
        "joint_names",
        "label_offset",
        "loss_curve",
        "train_seconds",
        "torch_version",
        "policy_config",
        "dataset",
    ):
        assert key in meta
    assert meta["joint_names"] == list(JOINT_NAMES) and meta["seed"] == 5
    assert meta["hyperparameters"]["lr"] == 1e-3 and len(meta["loss_curve"]) == 2
    np.testing.assert_allclose(meta["normalisation"]["mean"], states.mean(0), rtol=1e-4, atol=1e-6)
    assert loaded.config == SMALL
    torch.save({"format": "something else"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError):
        load_policy(tmp_path / "bad.pt")


# --- training ------------------------------------------------------------------------------


def test_stacked_equals_reference():
    """Four models (2 datasets of unequal, non-multiple-of-60 size × 2 seeds) trained stacked
    match the textbook autograd loop: the proof that stacking leaves the maths unchanged. In
    float64, so that float32 rounding amplified by Adam on near-zero gradients does not hide a
    real difference; float32 is checked on the loss curve."""
    big = build_dataset(synthetic_episodes(5, 10), name="big")  # 295 samples: 5 batches
    small = build_dataset(synthetic_episodes(2, 11), name="small")  # 118 samples: 2 batches
    cfg = TrainConfig(epochs=3, dtype="float64", workers=1)
    stacked = train_policies([big, small], [3, 4], cfg)
    assert [(p.dataset_name, p.seed) for p in stacked] == [
        ("big", 3),
        ("big", 4),
        ("small", 3),
        ("small", 4),
    ]
    for tp in stacked:
        ds = big if tp.dataset_name == "big" else small
        ref = train_reference(ds, tp.seed, cfg)
        diff = (ref.policy.model.flat - tp.policy.model.flat).abs().max().item()
        assert diff < 1e-10, (tp.dataset_name, tp.seed, diff)
        np.testing.assert_allclose(tp.loss_curve, ref.loss_curve, rtol=1e-10)
        moved = (
            (
                tp.policy.model.flat
                - StackedGaussianMLP.from_layers(
                    cfg.policy,
                    [init_layers(split_seed(tp.seed)[0], cfg.policy.layer_sizes, torch.float64)],
                    torch.zeros(60),
                    torch.ones(60),
                ).flat
            )
            .abs()
            .max()
            .item()
        )
        assert moved > 1e-3  # training did change the weights
    two_threads = train_policies(
        [big, small], [3, 4], TrainConfig(epochs=3, dtype="float64", workers=2)
    )
    for a, b in zip(stacked, two_threads, strict=True):
        assert (a.policy.model.flat - b.policy.model.flat).abs().max().item() < 1e-10

    # The stacked forward pass of K models equals each model served alone.
    states = big.states[:50].double()
    group = StackedGaussianMLP(
        cfg.policy,
        torch.cat([tp.policy.model.flat for tp in stacked]),
        torch.cat([tp.policy.model.obs_mean for tp in stacked]),
        torch.cat([tp.policy.model.obs_std for tp in stacked]),
    )
    mu_k, _ = group.forward(states.expand(4, -1, -1))
    for i, tp in enumerate(stacked):
        np.testing.assert_allclose(mu_k[i].numpy(), tp.policy.act_batch(states.numpy())[0])

    cfg32 = TrainConfig(epochs=3)
    (s32,) = train_policies([small], [4], cfg32)
    r32 = train_reference(small, 4, cfg32)
    np.testing.assert_allclose(s32.loss_curve, r32.loss_curve, rtol=1e-5)


def test_stacked_equals_reference_three_sizes_six_models():
    """Six models in two worker threads of three stacked models each, as in the three-seed
    reproduction, over three data sets of 5, 2 and 1 batches per epoch, so the Adam calls of
    an epoch cover three different sets of models. Also a depth (two hidden layers) and a mean
    head (unsquashed) other than the default. Each equals the textbook loop in float64."""
    sets = [
        build_dataset(synthetic_episodes(5, 20), name="five"),  # 295 samples
        build_dataset(synthetic_episodes(2, 21), name="two"),  # 118 samples
        build_dataset(synthetic_episodes(1, 22), name="one"),  # 59 samples
    ]
    pc = PolicyConfig(hidden=(48, 40), squash_means=False)
    cfg = TrainConfig(epochs=3, dtype="float64", workers=2, policy=pc)
    stacked = train_policies(sets, [1, 2], cfg)
    assert [(p.dataset_name, p.seed) for p in stacked] == [
        (name, seed) for name in ("five", "two", "one") for seed in (1, 2)
    ]
    assert {p.metadata["worker_threads"] for p in stacked} == {2}
    for tp in stacked:
        ds = next(d for d in sets if d.name == tp.dataset_name)
        ref = train_reference(ds, tp.seed, cfg)
        diff = (ref.policy.model.flat - tp.policy.model.flat).abs().max().item()
        assert diff < 1e-10, (tp.dataset_name, tp.seed, diff)
        np.testing.assert_allclose(tp.loss_curve, ref.loss_curve, rtol=1e-10)


def test_cancellation_stops_between_epochs():
    ds = build_dataset(synthetic_episodes(2, 4))
    calls: list[int] = []

    def progress(epoch, losses):
        calls.append(epoch)
        assert len(losses) == 2 and all(np.isfinite(losses))

    out = train_policies(
        [ds],
        [0, 1],
        TrainConfig(epochs=50, policy=SMALL),
        progress=progress,
        should_stop=lambda: len(calls) >= 2,
    )
    assert calls == [1, 2]
    for tp in out:
        assert tp.cancelled and tp.epochs_completed == 2 and len(tp.loss_curve) == 2
        assert tp.metadata["cancelled"] is True


def test_seeded_runs_are_reproducible():
    ds = build_dataset(synthetic_episodes(3, 5))
    cfg = TrainConfig(epochs=2, policy=SMALL)
    a = train_policies([ds], [7, 8], cfg)
    b = train_policies([ds], [7], cfg)
    assert torch.equal(a[0].policy.model.flat, b[0].policy.model.flat)
    assert a[0].loss_curve == b[0].loss_curve
    assert not torch.equal(a[0].policy.model.flat, a[1].policy.model.flat)


def test_nll_decreases_on_learnable_mapping():
    train = build_dataset(synthetic_episodes(20, 6), label_offset=0)
    (tp,) = train_policies([train], [0], TrainConfig(epochs=30))
    curve = tp.loss_curve
    assert curve[-1] < curve[0] - 3.0
    # Adam's steps are noisy epoch to epoch; the trend over the run must be down.
    assert np.mean(curve[-5:]) < np.mean(curve[5:10]) < np.mean(curve[:5])
    # It generalises: held-out episodes are imitated far better than by the mean action.
    test = synthetic_episodes(5, 99)
    mean_action = train.actions.numpy().mean(0)
    e_model = np.mean([episode_imitation_error(tp.policy, ep)[0] for ep in test])
    e_const = np.mean([np.linalg.norm(ep["joints"] - mean_action, axis=1).mean() for ep in test])
    assert e_model < 0.25 * e_const


# --- evaluation ----------------------------------------------------------------------------


def numpy_policy_mean(pol: LoadedPolicy, states: np.ndarray) -> np.ndarray:
    """An independent forward pass in float64 numpy from the stored parameter vector."""
    cfg = pol.config
    flat = pol.model.flat[0].double().numpy()
    x = (states - pol.model.obs_mean[0].double().numpy()) / pol.model.obs_std[0].double().numpy()
    off = 0
    sizes = cfg.layer_sizes
    for li, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        w = flat[off : off + n_in * n_out].reshape(n_in, n_out)
        off += n_in * n_out
        b = flat[off : off + n_out]
        off += n_out
        x = x @ w + b
        if li < len(sizes) - 2:
            x = np.maximum(x, 0)
    lim = np.array(cfg.joint_limits)
    return lim.mean(1) + (lim[:, 1] - lim[:, 0]) / 2 * np.tanh(x[:, :6])


def test_e_imit_equals_direct_numpy(published):
    woz = [e for e in published.episodes if e.condition == "wizard_of_oz"]
    assert len(woz) == 16
    pol = random_policy(seed=3)
    for offset in (0, 1):
        errs = imitation_errors(pol, woz, label_offset=offset)
        for ep, err in zip(woz, errs, strict=True):
            obs, joints = ep.arrays["observation"], ep.arrays["joints"]
            states = np.array(
                [np.concatenate([obs[max(t - k, 0)] for k in range(9, -1, -1)]) for t in range(60)]
            )
            n = 60 - offset
            mu = numpy_policy_mean(pol, states[:n])
            direct = np.mean(np.sqrt(((mu - joints[offset : offset + n]) ** 2).sum(1)))
            assert err.steps == n
            assert err.error == pytest.approx(direct, rel=1e-5)
    flagged = [e for e in errs if "frozen_pose" in e.flags]
    assert [e.subject for e in flagged] == [1]
    assert 1 not in per_participant(errs, exclude_flags=("frozen_pose",))


def test_per_participant_mean_and_paired_test_against_pingouin():
    errs = imitation_errors(random_policy(), [])
    assert errs == []
    from app.bc.evaluate import EpisodeError

    errs = [
        EpisodeError(2, 1.0, 60, ()),
        EpisodeError(2, 3.0, 60, ()),
        EpisodeError(1, 5.0, 60, ("frozen_pose",)),
    ]
    assert per_participant(errs) == {1: 5.0, 2: 2.0}
    rng = np.random.default_rng(0)
    a = rng.normal(0.4, 0.1, 16)
    b = a + rng.normal(0.05, 0.05, 16)
    res = paired_test(a, b)
    pg = pingouin.ttest(a, b, paired=True)
    assert res.t == pytest.approx(float(pg["T"].iloc[0]), rel=1e-10)
    assert res.df == int(pg["dof"].iloc[0]) == 15
    assert res.p == pytest.approx(float(pg["p_val"].iloc[0]), rel=1e-8)
    d = a - b
    assert res.d_z == pytest.approx(d.mean() / d.std(ddof=1), rel=1e-12)
    # For paired data t = d_z · √n.
    assert res.t == pytest.approx(res.d_z * math.sqrt(16), rel=1e-10)


def test_compare_models_pairs_participants(published):
    woz = [e for e in published.episodes if e.condition == "wizard_of_oz"]
    pa, pb = random_policy(seed=1), random_policy(seed=2)
    comp = compare_models(pa, pb, woz, exclude_flags=("frozen_pose",))
    assert comp.subjects == list(range(2, 17))
    direct_a = per_participant(imitation_errors(pa, woz), ("frozen_pose",))
    np.testing.assert_allclose(comp.errors_a, [direct_a[s] for s in comp.subjects])
    assert comp.test.n == 15 and comp.test.df == 14
    pb.metadata["label_offset"] = 1
    with pytest.raises(ValueError):
        compare_models(pa, pb, woz)
