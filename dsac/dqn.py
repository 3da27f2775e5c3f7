"""DQN: deep Q-learning with experience replay and a hard-copied target network.

Thesis Algorithm 1.4 (after Mnih et al., 2015). Every env step t:

    a_t   = epsilon-greedy w.r.t. q(s_t, ., theta)              (line 3; see `act_with_target`)
    store (s_t, a_t, r_t, s_{t+1}, terminated_t) in B           (line 4)
    L     = mean_i (r_i + gamma (1 - d_i) max_a' q(s'_i, a', theta^-) - q(s_i, a_i, theta))^2   (line 6)
    Adam step on L                                              (line 7)
    every C steps: theta^- <- theta                             (lines 9-10)

Choices where the thesis is silent or ambiguous (each is a config field, each is tested):
- Line 3 acts with the target network theta^- ("theta^- determines the policy"). Mnih et al. and SB3 act
  with the online network. Default `act_with_target=False` (standard DQN, comparable with SB3);
  `act_with_target=True` is the thesis's reading. With C=1 the two coincide.
- Squared TD error as in line 6 (`loss="mse"`); `loss="huber"` is SB3's smooth-L1.
- A time-limit truncation bootstraps: d_i is gymnasium's `terminated`, never `truncated`.
- Updates start at `learning_starts` and once the buffer holds a batch.

Not in the thesis: advantage learning (`advantage_learning` = alpha > 0; Bellemare et al., 2016,
"Increasing the action gap"). The target of line 6 loses alpha times the action gap of a_i at s_i under
the target network,

    y_i = r_i + gamma (1 - d_i) max_a' q(s'_i, a', theta^-)
          - alpha (max_b q(s_i, b, theta^-) - q(s_i, a_i, theta^-)),

which keeps the greedy action's value and widens the gaps to the others (1 / (1 - alpha) times the gaps of
the Bellman backups at the fixed point). alpha = 0 (default) is Algorithm 1.4 and runs exactly its code path.

Speed (the "Speed" section at the end of the class; docs/speed.md has the measurements): theta^- is fixed
for C steps, so max_a' q(s', a', theta^-) of a stored transition is a constant between two copies; where
that is less work, it is computed once per copy for the whole buffer (`cache_target_values`), and acting
uses a one-row numpy forward on views of the live weights. Both give the targets of the literal update up
to float rounding (tests/test_dqn.py).

This file is also the origin of the harness below the banner, which every agent file copies verbatim.

Run: python -m dsac.dqn --env cartpole --total-steps 50000
"""

from __future__ import annotations

import argparse
import ast
import copy
import csv
import dataclasses
import difflib
import inspect
import json
import math
import os
import pickle
import shlex
import shutil
import signal
import sys
import threading
import time
import warnings
import zipfile
from collections import deque
from dataclasses import asdict, dataclass
from itertools import pairwise
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import envs
from dsac.buffer import ReplayBuffer
from envs.viz import end_cause


@dataclass
class DQNConfig:
    """DQN hyperparameters. Defaults: thesis Table A.1 (CartPole-v1)."""

    learning_rate: float = 2.5e-4
    """Adam step size (thesis `lr`)."""
    buffer_size: int = 10_000
    """Replay buffer capacity (thesis `buffer_size`)."""
    learning_starts: int = 257
    """Env steps before the first gradient step (thesis `learning_starts`); updates also wait for a batch."""
    batch_size: int = 256
    """Minibatch size n (thesis `sampling_size`)."""
    gamma: float = 0.99
    """Discount factor (thesis `gamma`)."""
    train_freq: int = 1
    """Env steps between two rounds of gradient steps."""
    gradient_steps: int = 1
    """Gradient steps per round."""
    target_update_interval: int = 100
    """Env steps between hard copies theta^- <- theta (thesis inertia `C`)."""
    exploration_initial_eps: float = 1.0
    """Epsilon at step 0 (thesis `eps_start`)."""
    exploration_final_eps: float = 0.05
    """Epsilon after the decay (thesis `eps_end`)."""
    exploration_steps: int = 5000
    """Env steps of the linear epsilon decay (thesis `eps_coolsteps`)."""
    hidden_sizes: tuple[int, ...] = (128, 128)
    """Widths of the hidden ReLU layers of the Q-network (thesis `q_net`)."""
    loss: str = "mse"
    """TD loss: 'mse' (squared error, Algorithm 1.4 line 6) or 'huber' (smooth L1, as SB3)."""
    max_grad_norm: float | None = None
    """Clip the gradient norm to this value; None disables clipping (the thesis does not clip)."""
    act_with_target: bool = False
    """Act greedily w.r.t. the target network, as Algorithm 1.4 line 3 writes; False: online network."""
    cache_target_values: bool = True
    """Exact speed-up: max_a' q(s', a', theta^-) of the whole buffer once per copy where that is less work."""
    advantage_learning: float = 0.0
    """alpha in [0, 1) of advantage learning (not in the thesis; Bellemare et al., 2016); 0: Algorithm 1.4."""
    seed: int = 0
    """Seed of the network initialisation, exploration, replay sampling and the env."""
    device: str = "auto"
    """Torch device: 'auto' (CUDA where available, else the CPU), 'cpu', 'cuda' or 'cuda:1' ..."""


# Presets keyed by `envs` alias: thesis Tables A.1 (CartPole-v1), A.10 (cruise control), A.16 (lane keeping
# relative). Explicit overrides win over a preset.
PRESETS: dict[str, dict] = {
    "cartpole": dict(target_update_interval=100),
    "cruisecontrol": dict(
        target_update_interval=2000, exploration_steps=20_000, hidden_sizes=(512, 512, 512)
    ),
    "lanekeeping-relative": dict(
        target_update_interval=50, exploration_steps=40_000, hidden_sizes=(512, 512, 512)
    ),
}


# ----------------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------------


class MLP(nn.Module):
    """Linear-ReLU stack (the thesis's `LinearNet`); forward calls F.linear directly (fewer module calls)."""

    def __init__(self, in_dim: int, hidden_sizes: tuple[int, ...], out_dim: int):
        super().__init__()
        widths = [in_dim, *hidden_sizes, out_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in pairwise(widths))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        *hidden, last = self.layers
        for layer in hidden:
            # in place: addmm keeps its inputs, not its output
            x = F.linear(x, layer.weight, layer.bias).relu_()
        return F.linear(x, last.weight, last.bias)


# ----------------------------------------------------------------------------------------------------
# Losses (B: batch, A: actions)
# ----------------------------------------------------------------------------------------------------


def dqn_target(rewards, next_v_target, terminated, gamma: float):
    """TD target of thesis Algorithm 1.4 line 6: y = r + gamma * (1 - terminated) * max_a' q(s', a', theta^-).

    rewards, next_v_target, terminated: (B,) float32 torch tensors or numpy arrays; returns (B,) of the same
    kind. Both kinds run the same float32 operations in the same order, so they give the same bits (tested):
    DQN computes y in numpy where max_a' q(s', a', theta^-) comes from its target-value cache.
    """
    return rewards + gamma * (1.0 - terminated) * next_v_target


