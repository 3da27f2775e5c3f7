"""QRSAC: quantile regression soft actor-critic, for Box (QRSAC) and Discrete (DiscreteQRSAC) actions.

Thesis Sec. 3.6, Algorithm 3.3, in the "v from q" form the thesis used for its results (Sec. 4.1, note 3).
The critic is the quantile function of the soft return at the N midpoints tau_i = (2i - 1) / (2N):
continuous q(s, a, tau_i) is one net with N outputs (Table A.22), discrete q(s, ., tau_i) one net with
|A| x N outputs (Tables A.5, A.14). Every env step t, after `learning_starts`:

    a_t ~ pi(s_t, phi)                                                           (line 4)
    store (s_t, a_t, r_t, s_{t+1}, terminated_t) in B                            (line 5)
    L_alpha = -alpha (log pi(a' | s) + H), a' ~ pi(s, phi) reparametrised        (lines 7, 11)
    T_j  = r + gamma (1 - d) (q^-(s', a'', tau_j) - alpha log pi(a'' | s')), a'' ~ pi(s', phi^-)   (line 8)
    L_q  = sum_i (1/N') sum_j rho^kappa_{tau_i}(T_j - q(s, a, tau_i))            (line 8)
    L_pi = alpha log pi(a' | s) - (1/N) sum_i q(s, a', tau_i)                    (line 10)
    one Adam step each on L_alpha, L_q, L_pi (means over the minibatch)          (lines 12-15)
    every C steps: theta^- <- tau theta + (1 - tau) theta^-,
                   phi^-   <- tau_pi phi + (1 - tau_pi) phi^-                    (lines 17-18, notes 2-3)

with the quantile Huber loss (thesis Definition 2.11; Dabney et al., 2018, Eqs. 9-10), u = T_j - q_i:
    rho^kappa_tau(u) = |tau - 1{u < 0}| L_kappa(u) / kappa,   L_kappa(u) = u^2 / 2 if |u| <= kappa,
    else kappa (|u| - kappa / 2);   kappa = 0: rho_tau(u) = |tau - 1{u < 0}| |u|.

Discrete actions (Sec. 3.6, last paragraph: Algorithm 3.2 lines 8-9 replace lines 10-11):
    L_pi = pi(s) . (alpha log pi(s) - q_mean(s, .)),   L_alpha = -alpha (pi(s) . log pi(s) + H),
    target: the mixture over a'' ~ pi(. | s', phi^-) of the laws of q^-(s', a'', .) - alpha log pi(a'' | s').

Choices where the thesis is silent or ambiguous (each a config field, each tested):
- `discrete_target`: "mixture" (default) regresses onto that mixture exactly, the N' atoms of every a''
  weighted by pi(a'' | s') / N'; "sample" (the thesis's reading) onto one a'' ~ pi(. | s') per transition.
- `critic_rule` (Sec. 3.6: a per-quantile minimum of two critics is not the quantile function of anything,
  so no twin trick): "single", one critic (the thesis, all its presets); "min_mean", n_critics >= 2, per
  (s', a'') the target vector of the critic with the lowest mean (the QR-SAC behind GT Sophy), the actor
  maximises the minimum of the means; "truncate:k" (TQC, Kuznetsov et al., 2020): pool the K N target
  atoms, sort, drop the top k K, the actor maximises the mean of all atoms (`pendulum`: truncate:2, K = 2).
- `tau_pi` (note 2): a slow policy copy phi^- samples a''; 1: no copy (plain SAC). phi acts and learns.
- `kappa`: 1 (not in the tables; as QR-DQN and TQC). `critic_adam_eps`: 1e-8 (SAC, TQC); None: QR-DQN's
  0.01 / batch_size. The critic loss sums over the N online quantiles and the critics, averages over the
  target atoms and the batch.
- Continuous: log pi is the density of the env action (tanh-squashed Gaussian, affine map onto the Box,
  Jacobian included); the critics see the action rescaled to [-1, 1]^d. Uniform random actions before
  `learning_starts` (as SB3). The discrete actor uses the online critics after their update (as SAC;
  Algorithm 3.2 line 8 writes the target critic).
- Order within a gradient step (as SB3): alpha, the critics, then the actor against the updated critics,
  back-propagating through the critics' inputs only. d is gymnasium's `terminated`, never `truncated`.

Not in the thesis: `risk` (as dsac.iqnsac; Sec. 2.3.1 carried to the actor): the actor maximises
q_beta(s, a) = sum_i w_i q(s, a, tau_i) instead of the mean over the midpoints, w_i = g(i/N) - g((i-1)/N),
g = beta^-1 the inverse of IQN's distortion beta (cvar:eta, wang:eta, cpw:eta, pow:eta), so that q_beta
is E_tau[q(beta(tau))] of the step quantile function; cvar:eta: g(u) = min(u / eta, 1), the mean of the
lowest eta share of the midpoints, the boundary one weighted by its fraction. The weights follow the
fractions tau_i (outputs are not sorted); the critics, their target and the greedy action (the policy's)
are as risk-neutral, as in dsac.iqnsac. `precision="bf16"`: bf16 autocast of the network passes, fp32
weights and losses. All randomness of training comes from the agent's generators (saved by checkpoints).

Speed (the last section; tests/test_qrsac.py checks it against the literal forms): the quantile Huber sums
run as a dot product with an analytic backward (`_QuantileHuber`, `_WeightedQuantileHuber`); the K critics
are one ensemble of stacked weights with a hand-arranged backward (`EnsembleLinear`).

Run: python -m dsac.qrsac --env lanekeeping --total-steps 100000   (the class follows the action space)
"""

from __future__ import annotations

import argparse
import ast
import contextlib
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

# ----------------------------------------------------------------------------------------------------
# Part 1: QRSAC (Box actions). Config and presets
# ----------------------------------------------------------------------------------------------------


@dataclass
class QRSACConfig:
    """QRSAC hyperparameters (Box actions). Defaults: thesis Table A.22 (continuous lane keeping)."""

    learning_rate: float = 1.5e-4
    """Adam step size of the actor and the critics (thesis `lr`)."""
    critic_adam_eps: float | None = 1e-8
    """Adam epsilon of the critics (torch's default, as SAC / TQC); None: 0.01 / batch_size (as QR-DQN)."""
    buffer_size: int = 10_000
    """Replay buffer capacity (thesis `buffer_size`)."""
    learning_starts: int = 257
    """Env steps with uniformly random actions before the first gradient step (thesis `learning_starts`)."""
    batch_size: int = 256
    """Minibatch size n (thesis `sampling_size`)."""
    gamma: float = 0.99
    """Discount factor (thesis `gamma`)."""
    train_freq: int = 1
    """Env steps between two rounds of gradient steps."""
    gradient_steps: int = 1
    """Gradient steps per round."""
    target_update_interval: int = 1
    """Env steps between two Polyak updates of the target copies (thesis inertia `C`)."""
    tau: float = 0.005
    """Polyak coefficient of the critic target (thesis `tau`); 1 = hard copy."""
    tau_pi: float = 0.005
    """Polyak coefficient of the slow policy copy that samples a'' (thesis `tau_pi`); 1: no copy."""
    alpha: float = 1.0
    """Initial (or, with learn_alpha=False, fixed) entropy temperature (thesis `alpha`)."""
    learn_alpha: bool = True
    """Tune alpha towards the target entropy (Sec. 3.4, thesis `learn_alpha`)."""
    alpha_lr: float = 1.5e-4
    """Adam step size of log alpha (thesis `lr_alpha`)."""
    target_entropy: float | None = -1.0
    """Target entropy in nats of env actions (thesis `H`); None: -dim(A)."""
    actor_hidden_sizes: tuple[int, ...] = (256, 256)
    """Widths of the hidden ReLU layers of the policy net (not listed in Table A.22)."""
    critic_hidden_sizes: tuple[int, ...] = (256, 256, 256)
    """Widths of the hidden ReLU layers of each quantile critic (thesis `q1_net`)."""
    n_quantiles: int = 25
    """Number N of quantiles per critic, at the midpoints (2i - 1) / (2N) (thesis `nr_quantiles`)."""
    kappa: float = 1.0
    """Huber threshold of the quantile Huber loss; 0: plain quantile regression loss."""
    n_critics: int = 1
    """Number of quantile critics (1 for critic_rule='single')."""
    critic_rule: str = "single"
    """How several critics combine: 'single', 'min_mean' or 'truncate:k' (drop the top k atoms per critic)."""
    risk: str = "neutral"
    """The actor's distorted expectation: 'neutral', 'cvar:eta', 'wang:eta', 'cpw:eta' or 'pow:eta'."""
    max_grad_norm: float | None = None
    """Clip each network's gradient norm to this value; None disables clipping (the thesis does not clip)."""
    precision: str = "fp32"
    """Arithmetic of the updates: 'fp32' or 'bf16' (autocast, fp32 master weights and losses)."""
    seed: int = 0
    """Seed of the network initialisation, policy noise, warm-up actions, replay sampling and the env."""
    device: str = "auto"
    """Torch device: 'auto' (CUDA where available, else the CPU), 'cpu', 'cuda' or 'cuda:1' ..."""


