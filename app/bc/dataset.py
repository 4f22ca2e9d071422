"""(state, action) pairs for behavioural cloning, built from recorded episodes.

An episode is a dict of arrays as in ``PublishedEpisode.arrays``: "observation" (T, 6) — the
human's right wrist xyz then right elbow xyz — and "joints" (T, 6), the robot's joints.

* **State.** s_t = [P_{t-w+1} … P_t], the last w observation rows, oldest first, flattened to
  w·6 numbers (FRAMEWORK.md: w = 10 → 60).
* **Padding** (``pad``) for t < w − 1, where the window reaches before the episode start:
  ``"repeat_first"`` (default) repeats the first row. Episodes start at rest and the person
  stands still for several steps (DATA-FORMAT.md §2), so a constant history is what the
  unobserved past most plausibly was, and it is also what a controller can build at run time
  (app.bc.policy.StateWindow). ``"zeros"`` fills with 0, which in the MediaPipe world frame is a
  real position (the hip centre) that a person's wrist never holds, so it creates inputs off the
  data distribution. ``"drop"`` keeps only t ≥ w − 1 and loses the first w − 1 steps of each
  episode.
* **Label** (``label_offset``): the action paired with s_t is joints[t + label_offset]. The
  joints recorded at step t were read *before* that step's command was sent, so the wizard's
  reaction to what was seen at t appears in the recording at t + 1 (DATA-FORMAT.md §3). The
  default is therefore 1; with it the last step has no label and is dropped. 0 reproduces the
  recorded pairing literally.

Everything is kept in one float32 tensor ``data`` (N, state_dim + action_dim); ``states`` and
``actions`` are views of it, and ``episode`` / ``step`` say where each row came from.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import cast

import numpy as np
import torch

from app.domain.tasks import FISTBUMP

PAD_RULES = ("repeat_first", "zeros", "drop")


@dataclass
class BCDataset:
    data: torch.Tensor  # (N, state_dim + action_dim) float32
    state_dim: int
    episode: torch.Tensor  # (N,) int64: index of the source episode in the input list
    step: torch.Tensor  # (N,) int64: t of s_t within its episode
    window: int
    label_offset: int
    pad: str
    n_episodes: int
    name: str = ""
    episode_ids: list[str] = field(default_factory=list)

    @property
    def states(self) -> torch.Tensor:
        return self.data[:, : self.state_dim]

    @property
    def actions(self) -> torch.Tensor:
        return self.data[:, self.state_dim :]

    def __len__(self) -> int:
        return int(self.data.shape[0])

    def describe(self) -> dict[str, object]:
        return {
            "name": self.name,
            "samples": len(self),
            "episodes": self.n_episodes,
            "window": self.window,
            "label_offset": self.label_offset,
            "pad": self.pad,
            "episode_ids": list(self.episode_ids),
        }


def stack_windows(observation: np.ndarray, window: int, pad: str) -> np.ndarray:
    """(T, d) poses → (T', window·d) stacked states, oldest row first (T' = T unless "drop")."""
    obs = np.asarray(observation, dtype=np.float64)
    if obs.ndim != 2 or obs.shape[0] == 0:
        raise ValueError(f"observation must be a non-empty (T, d) array, got {obs.shape}")
    if window < 1:
        raise ValueError("window must be at least 1")
    if pad not in PAD_RULES:
        raise ValueError(f"pad must be one of {PAD_RULES}, got {pad!r}")
    n_pad = window - 1
    if pad == "repeat_first":
        padded = np.concatenate([np.repeat(obs[:1], n_pad, axis=0), obs])
    elif pad == "zeros":
        padded = np.concatenate([np.zeros((n_pad, obs.shape[1])), obs])
    else:
        padded = obs
    # Row t of the view is padded[t : t + window], i.e. poses t-w+1 .. t of the episode.
    win = np.lib.stride_tricks.sliding_window_view(padded, window, axis=0)  # (T', d, w)
    return win.transpose(0, 2, 1).reshape(win.shape[0], -1)


def episode_pairs(
    arrays: Mapping[str, np.ndarray],
    window: int = FISTBUMP.window,
    label_offset: int = 1,
    pad: str = "repeat_first",
    observation_key: str = "observation",
    action_key: str = "joints",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One episode's (states, actions, steps) as float64 / int arrays."""
    if label_offset not in (0, 1):
        raise ValueError("label_offset must be 0 or 1")
    obs = np.asarray(arrays[observation_key], dtype=np.float64)
    act = np.asarray(arrays[action_key], dtype=np.float64)
    if act.ndim != 2 or act.shape[0] != obs.shape[0]:
        raise ValueError(f"{action_key} must have one row per {observation_key} row")
    states = stack_windows(obs, window, pad)
    first = window - 1 if pad == "drop" else 0
    steps = np.arange(first, obs.shape[0])
    keep = steps + label_offset < obs.shape[0]
    steps = steps[keep]
    return states[keep], act[steps + label_offset], steps


def build_dataset(
    episodes: Sequence[Mapping[str, np.ndarray]],
    window: int = FISTBUMP.window,
    label_offset: int = 1,
    pad: str = "repeat_first",
    name: str = "",
    episode_ids: Sequence[str] | None = None,
    observation_key: str = "observation",
    action_key: str = "joints",
) -> BCDataset:
    """All (s_t, a_t) pairs of ``episodes`` in one float32 tensor (see the module docstring)."""
    if not episodes:
        raise ValueError("no episodes")
    if episode_ids is not None and len(episode_ids) != len(episodes):
        raise ValueError("episode_ids needs one id per episode")
    parts, ep_idx, step_idx = [], [], []
    state_dim: int | None = None
    for i, arrays in enumerate(episodes):
        s, a, t = episode_pairs(arrays, window, label_offset, pad, observation_key, action_key)
        if state_dim is None:
            state_dim = s.shape[1]
        elif s.shape[1] != state_dim:
            raise ValueError(f"episode {i}: pose width differs from the first episode's")
        parts.append(np.concatenate([s, a], axis=1))
        ep_idx.append(np.full(len(t), i))
        step_idx.append(t)
    data = torch.from_numpy(np.concatenate(parts).astype(np.float32))
    return BCDataset(
        data=data,
        state_dim=int(cast(int, state_dim)),  # set by the first of the (non-empty) episodes
        episode=torch.from_numpy(np.concatenate(ep_idx).astype(np.int64)),
        step=torch.from_numpy(np.concatenate(step_idx).astype(np.int64)),
        window=window,
        label_offset=label_offset,
        pad=pad,
        n_episodes=len(episodes),
        name=name,
        episode_ids=list(episode_ids) if episode_ids is not None else [],
    )