def action_gap(q_values: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Action gap of a_i at s_i: max_b q(s_i, b) - q(s_i, a_i) >= 0 (0 for the greedy action).

    q_values: (B, A); actions: (B,) int64; returns (B,).
    """
    return q_values.max(dim=1).values - q_values.gather(1, actions.long().unsqueeze(1)).squeeze(1)


def advantage_learning_target(target, gap_target, alpha: float):
    """Advantage learning (Bellemare et al., 2016, the operator T_AL applied with theta^-): y - alpha * gap.

    target: (B,) y of `dqn_target`; gap_target: (B,) `action_gap` of q(s, ., theta^-) at the stored actions.
    float32 torch tensors or numpy arrays, like `dqn_target` (the same bits for both kinds, tested).
    """
    return target - alpha * gap_target


def dqn_loss(q_values: torch.Tensor, actions: torch.Tensor, target: torch.Tensor,
             loss: str = "mse") -> torch.Tensor:
    """TD loss of thesis Algorithm 1.4 line 6: L = (1/B) sum_i (y_i - q(s_i, a_i, theta))^2.

    q_values: (B, A) online q(s, .); actions: (B,) int64; target: (B,) y from `dqn_target`, a constant.
    Returns the scalar mean over the batch of (y - q(s, a))^2 (or its Huber version).
    """
    q_sa = q_values.gather(1, actions.long().unsqueeze(1)).squeeze(1)  # (B,)
    target = target.detach()
    if loss == "mse":
        return F.mse_loss(q_sa, target)
    if loss == "huber":
        return F.smooth_l1_loss(q_sa, target)
    raise ValueError(f"dqn_loss: unknown loss {loss!r}; use 'mse' or 'huber'")


# ----------------------------------------------------------------------------------------------------
# The agent
# ----------------------------------------------------------------------------------------------------


class DQN:
    """DQN agent (thesis Algorithm 1.4). `DQN(env, env_kwargs=None, **overrides)`; see `DQNConfig` for the
    fields. `env_kwargs` go to `gymnasium.make` with an env name (the eval env and `load` use them too)."""

    NAME = "DQN"
    CONFIG = DQNConfig
    PRESETS = PRESETS
    ACTION_SPACE = gym.spaces.Discrete
    METRICS = ("step", "time", "loss", "q_mean", "epsilon", "steps_per_s", "episodes")

    def __init__(self, env, env_kwargs: dict | None = None, **overrides):
        setup_agent(self, env, env_kwargs, overrides)
        cfg = self.config
        self._check_config()
        n_obs = int(np.prod(self.env.observation_space.shape))
        n_actions = int(self.env.action_space.n)
        torch.manual_seed(cfg.seed)
        self.q_net = MLP(n_obs, cfg.hidden_sizes, n_actions).to(self.device)
        self.target_net = copy.deepcopy(self.q_net).requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.q_net.parameters(), lr=cfg.learning_rate, fused=True)
        self.buffer = ReplayBuffer(cfg.buffer_size, self.env.observation_space.shape, n_actions=n_actions,
                                   seed=cfg.seed, device=self.device)
        self.rng = np.random.default_rng(cfg.seed)  # exploration
        self.generator = None  # no torch randomness after the initialisation: checkpoints keep torch's global
        # Speed section: max_a' q(s', a', theta^-) per buffer slot, valid for the current target net, and with
        # advantage learning the action gap per slot; used where one pass over the buffer per copy costs fewer
        # rows than a target forward per minibatch
        self._target_values = np.zeros(cfg.buffer_size, dtype=np.float32)
        self._target_gaps = np.zeros(cfg.buffer_size if cfg.advantage_learning else 0, dtype=np.float32)
        rows_per_copy = cfg.target_update_interval * cfg.batch_size * cfg.gradient_steps / cfg.train_freq
        self._use_target_cache = cfg.cache_target_values and cfg.buffer_size < rows_per_copy
        self._numpy_views: dict = {}  # id(net) -> (parameters, their data pointers, numpy views); `_q_one`

    def _check_config(self) -> None:
        cfg, space = self.config, self.env.action_space
        if not isinstance(space, gym.spaces.Discrete):
            raise ValueError(f"DQN: needs a Discrete action space, got {space}")
        check_flat_box_observations("DQN", self.env.observation_space)
        check_config("DQN", [
            *common_checks(cfg),
            (0.0 <= cfg.exploration_initial_eps <= 1.0, "exploration_initial_eps must be in [0, 1]"),
            (0.0 <= cfg.exploration_final_eps <= 1.0, "exploration_final_eps must be in [0, 1]"),
            (cfg.exploration_steps >= 0, f"exploration_steps must be >= 0, got {cfg.exploration_steps}"),
            (widths_ok(cfg.hidden_sizes), f"hidden_sizes must be positive widths, got {cfg.hidden_sizes}"),
            (cfg.loss in ("mse", "huber"), f"loss must be 'mse' or 'huber', got {cfg.loss!r}"),
            (0.0 <= cfg.advantage_learning < 1.0,
             f"advantage_learning must be in [0, 1), got {cfg.advantage_learning}"),
        ])

    # -- acting --------------------------------------------------------------------------------------

    @property
    def epsilon(self) -> float:
        """Linear decay from exploration_initial_eps to exploration_final_eps over exploration_steps."""
        cfg = self.config
        frac = min(1.0, self.num_timesteps / cfg.exploration_steps) if cfg.exploration_steps else 1.0
        return cfg.exploration_initial_eps + frac * (cfg.exploration_final_eps - cfg.exploration_initial_eps)

    def _predict(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """Actions (B,) int64 for checked observations (B, obs_dim): greedy w.r.t. the online network, or
        epsilon-greedy with the current epsilon (`predict`, in the contract below, checks and shapes)."""
        with torch.no_grad():
            q = self.q_net(torch.as_tensor(obs, device=self.device))  # (B, A)
        actions = q.argmax(dim=1).cpu().numpy()
        if not deterministic:
            explore = self.rng.random(len(actions)) < self.epsilon
            actions = np.where(explore, self.rng.integers(self.env.action_space.n, size=len(actions)),
                               actions)
        return actions

    def _act(self, obs: np.ndarray) -> int:
        """Algorithm 1.4 line 3: epsilon-greedy w.r.t. the online (or, optionally, the target) network."""
        if self.rng.random() < self.epsilon:
            return int(self.rng.integers(self.env.action_space.n))
        net = self.target_net if self.config.act_with_target else self.q_net
        return int(np.argmax(self._q_one(obs, net)))

    def _store(self, obs: np.ndarray, action, reward, next_obs: np.ndarray, terminated: bool) -> None:
        """Algorithm 1.4 line 4 (and, with the target cache, the new slot's cached target values)."""
        slot = self.buffer.add(obs, action, reward, next_obs, terminated)
        if self._use_target_cache:
            if self.config.advantage_learning:
                q_target = self._q_one(obs, self.target_net)  # (A,) at s_t
                self._target_gaps[slot] = q_target.max() - q_target[action]
            self._target_values[slot] = self._q_one(next_obs, self.target_net).max()

    # -- the update ----------------------------------------------------------------------------------

    def train(self, gradient_steps: int) -> list[tuple[float, float]]:
        """`gradient_steps` gradient steps on replay minibatches (Algorithm 1.4 lines 5-7).

        Returns (loss, mean q) of each step.
        """
        cfg, buf = self.config, self.buffer
        stats = []
        for _ in range(gradient_steps):
            indices = buf.sample_indices(cfg.batch_size)  # (B,)
            if self._use_target_cache:  # the same y from the cached max_a' q(s', a', theta^-) (Speed section)
                obs, actions, target = self._cached_target(indices)
            else:
                batch = buf.take(indices)
                obs, actions = batch.obs, batch.actions
                with torch.no_grad():
                    next_v = self.target_net(batch.next_obs).max(dim=1).values  # (B,) line 6
                    target = dqn_target(batch.rewards, next_v, batch.terminated, cfg.gamma)  # (B,)
                    if cfg.advantage_learning:
                        gap = action_gap(self.target_net(obs), actions)  # (B,)
                        target = advantage_learning_target(target, gap, cfg.advantage_learning)
            q = self.q_net(obs)  # (B, A)
            loss = dqn_loss(q, actions, target, cfg.loss)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()  # line 7
            if cfg.max_grad_norm is not None:
                nn.utils.clip_grad_norm_(self.q_net.parameters(), cfg.max_grad_norm)
            self.optimizer.step()
            self.n_updates += 1
            loss_value = check_finite_loss("DQN", loss.item(), self.num_timesteps)
            stats.append((loss_value, q.detach().mean().item()))
        return stats

    def _update_targets(self, ready: bool) -> None:
        """Algorithm 1.4 lines 9-10: every C env steps, theta^- <- theta (from the first step on)."""
        if self.num_timesteps % self.config.target_update_interval == 0:
            self.target_net.load_state_dict(self.q_net.state_dict())
            if self._use_target_cache:
                self._refresh_target_values()

    def _metric_values(self, stats: list[tuple[float, float]]) -> list:
        """The metrics row's algorithm columns (loss, q_mean, epsilon) over the updates since the last row."""
        losses, q_means = [s[0] for s in stats], [s[1] for s in stats]
        return [float(np.mean(losses)) if losses else "", float(np.mean(q_means)) if q_means else "",
                self.epsilon]

    # -- what a checkpoint holds beyond the harness's counters, generators and buffer -----------------

    def _modules(self) -> dict[str, nn.Module]:
        return {"q_net": self.q_net, "target_net": self.target_net}

    def _optimizers(self) -> dict:
        return {"optimizer": self.optimizer}

    def _extra_state(self) -> dict:
        return {"target_values": torch.from_numpy(self._target_values[:self.buffer.size].copy()),
                "target_gaps": torch.from_numpy(self._target_gaps[:self.buffer.size].copy())}

    def _load_extra_state(self, state: dict, load_buffer: bool) -> None:
        if not load_buffer:
            return
        if "target_values" in state:
            self._target_values[:self.buffer.size] = state["target_values"].numpy()
            if self.config.advantage_learning:
                self._target_gaps[:self.buffer.size] = state["target_gaps"].numpy()
        elif self._use_target_cache:  # a checkpoint from before the cache
            self._refresh_target_values()

    # -- the agent contract: the same in every agent class (tests/test_copies.py) ---------------------

    # Copied from dsac.dqn.DQN.predict
    def predict(self, observation, state=None, episode_start=None, deterministic: bool = False):
        """SB3's `predict`: (action, state) for one observation, (actions, state) for a batch (B, obs_dim).

        deterministic=False acts as in training (sampled, or epsilon-greedy), True greedily. `state` and
        `episode_start` exist for SB3's recurrent policies; these agents have none and pass `state` through.
        """
        return predict_policy(self, observation, state, deterministic)

    # Copied from dsac.dqn.DQN.learn
    def learn(self, total_timesteps: int, callback=None, log_interval: int = 1000, tb_log_name=None,
              reset_num_timesteps: bool = False, progress_bar: bool = False, run_dir=None,
              checkpoint_every: int = 10_000):
        """Train for `total_timesteps` more env steps (SB3's meaning); returns self.

        Unlike SB3, whose default `reset_num_timesteps=True` restarts the step count, a second call
        continues: `learn(k)` then `learn(m)` is bit for bit `learn(k + m)`, schedules included.
        `reset_num_timesteps=True` restarts the step count, the schedules and the episode, as SB3 does (not
        with a run dir).
        `callback(agent)` is called after every env step; returning False stops training (SB3's callback
        objects are refused). With `run_dir`: config.json, episodes.csv, metrics.csv, checkpoint.pt and
        learning_curve.png, a checkpoint at the first episode end after every `checkpoint_every` steps and
        one at the end. With the constructor's `tensorboard_log`: TensorBoard events (CleanRL's tags) in
        `tensorboard_log/<tb_log_name>`. SIGINT / SIGTERM / SIGUSR1 / SIGUSR2 stop the run at the next episode
        end (a second one at once). The loop is `learn_loop`, below the banner; it calls `self.train`.
        """
        return learn_loop(self, total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps,
                          progress_bar, run_dir, checkpoint_every)

    # Copied from dsac.dqn.DQN.evaluate
    def evaluate(self, n_episodes: int = 10, seed: int | None = None, env=None) -> np.ndarray:
        """Returns of `n_episodes` deterministic episodes (default seeds: 10**6 + config seed + i) on `env`
        (alias, id or Env), or else on a new env made from the name this agent was built with, or on a copy
        of the env object it was given (wrappers and make arguments included)."""
        seed = 10**6 + self.config.seed if seed is None else seed
        return evaluate_policy(self, n_episodes, seed, env)["returns"]

    # Copied from dsac.dqn.DQN.state_dict
    def state_dict(self) -> dict:
        """Everything `save` writes: config, networks, optimizers, counters, RNG states, replay buffer."""
        return agent_state_dict(self)

    # Copied from dsac.dqn.DQN.save
    def save(self, path) -> None:
        """Write `state_dict()` atomically; refuses to overwrite a good checkpoint with non-finite weights."""
        save_agent(self, path)

    # Copied from dsac.dqn.DQN.load
    @classmethod
    def load(cls, path, env=None, device: str = "auto", load_buffer: bool = True, env_kwargs=None):
        """Restore a saved agent from a checkpoint file or a run dir (its checkpoint.pt) onto `device`.

        `env` (alias, id or Env) defaults to the one it was trained on (refused where that was an env object,
        which a checkpoint cannot rebuild); `env_kwargs` default to the checkpoint's where `env` does. A
        checkpoint taken at an episode end (the periodic ones are) continues bit-identically; one taken
        mid-episode cannot restore the env's internal state, so the next step starts a new episode.
        """
        return load_agent(cls, path, env, device, load_buffer, env_kwargs)

    # -- Speed: exact shortcuts of the literal update above (tests/test_dqn.py checks they agree) ----------

    def _cached_target(self, indices: np.ndarray):
        """(obs, actions, y) of the minibatch `indices`, y in numpy from the cached max_a' q(s', a', theta^-)
        (and action gaps): the same float32 operations as the literal branch of `train`; s' is not read."""
        cfg, buf = self.config, self.buffer
        obs = torch.from_numpy(np.take(buf.obs, indices, axis=0)).to(self.device)  # (B, obs_dim)
        actions = torch.from_numpy(np.take(buf.actions, indices)).to(self.device)  # (B,)
        target = dqn_target(np.take(buf.rewards, indices), np.take(self._target_values, indices),
                            np.take(buf.terminated, indices), cfg.gamma)  # (B,)
        if cfg.advantage_learning:
            target = advantage_learning_target(target, np.take(self._target_gaps, indices),
                                               cfg.advantage_learning)  # (B,)
        return obs, actions, torch.from_numpy(target).to(self.device)

    def _refresh_target_values(self) -> None:
        """After a hard copy: max_a' q(s', a', theta^-) of every stored s', in chunks of 4096 rows (and, with
        advantage learning, the action gap of every stored (s, a) under theta^-)."""
        buf = self.buffer
        with torch.no_grad():
            for start in range(0, buf.size, 4096):
                stop = min(start + 4096, buf.size)
                next_obs = torch.from_numpy(buf.next_obs[start:stop]).to(self.device)
                values = self.target_net(next_obs).max(dim=1).values  # (chunk,)
                self._target_values[start:stop] = values.cpu().numpy()
                if self.config.advantage_learning:
                    obs = torch.from_numpy(buf.obs[start:stop]).to(self.device)
                    q_target = self.target_net(obs)  # (chunk, A)
                    actions = torch.from_numpy(buf.actions[start:stop]).to(self.device)
                    self._target_gaps[start:stop] = action_gap(q_target, actions).cpu().numpy()

    def _q_one(self, obs: np.ndarray, net: MLP) -> np.ndarray:
        """q(obs, .) (A,) of one observation (obs_dim,). On the CPU a numpy forward on views of the live
        weights (~7x faster than torch's per-op overhead for these tiny products); the same MLP as `net`."""
        if self.device.type != "cpu":
            with torch.no_grad():
                return net(torch.as_tensor(obs, device=self.device).unsqueeze(0))[0].cpu().numpy()
        x = obs
        *hidden, (weight_t, bias) = self._numpy_layers(net)
        for hidden_weight_t, hidden_bias in hidden:
            x = np.maximum(x @ hidden_weight_t + hidden_bias, 0.0)
        return x @ weight_t + bias

    def _numpy_layers(self, net: MLP) -> list[tuple[np.ndarray, np.ndarray]]:
        """(W^T, b) numpy views per layer of `net`, sharing memory with its parameters: optimizer steps and
        load_state_dict write in place, so the views stay current. Rebuilt if a parameter's storage moves
        (the entry keeps the old parameters alive, so another net under a reused id has other pointers)."""
        params, pointers, views = self._numpy_views.get(id(net), ((), None, ()))
        if pointers != [p.data_ptr() for p in params]:
            params = [p for layer in net.layers for p in (layer.weight, layer.bias)]
            views = [(layer.weight.detach().numpy().T, layer.bias.detach().numpy()) for layer in net.layers]
            self._numpy_views[id(net)] = (params, [p.data_ptr() for p in params], views)
        return views


def main(argv=None) -> None:
    cli_main([DQN], argv)


# ====================================================================================================
# Harness: the same in every agent file (tests/test_copies.py checks each copy against dsac.dqn).
# Nothing below is algorithm-specific: construction, input checks, the run loop, checkpoints, the run
# directory, evaluation and the command line. An agent class provides NAME, CONFIG, PRESETS, METRICS,
# _act, _store, train, _update_targets, _metric_values, _modules, _optimizers and _extra_state /
# _load_extra_state; `generator` (a torch.Generator, or None for torch's global one) and `rng`.
# ====================================================================================================


def setup_agent(agent, env, env_kwargs, overrides: dict) -> None:
    """Resolve the env and the config (defaults < the env's preset < overrides) and zero the run state."""
    name = agent.NAME
    if (isinstance(env, str) and env.endswith("Policy")) or isinstance(env_kwargs, gym.Env):
        raise TypeError(f"{name}: dsac agents take the env first and have no policy argument: write "
                        f"{name}(env, **hyperparameters), not SB3's {name}({env!r}, env)")
    agent.tensorboard_log = overrides.pop("tensorboard_log", None)  # SB3's constructor argument
    agent.env_kwargs = check_env_kwargs(name, env_kwargs)
    agent.env, agent.env_name, alias = resolve_env(name, env, agent.env_kwargs)
    agent.env_source = "name" if isinstance(env, str) else "object"  # an object cannot be rebuilt by name
    agent.config = make_config(name, agent.CONFIG, agent.PRESETS, alias, overrides)
    agent.device = resolve_device(name, agent.config.device)
    agent.num_timesteps = 0
    agent.num_episodes = 0
    agent.n_updates = 0
    agent.episodes = []  # (step at end, return, length)
    agent._obs = None  # None: the next step starts a new episode
    agent._episode_return = 0.0
    agent._episode_length = 0
    agent._elapsed = 0.0  # wall seconds spent in learn(), over all sessions
    # statistics of each update since the last metrics row; checkpointed, so a resume logs it whole
    agent._pending_stats = []
    agent._eval_env = None
    agent._tb_dir = None  # TensorBoard run folder, fixed at the first learn() that writes one
    agent.stop_signal = None  # the signal that stopped the last learn(), if one did
    agent.stop_grace = (5_000, 120.0)  # after a stop signal: at most this many more steps / seconds
    agent.run_options = {}  # what the CLI adds to config.json


def widths_ok(sizes) -> bool:
    """Whether `sizes` is a non-empty sequence of positive layer widths."""
    return len(sizes) > 0 and all(int(h) >= 1 for h in sizes)


def common_checks(cfg) -> list[tuple[bool, str]]:
    """(ok, message) of the fields every agent's config has (SB3's names)."""
    return [
        (cfg.learning_rate > 0, f"learning_rate must be > 0, got {cfg.learning_rate}"),
        (0.0 <= cfg.gamma <= 1.0, f"gamma must be in [0, 1], got {cfg.gamma}"),
        (cfg.batch_size >= 1, f"batch_size must be >= 1, got {cfg.batch_size}"),
        (cfg.buffer_size >= cfg.batch_size,
         f"buffer_size ({cfg.buffer_size}) must be >= batch_size ({cfg.batch_size})"),
        (cfg.learning_starts >= 0, f"learning_starts must be >= 0, got {cfg.learning_starts}"),
        (cfg.train_freq >= 1, f"train_freq must be >= 1, got {cfg.train_freq}"),
        (cfg.gradient_steps >= 1, f"gradient_steps must be >= 1, got {cfg.gradient_steps}"),
        (cfg.target_update_interval >= 1,
         f"target_update_interval must be >= 1, got {cfg.target_update_interval}"),
        (cfg.max_grad_norm is None or cfg.max_grad_norm > 0,
         f"max_grad_norm must be > 0 or None, got {cfg.max_grad_norm}"),
    ]


def check_config(agent_name: str, checks: list[tuple[bool, str]]) -> None:
    """ValueError 'Agent: message' for the first failed check."""
    for ok, message in checks:
        if not ok:
            raise ValueError(f"{agent_name}: {message}")


def check_flat_box_observations(agent_name: str, space) -> None:
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"{agent_name}: needs a flat Box observation space, got {space}")


def check_finite_loss(agent_name: str, value: float, step: int) -> float:
    """`value`, or FloatingPointError naming the agent and the step if it is not finite."""
    if not math.isfinite(value):
        raise FloatingPointError(f"{agent_name}: non-finite loss {value} at step {step}")
    return value


STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGUSR1", "SIGUSR2")
                     if hasattr(signal, n))