# Keyed by `envs` alias; explicit overrides win. Thesis Tables A.22 (lane keeping, continuous) and A.25
# (combined), one quantile critic as the thesis; for Pendulum-v1 SB3's usual SAC / TQC settings (lr 1e-3,
# 256-256 nets) with 2 critics and TQC's truncate:2.
PRESETS: dict[str, dict] = {
    "lanekeeping": dict(target_update_interval=1, target_entropy=-1.0, critic_hidden_sizes=(256, 256, 256),
                        n_quantiles=25, critic_rule="single", n_critics=1),
    "combined": dict(target_update_interval=5, target_entropy=-1.0, critic_hidden_sizes=(256, 256, 256),
                     n_quantiles=25, critic_rule="single", n_critics=1),
    "pendulum": dict(
        learning_rate=1e-3, alpha_lr=1e-3, buffer_size=1_000_000, learning_starts=100, batch_size=256,
        target_update_interval=1, tau=0.005, tau_pi=1.0, alpha=1.0, target_entropy=-1.0 + math.log(2.0),
        actor_hidden_sizes=(256, 256), critic_hidden_sizes=(256, 256), n_quantiles=25, n_critics=2,
        critic_rule="truncate:2",
    ),
}

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # clamp of the policy's log standard deviation (as SB3)

# ----------------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------------

# The critics are K quantile heads in one `EnsembleMLP` (K x N outputs here, K x A x N for the discrete
# agent), the actors an `MLP`; both, `Temperature` and `polyak_update` are copies of dsac.sac / dsac.dqn in
# the section "Building blocks" after the classes.

# ----------------------------------------------------------------------------------------------------
# Losses (K critics, batch B, N online quantiles, M target atoms, A discrete actions)
# ----------------------------------------------------------------------------------------------------


# Copied from dsac.sac.temperature_loss
def temperature_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """L_alpha of Algorithm 3.1 line 11 (Sec. 3.4): mean_i -alpha (log pi(a'_i | s_i) + H),
    alpha = exp(log_alpha).

    log_prob: (B,), treated as a constant. d L / d alpha = (entropy estimate) - H: descending it raises
    alpha when the policy's entropy is below the target and lowers it when above.
    """
    return -(log_alpha.exp() * (log_prob.detach() + target_entropy)).mean()


# Copied from dsac.qrdqn.quantile_huber_loss
def quantile_huber_loss(
    current: torch.Tensor, target: torch.Tensor, taus: torch.Tensor, kappa: float = 1.0
) -> torch.Tensor:
    """Quantile Huber loss (thesis Definition 2.11 and Algorithm 2.1 line 8 / Algorithm 2.2 line 9).

    current: (B, N) predicted quantiles theta_i at the fractions `taus`, (B, N) or (N,);
    target: (B, N') target samples T theta_j, treated as constants (no gradient flows into them).
    Returns mean_b sum_i (1/N') sum_j rho^kappa_{tau_i}(delta_bij), delta_bij = target_bj - current_bi,
    rho^kappa_tau(u) = |tau - 1{u < 0}| L_kappa(u) / kappa with L_kappa the Huber loss; kappa = 0 gives
    rho_tau(u) = |tau - 1{u < 0}| |u|. Shapes that do not match raise ValueError (never broadcast).
    """
    if current.ndim != 2:
        raise ValueError(f"quantile_huber_loss: current must be (batch, N), got shape {tuple(current.shape)}")
    b, n = current.shape
    if target.ndim != 2 or target.shape[0] != b:
        raise ValueError(
            f"quantile_huber_loss: target must be (batch={b}, N'), got shape {tuple(target.shape)}"
        )
    if tuple(taus.shape) not in ((n,), (b, n)):
        raise ValueError(
            f"quantile_huber_loss: taus must be ({n},) or ({b}, {n}) like current, "
            f"got shape {tuple(taus.shape)}"
        )
    if not kappa >= 0:
        raise ValueError(f"quantile_huber_loss: kappa must be >= 0, got {kappa}")
    total = _QuantileHuber.apply(current, target.detach(), taus.detach().reshape(-1, n, 1), float(kappa))
    return total / (b * target.shape[1])  # sum over i, mean over j and the batch


def parse_critic_rule(rule: str) -> tuple[str, int]:
    """'single' -> ('single', 0), 'min_mean' -> ('min_mean', 0), 'truncate:k' -> ('truncate', k);
    else ValueError."""
    if rule in ("single", "min_mean"):
        return rule, 0
    if isinstance(rule, str) and rule.startswith("truncate:"):
        text = rule.split(":", 1)[1]
        if text.isdigit():
            return "truncate", int(text)
    raise ValueError(f"critic_rule must be 'single', 'min_mean' or 'truncate:k' with an integer k >= 0, "
                     f"got {rule!r}")


def combine_target_atoms(atoms: torch.Tensor, rule: str, k: int = 0) -> torch.Tensor:
    """Target atoms of K critics -> one set of atoms, per `critic_rule` (see the module docstring).

    atoms: (K, *batch, M) target-critic quantiles at (s', a''), *batch e.g. (B,) or (B, A).
    single: (*batch, M), the one critic (K = 1). min_mean: (*batch, M), per entry of *batch the atoms of
    the critic with the lowest mean. truncate (k): (*batch, K (M - k)), the K M pooled atoms sorted
    ascending without the top k K (TQC).
    """
    if rule == "single":
        if atoms.shape[0] != 1:
            raise ValueError(f"combine_target_atoms: 'single' needs one critic, got {atoms.shape[0]}")
        return atoms[0]
    if rule == "min_mean":
        lowest = atoms.mean(dim=-1).argmin(dim=0)  # (*batch,)
        index = lowest.unsqueeze(0).unsqueeze(-1).expand(1, *atoms.shape[1:])  # (1, *batch, M)
        return atoms.gather(0, index).squeeze(0)
    if rule == "truncate":
        n, m = atoms.shape[0], atoms.shape[-1]
        if not 0 <= k < m:
            raise ValueError(f"combine_target_atoms: truncate:k needs 0 <= k < {m} atoms per critic, "
                             f"got k={k}")
        pooled = atoms.movedim(0, -2).reshape(*atoms.shape[1:-1], n * m)  # (*batch, K M)
        return pooled.sort(dim=-1).values[..., : n * (m - k)]
    raise ValueError(f"combine_target_atoms: unknown rule {rule!r}")


def critic_mean(q_mean: torch.Tensor, rule: str) -> torch.Tensor:
    """The q value the actor maximises, from the K critics' means over taus q_mean (K, *batch).

    single: the critic; min_mean: the minimum over critics; truncate: the mean over critics (TQC).
    """
    if rule == "min_mean":
        return q_mean.min(dim=0).values
    return q_mean.mean(dim=0)


def quantile_soft_target(rewards: torch.Tensor, terminated: torch.Tensor, next_atoms: torch.Tensor,
                         next_log_prob: torch.Tensor, alpha: torch.Tensor | float,
                         gamma: float) -> torch.Tensor:
    """Target atoms of Algorithm 3.3 line 8, "v from q" (note 3): r + gamma (1 - d) (z_j - alpha log pi).

    rewards, terminated: (B,); next_atoms: (B, M) continuous, or (B, A, M) atoms per next action a'';
    next_log_prob: (B,) of the sampled a'', or (B, A) of every a''. Returns the atoms' shape, no gradient.
    """
    with torch.no_grad():
        soft = next_atoms - alpha * next_log_prob.unsqueeze(-1)
        shape = (-1,) + (1,) * (soft.dim() - 1)
        return rewards.view(shape) + (gamma * (1.0 - terminated)).view(shape) * soft


def quantile_critic_loss(current: torch.Tensor, target: torch.Tensor, taus: torch.Tensor,
                         kappa: float = 1.0) -> torch.Tensor:
    """L_q of Algorithm 3.3 line 8 (3.4 line 9), summed over the critics.

    current: (K, B, N) online quantiles at (s, a) at fractions `taus` (N,) or (B, N) (the same for every
    critic); target: (B, M) atoms, constants. Returns sum_k mean_b sum_i (1/M) sum_j rho^kappa_{tau_i}.
    """
    n_critics, b, n = current.shape
    flat_target = target.detach().unsqueeze(0).expand(n_critics, *target.shape).reshape(n_critics * b, -1)
    flat_taus = (taus if taus.dim() == 1
                 else taus.unsqueeze(0).expand(n_critics, b, n).reshape(n_critics * b, n))
    return n_critics * quantile_huber_loss(current.reshape(n_critics * b, n), flat_target, flat_taus, kappa)


