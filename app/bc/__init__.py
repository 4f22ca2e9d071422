"""Behavioural cloning for the evaluation study (FRAMEWORK.md): dataset, policy, training,
evaluation. No database code: callers pass episodes in and get models and numbers out."""

from app.bc.dataset import BCDataset, build_dataset, episode_pairs, stack_windows
from app.bc.evaluate import (
    Comparison,
    EpisodeError,
    PairedTest,
    compare_models,
    episode_imitation_error,
    imitation_errors,
    paired_test,
    per_participant,
)
from app.bc.policy import (
    JOINT_NAMES,
    PEPPER_JOINT_LIMITS,
    LoadedPolicy,
    PolicyConfig,
    StateWindow,
    load_policy,
    save_policy,
)
from app.bc.train import TrainConfig, TrainedPolicy, train_policies, train_reference

__all__ = [
    "JOINT_NAMES",
    "PEPPER_JOINT_LIMITS",
    "BCDataset",
    "Comparison",
    "EpisodeError",
    "LoadedPolicy",
    "PairedTest",
    "PolicyConfig",
    "StateWindow",
    "TrainConfig",
    "TrainedPolicy",
    "build_dataset",
    "compare_models",
    "episode_imitation_error",
    "episode_pairs",
    "imitation_errors",
    "load_policy",
    "paired_test",
    "per_participant",
    "save_policy",
    "stack_windows",
    "train_policies",
    "train_reference",
]