# metrics column -> TensorBoard tag (CleanRL's names); other columns go to losses/<column>
TB_TAGS = {"loss": "losses/qf_loss", "critic_loss": "losses/qf_loss", "q_mean": "losses/q_values",
           "epsilon": "charts/epsilon", "steps_per_s": "charts/SPS", "actor_loss": "losses/actor_loss",
           "alpha": "losses/alpha", "entropy": "losses/entropy"}


def learn_loop(agent, total_timesteps: int, callback, log_interval: int, tb_log_name,
               reset_num_timesteps: bool, progress_bar: bool, run_dir, checkpoint_every: int):
    """The env loop of every agent: act, store, `agent.train` every `train_freq` steps once a batch is
    ready, `agent._update_targets`, episode and metrics rows, checkpoints at episode ends; returns agent.

    A stop signal (SIGINT, SIGTERM, SIGUSR1, SIGUSR2) ends the loop at the next episode end, or after
    `agent.stop_grace` (steps, seconds) at the latest; the final checkpoint is written as at the end of a
    run, so a resume continues bit-identically when the stop fell on an episode end. A second signal stops at
    once (KeyboardInterrupt) and leaves the last checkpoint as it was (saves are atomic).
    """
    name, cfg = agent.NAME, agent.config
    for label, value, low in (("total_timesteps", total_timesteps, 0), ("log_interval", log_interval, 1),
                              ("checkpoint_every", checkpoint_every, 1)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name}.learn: {label} must be an integer >= {low}, got {value!r}")
    if callback is not None and (hasattr(callback, "init_callback") or not callable(callback)):
        raise TypeError(f"{name}.learn: callback must be a function callback(agent) -> bool | None (False "
                        f"stops training); SB3's callback objects are not supported, got "
                        f"{type(callback).__name__}")
    if reset_num_timesteps:
        if run_dir is not None:
            raise ValueError(f"{name}.learn: reset_num_timesteps=True restarts the step count, which the "
                             "files of a run dir cannot follow; use a new run dir")
        agent.num_timesteps = agent.num_episodes = 0
        agent.episodes, agent._pending_stats, agent._obs, agent._elapsed = [], [], None, 0.0
    from tqdm.auto import tqdm

    end = agent.num_timesteps + int(total_timesteps)
    run_config = asdict(cfg) | {"agent": name, "env": agent.env_name, "env_kwargs": agent.env_kwargs,
                                "run": {"end_step": end, "checkpoint_every": checkpoint_every,
                                        "log_interval": log_interval, **agent.run_options}}
    logger = RunLogger(run_dir, run_config, agent.METRICS, agent.num_timesteps) if run_dir else None
    board = open_tensorboard(agent, tb_log_name, run_dir)
    next_checkpoint = (agent.num_timesteps // checkpoint_every + 1) * checkpoint_every
    bar = tqdm(initial=agent.num_timesteps, total=end, disable=not progress_bar, unit="step",
               dynamic_ncols=True)
    shown = agent.num_timesteps  # steps the bar has counted
    recent = deque((r for _, r, _ in agent.episodes[-20:]), maxlen=20)
    stats = agent._pending_stats  # since the last metrics row
    stop: dict = {}  # signal, step, time of the first stop signal

    def request_stop(signum, frame):
        if stop:  # the second signal: at once
            raise KeyboardInterrupt(f"{signal.Signals(signum).name} again")
        stop.update(signal=signum, step=agent.num_timesteps, time=time.monotonic())

    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {s: signal.signal(s, request_stop) for s in STOP_SIGNALS}
    agent.stop_signal = None
    start, last_log_time, last_log_step = time.perf_counter(), time.perf_counter(), agent.num_timesteps
    try:
        while agent.num_timesteps < end:
            if agent._obs is None:
                agent._obs = reset_env(agent)
            action = agent._act(agent._obs)
            next_obs, reward, terminated, truncated, _ = agent.env.step(action)
            agent.num_timesteps += 1
            next_obs = np.asarray(next_obs, dtype=np.float32)
            try:
                agent._store(agent._obs, action, reward, next_obs, terminated)
            except ValueError as err:
                raise ValueError(f"{name}: at step {agent.num_timesteps}: {err}") from None
            agent._episode_return += float(reward)
            agent._episode_length += 1
            agent._obs = next_obs
            t = agent.num_timesteps
            ready = t >= cfg.learning_starts and len(agent.buffer) >= cfg.batch_size  # replay needs a batch
            if ready and t % cfg.train_freq == 0:
                stats.extend(agent.train(cfg.gradient_steps))
            agent._update_targets(ready)
            if terminated or truncated:
                agent.num_episodes += 1
                agent.episodes.append((t, agent._episode_return, agent._episode_length))
                recent.append(agent._episode_return)
                agent._obs = None
                if logger:
                    wall = agent._elapsed + time.perf_counter() - start
                    logger.episode(t, agent._episode_return, agent._episode_length, wall)
                if board:
                    board.add_scalar("charts/episodic_return", agent._episode_return, t)
                    board.add_scalar("charts/episodic_length", agent._episode_length, t)
            if t % log_interval == 0:
                now = time.perf_counter()
                sps = (t - last_log_step) / max(now - last_log_time, 1e-9)
                last_log_time, last_log_step = now, t
                row = [t, agent._elapsed + now - start, *agent._metric_values(stats), sps, agent.num_episodes]
                if logger:
                    logger.metrics(row)
                if board:
                    for column, value in zip(agent.METRICS, row, strict=True):
                        if column not in ("step", "time", "episodes") and value != "":
                            board.add_scalar(TB_TAGS.get(column, f"losses/{column}"), value, t)
                stats.clear()
                bar.set_postfix(ret=f"{np.mean(recent):.1f}" if recent else "-", sps=f"{sps:.0f}",
                                refresh=False)
            # at an episode end (the env's state is not saved), after the metrics row: a checkpoint at a
            # row's step must not hold the statistics logged in it
            if logger and agent._obs is None and t >= next_checkpoint:
                agent._elapsed += time.perf_counter() - start
                start = time.perf_counter()
                agent.save(Path(run_dir) / "checkpoint.pt")
                plot_learning_curve(run_dir, f"{name} on {agent.env_name} (seed {cfg.seed})")
                next_checkpoint = (t // checkpoint_every + 1) * checkpoint_every
            if t % 100 == 0:
                bar.update(t - shown)
                shown = t
            if callback is not None and callback(agent) is False:
                break
            if stop and (agent._obs is None or t - stop["step"] >= agent.stop_grace[0]
                         or time.monotonic() - stop["time"] >= agent.stop_grace[1]):
                agent.stop_signal = stop["signal"]
                break
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        agent._elapsed += time.perf_counter() - start
        bar.update(agent.num_timesteps - shown)
        bar.close()
        if logger:
            logger.close()
        if board:
            board.close()
    if run_dir:
        agent.save(Path(run_dir) / "checkpoint.pt")
        plot_learning_curve(run_dir, f"{name} on {agent.env_name} (seed {cfg.seed})")
    if agent.stop_signal is not None and not agent.run_options:  # the CLI prints its own line
        where = "at an episode end" if agent._obs is None else "mid-episode (the grace ran out)"
        print(f"{name}: {signal.Signals(agent.stop_signal).name}: stopped at step {agent.num_timesteps} "
              f"{where}" + (f"; checkpoint in {run_dir}" if run_dir else ""), file=sys.stderr)
    return agent


def open_tensorboard(agent, tb_log_name, run_dir):
    """A SummaryWriter in `agent.tensorboard_log` or None. With a run dir (or `tb_log_name`) the folder is
    fixed by the run, so a resumed run writes on (events after the resumed step are purged); else SB3's
    `<name>_<k>`, new per agent, the same for its later learn() calls."""
    if not agent.tensorboard_log:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise ImportError(f"{agent.NAME}: tensorboard_log needs the tensorboard package: "
                          "pip install 'dsac[tensorboard]'") from None
    root = Path(agent.tensorboard_log)
    if agent._tb_dir is None:
        if tb_log_name or run_dir:
            env_label = str(agent.env_name).replace("/", "_")
            label = tb_log_name or f"{agent.NAME}_{env_label}_seed{agent.config.seed}"
            agent._tb_dir = root / label
        else:
            k = 1
            while (root / f"{agent.NAME}_{k}").exists():
                k += 1
            agent._tb_dir = root / f"{agent.NAME}_{k}"
    return SummaryWriter(str(agent._tb_dir), purge_step=agent.num_timesteps or None)


def reset_env(agent) -> np.ndarray:
    """The first episode is seeded; later resets continue the env's own generator (saved in checkpoints)."""
    seed = agent.config.seed if agent.num_episodes == 0 else None
    obs, _ = agent.env.reset(seed=seed)
    agent._episode_return, agent._episode_length = 0.0, 0
    return np.asarray(obs, dtype=np.float32)


def agent_state_dict(agent) -> dict:
    """The checkpoint: config, env, networks, optimizers, counters, RNG states, buffer, the agent's extras."""
    generator = agent.generator
    return {
        "agent": agent.NAME,
        "format": 2,
        "env_name": agent.env_name,
        "env_source": agent.env_source,
        "env_kwargs": json.dumps(agent.env_kwargs),
        "config": asdict(agent.config),
        "modules": {n: m.state_dict() for n, m in agent._modules().items()},
        "optimizers": {n: o.state_dict() for n, o in agent._optimizers().items()},
        "counters": {
            "num_timesteps": agent.num_timesteps,
            "num_episodes": agent.num_episodes,
            "n_updates": agent.n_updates,
            "elapsed": agent._elapsed,
            "in_episode": agent._obs is not None,
        },
        "episodes": torch.tensor(agent.episodes, dtype=torch.float64).reshape(-1, 3),
        "pending_metrics": [list(s) for s in agent._pending_stats],
        "rng": {
            "agent": rng_state(agent.rng),
            "env": rng_state(agent.env.unwrapped.np_random),
            "torch": torch.get_rng_state() if generator is None else generator.get_state(),
        },
        "buffer": agent.buffer.state_dict(),
        **agent._extra_state(),
    }


def save_agent(agent, path) -> None:
    """Write `agent.state_dict()` atomically; never overwrites a good checkpoint with non-finite weights."""
    check_finite_parameters(agent.NAME, agent._modules(), agent.num_timesteps)
    atomic_torch_save(agent.state_dict(), path)


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit: one line naming the file, the fault, what to do."""


def read_checkpoint(agent_name: str, path) -> tuple[dict, Path]:
    """(the checkpoint's dict on the CPU, its path); a run dir stands for its checkpoint.pt."""
    path = Path(path)
    if path.is_dir():
        if not (path / "checkpoint.pt").is_file():
            raise CheckpointError(f"{agent_name}: {path} is a directory without a checkpoint.pt")
        path = path / "checkpoint.pt"
    if not path.exists():
        raise CheckpointError(f"{agent_name}: no checkpoint at {path}")
    size = path.stat().st_size
    if size == 0:
        raise CheckpointError(f"{agent_name}: checkpoint {path} is empty (its write was cut short?)")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{agent_name}: {path} ({size} bytes) is not a torch checkpoint (not a zip "
                              "archive: truncated, or another kind of file)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError, ValueError, zipfile.BadZipFile, OSError) as err:
        first = (str(err).strip().splitlines() or [type(err).__name__])[0][:100]
        raise CheckpointError(f"{agent_name}: checkpoint {path} is damaged or holds more than tensors and "
                              f"plain data ({type(err).__name__}: {first})") from None
    if not isinstance(state, dict) or "agent" not in state or "config" not in state:
        raise CheckpointError(f"{agent_name}: {path} is a torch file but not a dsac checkpoint")
    return state, path


def load_agent(cls, path, env, device, load_buffer: bool, env_kwargs: dict | None):
    """An agent of class `cls` restored from the checkpoint at `path` (see the class's `load`)."""
    name = cls.NAME
    state, path = read_checkpoint(name, path)
    if state.get("agent") != name:
        raise CheckpointError(f"{name}.load: {path} holds a {state.get('agent')} checkpoint, not {name}; "
                              f"dsac.load(path) picks the class from the checkpoint")
    if env is None:
        env = state["env_name"]
        if env_kwargs is None:  # absent in checkpoints from before env_kwargs: none
            env_kwargs = json.loads(state.get("env_kwargs", "{}"))
        if env is None or state.get("env_source") == "object":
            raise CheckpointError(f"{name}.load: {path} was trained on an env object ({env or 'no id'}), "
                                  "which a checkpoint cannot rebuild; pass it: load(path, env=...)")
    agent = cls(env, env_kwargs=env_kwargs, **{**state["config"], "device": device})
    # format 1 (DQN family): each network and the optimizer at the top level
    modules = state.get("modules") or {n: state[n] for n in agent._modules()}
    optimizers = state.get("optimizers") or {"optimizer": state["optimizer"]}
    for key, module in agent._modules().items():
        try:
            module.load_state_dict(modules[key])
        except RuntimeError:  # other layer shapes: another observation or action space
            raise CheckpointError(f"{name}.load: {path} does not fit env {agent.env_name or env!r}: its "
                                  f"{key} has other shapes (trained on {state['env_name']!r})") from None
    for key, optimizer in agent._optimizers().items():
        optimizer.load_state_dict(optimizers[key])
    counters = state["counters"]
    agent.num_timesteps = int(counters["num_timesteps"])
    agent.num_episodes = int(counters["num_episodes"])
    agent.n_updates = int(counters["n_updates"])
    agent._elapsed = float(counters["elapsed"])
    agent.episodes = [(int(s), float(r), int(n)) for s, r, n in state["episodes"].tolist()]
    pending = state.get("pending_metrics", [])  # absent in checkpoints from before it was saved
    if isinstance(pending, dict):  # format 1 of the DQN family: one list per statistic
        pending = list(zip(*pending.values(), strict=True))
    agent._pending_stats = [tuple(float(v) for v in s) for s in pending]
    set_rng_state(agent.rng, state["rng"]["agent"])
    set_rng_state(agent.env.unwrapped.np_random, state["rng"]["env"])
    if agent.generator is None:
        torch.set_rng_state(state["rng"]["torch"])
    elif agent.generator.get_state().numel() != state["rng"]["torch"].numel():
        # saved by a generator of another device type (a CUDA Philox state is 16 bytes, a CPU one 5056):
        # that stream cannot go on here, so the agent's own generator keeps its fresh seed
        warnings.warn(f"{name}.load: {path} was saved on another device type than {agent.device}; its torch "
                      "random stream cannot continue here, so further training is not the run's exact "
                      "continuation (acting and evaluation are unaffected)", stacklevel=3)
    else:
        agent.generator.set_state(state["rng"]["torch"])
    if load_buffer:
        agent.buffer.load_state_dict(state["buffer"])
    agent._load_extra_state(state, load_buffer)
    return agent


def evaluate_policy(agent, n_episodes: int, seed: int, env=None) -> dict:
    """Deterministic episodes, episode i reset with seed + i, on `env` (alias, id or Env) or else the agent's
    evaluation env: made by name like the training env, or a deep copy of the env object it was given.
    Returns {"returns", "lengths" (arrays), "causes" (`envs.viz.end_cause` of each end: the driving envs'
    info["cause"], else "terminated", or "truncated" at a time limit)}."""
    name = agent.NAME
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, (int, np.integer)) or n_episodes < 0:
        raise ValueError(f"{name}.evaluate: n_episodes must be an integer >= 0, got {n_episodes!r}")
    if env is not None:
        env = resolve_env(name, env)[0]
        if env.observation_space.shape != agent.env.observation_space.shape:
            raise ValueError(f"{name}.evaluate: env observations {env.observation_space.shape} differ from "
                             f"the agent's {agent.env.observation_space.shape}")
    else:
        if agent._eval_env is None:
            if agent.env_source == "name":
                agent._eval_env = envs.make(agent.env_name, **agent.env_kwargs)
            else:
                try:
                    agent._eval_env = copy.deepcopy(agent.env)
                except Exception as err:  # noqa: BLE001 - any failure means: no faithful copy
                    raise TypeError(f"{name}.evaluate: cannot copy the env object it trains on for "
                                    f"evaluation ({type(err).__name__}: {err}); pass one: evaluate(n, env=)"
                                    ) from None
        env = agent._eval_env
    returns, lengths, causes = np.zeros(n_episodes), np.zeros(n_episodes, dtype=np.int64), []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        done, info = False, {}
        while not done:
            action = agent.predict(obs, deterministic=True)[0]
            obs, reward, terminated, truncated, info = env.step(action)
            returns[i] += float(reward)
            lengths[i] += 1
            done = terminated or truncated
        causes.append(end_cause(info, terminated, truncated))
    return {"returns": returns, "lengths": lengths, "causes": causes}


def field_docs(config_cls) -> dict[str, str]:
    """One-line docs of a config dataclass: the string literal under each field."""
    try:
        tree = ast.parse(inspect.getsource(config_cls))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body
    docs = {}
    for node, after in pairwise(body):
        if isinstance(node, ast.AnnAssign) and isinstance(after, ast.Expr):
            if isinstance(after.value, ast.Constant) and isinstance(after.value.value, str):
                docs[node.target.id] = after.value.value.strip()
    return docs


def make_config(agent_name: str, config_cls, presets: dict, alias: str | None, overrides: dict):
    """Defaults < preset of `alias` < overrides; unknown keys raise TypeError naming the agent."""
    names = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise TypeError(f"{agent_name}: unknown hyperparameter(s) {unknown}; valid: {sorted(names)}")
    values = {**presets.get(alias or "", {}), **overrides}
    for f in dataclasses.fields(config_cls):
        if f.name in values and isinstance(values[f.name], list):
            values[f.name] = tuple(values[f.name])  # JSON lists -> tuples
        if f.name in values and "tuple[" in str(f.type) and not isinstance(values[f.name], tuple):
            raise ValueError(f"{agent_name}: {f.name} must be a list of layer widths such as [256, 256], "
                             f"got {values[f.name]!r}")
    return config_cls(**values)


def resolve_env(agent_name: str, env, env_kwargs: dict | None = None
                ) -> tuple[gym.Env, str | None, str | None]:
    """(env instance, name to rebuild it from or None, preset alias or None) from an alias, id or Env.

    `env_kwargs` (checked by `check_env_kwargs`) go to `gymnasium.make` with a name, e.g. a driving env's
    `{"config": {"speed_reward_scale": 30.0}}`; with an Env instance they are refused (it is built already).
    """
    if env_kwargs and not isinstance(env, str):
        raise TypeError(f"{agent_name}: env_kwargs apply to an env given by name; got a {type(env).__name__} "
                        "instance, so build it with those arguments instead")
    if isinstance(env, str):
        try:
            env_id = envs.resolve(env)
        except ValueError as err:
            raise ValueError(f"{agent_name}: {err}") from None
        alias = env if env in envs.ALIASES else None
        try:
            made = gym.make(env_id, **(env_kwargs or {}))
        except (TypeError, ValueError) as err:  # an argument the env does not take, or a bad value
            if not env_kwargs:
                raise
            raise type(err)(f"{agent_name}: env {env!r} refused env_kwargs {env_kwargs}: {err}") from None
        return made, env, alias
    if isinstance(env, gym.Env):
        spec_id = env.spec.id if env.spec is not None else None
        return env, spec_id, None
    raise TypeError(f"{agent_name}: env must be an alias, a gymnasium id or a gymnasium.Env, got {type(env)}")


def check_env_kwargs(agent_name: str, env_kwargs) -> dict:
    """A copy of `env_kwargs` (None: {}); TypeError unless it is a dict of JSON data with string keys, which
    config.json and the checkpoint store exactly (a tuple would come back as a list, so it is refused)."""
    if env_kwargs is None:
        return {}
    if not isinstance(env_kwargs, dict):
        raise TypeError(f"{agent_name}: env_kwargs must be a dict, got {type(env_kwargs).__name__}")
    try:
        copied = json.loads(json.dumps(env_kwargs, allow_nan=False))
    except (TypeError, ValueError) as err:
        raise TypeError(f"{agent_name}: env_kwargs must be JSON data (dicts with string keys, lists, "
                        f"numbers, strings, booleans, None): {err}") from None
    if copied != env_kwargs:
        raise TypeError(f"{agent_name}: env_kwargs must be JSON data: {env_kwargs!r} does not survive a JSON "
                        f"round trip (it comes back as {copied!r}); use lists for tuples, string keys")
    return copied


def rng_state(generator: np.random.Generator) -> str:
    """A numpy Generator's state as a JSON string (weights_only-safe)."""
    return json.dumps(generator.bit_generator.state)


def set_rng_state(generator: np.random.Generator, state: str) -> None:
    """Restore a state written by `rng_state`."""
    generator.bit_generator.state = json.loads(state)


def atomic_torch_save(obj, path: str | os.PathLike) -> None:
    """torch.save to a temporary file in the same folder, then rename over `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def check_finite_parameters(agent_name: str, modules: dict[str, nn.Module], step: int) -> None:
    """Raise FloatingPointError naming the agent, the module and the step if any parameter is not finite."""
    for name, module in modules.items():
        for p in module.parameters():
            if not torch.isfinite(p).all():
                raise FloatingPointError(f"{agent_name}: non-finite parameters in {name} at step {step}")


def resolve_device(agent_name: str, device) -> torch.device:
    """The torch device of `device`: 'auto' is CUDA where available, else the CPU; ValueError naming the agent
    for an unknown device or a CUDA device this machine does not have."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"{agent_name}: device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}"
                         ) from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{agent_name}: device {device!r} asked for, but torch sees no CUDA GPU here "
                         f"(torch {torch.__version__}, CUDA build: {torch.version.cuda or 'no'}); "
                         "use device='cpu'")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"{agent_name}: device {device!r} asked for, but this machine has "
                         f"{torch.cuda.device_count()} CUDA device(s)")
    return dev