def quantile_actor_loss(log_prob: torch.Tensor, q_pi: torch.Tensor, alpha: torch.Tensor | float,
                        rule: str) -> torch.Tensor:
    """L_pi of Algorithm 3.3 line 10: mean_b (alpha log pi(a'_b | s_b) - q(s_b, a'_b)), q the critics' mean.

    log_prob: (B,) of the reparametrised a' ~ pi(s); q_pi: (K, B, N) critics' quantiles at (s, a');
    the K means over taus combine by `critic_mean` (rule). alpha: constant.
    """
    return (alpha * log_prob - critic_mean(q_pi.mean(dim=-1), rule)).mean()


def risk_weights(n: int, risk: str, device=None) -> torch.Tensor | None:
    """Weights w (n,) of the actor's distorted expectation sum_i w_i q(s, a, tau_i) over the n midpoints;
    None for 'neutral' (the plain mean). w_i = g(i/n) - g((i-1)/n), g = beta^-1 the inverse of the IQN
    distortion beta of `risk` (`distort`): sum_i w_i q_i is E_tau[q(beta(tau))] for the quantile function
    that is q_i on ((i-1)/n, i/n]. cvar:eta: g(u) = min(u / eta, 1). g by bisection on beta, in float64.
    """
    if parse_risk(risk)[0] == "neutral":
        return None
    u = torch.arange(n + 1, dtype=torch.float64) / n  # (n + 1,) levels i / n
    lo, hi = torch.zeros_like(u), torch.ones_like(u)
    for _ in range(64):  # g(u) = sup {tau in [0, 1]: beta(tau) <= u}, beta nondecreasing
        mid = (lo + hi) / 2
        below = distort(mid, risk) <= u
        lo, hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
    lo[-1] = 1.0  # g(1) = 1
    return lo.diff().to(device=device, dtype=torch.float32)


