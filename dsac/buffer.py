"""Uniform experience replay, the only module dsac's agents share (thesis Sec. 4.1).

Storage is a set of preallocated numpy arrays (obs, action, reward, next_obs, terminated) written as a
ring. Bootstrapping masks use `terminated` only: an episode cut by a time limit (`truncated`) still
bootstraps from its true final observation, which the agent stores as `next_obs` (gymnasium hands it
back from `step` before any reset), never the observation of the next episode's reset.

The buffer owns its `np.random.Generator`; `state_dict()` captures contents, position, size and the
generator, so the first `sample` after `load_state_dict` equals the one the saved buffer would draw.
A state dict holds only tensors, ints and strings, so it loads with `torch.load(weights_only=True)`.
"""

from __future__ import annotations

import json
import math
from typing import NamedTuple, Sequence

import numpy as np
import torch


class Batch(NamedTuple):
    """A minibatch of transitions as torch tensors on the buffer's device."""

    obs: torch.Tensor  # (B, *obs_shape) float32
    actions: torch.Tensor  # (B,) int64 for discrete actions, (B, *action_shape) float32 otherwise
    rewards: torch.Tensor  # (B,) float32
    next_obs: torch.Tensor  # (B, *obs_shape) float32
    terminated: torch.Tensor  # (B,) float32, 1.0 where the episode ended in a terminal state


class ReplayBuffer:
    """Fixed-capacity ring buffer of transitions with its own random generator.

    Args:
        capacity: maximum number of transitions kept; the oldest is overwritten first.
        obs_shape: shape of one observation.
        action_shape: shape of one continuous action (Box); give this or `n_actions`.
        n_actions: number of discrete actions (Discrete); actions are stored as int64 indices.
        seed: seed of the sampling generator.
        device: torch device of the sampled tensors.
    """

    def __init__(
        self,
        capacity: int,
        obs_shape: Sequence[int],
        action_shape: Sequence[int] | None = None,
        n_actions: int | None = None,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ):
        if not isinstance(capacity, (int, np.integer)) or isinstance(capacity, bool) or capacity < 1:
            raise ValueError(f"ReplayBuffer: capacity must be an integer >= 1, got {capacity!r}")
        if (action_shape is None) == (n_actions is None):
            raise ValueError("ReplayBuffer: give exactly one of action_shape (Box) or n_actions (Discrete)")
        if n_actions is not None and n_actions < 1:
            raise ValueError(f"ReplayBuffer: n_actions must be >= 1, got {n_actions}")
        self.capacity = int(capacity)
        self.obs_shape = tuple(int(d) for d in obs_shape)
        self.discrete = n_actions is not None
        self.n_actions = n_actions
        self.action_shape = () if self.discrete else tuple(int(d) for d in action_shape)
        self.device = torch.device(device)
        self.obs = np.zeros((self.capacity, *self.obs_shape), dtype=np.float32)
        self.next_obs = np.zeros((self.capacity, *self.obs_shape), dtype=np.float32)
        action_dtype = np.int64 if self.discrete else np.float32
        self.actions = np.zeros((self.capacity, *self.action_shape), dtype=action_dtype)
        self.rewards = np.zeros(self.capacity, dtype=np.float32)
        self.terminated = np.zeros(self.capacity, dtype=np.float32)
        self.pos = 0  # next slot to write
        self.size = 0  # number of valid transitions
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self.size

    def add(self, obs, action, reward: float, next_obs, terminated: bool) -> int:
        """Store one transition; returns its slot. `terminated` is the env's terminal flag, not
        `terminated or truncated`."""
        obs = np.asarray(obs, dtype=np.float32)
        next_obs = np.asarray(next_obs, dtype=np.float32)
        if obs.shape != self.obs_shape or next_obs.shape != self.obs_shape:
            raise ValueError(
                f"ReplayBuffer.add: obs shape {obs.shape} / next_obs shape {next_obs.shape}, "
                f"expected {self.obs_shape}"
            )
        if not np.isfinite(obs).all():
            raise ValueError(f"ReplayBuffer.add: non-finite value in obs: {obs}")
        if not np.isfinite(next_obs).all():
            raise ValueError(f"ReplayBuffer.add: non-finite value in next_obs: {next_obs}")
        reward = float(reward)
        if not math.isfinite(reward):
            raise ValueError(f"ReplayBuffer.add: non-finite reward {reward}")
        if not self.discrete:
            action = np.asarray(action, dtype=np.float32)
            if action.shape != self.action_shape:
                raise ValueError(f"ReplayBuffer.add: action shape {action.shape}, "
                                 f"expected {self.action_shape}")
            if not np.isfinite(action).all():
                raise ValueError(f"ReplayBuffer.add: non-finite value in action: {action}")
        i = self.pos
        self.obs[i] = obs
        self.next_obs[i] = next_obs
        self.actions[i] = action
        self.rewards[i] = reward
        self.terminated[i] = float(bool(terminated))
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        return i

    def sample(self, batch_size: int) -> Batch:
        """Draw `batch_size` transitions uniformly with replacement."""
        return self.take(self.sample_indices(batch_size))

    def sample_indices(self, batch_size: int) -> np.ndarray:
        """The slots `sample` draws: (batch_size,) int64, uniform with replacement over the stored ones."""
        if batch_size < 1:
            raise ValueError(f"ReplayBuffer.sample: batch_size must be >= 1, got {batch_size}")
        if batch_size > self.size:
            raise ValueError(
                f"ReplayBuffer.sample: batch_size {batch_size} > {self.size} stored transitions"
            )
        return self.rng.integers(0, self.size, size=batch_size)

    def take(self, indices: np.ndarray) -> Batch:
        """The transitions at `indices` (slots from `sample_indices`) as a Batch on the device."""
        # np.take: faster than a[indices]
        batch = Batch(*(torch.from_numpy(np.take(a, indices, axis=0)) for a in self._arrays()))
        if self.device.type != "cpu":
            batch = Batch(*(t.to(self.device) for t in batch))
        return batch

    def _arrays(self) -> tuple[np.ndarray, ...]:
        # in Batch field order
        return self.obs, self.actions, self.rewards, self.next_obs, self.terminated

    def state_dict(self) -> dict:
        """Contents (the filled part only), position, size and generator state; weights_only-safe."""
        n = self.size
        return {
            "capacity": self.capacity,
            "pos": self.pos,
            "size": n,
            "obs": torch.from_numpy(self.obs[:n].copy()),
            "next_obs": torch.from_numpy(self.next_obs[:n].copy()),
            "actions": torch.from_numpy(self.actions[:n].copy()),
            "rewards": torch.from_numpy(self.rewards[:n].copy()),
            "terminated": torch.from_numpy(self.terminated[:n].copy()),
            "rng": json.dumps(self.rng.bit_generator.state),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a `state_dict()`; the capacity and shapes must match this buffer's."""
        if int(state["capacity"]) != self.capacity:
            raise ValueError(
                f"ReplayBuffer.load_state_dict: capacity {state['capacity']} != this buffer's {self.capacity}"
            )
        n = int(state["size"])
        for name in ("obs", "next_obs", "actions", "rewards", "terminated"):
            src = state[name].numpy()
            dst = getattr(self, name)
            if src.shape[1:] != dst.shape[1:]:
                raise ValueError(
                    f"ReplayBuffer.load_state_dict: {name} has shape {src.shape[1:]} per item, "
                    f"expected {dst.shape[1:]}"
                )
            dst[:n] = src
        self.size = n
        self.pos = int(state["pos"])
        self.rng.bit_generator.state = json.loads(state["rng"])