def predict_policy(agent, observation, state, deterministic: bool):
    """`predict` of every agent: check the observation, call the class's `_predict` on a (B, obs_dim) batch,
    and return (action, state): an int or an (act_dim,) array for one observation, an array for a batch."""
    arr, batched = check_observation(agent.NAME, observation, agent.env.observation_space)
    actions = agent._predict(arr.reshape(-1, arr.shape[-1]), bool(deterministic))
    if batched:
        return actions, state
    single = actions[0]
    return (int(single) if isinstance(agent.env.action_space, gym.spaces.Discrete) else single), state


def check_observation(agent_name: str, obs, space: gym.spaces.Box) -> tuple[np.ndarray, bool]:
    """(obs as float32 array, whether it is a batch); ValueError on a wrong shape or non-finite value."""
    arr = np.asarray(obs, dtype=np.float32)
    shape = space.shape
    if arr.shape == shape:
        batched = False
    elif arr.ndim == len(shape) + 1 and arr.shape[1:] == shape:
        batched = True
    else:
        raise ValueError(
            f"{agent_name}.predict: observation shape {arr.shape}, expected {shape} or (batch, *{shape})"
        )
    if not np.isfinite(arr).all():
        raise ValueError(f"{agent_name}.predict: non-finite value in observation")
    return arr, batched