def distorted_mean(z: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """q_beta = sum_i w_i z_i over the last dim (N) of z; weights None: the mean (risk-neutral)."""
    return z.mean(dim=-1) if weights is None else (z * weights).sum(dim=-1)


def distorted_actor_loss(log_prob: torch.Tensor, q_pi: torch.Tensor, weights: torch.Tensor | None,
                         alpha: torch.Tensor | float, rule: str) -> torch.Tensor:
    """L_pi of Algorithm 3.3 line 10 with q_beta (`risk_weights`) for the mean over taus:
    mean_b (alpha log pi(a'_b | s_b) - q_beta(s_b, a'_b)); weights None: `quantile_actor_loss`."""
    if weights is None:
        return quantile_actor_loss(log_prob, q_pi, alpha, rule)
    return (alpha * log_prob - critic_mean(distorted_mean(q_pi, weights), rule)).mean()


# ----------------------------------------------------------------------------------------------------
# The agent QRSAC
# ----------------------------------------------------------------------------------------------------


class QRSAC:
    """QRSAC agent for Box actions (thesis Algorithm 3.3). `QRSAC(env, env_kwargs=None, **overrides)`; see
    `QRSACConfig` for the fields. `env_kwargs` go to `gymnasium.make` with an env name."""

    NAME = "QRSAC"
    CONFIG = QRSACConfig
    PRESETS = PRESETS
    ACTION_SPACE = gym.spaces.Box
    METRICS = ("step", "time", "critic_loss", "actor_loss", "alpha", "entropy", "q_mean", "steps_per_s",
               "episodes")

    def __init__(self, env, env_kwargs: dict | None = None, **overrides):
        setup_agent(self, env, env_kwargs, overrides)
        cfg, space = self.config, self.env.action_space
        self._check_config()
        self.rule, self.truncate_k = parse_critic_rule(cfg.critic_rule)
        self.obs_dim, self.act_dim = int(np.prod(self.env.observation_space.shape)), int(space.shape[0])
        self._low, self._high = np.asarray(space.low, np.float32), np.asarray(space.high, np.float32)
        self._loc, self._scale = (self._high + self._low) / 2, (self._high - self._low) / 2
        self.action_loc = torch.as_tensor(self._loc, device=self.device)
        self.action_scale = torch.as_tensor(self._scale, device=self.device)
        self.log_scale = torch.log(self.action_scale)
        self.target_entropy = float(-self.act_dim if cfg.target_entropy is None else cfg.target_entropy)
        with torch.random.fork_rng(devices=[]):  # the initialisation leaves torch's global generator alone
            torch.manual_seed(cfg.seed)
            self.actor = MLP(self.obs_dim, cfg.actor_hidden_sizes, 2 * self.act_dim).to(self.device)
            self.critic = EnsembleMLP(cfg.n_critics, self.obs_dim + self.act_dim, cfg.critic_hidden_sizes,
                                      cfg.n_quantiles).to(self.device)  # K critics, N outputs each
        self.taus = quantile_midpoints(cfg.n_quantiles, self.device)  # (N,)
        self.risk_weights = risk_weights(cfg.n_quantiles, cfg.risk, self.device)  # (N,) or None
        setup_soft_agent(self)
        self.buffer = ReplayBuffer(cfg.buffer_size, self.env.observation_space.shape,
                                   action_shape=space.shape, seed=cfg.seed, device=self.device)

    def _check_config(self) -> None:
        cfg, space = self.config, self.env.action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"QRSAC: needs a flat Box action space, got {space}")
        if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
            raise ValueError(f"QRSAC: needs finite Box action bounds to squash into, got low={space.low}, "
                             f"high={space.high}; wrap the env in gymnasium.wrappers.ClipAction or "
                             "RescaleAction")
        if not (space.high > space.low).all():
            raise ValueError(f"QRSAC: needs Box action bounds with high > low, got low={space.low}, "
                             f"high={space.high}")
        if cfg.target_entropy is not None and not math.isfinite(cfg.target_entropy):
            raise ValueError(f"QRSAC: target_entropy must be finite or None, got {cfg.target_entropy}")
        check_flat_box_observations("QRSAC", self.env.observation_space)
        check_soft_config("QRSAC", cfg)

    # Copied from dsac.sac.SAC._policy
    def _policy(self, actor: nn.Module, obs: torch.Tensor, deterministic: bool = False,
                with_log_prob: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(action in [-1, 1]^d (B, d), log pi of the env action (B,) or None) for obs (B, obs_dim)."""
        mean, log_std = actor(obs).float().chunk(2, dim=-1)  # (B, d) each, fp32 also under autocast
        if deterministic:
            return torch.tanh(mean), None
        log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        noise = torch.randn(mean.shape, generator=self.generator, device=mean.device, dtype=mean.dtype)
        u = mean + log_std.exp() * noise  # reparametrisation trick (Sec. 3.3)
        log_prob = squashed_gaussian_log_prob(u, mean, log_std, self.log_scale) if with_log_prob else None
        return torch.tanh(u), log_prob

    # Copied from dsac.sac.SAC._predict
    def _predict(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """(B, d) float32 env actions for checked obs (B, obs_dim): loc + scale * tanh(mean), or sampled."""
        with torch.no_grad():
            squashed, _ = self._policy(self.actor, torch.as_tensor(obs, device=self.device),
                                       deterministic=deterministic, with_log_prob=False)
        actions = self._loc + self._scale * squashed.cpu().numpy()  # [-1, 1]^d -> the Box
        return np.clip(actions, self._low, self._high).astype(np.float32)  # against rounding

    # Copied from dsac.sac.SAC._act
    def _act(self, obs: np.ndarray) -> np.ndarray:
        """Algorithm 3.1 line 4: sample from pi(s, phi); uniform on the Box before learning_starts."""
        if self.num_timesteps < self.config.learning_starts:
            return self.rng.uniform(self._low, self._high).astype(np.float32)
        return self._predict(obs[None], deterministic=False)[0]

    # Copied from dsac.sac.SAC._store
    def _store(self, obs: np.ndarray, action, reward, next_obs: np.ndarray, terminated: bool) -> None:
        """Algorithm 3.1 line 5."""
        self.buffer.add(obs, action, reward, next_obs, terminated)

    def train(self, gradient_steps: int) -> list[tuple[float, float, float, float]]:
        """`gradient_steps` gradient steps (Algorithm 3.3 lines 6-15).

        Returns (critic loss, actor loss, entropy, mean q) of each step.
        """
        cfg, stats = self.config, []
        for _ in range(gradient_steps):
            batch = self.buffer.sample(cfg.batch_size)  # line 6
            obs, next_obs = batch.obs, batch.next_obs  # (B, obs_dim)
            actions = (batch.actions - self.action_loc) / self.action_scale  # (B, d) in [-1, 1]
            alpha = self.temperature().detach()
            with self._autocast():
                a_pi, log_pi = self._policy(self.actor, obs)  # (B, d), (B,): line 7
            if self.alpha_optimizer is not None:  # lines 11, 15
                optimizer_step(self.alpha_optimizer, temperature_loss(self.temperature.log_alpha, log_pi,
                                                                      self.target_entropy),
                               self.temperature, cfg.max_grad_norm)
            slow_actor = self.actor_target if self.actor_target is not None else self.actor
            with torch.no_grad():  # line 8: the target atoms, v from q
                with self._autocast():
                    a_next, log_next = self._policy(slow_actor, next_obs)  # (B, d), (B,)
                    next_atoms = self.critic_target(torch.cat([next_obs, a_next], -1)).float()  # (K, B, N)
                atoms = combine_target_atoms(next_atoms, self.rule, self.truncate_k)  # (B, M)
                target = quantile_soft_target(batch.rewards, batch.terminated, atoms, log_next, alpha,
                                              cfg.gamma)  # (B, M)
            with self._autocast():
                z = self.critic(torch.cat([obs, actions], dim=-1)).float()  # (K, B, N)
            loss_q = quantile_critic_loss(z, target, self.taus, cfg.kappa)  # line 8
            optimizer_step(self.critic_optimizer, loss_q, self.critic, cfg.max_grad_norm)  # line 12
            frozen = [p.detach() for p in self.critic.params]  # no critic weight gradients in the actor step
            with self._autocast():
                z_pi = self.critic(torch.cat([obs, a_pi], dim=-1), params=frozen).float()  # (K, B, N)
            loss_pi = distorted_actor_loss(log_pi, z_pi, self.risk_weights, alpha, self.rule)  # line 10
            optimizer_step(self.actor_optimizer, loss_pi, self.actor, cfg.max_grad_norm)  # line 14
            self.n_updates += 1
            stats.append((check_finite_loss("QRSAC", loss_q.item(), self.num_timesteps),
                          check_finite_loss("QRSAC", loss_pi.item(), self.num_timesteps),
                          -log_pi.detach().mean().item(), z.detach().mean().item()))
        return stats

    def _update_targets(self, ready: bool) -> None:
        """Algorithm 3.3 lines 17-18 (notes 2-3): every C env steps once updates run, Polyak updates."""
        if ready and self.num_timesteps % self.config.target_update_interval == 0:
            polyak_update(self.critic_target, self.critic, self.config.tau)
            if self.actor_target is not None:
                polyak_update(self.actor_target, self.actor, self.config.tau_pi)

    # Copied from dsac.discrete_sac.DiscreteSAC._metric_values
    def _metric_values(self, stats: list[tuple[float, float, float, float]]) -> list:
        """The metrics row's algorithm columns (critic_loss, actor_loss, alpha, entropy, q_mean) over the
        updates since the last row."""
        means = [float(v) for v in np.mean(stats, axis=0)] if stats else [""] * 4
        return [means[0], means[1], self.alpha, means[2], means[3]]

    # Copied from dsac.discrete_sac.DiscreteSAC._modules
    def _modules(self) -> dict[str, nn.Module]:
        names = ("actor", "actor_target", "critic", "critic_target", "temperature")
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}

    # Copied from dsac.discrete_sac.DiscreteSAC._optimizers
    def _optimizers(self) -> dict:
        names = ("actor_optimizer", "critic_optimizer", "alpha_optimizer")
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}

    # Copied from dsac.sac.SAC._extra_state
    def _extra_state(self) -> dict:
        return {}

    # Copied from dsac.sac.SAC._load_extra_state
    def _load_extra_state(self, state: dict, load_buffer: bool) -> None:
        pass

    # Copied from dsac.sac.SAC.alpha
    @property
    def alpha(self) -> float:
        """The current entropy temperature."""
        return float(self.temperature.log_alpha.detach().exp())

    def quantiles(self, obs, actions) -> torch.Tensor:
        """q(s, a, tau_i) of every critic, (K, B, N), for obs (B, obs_dim) and env actions (B, d); no grad."""
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs, np.float32), device=self.device).reshape(-1, self.obs_dim)
            a = torch.as_tensor(np.asarray(actions, np.float32), device=self.device).reshape(-1, self.act_dim)
            return self.critic(torch.cat([x, (a - self.action_loc) / self.action_scale], dim=-1))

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


# ----------------------------------------------------------------------------------------------------
# Plain functions both classes call (QRSAC above, DiscreteQRSAC below)
# ----------------------------------------------------------------------------------------------------


def check_soft_config(agent_name: str, cfg) -> None:
    """The config checks both classes share (ValueError 'Agent: message' for the first that fails)."""
    check_config(agent_name, [
        *common_checks(cfg),
        (cfg.critic_adam_eps is None or cfg.critic_adam_eps > 0,
         f"critic_adam_eps must be > 0 or None, got {cfg.critic_adam_eps}"),
        (0.0 < cfg.tau <= 1.0, f"tau must be in (0, 1], got {cfg.tau}"),
        (0.0 < cfg.tau_pi <= 1.0, f"tau_pi must be in (0, 1], got {cfg.tau_pi}"),
        (cfg.alpha > 0 and math.isfinite(cfg.alpha), f"alpha must be > 0, got {cfg.alpha}"),
        (cfg.alpha_lr > 0, f"alpha_lr must be > 0, got {cfg.alpha_lr}"),
        (widths_ok(cfg.actor_hidden_sizes),
         f"actor_hidden_sizes must be positive widths, got {cfg.actor_hidden_sizes}"),
        (widths_ok(cfg.critic_hidden_sizes),
         f"critic_hidden_sizes must be positive widths, got {cfg.critic_hidden_sizes}"),
        (isinstance(cfg.n_quantiles, int) and cfg.n_quantiles >= 1,
         f"n_quantiles must be an integer >= 1, got {cfg.n_quantiles!r}"),
        (math.isfinite(cfg.kappa) and cfg.kappa >= 0, f"kappa must be finite and >= 0, got {cfg.kappa}"),
        (isinstance(cfg.n_critics, int) and cfg.n_critics >= 1,
         f"n_critics must be an integer >= 1, got {cfg.n_critics!r}"),
        (cfg.precision in ("fp32", "bf16"), f"precision must be 'fp32' or 'bf16', got {cfg.precision!r}"),
    ])
    try:
        rule, k = parse_critic_rule(cfg.critic_rule)
        parse_risk(cfg.risk)
    except ValueError as err:
        raise ValueError(f"{agent_name}: {err}") from None
    check_config(agent_name, [
        (rule != "single" or cfg.n_critics == 1,
         f"critic_rule 'single' needs n_critics=1, got {cfg.n_critics}"),
        (rule != "min_mean" or cfg.n_critics >= 2,
         f"critic_rule 'min_mean' needs n_critics >= 2, got {cfg.n_critics}"),
        (rule != "truncate" or k < cfg.n_quantiles,
         f"critic_rule 'truncate:{k}' must keep atoms: k < {cfg.n_quantiles} target atoms per critic"),
    ])


def setup_soft_agent(agent) -> None:
    """After `agent.actor` and `agent.critic` exist: the target copies theta^- and phi^- (none for tau_pi=1),
    the temperature, the three Adam optimizers and the generators (rng: warm-up actions; generator: policy
    noise and sampled a'')."""
    cfg = agent.config
    agent.actor_target = copy.deepcopy(agent.actor).requires_grad_(False) if cfg.tau_pi < 1 else None
    agent.critic_target = copy.deepcopy(agent.critic).requires_grad_(False)
    agent.temperature = Temperature(cfg.alpha).to(agent.device)
    agent.actor_optimizer = torch.optim.Adam(agent.actor.parameters(), lr=cfg.learning_rate, fused=True)
    critic_eps = cfg.critic_adam_eps if cfg.critic_adam_eps is not None else 0.01 / cfg.batch_size
    agent.critic_optimizer = torch.optim.Adam(agent.critic.parameters(), lr=cfg.learning_rate, eps=critic_eps,
                                              fused=True)
    agent.alpha_optimizer = (torch.optim.Adam(agent.temperature.parameters(), lr=cfg.alpha_lr)
                             if cfg.learn_alpha else None)
    agent.rng = np.random.default_rng(cfg.seed)
    agent.generator = torch.Generator(device=agent.device).manual_seed(cfg.seed)
    agent._autocast = bf16_autocast(agent.NAME, cfg.precision, agent.device)


def optimizer_step(optimizer, loss: torch.Tensor, module: nn.Module, max_grad_norm: float | None) -> None:
    """One Adam step on `loss` (Algorithm 3.3 lines 12-15), the gradient norm of `module` clipped if asked."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if max_grad_norm is not None:
        nn.utils.clip_grad_norm_(module.parameters(), max_grad_norm)
    optimizer.step()


# ----------------------------------------------------------------------------------------------------
# Part 2: DiscreteQRSAC. Config and presets
# ----------------------------------------------------------------------------------------------------


@dataclass
class DiscreteQRSACConfig:
    """Discrete QRSAC hyperparameters. Defaults: thesis Table A.5 (CartPole-v1), with C = 10."""

    learning_rate: float = 2.5e-4
    """Adam step size of the actor and the critics (thesis `lr`)."""
    critic_adam_eps: float | None = 1e-8
    """Adam epsilon of the critics (torch's default); None: 0.01 / batch_size (as QR-DQN)."""
    buffer_size: int = 10_000
    """Replay buffer capacity (thesis `buffer_size`)."""
    learning_starts: int = 257
    """Env steps with uniformly random actions before the first gradient step (thesis `learning_starts`)."""
    batch_size: int = 256
    """Minibatch size n (thesis `sampling_size`)."""
    gamma: float = 0.99
    """Discount factor (thesis `gamma`)."""
    train_freq: int = 1
    """Env steps between two rounds of gradient steps."""
    gradient_steps: int = 1
    """Gradient steps per round."""
    target_update_interval: int = 10
    """Env steps between two Polyak updates of the target copies (thesis inertia `C`)."""
    tau: float = 0.05
    """Polyak coefficient of the critic target (thesis `tau`); 1 = hard copy."""
    tau_pi: float = 0.005
    """Polyak coefficient of the slow policy copy that gives pi(. | s') for the target (thesis `tau_pi`)."""
    alpha: float = 0.12
    """Initial (or, with learn_alpha=False, fixed) entropy temperature (thesis `alpha`)."""
    learn_alpha: bool = True
    """Tune alpha towards the target entropy (Sec. 3.4, thesis `learn_alpha`)."""
    alpha_lr: float = 1e-4
    """Adam step size of log alpha (thesis `lr_alpha`)."""
    target_entropy: float = 0.4
    """Target entropy in nats, in [0, log |A|) (thesis `H`: 0.4 CartPole, 0.5 driving)."""
    actor_hidden_sizes: tuple[int, ...] = (256, 256)
    """Widths of the hidden ReLU layers of the softmax policy net (thesis `policy_net`)."""
    critic_hidden_sizes: tuple[int, ...] = (128, 128)
    """Widths of the hidden ReLU layers of each quantile critic, |A| x N outputs (thesis `q_net`)."""
    n_quantiles: int = 25
    """Number N of quantiles per action, at the midpoints (2i - 1) / (2N) (thesis `nr_quantiles`)."""
    kappa: float = 1.0
    """Huber threshold of the quantile Huber loss; 0: plain quantile regression loss."""
    n_critics: int = 1
    """Number of quantile critics (1 for critic_rule='single')."""
    critic_rule: str = "single"
    """How several critics combine: 'single', 'min_mean' or 'truncate:k' (drop the top k atoms per critic)."""
    risk: str = "neutral"
    """The actor's distorted expectation: 'neutral', 'cvar:eta', 'wang:eta', 'cpw:eta' or 'pow:eta'."""
    discrete_target: str = "mixture"
    """'mixture': the atoms of every a'' weighted by pi(a'' | s'); 'sample': one a'' ~ pi (the thesis)."""
    max_grad_norm: float | None = None
    """Clip each network's gradient norm to this value; None disables clipping (the thesis does not clip)."""
    precision: str = "fp32"
    """Arithmetic of the updates: 'fp32' or 'bf16' (autocast, fp32 master weights and losses)."""
    seed: int = 0
    """Seed of the network initialisation, policy noise, warm-up actions, replay sampling and the env."""
    device: str = "auto"
    """Torch device: 'auto' (CUDA where available, else the CPU), 'cpu', 'cuda' or 'cuda:1' ..."""


# Thesis Tables A.5 (CartPole-v1; C is not in the table: 10), A.8 (cruise control), A.14 (lane keeping
# relative).
DISCRETE_PRESETS: dict[str, dict] = {
    "cartpole": dict(target_update_interval=10, target_entropy=0.4, alpha=0.12, learning_rate=2.5e-4,
                     alpha_lr=1e-4, tau=0.05, tau_pi=0.005, actor_hidden_sizes=(256, 256),
                     critic_hidden_sizes=(128, 128), n_quantiles=25),
    "cruisecontrol": dict(target_update_interval=4, target_entropy=0.5, alpha=1.0, learning_rate=1.5e-4,
                          alpha_lr=1e-4, tau=0.005, tau_pi=0.005, actor_hidden_sizes=(128, 128),
                          critic_hidden_sizes=(512, 512, 512), n_quantiles=25),
    "lanekeeping-relative": dict(target_update_interval=4, target_entropy=0.5, alpha=1.0,
                                 learning_rate=1.5e-4, alpha_lr=1e-4, tau=0.005, tau_pi=0.005,
                                 actor_hidden_sizes=(128, 128), critic_hidden_sizes=(512, 512, 512, 512, 512),
                                 n_quantiles=25),
}

# Thesis Table A.19, "lower capacity" on lane keeping relative, as overrides on top of that preset:
# DiscreteQRSAC("lanekeeping-relative", **LOWER_CAPACITY), or `--critic-hidden-sizes 512 512 512`.
LOWER_CAPACITY: dict = dict(DISCRETE_PRESETS["lanekeeping-relative"], critic_hidden_sizes=(512, 512, 512))

# ----------------------------------------------------------------------------------------------------
# Losses of the discrete agent (K critics, batch B, N online quantiles, M target atoms, A actions)
# ----------------------------------------------------------------------------------------------------


def discrete_quantile_critic_loss(current: torch.Tensor, target_atoms: torch.Tensor, next_probs: torch.Tensor,
                                  taus: torch.Tensor, kappa: float = 1.0,
                                  sampled_actions: torch.Tensor | None = None) -> torch.Tensor:
    """L_q of Discrete QRSAC / IQNSAC, summed over the critics.

    current: (K, B, N) online quantiles at (s, a); target_atoms: (B, A, M) soft target atoms of every next
    action a'' (`quantile_soft_target`); next_probs: (B, A) pi(a'' | s'); taus: (N,) or (B, N).
    sampled_actions None ('mixture'): every atom z_{a'' j} enters with weight pi(a'' | s') / M, an exact
    regression onto the mixture over a'' ~ pi. sampled_actions (B,) ('sample'): only the M atoms of the
    sampled a'', weight 1/M. The mixture loss is the expectation of the sampled loss over a'' ~ pi.
    """
    n_critics, b, n = current.shape
    if sampled_actions is not None:
        target = target_atoms[torch.arange(b, device=target_atoms.device), sampled_actions]  # (B, M)
        return quantile_critic_loss(current, target, taus, kappa)
    _, n_actions, m = target_atoms.shape
    target = target_atoms.reshape(b, n_actions * m)  # (B, A M)
    weights = (next_probs / m).unsqueeze(-1).expand(b, n_actions, m).reshape(b, n_actions * m)  # (B, A M)
    flat = lambda x: x.unsqueeze(0).expand(n_critics, *x.shape).reshape(n_critics * b, -1)  # noqa: E731
    flat_taus = taus if taus.dim() == 1 else flat(taus)
    return n_critics * weighted_quantile_huber_loss(current.reshape(n_critics * b, n), flat(target),
                                                    flat(weights), flat_taus, kappa)


def weighted_quantile_huber_loss(current: torch.Tensor, target: torch.Tensor, weights: torch.Tensor,
                                 taus: torch.Tensor, kappa: float = 1.0, fast: bool = True) -> torch.Tensor:
    """Quantile Huber loss against weighted target atoms (Dabney et al., 2018, Eqs. 9-10, with weights w):

        mean_b sum_i sum_j w_bj rho^kappa_{tau_i}(delta_bij),   delta_bij = target_bj - current_bi,
        rho^kappa_tau(u) = |tau - 1{u < 0}| L_kappa(u) / kappa,   L_kappa(u) = u^2 / 2 (|u| <= kappa),
        kappa (|u| - kappa / 2) (else);   kappa = 0: rho_tau(u) = |tau - 1{u < 0}| |u|.

    current: (B, N) at fractions taus (N,) or (B, N); target, weights: (B, M), constants, each row of
    weights summing to 1 (weights 1/M give `quantile_huber_loss`). fast=False computes the sum as written
    here; fast=True (the update's path) the same sum as `_WeightedQuantileHuber` (Speed section; tested).
    """
    b, n = current.shape
    if target.shape != weights.shape or target.shape[0] != b:
        raise ValueError(f"weighted_quantile_huber_loss: target {tuple(target.shape)} and weights "
                         f"{tuple(weights.shape)} must both be (batch={b}, M)")
    if not kappa >= 0:
        raise ValueError(f"weighted_quantile_huber_loss: kappa must be >= 0, got {kappa}")
    target, weights, taus = target.detach(), weights.detach(), taus.detach().reshape(-1, n, 1)  # (1|B, N, 1)
    if fast:
        return _WeightedQuantileHuber.apply(current, target, weights, taus, float(kappa)) / b
    delta = target.unsqueeze(1) - current.unsqueeze(2)  # (B, N, M)
    if kappa > 0:  # L_kappa(u) / kappa, Eq. 9
        huber = torch.where(delta.abs() <= kappa, 0.5 * delta**2, kappa * (delta.abs() - 0.5 * kappa)) / kappa
    else:
        huber = delta.abs()
    rho = (taus - (delta < 0).float()).abs() * huber  # (B, N, M), Eq. 10
    return (weights.unsqueeze(1) * rho).sum(dim=(1, 2)).mean()


# Copied from dsac.discrete_sac.discrete_actor_loss
def discrete_actor_loss(probs: torch.Tensor, log_probs: torch.Tensor, q: torch.Tensor,
                        alpha: torch.Tensor | float) -> torch.Tensor:
    """L_pi of Algorithm 3.2 line 8: mean_i sum_a pi(a|s_i) (alpha log pi(a|s_i) - min_k q_k(s_i, a)).

    probs, log_probs: (B, A) policy at s (with gradient); q: (K, B, A) critics at s, treated as constants.
    """
    return (probs * (alpha * log_probs - q.detach().min(dim=0).values)).sum(dim=-1).mean()


# Copied from dsac.discrete_sac.discrete_temperature_loss
def discrete_temperature_loss(log_alpha: torch.Tensor, probs: torch.Tensor, log_probs: torch.Tensor,
                              target_entropy: float) -> torch.Tensor:
    """L_alpha of Algorithm 3.2 line 9: mean_i (-alpha pi(s_i) . log pi(s_i) - alpha H),
    alpha = exp(log_alpha).

    probs, log_probs: (B, A), treated as constants. d L / d alpha = mean entropy - H: descending it raises
    alpha when the policy's entropy is below the target and lowers it when above.
    """
    entropy = -(probs * log_probs).sum(dim=-1).detach()  # (B,)
    return (log_alpha.exp() * (entropy - target_entropy)).mean()


# ----------------------------------------------------------------------------------------------------
# The agent DiscreteQRSAC
# ----------------------------------------------------------------------------------------------------


class DiscreteQRSAC:
    """Discrete QRSAC agent (thesis Sec. 3.6, Algorithm 3.3 with Algorithm 3.2 lines 8-9).
    `DiscreteQRSAC(env, env_kwargs=None, **overrides)`; see `DiscreteQRSACConfig` for the fields."""

    NAME = "DiscreteQRSAC"
    CONFIG = DiscreteQRSACConfig
    PRESETS = DISCRETE_PRESETS
    ACTION_SPACE = gym.spaces.Discrete
    METRICS = ("step", "time", "critic_loss", "actor_loss", "alpha", "entropy", "q_mean", "steps_per_s",
               "episodes")

    def __init__(self, env, env_kwargs: dict | None = None, **overrides):
        setup_agent(self, env, env_kwargs, overrides)
        cfg = self.config
        self._check_config()
        self.rule, self.truncate_k = parse_critic_rule(cfg.critic_rule)
        self.obs_dim = int(np.prod(self.env.observation_space.shape))
        self.n_actions = int(self.env.action_space.n)
        self.target_entropy = float(cfg.target_entropy)
        with torch.random.fork_rng(devices=[]):  # the initialisation leaves torch's global generator alone
            torch.manual_seed(cfg.seed)
            self.actor = MLP(self.obs_dim, cfg.actor_hidden_sizes, self.n_actions).to(self.device)  # logits
            self.critic = EnsembleMLP(cfg.n_critics, self.obs_dim, cfg.critic_hidden_sizes,
                                      self.n_actions * cfg.n_quantiles).to(self.device)  # K critics, A N each
        self.taus = quantile_midpoints(cfg.n_quantiles, self.device)  # (N,)
        self.risk_weights = risk_weights(cfg.n_quantiles, cfg.risk, self.device)  # (N,) or None
        setup_soft_agent(self)
        self.buffer = ReplayBuffer(cfg.buffer_size, self.env.observation_space.shape,
                                   n_actions=self.n_actions, seed=cfg.seed, device=self.device)

    def _check_config(self) -> None:
        cfg, space = self.config, self.env.action_space
        if not isinstance(space, gym.spaces.Discrete):
            raise ValueError(f"DiscreteQRSAC: needs a Discrete action space, got {space}")
        if int(space.n) < 2:
            raise ValueError(f"DiscreteQRSAC: needs at least 2 discrete actions, got {space}")
        if not (math.isfinite(cfg.target_entropy) and 0.0 <= cfg.target_entropy < math.log(int(space.n))):
            raise ValueError(f"DiscreteQRSAC: target_entropy must be in [0, log |A|) = "
                             f"[0, {math.log(int(space.n)):.4g}) nats, got {cfg.target_entropy}")
        if cfg.discrete_target not in ("mixture", "sample"):
            raise ValueError(f"DiscreteQRSAC: discrete_target must be 'mixture' or 'sample', "
                             f"got {cfg.discrete_target!r}")
        check_flat_box_observations("DiscreteQRSAC", self.env.observation_space)
        check_soft_config("DiscreteQRSAC", cfg)

    # Copied from dsac.discrete_sac.DiscreteSAC._predict
    def _predict(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """Actions (B,) int64 for checked observations (B, obs_dim): the most probable action, or a sample
        of pi(s, phi) (`predict`, in the contract below, checks and shapes)."""
        with torch.no_grad():
            logits = self.actor(torch.as_tensor(obs, device=self.device))  # (B, A)
            if deterministic:
                actions = logits.argmax(dim=1)
            else:
                actions = torch.multinomial(torch.softmax(logits, dim=1), 1,
                                            generator=self.generator).squeeze(1)  # (B,)
        return actions.cpu().numpy()

    # Copied from dsac.discrete_sac.DiscreteSAC._act
    def _act(self, obs: np.ndarray) -> int:
        """Algorithm 3.2 line 4: sample from pi(s, phi); uniform before learning_starts."""
        if self.num_timesteps < self.config.learning_starts:
            return int(self.rng.integers(self.n_actions))
        with torch.no_grad():
            probs = torch.softmax(self.actor(torch.as_tensor(obs, device=self.device).unsqueeze(0)), dim=1)
            return int(torch.multinomial(probs, 1, generator=self.generator))

    # Copied from dsac.discrete_sac.DiscreteSAC._store
    def _store(self, obs: np.ndarray, action, reward, next_obs: np.ndarray, terminated: bool) -> None:
        """Algorithm 3.2 line 5."""
        self.buffer.add(obs, action, reward, next_obs, terminated)

    def _sample(self, probs: torch.Tensor) -> torch.Tensor:
        """One action per row of probs (B, A), drawn with the agent's generator: (B,) int64."""
        return torch.multinomial(probs, 1, generator=self.generator).squeeze(1)

    def _critic(self, net: nn.Module, obs: torch.Tensor) -> torch.Tensor:
        """(K, B, A, N) quantiles of every critic in `net` for obs (B, obs_dim), fp32 (also in autocast)."""
        with self._autocast():
            out = net(obs).float()  # (K, B, A N)
        return out.view(out.shape[0], out.shape[1], self.n_actions, self.config.n_quantiles)

    def train(self, gradient_steps: int) -> list[tuple[float, float, float, float]]:
        """`gradient_steps` gradient steps (Algorithm 3.3 lines 6-15 with Algorithm 3.2 lines 8-9).

        Returns (critic loss, actor loss, entropy, mean q) of each step.
        """
        cfg, stats = self.config, []
        for _ in range(gradient_steps):
            batch = self.buffer.sample(cfg.batch_size)
            obs, next_obs = batch.obs, batch.next_obs  # (B, obs_dim)
            b = obs.shape[0]
            alpha = self.temperature().detach()
            with self._autocast():
                logits = self.actor(obs).float()  # (B, A)
            log_probs = torch.log_softmax(logits, dim=-1)  # (B, A)
            probs = log_probs.exp()
            if self.alpha_optimizer is not None:  # Algorithm 3.2 line 9
                optimizer_step(self.alpha_optimizer,
                               discrete_temperature_loss(self.temperature.log_alpha, probs, log_probs,
                                                         self.target_entropy),
                               self.temperature, cfg.max_grad_norm)
            slow_actor = self.actor_target if self.actor_target is not None else self.actor
            with torch.no_grad():  # the target atoms of every next action a''
                with self._autocast():
                    next_logits = slow_actor(next_obs).float()  # (B, A)
                next_log_probs = torch.log_softmax(next_logits, dim=-1)
                next_probs = next_log_probs.exp()  # (B, A)
                atoms = combine_target_atoms(self._critic(self.critic_target, next_obs), self.rule,
                                             self.truncate_k)  # (B, A, M)
                target = quantile_soft_target(batch.rewards, batch.terminated, atoms, next_log_probs, alpha,
                                              cfg.gamma)  # (B, A, M)
                sampled = self._sample(next_probs) if cfg.discrete_target == "sample" else None  # (B,)
            z_all = self._critic(self.critic, obs)  # (K, B, A, N)
            index = batch.actions.view(1, b, 1, 1).expand(z_all.shape[0], b, 1, cfg.n_quantiles)
            z = z_all.gather(2, index).squeeze(2)  # (K, B, N) at the stored actions
            loss_q = discrete_quantile_critic_loss(z, target, next_probs, self.taus, cfg.kappa, sampled)
            optimizer_step(self.critic_optimizer, loss_q, self.critic, cfg.max_grad_norm)
            with torch.no_grad():  # (B, A), the updated critics
                q = critic_mean(distorted_mean(self._critic(self.critic, obs), self.risk_weights), self.rule)
            loss_pi = discrete_actor_loss(probs, log_probs, q.unsqueeze(0), alpha)  # Algorithm 3.2 line 8
            optimizer_step(self.actor_optimizer, loss_pi, self.actor, cfg.max_grad_norm)
            self.n_updates += 1
            stats.append((check_finite_loss("DiscreteQRSAC", loss_q.item(), self.num_timesteps),
                          check_finite_loss("DiscreteQRSAC", loss_pi.item(), self.num_timesteps),
                          -(probs * log_probs).sum(dim=-1).mean().item(), z.detach().mean().item()))
        return stats

    # Copied from dsac.qrsac.QRSAC._update_targets
    def _update_targets(self, ready: bool) -> None:
        """Algorithm 3.3 lines 17-18 (notes 2-3): every C env steps once updates run, Polyak updates."""
        if ready and self.num_timesteps % self.config.target_update_interval == 0:
            polyak_update(self.critic_target, self.critic, self.config.tau)
            if self.actor_target is not None:
                polyak_update(self.actor_target, self.actor, self.config.tau_pi)

    # Copied from dsac.discrete_sac.DiscreteSAC._metric_values
    def _metric_values(self, stats: list[tuple[float, float, float, float]]) -> list:
        """The metrics row's algorithm columns (critic_loss, actor_loss, alpha, entropy, q_mean) over the
        updates since the last row."""
        means = [float(v) for v in np.mean(stats, axis=0)] if stats else [""] * 4
        return [means[0], means[1], self.alpha, means[2], means[3]]

    # Copied from dsac.discrete_sac.DiscreteSAC._modules
    def _modules(self) -> dict[str, nn.Module]:
        names = ("actor", "actor_target", "critic", "critic_target", "temperature")
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}

    # Copied from dsac.discrete_sac.DiscreteSAC._optimizers
    def _optimizers(self) -> dict:
        names = ("actor_optimizer", "critic_optimizer", "alpha_optimizer")
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}

    # Copied from dsac.sac.SAC._extra_state
    def _extra_state(self) -> dict:
        return {}

    # Copied from dsac.sac.SAC._load_extra_state
    def _load_extra_state(self, state: dict, load_buffer: bool) -> None:
        pass

    # Copied from dsac.sac.SAC.alpha
    @property
    def alpha(self) -> float:
        """The current entropy temperature."""
        return float(self.temperature.log_alpha.detach().exp())

    def quantiles(self, obs) -> torch.Tensor:
        """q(s, ., tau_i) of every critic: (K, B, A, N) for obs (B, obs_dim), without gradient."""
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs, np.float32), device=self.device).reshape(-1, self.obs_dim)
            return self._critic(self.critic, x)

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


# ----------------------------------------------------------------------------------------------------
# Building blocks: copied verbatim from dsac.dqn, dsac.sac, dsac.qrdqn, dsac.iqn (tests/test_copies.py)
# ----------------------------------------------------------------------------------------------------


# Copied from dsac.dqn.MLP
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


# Copied from dsac.sac.EnsembleMLP
class EnsembleMLP(nn.Module):
    """`n` independent Linear-ReLU stacks in one batched pass: weights (n, in, out), `EnsembleLinear`.

    Each member is initialised like nn.Linear. forward(x) takes x of shape (B, in) (shared by all members)
    or (n, B, in) and returns (n, B, out). `params` replaces the module's own tensors (e.g. detached ones).
    """

    def __init__(self, n: int, in_dim: int, hidden_sizes: tuple[int, ...], out_dim: int):
        super().__init__()
        self.n = n
        widths = [in_dim, *hidden_sizes, out_dim]
        self.params = nn.ParameterList()
        for a, b in pairwise(widths):
            bound = 1.0 / math.sqrt(a)
            self.params.append(nn.Parameter(torch.empty(n, a, b).uniform_(-bound, bound)))  # weight
            self.params.append(nn.Parameter(torch.empty(n, 1, b).uniform_(-bound, bound)))  # bias

    def forward(self, x: torch.Tensor, params=None) -> torch.Tensor:
        p = list(self.params) if params is None else params
        h = x.unsqueeze(0).expand(self.n, *x.shape) if x.dim() == 2 else x
        last = len(p) // 2 - 1
        for i in range(last + 1):
            h = EnsembleLinear.apply(h, p[2 * i], p[2 * i + 1])
            if i < last:
                h = torch.relu(h)
        return h