class RunLogger:
    """Writes a run directory: config.json, episodes.csv and metrics.csv (one row flushed per write).

    Opening an existing directory keeps only rows with step <= `step` (the checkpoint being resumed), so
    a resumed run never counts an episode twice.
    """

    EPISODE_COLUMNS = ("step", "return", "length", "time")

    def __init__(self, run_dir, config: dict, metric_columns: tuple[str, ...], step: int):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        tmp = self.run_dir / "config.json.tmp"
        tmp.write_text(json.dumps(config, indent=2, default=str))
        os.replace(tmp, self.run_dir / "config.json")
        self._episodes = self._open("episodes.csv", self.EPISODE_COLUMNS, step)
        self._metrics = self._open("metrics.csv", metric_columns, step)

    def _open(self, name: str, columns: tuple[str, ...], step: int):
        path = self.run_dir / name
        rows = []
        if path.exists():
            with open(path, newline="") as f:
                rows = [r for r in csv.reader(f)][1:]
            rows = [r for r in rows if r and int(float(r[0])) <= step]
        tmp = path.with_name(name + ".tmp")
        with open(tmp, "w", newline="") as f:
            csv.writer(f).writerows([columns, *rows])
        os.replace(tmp, path)
        handle = open(path, "a", newline="")
        return handle, csv.writer(handle)

    def episode(self, step: int, ret: float, length: int, wall: float) -> None:
        handle, writer = self._episodes
        writer.writerow([step, f"{ret:.6g}", length, f"{wall:.3f}"])
        handle.flush()

    def metrics(self, row: list) -> None:
        handle, writer = self._metrics
        writer.writerow([f"{v:.6g}" if isinstance(v, float) else v for v in row])
        handle.flush()

    def close(self) -> None:
        for handle, _ in (self._episodes, self._metrics):
            handle.close()