# Copied from dsac.sac.Temperature
class Temperature(nn.Module):
    """The entropy temperature, stored as log alpha so that alpha = exp(log alpha) stays positive."""

    def __init__(self, alpha: float):
        super().__init__()
        self.log_alpha = nn.Parameter(torch.tensor(math.log(alpha), dtype=torch.float32))

    def forward(self) -> torch.Tensor:
        return self.log_alpha.exp()


# Copied from dsac.sac.bf16_autocast
def bf16_autocast(agent: str, precision: str, device: torch.device):
    """The context manager of the update passes: bf16 autocast for precision='bf16', else a no-op; warns on
    an x86 CPU without AVX512, where torch's bf16 matmuls take a slow path (docs/notes/sac.md), and refuses a
    CUDA device without bf16 (before Ampere)."""
    if precision != "bf16":
        return contextlib.nullcontext
    if device.type == "cuda" and not torch.cuda.is_bf16_supported(including_emulation=False):
        raise ValueError(f"{agent}: precision='bf16' needs a GPU with bf16 (Ampere or newer); "
                         f"{torch.cuda.get_device_name(device)} has none: use precision='fp32'")
    avx2, avx512 = (getattr(torch.cpu, f"_is_{isa}_supported", lambda: None)() for isa in ("avx2", "avx512"))
    if device.type == "cpu" and avx2 and not avx512:
        warnings.warn(f"{agent}: precision='bf16' on a CPU without AVX512 runs torch's slow bf16 matmuls "
                      "(training measured 17x slower than fp32 on AVX2); use precision='fp32' here",
                      stacklevel=3)
    return lambda: torch.autocast(device.type, dtype=torch.bfloat16)