def plot_learning_curve(run_dir, title: str, window: int = 20) -> Path:
    """Save learning_curve.png: episode returns against env steps and their moving average."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(Path(run_dir) / "episodes.csv", newline="") as f:
        rows = [(float(r["step"]), float(r["return"])) for r in csv.DictReader(f)]
    fig, ax = plt.subplots(figsize=(7, 4))
    if rows:
        steps, returns = np.array(rows).T  # (episodes,) each
        ax.plot(steps, returns, alpha=0.3, label="episode return")
        if len(returns) >= window:
            avg = np.convolve(returns, np.ones(window) / window, mode="valid")
            ax.plot(steps[window - 1 :], avg, label=f"moving average ({window} episodes)")
        ax.legend(loc="best")
    else:  # a checkpoint before the first episode end
        ax.text(0.5, 0.5, "no finished episode yet", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("env steps")
    ax.set_ylabel("return")
    ax.set_title(title)
    fig.tight_layout()
    out = Path(run_dir) / "learning_curve.png"
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def parse_bool(text: str) -> bool:
    """'true'/'1'/'yes' -> True, 'false'/'0'/'no' -> False."""
    lowered = text.lower()
    if lowered in ("true", "1", "yes"):
        return True
    if lowered in ("false", "0", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean, got {text!r}")


def parse_optional_float(text: str) -> float | None:
    """A float, or None for 'none'."""
    return None if text.lower() == "none" else float(text)


class CLIParser(argparse.ArgumentParser):
    """argparse without prefix abbreviations; an unknown flag gets one line and a 'did you mean'."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, allow_abbrev=False, **kwargs)

    def error(self, message: str):
        if message.startswith("unrecognized arguments:"):
            flags = [s for a in self._actions for s in a.option_strings]
            for word in message.split(":", 1)[1].split():
                close = difflib.get_close_matches(word.split("=")[0], flags, n=1)
                if word.startswith("-") and close:
                    message = f"unrecognized argument {word}; did you mean {close[0]}?"
                    break
        self.exit(2, f"{self.prog}: error: {message} (--help lists the options)\n")


def build_parser(agent_cls, alias: str | None = None) -> argparse.ArgumentParser:
    """The agent's CLI: run options plus one --flag per config field, with the field's doc as help and the
    default of the env's preset (`alias`) where it has one."""
    module = sys.modules[agent_cls.__module__]
    module_name = module.__spec__.name if module.__spec__ else agent_cls.__module__  # not "__main__"
    doc = (agent_cls.__doc__ or "").strip().splitlines()[0]
    parser = CLIParser(prog=f"python -m {module_name}", description=doc)
    run = parser.add_argument_group("run")
    run.add_argument("--env", required=True,
                     help=f"alias ({', '.join(sorted(envs.ALIASES))}) or gymnasium id")
    run.add_argument("--env-kwargs", default=None, metavar="JSON",
                     help="keyword arguments of gymnasium.make as a JSON object, e.g. "
                          "'{\"config\": {\"speed_reward_scale\": 30}}' for a driving env (stored with the "
                          "run; a resumed run keeps its own)")
    run.add_argument("--total-steps", type=int, default=50_000, help="train until this many env steps")
    run.add_argument("--run-dir", default=None, help="results folder (default runs/<env>/<agent>/seed<k>)")
    run.add_argument("--checkpoint-every", type=int, default=10_000,
                     help="env steps between checkpoints (each at the next episode end) [default: 10000]")
    run.add_argument("--config", default=None, help="JSON file of config fields (CLI flags win)")
    run.add_argument("--fresh", action="store_true",
                     help="start over; the run dir's files move to <run-dir>/replaced-<time>/ (not deleted)")
    run.add_argument("--eval-episodes", type=int, default=10,
                     help="deterministic episodes at the end (0: no final evaluation)")
    run.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    run.add_argument("--time-limit", type=float, default=None, metavar="MINUTES",
                     help="stop at the first episode end after this many minutes, with a checkpoint there, "
                          "and exit with status 75; re-running resumes as if never stopped")
    run.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    run.add_argument("--tensorboard", default=None, metavar="DIR",
                     help="also write TensorBoard events to DIR/<agent>_<env>_seed<k> "
                          "(pip install 'dsac[tensorboard]')")
    run.add_argument("--stop-grace-steps", type=int, default=5_000,
                     help="after Ctrl-C / SIGTERM, finish the episode for at most this many steps "
                          "[default: 5000]")
    run.add_argument("--stop-grace-seconds", type=float, default=120.0,
                     help="... or at most this many seconds [default: 120]")
    preset = agent_cls.PRESETS.get(alias or "", {})
    title = f"hyperparameters of {agent_cls.NAME} ([default: ...] includes the {alias!r} preset)" if preset \
        else f"hyperparameters of {agent_cls.NAME} (defaults, then the env's preset, then --config)"
    hyper = parser.add_argument_group(title)
    docs = field_docs(agent_cls.CONFIG)
    for f in dataclasses.fields(agent_cls.CONFIG):
        flag = "--" + f.name.replace("_", "-")
        default = preset.get(f.name, f.default)
        mark = " (preset)" if f.name in preset else ""
        kwargs: dict = dict(default=argparse.SUPPRESS,
                            help=f"{docs.get(f.name, '')} [default: {default}{mark}]")
        if f.type in ("bool", bool):
            kwargs.update(type=parse_bool, metavar="BOOL")
        elif str(f.type).startswith("tuple"):
            kwargs.update(type=int, nargs="+")
        elif f.type in ("float | None", "Optional[float]"):
            kwargs.update(type=parse_optional_float)
        elif f.type in ("int", int):
            kwargs.update(type=int)
        elif f.type in ("float", float):
            kwargs.update(type=float)
        hyper.add_argument(flag, dest=f.name, **kwargs)
    return parser


def join_negative_numbers(argv: list[str]) -> list[str]:
    """`--flag -1e-3` -> `--flag=-1e-3`: argparse takes a negative number in exponent form for a flag."""
    out: list[str] = []
    for word in argv:
        if out and out[-1].startswith("--") and "=" not in out[-1] and word.startswith("-"):
            try:
                float(word)
            except ValueError:
                pass
            else:
                out[-1] = f"{out[-1]}={word}"
                continue
        out.append(word)
    return out


def agent_for(classes, env_name: str, env_kwargs: dict | None = None):
    """The class of `classes` whose action space fits the env `env_name` (alias or id), built with
    `env_kwargs` (they may change the action space); the first where there is one class."""
    if len(classes) == 1:
        return classes[0]
    env = envs.make(env_name, **(env_kwargs or {}))
    try:
        space = env.action_space
    finally:
        env.close()
    for cls in classes:
        if isinstance(space, cls.ACTION_SPACE):
            return cls
    raise ValueError(f"no agent of {', '.join(c.NAME for c in classes)} for the action space {space} of "
                     f"{env_name!r}")


RUN_FILES = ("checkpoint.pt", "episodes.csv", "metrics.csv", "config.json", "evaluation.json",
             "learning_curve.png")
def move_aside(run_dir: Path) -> Path | None:
    """Move the run files of `run_dir` into run_dir/replaced-<time>/ (never deleted); that folder or None."""
    present = [f for f in RUN_FILES if (run_dir / f).exists()]
    if not present:
        return None
    aside = run_dir / f"replaced-{time.strftime('%Y%m%d-%H%M%S')}"
    k = 1
    while aside.exists():
        aside, k = run_dir / f"replaced-{time.strftime('%Y%m%d-%H%M%S')}-{k}", k + 1
    aside.mkdir(parents=True)
    for f in present:
        shutil.move(str(run_dir / f), str(aside / f))
    return aside


def resume_differences(agent, env_name: str, env_kwargs, overrides: dict) -> list[str]:
    """What this command asks for that differs from the checkpointed run: env, env kwargs, hyperparameters."""
    diffs = []
    try:
        same_env = envs.resolve(env_name) == envs.resolve(agent.env_name)
    except ValueError:
        same_env = env_name == agent.env_name
    if not same_env:
        diffs.append(f"env: run {agent.env_name!r}, command {env_name!r}")
    if env_kwargs is not None and env_kwargs != agent.env_kwargs:
        diffs.append(f"env_kwargs: run {json.dumps(agent.env_kwargs)}, command {json.dumps(env_kwargs)}")
    for key, value in overrides.items():
        have = getattr(agent.config, key, None)
        want = tuple(value) if isinstance(value, list) else value
        if key != "device" and want != have:  # the device may change: load() moves the run onto it
            diffs.append(f"{key}: run {have!r}, command {want!r}")
    return diffs