# Copied from dsac.sac.polyak_update
def polyak_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target <- tau * online + (1 - tau) * target, parameter-wise, in place (thesis Sec. 3.4)."""
    with torch.no_grad():
        target_params, online_params = list(target.parameters()), list(online.parameters())
        if tau == 1.0:
            for t, o in zip(target_params, online_params, strict=True):
                t.copy_(o)
        else:
            torch._foreach_lerp_(target_params, online_params, tau)


# Copied from dsac.sac.squashed_gaussian_log_prob
def squashed_gaussian_log_prob(u: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor,
                               log_scale: torch.Tensor) -> torch.Tensor:
    """log pi(a | s) of a = loc + scale * tanh(u), u ~ N(mean, exp(log_std)^2) per dimension (Sec. 3.3).

    u, mean, log_std: (B, d); log_scale: (d,) = log((high - low) / 2). Returns (B,):
    sum_j [log N(u_j; mean_j, std_j) - log(1 - tanh(u_j)^2) - log scale_j], with the stable form
    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2 u)).
    """
    z = (u - mean) * torch.exp(-log_std)
    log_normal = -0.5 * z.pow(2) - log_std - 0.5 * math.log(2.0 * math.pi)  # (B, d)
    log_det_tanh = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))  # (B, d)
    return (log_normal - log_det_tanh - log_scale).sum(dim=-1)


# Copied from dsac.qrdqn.quantile_midpoints
def quantile_midpoints(n: int, device=None) -> torch.Tensor:
    """(n,) fractions tau_i = (2i - 1) / (2n), i = 1..n (thesis Sec. 2.2.1, the quantile midpoints)."""
    return (torch.arange(n, dtype=torch.float32, device=device) * 2.0 + 1.0) / (2.0 * n)


# Copied from dsac.iqn.distortion_cvar
def distortion_cvar(tau: torch.Tensor, eta: float) -> torch.Tensor:
    """CVaR(eta): beta(tau) = eta tau, 0 < eta <= 1 (the mean of the lowest eta fraction of returns)."""
    return tau * eta


# Copied from dsac.iqn.distortion_wang
def distortion_wang(tau: torch.Tensor, eta: float) -> torch.Tensor:
    """Wang(eta): beta(tau) = Phi(Phi^-1(tau) + eta), Phi the standard normal CDF; eta < 0 risk-averse."""
    return torch.special.ndtr(torch.special.ndtri(tau) + eta)


# Copied from dsac.iqn.distortion_cpw
def distortion_cpw(tau: torch.Tensor, eta: float) -> torch.Tensor:
    """CPW(eta): beta(tau) = tau^eta / (tau^eta + (1 - tau)^eta)^(1/eta)
    (Tversky-Kahneman; paper eta=0.71)."""
    a, b = tau.pow(eta), (1.0 - tau).pow(eta)
    return a / (a + b).pow(1.0 / eta)


# Copied from dsac.iqn.distortion_pow
def distortion_pow(tau: torch.Tensor, eta: float) -> torch.Tensor:
    """Pow(eta): tau^(1/(1+|eta|)) for eta >= 0, else 1 - (1 - tau)^(1/(1+|eta|)); eta < 0 risk-averse."""
    exponent = 1.0 / (1.0 + abs(eta))
    return tau.pow(exponent) if eta >= 0 else 1.0 - (1.0 - tau).pow(exponent)


DISTORTIONS = {"cvar": distortion_cvar, "wang": distortion_wang, "cpw": distortion_cpw, "pow": distortion_pow}


# Copied from dsac.iqn.parse_risk
def parse_risk(risk: str) -> tuple[str, float]:
    """'neutral' -> ('neutral', 0.0); 'name:eta' -> (name, eta); ValueError naming the valid forms."""
    if risk == "neutral":
        return "neutral", 0.0
    name, _, value = str(risk).partition(":")
    try:
        eta = float(value)
    except ValueError:
        eta = float("nan")
    valid = {"cvar": 0.0 < eta <= 1.0, "wang": math.isfinite(eta), "cpw": 0.28 <= eta < math.inf,
             "pow": math.isfinite(eta)}
    if name not in DISTORTIONS or not valid[name]:
        raise ValueError(
            f"risk must be 'neutral', 'cvar:eta' (0 < eta <= 1), 'wang:eta', "
            f"'cpw:eta' (eta >= 0.28, monotone) or 'pow:eta' (eta finite), got {risk!r}"
        )
    return name, eta


# Copied from dsac.iqn.distort
def distort(taus: torch.Tensor, risk: str) -> torch.Tensor:
    """beta(taus) for a `risk` spec (elementwise; 'neutral' returns taus unchanged)."""
    name, eta = parse_risk(risk)
    return taus if name == "neutral" else DISTORTIONS[name](taus, eta)


# -- Speed: exact shortcuts of the literal update above (tests/test_qrsac.py checks they agree) ---------


# Copied from dsac.sac.narrow_rhs
def narrow_rhs(b: torch.Tensor) -> torch.Tensor:
    """`b` as a column-major copy when it is narrow (< 16 columns) and row-major, else unchanged: on the CPU,
    torch.bmm takes a slow path for a narrow row-major right operand, not a column-major one."""
    if b.shape[-1] < 16 and b.stride(-1) == 1:
        return b.transpose(-1, -2).contiguous().transpose(-1, -2)
    return b


# Copied from dsac.sac.EnsembleLinear
class EnsembleLinear(torch.autograd.Function):
    """y = x @ w + b for stacked members: x (n, B, in), w (n, in, out), b (n, 1, out) -> (n, B, out).

    Autograd's own bmm backward hits the slow narrow-operand path for the first and the last layers; this
    backward arranges every product with `narrow_rhs` and computes only the gradients that are needed
    (none for detached weights).
    """

    @staticmethod
    def forward(ctx, x, weight, bias):
        # the backward runs under the forward's autocast state on x's device type (CPU or CUDA): what
        # torch.amp.custom_fwd / custom_bwd do for one device type fixed when the class is defined
        device = x.device.type
        ctx.autocast = (device, torch.is_autocast_enabled(device), torch.get_autocast_dtype(device))
        ctx.save_for_backward(x, weight)
        return torch.baddbmm(bias, x, narrow_rhs(weight))

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        grad_x = grad_w = grad_b = None
        device, enabled, dtype = ctx.autocast
        with torch.autocast(device, dtype=dtype, enabled=enabled):
            if ctx.needs_input_grad[0]:  # (n, B, in); an outer product when out = 1, also slow as a bmm
                w_t = weight.transpose(1, 2)
                grad_x = grad * w_t if w_t.shape[1] == 1 else torch.bmm(grad, narrow_rhs(w_t))
            if ctx.needs_input_grad[1]:
                grad_w = torch.bmm(x.transpose(1, 2), narrow_rhs(grad))  # (n, in, out)
            if ctx.needs_input_grad[2]:
                grad_b = grad.sum(dim=1, keepdim=True)  # (n, 1, out)
        return grad_x, grad_w, grad_b


# Copied from dsac.qrdqn._QuantileHuber
class _QuantileHuber(torch.autograd.Function):
    """sum_bij rho^kappa_{tau_i}(target_bj - current_bi) with an analytic backward (few big tensor ops).

    With g = clip(delta / kappa, -1, 1) (kappa > 0) or sign(delta) (kappa = 0), L_kappa(delta) / kappa equals
    g (delta - kappa g / 2) and its derivative in delta is g, so
    d/d current_bi = -sum_j |tau_i - 1{delta < 0}| g.
    """

    @staticmethod
    def forward(ctx, current, target, taus, kappa):
        delta = target.unsqueeze(1) - current.unsqueeze(2)  # (B, N, N')
        g = delta.mul(1.0 / kappa).clamp_(-1.0, 1.0) if kappa > 0 else delta.sign()  # (B, N, N')
        # |tau_i - 1{delta < 0}| g, (B, N, N'); this form is several times faster than torch.where on CPU
        weighted = (delta < 0).float().sub_(taus).abs_().mul_(g)
        ctx.save_for_backward(weighted)
        return torch.dot(weighted.flatten(), delta.add_(g, alpha=-0.5 * kappa).flatten())

    @staticmethod
    def backward(ctx, grad_output):
        (weighted,) = ctx.saved_tensors
        return -grad_output * weighted.sum(dim=2), None, None, None


class _WeightedQuantileHuber(torch.autograd.Function):
    """B times `weighted_quantile_huber_loss`: a dot product with an analytic backward (as `_QuantileHuber`).

    sum_bij w_bj rho^kappa_{tau_i}(delta_bij); d/d current_bi = -sum_j w_bj |tau_i - 1{delta < 0}| g,
    g = clip(delta / kappa, -1, 1) (sign for kappa = 0).
    """

    @staticmethod
    def forward(ctx, current, target, weights, taus, kappa):
        delta = target.unsqueeze(1) - current.unsqueeze(2)  # (B, N, M)
        g = delta.mul(1.0 / kappa).clamp_(-1.0, 1.0) if kappa > 0 else delta.sign()  # (B, N, M)
        # w_bj |tau_i - 1{delta < 0}| g, (B, N, M); faster than torch.where on CPU (see `_QuantileHuber`)
        weighted = (delta < 0).float().sub_(taus).abs_().mul_(g).mul_(weights.unsqueeze(1))
        ctx.save_for_backward(weighted)
        return torch.dot(weighted.flatten(), delta.add_(g, alpha=-0.5 * kappa).flatten())

    @staticmethod
    def backward(ctx, grad_output):
        (weighted,) = ctx.saved_tensors
        return -grad_output * weighted.sum(dim=2), None, None, None, None


def main(argv=None) -> None:
    cli_main([QRSAC, DiscreteQRSAC], argv)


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