def cli_main(classes, argv=None) -> None:
    """Train from the command line; re-running on an existing run dir resumes from its checkpoint.

    Every user error is one line and exit status 2. `classes`: the agent classes of the file; the env's
    action space picks one. A run stops early, with an episode-end checkpoint like the periodic ones (so the
    resumed run is the uninterrupted one), on --time-limit (exit 75, EX_TEMPFAIL: try again) and on SIGINT /
    SIGTERM / SIGUSR1 / SIGUSR2 (exit 128 + the signal: 130 for Ctrl-C, 143 for SIGTERM).
    """
    prog = f"python -m {classes[0].__module__}"
    raw = list(sys.argv[1:] if argv is None else argv)
    try:
        run_cli(classes, raw)
    except (ValueError, TypeError, OSError, ImportError, gym.error.Error) as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    except FloatingPointError as err:  # diverged during training: the last good checkpoint is kept
        print(f"{prog}: {err}; the run dir keeps its last finite checkpoint", file=sys.stderr)
        raise SystemExit(1) from None


def run_cli(classes, raw: list[str]) -> None:
    """The body of `cli_main`."""
    argv = join_negative_numbers(raw)
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument("--env", default=None)
    pre.add_argument("--env-kwargs", default=None)
    known, _ = pre.parse_known_args(argv)
    if known.env is None:
        if len(classes) > 1 and ("-h" in argv or "--help" in argv):
            print(f"(the action space of --env picks {' or '.join(c.NAME for c in classes)}; "
                  f"`--env X --help` shows the options of X's agent with X's preset)")
        build_parser(classes[0]).parse_args(argv)  # prints the help, or exits: --env is required
    env_kwargs = None
    try:  # a malformed --env-kwargs is reported below; the env's defaults pick the class then
        env_kwargs = json.loads(known.env_kwargs) if known.env_kwargs else None
    except json.JSONDecodeError:
        pass
    agent_cls = agent_for(classes, known.env, env_kwargs if isinstance(env_kwargs, dict) else None)
    alias = known.env if known.env in envs.ALIASES else None
    parser = build_parser(agent_cls, alias)
    args = parser.parse_args(argv)
    if args.eval_episodes < 0:
        parser.error(f"--eval-episodes must be >= 0 (0: no final evaluation), got {args.eval_episodes}")
    if args.time_limit is not None and not math.isfinite(args.time_limit):
        parser.error(f"--time-limit must be a finite number of minutes, got {args.time_limit}")
    for flag, value, low in (("--checkpoint-every", args.checkpoint_every, 1),
                             ("--total-steps", args.total_steps, 0),
                             ("--stop-grace-steps", args.stop_grace_steps, 0),
                             ("--threads", args.threads, 1)):
        if value is not None and value < low:
            parser.error(f"{flag} must be >= {low}, got {value}")
    stop_time = None if args.time_limit is None else time.monotonic() + 60.0 * args.time_limit
    env_kwargs = None
    if args.env_kwargs is not None:
        try:
            env_kwargs = json.loads(args.env_kwargs)
        except json.JSONDecodeError as err:
            parser.error(f"--env-kwargs must be a JSON object, got {args.env_kwargs!r} ({err})")
        if not isinstance(env_kwargs, dict):
            parser.error(f"--env-kwargs must be a JSON object ({{...}}), got {args.env_kwargs!r}")
    name = agent_cls.NAME
    field_names = [f.name for f in dataclasses.fields(agent_cls.CONFIG)]
    overrides = {}
    if args.config:
        try:
            loaded = json.loads(Path(args.config).read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"{name}: --config {args.config}: {err}") from None
        if not isinstance(loaded, dict):
            raise ValueError(f"{name}: --config {args.config} must hold a JSON object of config fields")
        overrides.update(loaded)
    overrides.update({k: getattr(args, k) for k in field_names if hasattr(args, k)})
    if args.threads:
        torch.set_num_threads(args.threads)
    seed = overrides.get("seed", 0)
    run_dir = Path(args.run_dir or f"runs/{args.env.replace('/', '_')}/{name.lower()}/seed{seed}")
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"{name}: --run-dir {run_dir} is a file, not a directory")
    checkpoint = run_dir / "checkpoint.pt"
    module = sys.modules[agent_cls.__module__]
    module_name = module.__spec__.name if module.__spec__ else agent_cls.__module__
    command = f"python -m {module_name} {shlex.join(a for a in raw if a != '--fresh')}"  # resumes
    if args.fresh:
        aside = move_aside(run_dir)
        if aside:
            print(f"{name}: --fresh: the old run files are now in {aside}")
    if checkpoint.exists():
        try:
            agent = agent_cls.load(checkpoint, device=overrides.get("device", "auto"))  # --device obeyed
        except CheckpointError as err:
            raise CheckpointError(f"{err}; --fresh moves the run's files aside and starts over") from None
        diffs = resume_differences(agent, args.env, env_kwargs, overrides)
        if diffs:
            raise ValueError(f"{name}: {run_dir} holds a run that this command does not match ("
                             + "; ".join(diffs) + "); drop those flags to resume it, or add --fresh to start "
                             "over (its files are moved aside)")
        print(f"{name}: resuming {run_dir} from step {agent.num_timesteps} (config from the checkpoint)")
    else:
        present = [f for f in RUN_FILES if (run_dir / f).exists()]
        if present:
            raise ValueError(f"{name}: {run_dir} holds results ({', '.join(present)}) but no checkpoint.pt "
                             "to resume from; --fresh moves them aside and starts over")
        agent = agent_cls(args.env, env_kwargs=env_kwargs, **overrides)
        print(f"{name} on {args.env}: writing {run_dir}/")
    agent.tensorboard_log = args.tensorboard
    agent.stop_grace = (args.stop_grace_steps, args.stop_grace_seconds)
    agent.run_options = {"total_steps": args.total_steps, "eval_episodes": args.eval_episodes,
                         "threads": args.threads, "time_limit": args.time_limit, "command": command}
    remaining = args.total_steps - agent.num_timesteps
    if remaining > 0 and (stop_time is None or time.monotonic() < stop_time):
        def in_time(learner) -> bool:  # False (stop) at an episode end after the limit
            return learner._obs is not None or time.monotonic() < stop_time

        try:
            agent.learn(remaining, progress_bar=not args.no_progress, run_dir=run_dir,
                        checkpoint_every=args.checkpoint_every,
                        callback=None if stop_time is None else in_time)
        except KeyboardInterrupt:
            last = (f"the last checkpoint ({checkpoint}) is intact" if checkpoint.exists()
                    else "no checkpoint was written yet")
            print(f"{name}: stopped at once at step {agent.num_timesteps} (second signal); {last}; resume "
                  f"with: {command}", file=sys.stderr)
            raise SystemExit(130) from None
    if agent.stop_signal is not None:
        where = ("an episode end" if agent._obs is None
                 else "mid-episode (the grace ran out; that episode restarts)")
        print(f"{name}: {signal.Signals(agent.stop_signal).name}: stopped at step {agent.num_timesteps} of "
              f"{args.total_steps} at {where}; checkpoint and learning curve in {run_dir}; resume with: "
              f"{command}", file=sys.stderr)
        raise SystemExit(128 + int(agent.stop_signal))
    if agent.num_timesteps < args.total_steps:
        again = (f"resume from {checkpoint}: {command}" if checkpoint.exists()
                 else f"start it (the limit ran out before training began; nothing was written): {command}")
        print(f"{name}: stopped at step {agent.num_timesteps} of {args.total_steps} (--time-limit "
              f"{args.time_limit:g} min); run this to {again}")
        raise SystemExit(os.EX_TEMPFAIL)  # 75: stopped, run it again
    if remaining <= 0 and run_dir.exists():
        plot_learning_curve(run_dir, f"{name} on {agent.env_name} (seed {agent.config.seed})")
    if args.eval_episodes:
        seed0 = 10**6 + agent.config.seed
        result = evaluate_policy(agent, args.eval_episodes, seed0)
        returns = result["returns"]
        evaluation = {"step": agent.num_timesteps, "episodes": args.eval_episodes,
                      "seeds": [seed0, seed0 + len(returns) - 1], "deterministic": True,
                      "mean": float(returns.mean()), "std": float(returns.std()),
                      "returns": returns.tolist(), "lengths": result["lengths"].tolist(),
                      "causes": {c: result["causes"].count(c) for c in sorted(set(result["causes"]))}}
        tmp = run_dir / "evaluation.json.tmp"
        tmp.write_text(json.dumps(evaluation, indent=1))
        os.replace(tmp, run_dir / "evaluation.json")
        summary = (f"final evaluation return {returns.mean():.2f} +- {returns.std():.2f} over {len(returns)} "
                   f"greedy episodes (evaluation.json)")
    else:
        summary = "no final evaluation (--eval-episodes 0)"  # not the nan mean of zero returns
    print(f"{name} on {args.env}: {agent.num_timesteps} steps, {agent.num_episodes} episodes; {summary}")
    print(f"results written to {run_dir}/ (config.json, episodes.csv, metrics.csv, checkpoint.pt, "
          "learning_curve.png)")


if __name__ == "__main__":
    main()
