"""IQN: implicit quantile networks, with risk-sensitive action selection.

Thesis Algorithm 2.2, Sec. 2.3 and 2.3.1 (after Dabney et al., 2018a). A network Z_tau(s, a) takes the
quantile fraction tau as an input; its mean over tau ~ U(0, 1) is q. Every env step t:

    q_beta(s, a) = (1/K) sum_k Z_{beta(tau_k)}(s, a), tau_k ~ U(0, 1)      (K = num_quantile_samples)
    a_t   = epsilon-greedy w.r.t. q_beta(s_t, ., xi)                     (line 3; see `act_with_target`)
    store (s_t, a_t, r_t, s_{t+1}, terminated_t) in B                   (line 4)
    a*    = argmax_a q_beta(s', a, xi)                                  (line 6 has xi^-; `double_q`,
                                                                        `risk_in_target`)
    tau_i, tau'_j ~ U(0, 1), i = 1..N, j = 1..N'                         (line 7)
    delta_ij = r + gamma (1 - d) Z_{tau'_j}(s', a*, xi^-) - Z_{tau_i}(s, a, xi)      (line 8)
    L     = mean over the minibatch of sum_i (1/N') sum_j rho^kappa_{tau_i}(delta_ij) (line 9)
    Adam step on L; every C steps xi^- <- xi                             (lines 10-13)

The network (thesis Sec. 4.1, implementation note 1): Z_tau(s, .) = q_c(q_s(s) * q_q(tau)), a Hadamard
product of a state embedding and a tau embedding, then the final net q_c. `tau_embedding="mlp"` is the
thesis's q_q, an MLP on the raw tau (Tables A.3, A.12, A.18: Linear(1, E), ReLU, Linear(E, E));
`"cosine"` is the IQN paper's ReLU(Linear(cos(pi i tau), i = 0..n-1)), n = `num_cosines`.

Risk (Sec. 2.3.1): `risk` is "neutral" (beta(tau) = tau) or "<name>:<eta>" with the distortions of
Dabney et al. (2018a), Sec. 3.1: cvar (eta tau), wang (Phi(Phi^-1(tau) + eta)), cpw
(tau^eta / (tau^eta + (1 - tau)^eta)^(1/eta)) and pow (tau^(1/(1+|eta|)) for eta >= 0, else
1 - (1 - tau)^(1/(1+|eta|))). Only acting (and a*) uses beta(tau); the loss keeps the undistorted taus.
A beta with beta(tau) <= tau (cvar, wang and pow with eta < 0) weights low returns more: risk-averse.
(The thesis calls such a beta concave; as a map of tau it is convex for pow; its "concave" holds for
the dual distortion g(u) = 1 - beta(1 - u) of the decumulative distribution, Wang's convention.)

Choices where the thesis is silent or ambiguous (each is a config field or documented behaviour):
- Line 7 draws one set of N (and N') taus per minibatch, shared by all its transitions, as the line is
  written (`share_taus=True`; the tau network then runs on N rows, not n * N, several times cheaper);
  `share_taus=False` draws them per transition, as the IQN paper's implementation does.
- The thesis's `quantile_samples` (25 in every table) is used for N, N' and K alike.
- a* uses q_beta (`risk_in_target=True`), as the IQN paper's Algorithm 1 does: the critic then learns the
  return distribution of the risk-sensitive policy it acts with. False: a* from the risk-neutral q.
- `predict(deterministic=True)` (and `evaluate`) replaces the K random taus by the K midpoints
  (2k - 1) / (2K), a deterministic estimate of the same integral; training acts with sampled taus.
- Line 3 acts with the target network xi^- as written; default `act_with_target=False` (online network).
- kappa = 1 (not in the thesis tables), the Huber part divided by kappa as in the IQN paper.
- A time-limit truncation bootstraps: d is gymnasium's `terminated`, never `truncated`.
- Adam's epsilon is 0.01 / batch_size (`adam_eps=None`), the IQN paper's 0.01 / 32 at its batch of 32
  (see dsac.qrdqn for why torch's 1e-8 is not used).
- a* comes from the online network (double Q-learning, `double_q=True`, default); `double_q=False` is line 6
  as written. Why: with line 6 as written the CartPole preset's mean quantile climbed past
  1 / (1 - gamma) = 100 and the return collapsed. Last-20 means after 50k steps, seeds 0 / 1 / 2: line 6
  305.2 / 105.2 / 227.3 with epsilon 1e-8 and 419.8 / 479.1 / 60.9 with 0.01 / 256 (seed 2 fell from 482
  at 45k); double Q 407.3 / 482.3 / 414.2 (1e-8) and 424.2 / 379.1 / 500.0 (0.01 / 256).

Run: python -m dsac.iqn --env cartpole --total-steps 50000 --risk cvar:0.25
"""

from __future__ import annotations

import argparse
import ast
import copy
import csv
import dataclasses
import inspect
import json
import math
import os
import sys
import time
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


@dataclass
class IQNConfig:
    """IQN hyperparameters. Defaults: thesis Table A.3 (CartPole-v1), with C = 100."""

    learning_rate: float = 2.5e-4
    """Adam step size (SB3 `learning_rate`, thesis `lr`)."""
    adam_eps: float | None = None
    """Adam's epsilon; None: 0.01 / batch_size (the QR-DQN and IQN papers' 0.01 / 32 at batch 32;
    sb3-contrib)."""
    buffer_size: int = 10_000
    """Replay buffer capacity (SB3 `buffer_size`, thesis `buffer_size`)."""
    learning_starts: int = 257
    """Env steps before the first gradient step (thesis `learning_starts`); updates also wait for a batch."""
    batch_size: int = 256
    """Minibatch size n (SB3 `batch_size`, thesis `sampling_size`)."""
    gamma: float = 0.99
    """Discount factor (thesis `gamma`)."""
    train_freq: int = 1
    """Env steps between two rounds of gradient steps (SB3 `train_freq`)."""
    gradient_steps: int = 1
    """Gradient steps per round (SB3 `gradient_steps`)."""
    target_update_interval: int = 100
    """Env steps between hard copies xi^- <- xi (SB3 `target_update_interval`, thesis inertia `C`)."""
    exploration_initial_eps: float = 1.0
    """Epsilon at step 0 (thesis `eps_start`)."""
    exploration_final_eps: float = 0.05
    """Epsilon after the decay (thesis `eps_end`)."""
    exploration_steps: int = 5000
    """Env steps of the linear epsilon decay (thesis `eps_coolsteps`; SB3: exploration_fraction * steps)."""
    num_tau_samples: int = 25
    """N: taus tau_i of the online network per update (thesis `quantile_samples`; IQN paper N)."""
    num_tau_prime_samples: int = 25
    """N': taus tau'_j of the target network per update (thesis `quantile_samples`; IQN paper N')."""
    num_quantile_samples: int = 25
    """K: taus averaged to compute q for acting and for a* (thesis `quantile_samples`; IQN paper K)."""
    tau_embedding: str = "mlp"
    """q_q: 'mlp' (an MLP on the raw tau, the thesis) or 'cosine' (ReLU(Linear(cos(pi i tau))), IQN paper)."""
    num_cosines: int = 64
    """Number of cosines cos(pi i tau), i = 0..n-1, of the 'cosine' tau embedding (IQN paper: 64)."""
    embedding_dim: int = 128
    """Width E of the two embeddings multiplied elementwise (thesis: out_features of q_states_net)."""
    state_hidden_sizes: tuple[int, ...] = (128,)
    """Hidden ReLU layers of q_s, the state net obs -> E (thesis `q_states_net`)."""
    tau_hidden_sizes: tuple[int, ...] = (128,)
    """Hidden ReLU layers of the 'mlp' q_q, tau -> E (thesis `q_quantiles_net`)."""
    final_hidden_sizes: tuple[int, ...] = ()
    """Hidden ReLU layers of q_c, E -> |A| (thesis `q_final_net`; () is one linear layer)."""
    kappa: float = 1.0
    """Huber threshold of the quantile Huber loss; 0: plain quantile regression loss (thesis kappa)."""
    risk: str = "neutral"
    """Distortion beta for acting: neutral, cvar:eta, wang:eta, cpw:eta or pow:eta (thesis Sec. 2.3.1)."""
    risk_in_target: bool = True
    """Choose a* of the target by the distorted q_beta too (IQN paper, Algorithm 1); False: by q."""
    share_taus: bool = True
    """One set of taus per minibatch (Algorithm 2.2 line 7 as written); False: independent per transition."""
    max_grad_norm: float | None = None
    """Clip the gradient norm to this value; None disables clipping (the thesis does not clip)."""
    act_with_target: bool = False
    """Act greedily w.r.t. the target network, as Algorithm 2.2 line 3 writes; False: online network."""
    double_q: bool = True
    """a* from the online network's q_beta (double Q-learning); False: the target network's
    (Alg. 2.2 line 6)."""
    seed: int = 0
    """Seed of the network initialisation, the taus, exploration, replay sampling and the env."""
    device: str = "cpu"
    """Torch device."""


# Presets keyed by `envs` alias: thesis Tables A.3 (CartPole-v1), A.12 (cruise control), A.18 (lane keeping
# relative). Explicit overrides win over a preset.
_WIDE = dict(embedding_dim=512, state_hidden_sizes=(512,), tau_hidden_sizes=(512,), final_hidden_sizes=(512,))
PRESETS: dict[str, dict] = {
    "cartpole": dict(target_update_interval=100),
    "cruisecontrol": dict(target_update_interval=2000, exploration_steps=20_000, **_WIDE),
    "lanekeeping-relative": dict(target_update_interval=50, exploration_steps=40_000, **_WIDE),
}


# -- risk distortions beta: [0, 1] -> [0, 1] (Dabney et al., 2018a, Sec. 3.1) ------------------------


def distortion_cvar(tau: torch.Tensor, eta: float) -> torch.Tensor:
    """CVaR(eta): beta(tau) = eta tau, 0 < eta <= 1 (the mean of the lowest eta fraction of returns)."""
    return tau * eta


def distortion_wang(tau: torch.Tensor, eta: float) -> torch.Tensor:
    """Wang(eta): beta(tau) = Phi(Phi^-1(tau) + eta), Phi the standard normal CDF; eta < 0 risk-averse."""
    return torch.special.ndtr(torch.special.ndtri(tau) + eta)


def distortion_cpw(tau: torch.Tensor, eta: float) -> torch.Tensor:
    """CPW(eta): beta(tau) = tau^eta / (tau^eta + (1 - tau)^eta)^(1/eta)
    (Tversky-Kahneman; paper eta=0.71)."""
    a, b = tau.pow(eta), (1.0 - tau).pow(eta)
    return a / (a + b).pow(1.0 / eta)


def distortion_pow(tau: torch.Tensor, eta: float) -> torch.Tensor:
    """Pow(eta): tau^(1/(1+|eta|)) for eta >= 0, else 1 - (1 - tau)^(1/(1+|eta|)); eta < 0 risk-averse."""
    exponent = 1.0 / (1.0 + abs(eta))
    return tau.pow(exponent) if eta >= 0 else 1.0 - (1.0 - tau).pow(exponent)


DISTORTIONS = {"cvar": distortion_cvar, "wang": distortion_wang, "cpw": distortion_cpw, "pow": distortion_pow}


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


def distort(taus: torch.Tensor, risk: str) -> torch.Tensor:
    """beta(taus) for a `risk` spec (elementwise; 'neutral' returns taus unchanged)."""
    name, eta = parse_risk(risk)
    return taus if name == "neutral" else DISTORTIONS[name](taus, eta)


# -- networks and the loss ----------------------------------------------------------------------------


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


class ImplicitQuantileNet(nn.Module):
    """Z_tau(s, .) = q_c(q_s(s) * q_q(tau)) (thesis Sec. 4.1, note 1).

    forward: obs (B, O) and taus (T,) (shared by the batch) or (B, T) -> (B, T, A).
    """

    def __init__(self, n_obs: int, n_actions: int, cfg: IQNConfig):
        super().__init__()
        e = cfg.embedding_dim
        self.state_net = MLP(n_obs, cfg.state_hidden_sizes, e)  # q_s
        self.cosine = cfg.tau_embedding == "cosine"
        if self.cosine:
            self.tau_net = MLP(cfg.num_cosines, (), e)  # q_q: ReLU(Linear(cos(pi i tau)))
            self.register_buffer("frequencies", math.pi * torch.arange(cfg.num_cosines, dtype=torch.float32))
        else:
            self.tau_net = MLP(1, cfg.tau_hidden_sizes, e)  # q_q on the raw tau
        self.final_net = MLP(e, cfg.final_hidden_sizes, n_actions)  # q_c

    def embed_taus(self, taus: torch.Tensor) -> torch.Tensor:
        """q_q(tau): (..., ) -> (..., E)."""
        if self.cosine:
            return torch.relu(self.tau_net(torch.cos(taus.unsqueeze(-1) * self.frequencies)))
        return self.tau_net(taus.unsqueeze(-1))

    def forward(self, obs: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        state = self.state_net(obs).unsqueeze(1)  # (B, 1, E)
        tau = self.embed_taus(taus)  # (T, E) shared by the batch, or (B, T, E)
        if len(self.final_net.layers) == 1:
            # q_c is one linear layer: sum_e W_ae s_e t_e = ((s * W_a.) @ t^T)_a, the same function without
            # the (B, T, E) product tensor: (B, A, E) @ (E, T) or (B, E, T) -> (B, A, T)
            last = self.final_net.layers[0]
            return torch.matmul(state * last.weight, tau.transpose(-1, -2)).transpose(1, 2) + last.bias
        return self.final_net(state * tau)  # (B, T, E) -> (B, T, A)


# Copied from dsac.qrdqn.quantile_midpoints
def quantile_midpoints(n: int, device=None) -> torch.Tensor:
    """(n,) fractions tau_i = (2i - 1) / (2n), i = 1..n (thesis Sec. 2.2.1, the quantile midpoints)."""
    return (torch.arange(n, dtype=torch.float32, device=device) * 2.0 + 1.0) / (2.0 * n)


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


def iqn_loss(
    z: torch.Tensor,
    taus: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor,
    next_z_select: torch.Tensor,
    next_z: torch.Tensor,
    terminated: torch.Tensor,
    gamma: float,
    kappa: float = 1.0,
) -> torch.Tensor:
    """IQN loss of thesis Algorithm 2.2 lines 6-9.

    z: (B, N, A) online Z_{tau_i}(s, ., xi) at `taus`, (N,) or (B, N): the taus the loss weights with;
    actions: (B,) int64; rewards, terminated: (B,);
    next_z_select: (B, K, A) Z_{beta(tau_k)}(s', ., xi^-) (or xi, `double_q`) that choose
    a* = argmax_a mean_k;
    next_z: (B, N', A) target Z_{tau'_j}(s', ., xi^-); both treated as constants.
    Returns quantile_huber_loss(Z_{tau_i}(s, a), r + gamma (1 - d) Z_{tau'_j}(s', a*), taus, kappa).
    """
    if z.ndim != 3 or next_z.ndim != 3 or next_z_select.ndim != 3:
        raise ValueError(
            f"iqn_loss: z, next_z_select and next_z must be (batch, taus, actions), got {tuple(z.shape)}, "
            f"{tuple(next_z_select.shape)} and {tuple(next_z.shape)}"
        )
    b, n, n_actions = z.shape
    if next_z.shape[0] != b or next_z.shape[2] != n_actions or next_z_select.shape[::2] != (b, n_actions):
        raise ValueError(
            f"iqn_loss: batch and action sizes differ: z {tuple(z.shape)}, next_z_select "
            f"{tuple(next_z_select.shape)}, next_z {tuple(next_z.shape)}"
        )
    current = z.gather(2, actions.long().view(b, 1, 1).expand(b, n, 1)).squeeze(2)  # (B, N)
    with torch.no_grad():
        a_star = next_z_select.mean(dim=1).argmax(dim=1)  # (B,)
        n_prime = next_z.shape[1]
        next_theta = next_z.gather(2, a_star.view(b, 1, 1).expand(b, n_prime, 1)).squeeze(2)  # (B, N')
        target = rewards.unsqueeze(1) + (gamma * (1.0 - terminated)).unsqueeze(1) * next_theta  # (B, N')
    return quantile_huber_loss(current, target, taus, kappa)


# ----------------------------------------------------------------------------------------------------
# Helpers of the agent contract, copied verbatim from dsac.dqn (tests/test_copies.py checks them).
# ----------------------------------------------------------------------------------------------------


# Copied from dsac.dqn.field_docs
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


# Copied from dsac.dqn.make_config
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


# Copied from dsac.dqn.resolve_env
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


# Copied from dsac.dqn.check_env_kwargs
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


# Copied from dsac.dqn.rng_state
def rng_state(generator: np.random.Generator) -> str:
    """A numpy Generator's state as a JSON string (weights_only-safe)."""
    return json.dumps(generator.bit_generator.state)


# Copied from dsac.dqn.set_rng_state
def set_rng_state(generator: np.random.Generator, state: str) -> None:
    """Restore a state written by `rng_state`."""
    generator.bit_generator.state = json.loads(state)


# Copied from dsac.dqn.atomic_torch_save
def atomic_torch_save(obj, path: str | os.PathLike) -> None:
    """torch.save to a temporary file in the same folder, then rename over `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


# Copied from dsac.dqn.check_finite_parameters
def check_finite_parameters(agent_name: str, modules: dict[str, nn.Module], step: int) -> None:
    """Raise FloatingPointError naming the agent, the module and the step if any parameter is not finite."""
    for name, module in modules.items():
        for p in module.parameters():
            if not torch.isfinite(p).all():
                raise FloatingPointError(f"{agent_name}: non-finite parameters in {name} at step {step}")


# Copied from dsac.dqn.check_observation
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


# Copied from dsac.dqn.RunLogger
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


# Copied from dsac.dqn.plot_learning_curve
def plot_learning_curve(run_dir, title: str, window: int = 20) -> Path:
    """Save learning_curve.png: episode returns against env steps and their moving average."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = np.loadtxt(Path(run_dir) / "episodes.csv", delimiter=",", skiprows=1, ndmin=2)
    fig, ax = plt.subplots(figsize=(7, 4))
    if len(data):
        steps, returns = data[:, 0], data[:, 1]
        ax.plot(steps, returns, alpha=0.3, label="episode return")
        if len(returns) >= window:
            avg = np.convolve(returns, np.ones(window) / window, mode="valid")
            ax.plot(steps[window - 1 :], avg, label=f"moving average ({window} episodes)")
    ax.set_xlabel("env steps")
    ax.set_ylabel("return")
    ax.set_title(title)
    ax.legend(loc="best")
    fig.tight_layout()
    out = Path(run_dir) / "learning_curve.png"
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


# Copied from dsac.dqn.evaluate_policy
def evaluate_policy(agent, n_episodes: int, seed: int) -> np.ndarray:
    """Returns of `n_episodes` deterministic episodes on a separate env, episode i reset with seed + i."""
    if agent._eval_env is None:
        agent._eval_env = (envs.make(agent.env_name, **agent.env_kwargs) if agent.env_name
                           else copy.deepcopy(agent.env))
    env = agent._eval_env
    returns = np.zeros(n_episodes)
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        done = False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(agent.predict(obs, deterministic=True))
            returns[i] += float(reward)
            done = terminated or truncated
    return returns


# Copied from dsac.dqn.parse_bool
def parse_bool(text: str) -> bool:
    """'true'/'1'/'yes' -> True, 'false'/'0'/'no' -> False."""
    lowered = text.lower()
    if lowered in ("true", "1", "yes"):
        return True
    if lowered in ("false", "0", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean, got {text!r}")


# Copied from dsac.dqn.parse_optional_float
def parse_optional_float(text: str) -> float | None:
    """A float, or None for 'none'."""
    return None if text.lower() == "none" else float(text)


# Copied from dsac.dqn.build_parser
def build_parser(agent_cls, config_cls) -> argparse.ArgumentParser:
    """The agent's CLI: run options plus one --flag per config field, with the field's doc as help."""
    module = sys.modules[agent_cls.__module__]
    module_name = module.__spec__.name if module.__spec__ else agent_cls.__module__  # not "__main__"
    doc = (module.__doc__ or "").strip().splitlines()[0]
    parser = argparse.ArgumentParser(prog=f"python -m {module_name}", description=doc)
    run = parser.add_argument_group("run")
    run.add_argument("--env", required=True,
                     help=f"alias ({', '.join(sorted(envs.ALIASES))}) or gymnasium id")
    run.add_argument("--env-kwargs", default=None, metavar="JSON",
                     help="keyword arguments of gymnasium.make as a JSON object, e.g. "
                          "'{\"config\": {\"speed_reward_scale\": 30}}' for a driving env (stored with the "
                          "run; a resumed run keeps its own)")
    run.add_argument("--total-steps", type=int, default=50_000, help="train until this many env steps")
    run.add_argument("--run-dir", default=None, help="results folder (default runs/<env>/<agent>/seed<k>)")
    run.add_argument("--checkpoint-every", type=int, default=10_000, help="env steps between checkpoints")
    run.add_argument("--config", default=None, help="JSON file of config fields (CLI flags win)")
    run.add_argument("--fresh", action="store_true", help="start over instead of resuming the run dir")
    run.add_argument("--eval-episodes", type=int, default=10,
                     help="deterministic episodes at the end (0: no final evaluation)")
    run.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    run.add_argument("--time-limit", type=float, default=None, metavar="MINUTES",
                     help="stop at the first episode end after this many minutes, with a checkpoint there, "
                          "and exit with status 75; re-running resumes as if never stopped")
    run.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    hyper = parser.add_argument_group("hyperparameters (defaults, then the env's preset, then --config)")
    docs = field_docs(config_cls)
    for f in dataclasses.fields(config_cls):
        flag = "--" + f.name.replace("_", "-")
        kwargs: dict = dict(default=argparse.SUPPRESS, help=f"{docs.get(f.name, '')} [default: {f.default}]")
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


# Copied from dsac.dqn.cli_main
def cli_main(agent_cls, config_cls, argv=None) -> None:
    """Train from the command line; re-running on an existing run dir resumes from its checkpoint.

    With --time-limit the run stops at the first episode end after the limit: `learn`'s callback stops it
    there and `learn` writes its checkpoint, an episode-boundary one like the periodic checkpoints, so the
    resumed run is the uninterrupted one. It then exits with status 75 (EX_TEMPFAIL: try again) before the
    final evaluation.
    """
    parser = build_parser(agent_cls, config_cls)
    args = parser.parse_args(argv)
    if args.eval_episodes < 0:
        parser.error(f"--eval-episodes must be >= 0 (0: no final evaluation), got {args.eval_episodes}")
    if args.time_limit is not None and not math.isfinite(args.time_limit):
        parser.error(f"--time-limit must be a finite number of minutes, got {args.time_limit}")
    stop_time = None if args.time_limit is None else time.monotonic() + 60.0 * args.time_limit
    env_kwargs = None
    if args.env_kwargs is not None:
        try:
            env_kwargs = json.loads(args.env_kwargs)
        except json.JSONDecodeError as err:
            parser.error(f"--env-kwargs must be a JSON object, got {args.env_kwargs!r} ({err})")
        if not isinstance(env_kwargs, dict):
            parser.error(f"--env-kwargs must be a JSON object ({{...}}), got {args.env_kwargs!r}")
    field_names = [f.name for f in dataclasses.fields(config_cls)]
    overrides = {}
    if args.config:
        overrides.update(json.loads(Path(args.config).read_text()))
    overrides.update({k: getattr(args, k) for k in field_names if hasattr(args, k)})
    if args.threads:
        torch.set_num_threads(args.threads)
    name = agent_cls.__name__
    seed = overrides.get("seed", 0)
    run_dir = Path(args.run_dir or f"runs/{args.env.replace('/', '_')}/{name.lower()}/seed{seed}")
    checkpoint = run_dir / "checkpoint.pt"
    if checkpoint.exists() and not args.fresh:
        agent = agent_cls.load(checkpoint)
        if env_kwargs is not None and env_kwargs != agent.env_kwargs:  # another task: never mix the two
            parser.error(f"--env-kwargs {json.dumps(env_kwargs)} differ from the env_kwargs of the run in "
                         f"{run_dir} ({json.dumps(agent.env_kwargs)}); use --fresh to start it over")
        print(f"{name}: resuming {run_dir} from step {agent.num_timesteps} (config from the checkpoint)")
    else:
        for stale in ("checkpoint.pt", "episodes.csv", "metrics.csv", "learning_curve.png"):
            (run_dir / stale).unlink(missing_ok=True)
        agent = agent_cls(args.env, env_kwargs=env_kwargs, **overrides)
    remaining = args.total_steps - agent.num_timesteps
    if remaining > 0 and (stop_time is None or time.monotonic() < stop_time):
        def in_time(learner) -> bool:  # False (stop) at an episode end after the limit
            return learner._obs is not None or time.monotonic() < stop_time

        agent.learn(remaining, progress_bar=not args.no_progress, run_dir=run_dir,
                    checkpoint_every=args.checkpoint_every, callback=None if stop_time is None else in_time)
    if agent.num_timesteps < args.total_steps:
        again = (f"resume from {checkpoint}" if checkpoint.exists()
                 else "start it (the limit ran out before training began; nothing was written)")
        print(f"{name}: stopped at step {agent.num_timesteps} of {args.total_steps} (--time-limit "
              f"{args.time_limit:g} min); re-run the same command to {again}")
        raise SystemExit(os.EX_TEMPFAIL)  # 75: stopped, run it again
    plot_learning_curve(run_dir, f"{name} on {args.env} (seed {agent.config.seed})")
    if args.eval_episodes:
        returns = agent.evaluate(args.eval_episodes)
        result = (f"final evaluation return {returns.mean():.2f} +- {returns.std():.2f} "
                  f"over {len(returns)} episodes")
    else:
        result = "no final evaluation (--eval-episodes 0)"  # not the nan mean of zero returns
    print(f"{name} on {args.env}: {agent.num_timesteps} steps, {agent.num_episodes} episodes; {result}")
    print(f"results written to {run_dir}/ (config.json, episodes.csv, metrics.csv, checkpoint.pt, "
          "learning_curve.png)")


# ----------------------------------------------------------------------------------------------------
# The agent
# ----------------------------------------------------------------------------------------------------


class IQN:
    """IQN agent (thesis Algorithm 2.2). `IQN(env, env_kwargs=None, **overrides)`; see `IQNConfig` for the
    fields."""

    METRICS = ("step", "time", "loss", "q_mean", "epsilon", "steps_per_s", "episodes")

    def __init__(self, env, env_kwargs: dict | None = None, **overrides):
        self.env_kwargs = check_env_kwargs("IQN", env_kwargs)
        self.env, self.env_name, alias = resolve_env("IQN", env, self.env_kwargs)
        self.config = cfg = make_config("IQN", IQNConfig, PRESETS, alias, overrides)
        self._validate()
        self.device = torch.device(cfg.device)
        n_obs = int(np.prod(self.env.observation_space.shape))
        self.n_actions = n_actions = int(self.env.action_space.n)
        torch.manual_seed(cfg.seed)
        self.q_net = ImplicitQuantileNet(n_obs, n_actions, cfg).to(self.device)
        self.target_net = copy.deepcopy(self.q_net).requires_grad_(False)
        adam_eps = cfg.adam_eps if cfg.adam_eps is not None else 0.01 / cfg.batch_size
        self.optimizer = torch.optim.Adam(self.q_net.parameters(), lr=cfg.learning_rate, eps=adam_eps,
                                          fused=True)
        self.buffer = ReplayBuffer(cfg.buffer_size, self.env.observation_space.shape, n_actions=n_actions,
                                   seed=cfg.seed, device=self.device)
        self.rng = np.random.default_rng(cfg.seed)  # exploration
        self.tau_generator = torch.Generator().manual_seed(cfg.seed)  # every tau (CPU, moved to the device)
        self.num_timesteps = 0
        self.num_episodes = 0
        self.n_updates = 0
        self.episodes: list[tuple[int, float, int]] = []  # (step at end, return, length)
        self._obs = None  # None: the next step starts a new episode
        self._episode_return = 0.0
        self._episode_length = 0
        self._elapsed = 0.0  # wall seconds spent in learn(), over all sessions
        # (loss, mean q) of each update since the last metrics row; checkpointed, so a resume logs it whole
        self._pending_losses: list[float] = []
        self._pending_q_means: list[float] = []
        self._eval_env = None

    def _validate(self) -> None:
        cfg, space = self.config, self.env.action_space
        if not isinstance(space, gym.spaces.Discrete):
            raise ValueError(f"IQN: needs a Discrete action space, got {space}")
        obs_space = self.env.observation_space
        if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
            raise ValueError(f"IQN: needs a flat Box observation space, got {obs_space}")

        def widths(sizes):
            return all(isinstance(h, int) and h >= 1 for h in sizes)

        def count(v):
            return isinstance(v, int) and not isinstance(v, bool) and v >= 1

        checks = [
            (cfg.learning_rate > 0, f"learning_rate must be > 0, got {cfg.learning_rate}"),
            (cfg.adam_eps is None or cfg.adam_eps > 0, f"adam_eps must be > 0 or None, got {cfg.adam_eps}"),
            (0.0 <= cfg.gamma <= 1.0, f"gamma must be in [0, 1], got {cfg.gamma}"),
            (cfg.batch_size >= 1, f"batch_size must be >= 1, got {cfg.batch_size}"),
            (cfg.buffer_size >= cfg.batch_size,
             f"buffer_size ({cfg.buffer_size}) must be >= batch_size ({cfg.batch_size})"),
            (cfg.learning_starts >= 0, f"learning_starts must be >= 0, got {cfg.learning_starts}"),
            (cfg.train_freq >= 1, f"train_freq must be >= 1, got {cfg.train_freq}"),
            (cfg.gradient_steps >= 1, f"gradient_steps must be >= 1, got {cfg.gradient_steps}"),
            (cfg.target_update_interval >= 1,
             f"target_update_interval must be >= 1, got {cfg.target_update_interval}"),
            (0.0 <= cfg.exploration_initial_eps <= 1.0, "exploration_initial_eps must be in [0, 1]"),
            (0.0 <= cfg.exploration_final_eps <= 1.0, "exploration_final_eps must be in [0, 1]"),
            (cfg.exploration_steps >= 0, f"exploration_steps must be >= 0, got {cfg.exploration_steps}"),
            (count(cfg.num_tau_samples),
             f"num_tau_samples must be an integer >= 1, got {cfg.num_tau_samples!r}"),
            (count(cfg.num_tau_prime_samples),
             f"num_tau_prime_samples must be an integer >= 1, got {cfg.num_tau_prime_samples!r}"),
            (count(cfg.num_quantile_samples),
             f"num_quantile_samples must be an integer >= 1, got {cfg.num_quantile_samples!r}"),
            (cfg.tau_embedding in ("mlp", "cosine"),
             f"tau_embedding must be 'mlp' or 'cosine', got {cfg.tau_embedding!r}"),
            (count(cfg.num_cosines), f"num_cosines must be an integer >= 1, got {cfg.num_cosines!r}"),
            (count(cfg.embedding_dim), f"embedding_dim must be an integer >= 1, got {cfg.embedding_dim!r}"),
            *((widths(getattr(cfg, name)), f"{name} must be positive widths, got {getattr(cfg, name)}")
              for name in ("state_hidden_sizes", "tau_hidden_sizes", "final_hidden_sizes")),
            (math.isfinite(cfg.kappa) and cfg.kappa >= 0, f"kappa must be finite and >= 0, got {cfg.kappa}"),
            (cfg.max_grad_norm is None or cfg.max_grad_norm > 0,
             f"max_grad_norm must be > 0 or None, got {cfg.max_grad_norm}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"IQN: {message}")
        try:
            parse_risk(cfg.risk)
        except ValueError as err:
            raise ValueError(f"IQN: {err}") from None

    # -- taus ----------------------------------------------------------------------------------------

    def _sample_taus(self, n: int, rows: int | None = None) -> torch.Tensor:
        """tau ~ U(0, 1): (n,) shared by a minibatch, or (rows, n) if `share_taus` is off and rows given."""
        shape = (n,) if rows is None or self.config.share_taus else (rows, n)
        return torch.rand(shape, generator=self.tau_generator).to(self.device)

    def _acting_taus(self, rows: int, deterministic: bool, target: bool = False) -> torch.Tensor:
        """beta(tau_k), k = 1..K: the midpoints if deterministic, else sampled (see `risk_in_target`)."""
        k = self.config.num_quantile_samples
        taus = quantile_midpoints(k, self.device) if deterministic else self._sample_taus(k, rows)
        if target and not self.config.risk_in_target:
            return taus
        return distort(taus, self.config.risk)

    # -- acting --------------------------------------------------------------------------------------

    @property
    def epsilon(self) -> float:
        """Linear decay from exploration_initial_eps to exploration_final_eps over exploration_steps."""
        cfg = self.config
        frac = min(1.0, self.num_timesteps / cfg.exploration_steps) if cfg.exploration_steps else 1.0
        return cfg.exploration_initial_eps + frac * (cfg.exploration_final_eps - cfg.exploration_initial_eps)

    def quantile_values(self, obs, taus, net: nn.Module | None = None) -> torch.Tensor:
        """Z_tau(s, .): (B, T, A) for observations (B, obs_dim) at taus (T,) or (B, T), without gradient."""
        net = self.q_net if net is None else net
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
            taus = torch.as_tensor(taus, dtype=torch.float32, device=self.device)
            return net(x.reshape(-1, x.shape[-1]), taus)

    def q_values(self, obs, deterministic: bool = True, net: nn.Module | None = None) -> torch.Tensor:
        """q_beta(s, .) = mean_k Z_{beta(tau_k)}(s, .): (B, A), the risk-distorted q that acting maximises."""
        rows = 1 if np.ndim(obs) == 1 else len(obs)
        return self.quantile_values(obs, self._acting_taus(rows, deterministic), net).mean(dim=1)

    def _greedy(self, obs: np.ndarray, net: nn.Module, deterministic: bool) -> np.ndarray:
        return self.q_values(obs, deterministic, net).argmax(dim=1).cpu().numpy()  # never a per-tau argmax

    def predict(self, obs, deterministic: bool = True):
        """Greedy action (int) w.r.t. q_beta for one observation, or an int64 array for a batch (B, obs_dim).

        deterministic=True averages Z over the K tau midpoints; False samples the K taus and acts
        epsilon-greedily with the current epsilon, as during training.
        """
        arr, batched = check_observation("IQN", obs, self.env.observation_space)
        actions = self._greedy(arr, self.q_net, deterministic)
        if not deterministic:
            explore = self.rng.random(len(actions)) < self.epsilon
            actions = np.where(explore, self.rng.integers(self.n_actions, size=len(actions)), actions)
        return actions if batched else int(actions[0])

    def _act(self, obs: np.ndarray) -> int:
        """Algorithm 2.2 line 3: epsilon-greedy w.r.t. q_beta of the online (optionally: target) network."""
        if self.rng.random() < self.epsilon:
            return int(self.rng.integers(self.n_actions))
        net = self.target_net if self.config.act_with_target else self.q_net
        return int(self._greedy(obs, net, deterministic=False)[0])

    # -- learning ------------------------------------------------------------------------------------

    def _train_step(self) -> tuple[float, float]:
        """One gradient step on a replay minibatch (Algorithm 2.2 lines 5-10). Returns (loss, mean Z)."""
        cfg = self.config
        batch = self.buffer.sample(cfg.batch_size)
        b, k = cfg.batch_size, cfg.num_quantile_samples
        taus = self._sample_taus(cfg.num_tau_samples, b)  # tau_i: (N,) or (B, N)
        tau_prime = self._sample_taus(cfg.num_tau_prime_samples, b)  # tau'_j: (N',) or (B, N')
        select = self._acting_taus(b, deterministic=False, target=True)  # beta(tau_k): (K,) or (B, K)
        with torch.no_grad():
            if cfg.double_q:  # a* from the online network's (B, K, A); the target runs on the N' taus only
                chooser = self.q_net(batch.next_obs, select)
                next_z = self.target_net(batch.next_obs, tau_prime)  # (B, N', A)
            else:  # one target pass, (B, K + N', A): K taus for a*, then the N' target taus
                next_all = self.target_net(batch.next_obs, torch.cat([select, tau_prime], dim=-1))
                chooser, next_z = next_all[:, :k], next_all[:, k:]
        z = self.q_net(batch.obs, taus)  # (B, N, A), at the same taus the loss weights with
        loss = iqn_loss(z, taus, batch.actions, batch.rewards, chooser, next_z,
                        batch.terminated, cfg.gamma, cfg.kappa)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(self.q_net.parameters(), cfg.max_grad_norm)
        self.optimizer.step()
        self.n_updates += 1
        loss_value = loss.item()
        if not math.isfinite(loss_value):
            raise FloatingPointError(f"IQN: non-finite loss {loss_value} at step {self.num_timesteps}")
        return loss_value, z.detach().mean().item()

    def _reset_env(self) -> np.ndarray:
        # The first episode is seeded; later resets continue the env's own generator (saved in checkpoints).
        seed = self.config.seed if self.num_episodes == 0 else None
        obs, _ = self.env.reset(seed=seed)
        self._episode_return, self._episode_length = 0.0, 0
        return np.asarray(obs, dtype=np.float32)

    def learn(self, total_steps: int, progress_bar: bool = False, callback=None, run_dir=None,
              checkpoint_every: int = 10_000, log_interval: int = 1000):
        """Train for `total_steps` more env steps; returns self.

        callback(agent) is called after every env step; returning False stops training.
        With `run_dir`, writes config.json, episodes.csv, metrics.csv and checkpoint.pt there: a checkpoint
        at the first episode boundary after every `checkpoint_every` steps, and one at the end.
        """
        if total_steps < 0:
            raise ValueError(f"IQN.learn: total_steps must be >= 0, got {total_steps}")
        from tqdm.auto import tqdm

        cfg = self.config
        run_config = asdict(cfg) | {"agent": "IQN", "env": self.env_name, "env_kwargs": self.env_kwargs}
        logger = RunLogger(run_dir, run_config, self.METRICS, self.num_timesteps) if run_dir else None
        end = self.num_timesteps + total_steps
        next_checkpoint = (self.num_timesteps // checkpoint_every + 1) * checkpoint_every
        bar = tqdm(total=total_steps, disable=not progress_bar, unit="step", dynamic_ncols=True)
        recent = deque((r for _, r, _ in self.episodes[-20:]), maxlen=20)
        losses, q_means = self._pending_losses, self._pending_q_means  # since the last metrics row
        start, last_log_time, last_log_step = time.perf_counter(), time.perf_counter(), self.num_timesteps
        try:
            while self.num_timesteps < end:
                if self._obs is None:
                    self._obs = self._reset_env()
                action = self._act(self._obs)
                next_obs, reward, terminated, truncated, _ = self.env.step(action)
                self.num_timesteps += 1
                try:
                    self.buffer.add(self._obs, action, reward, next_obs, terminated)
                except ValueError as err:
                    raise ValueError(f"IQN: at step {self.num_timesteps}: {err}") from None
                self._episode_return += float(reward)
                self._episode_length += 1
                self._obs = np.asarray(next_obs, dtype=np.float32)
                t = self.num_timesteps
                ready = t >= cfg.learning_starts and len(self.buffer) >= cfg.batch_size  # needs a batch
                if ready and t % cfg.train_freq == 0:
                    for _ in range(cfg.gradient_steps):
                        loss, q_mean = self._train_step()
                        losses.append(loss)
                        q_means.append(q_mean)
                if t % cfg.target_update_interval == 0:  # Algorithm 2.2 lines 12-13
                    self.target_net.load_state_dict(self.q_net.state_dict())
                if terminated or truncated:
                    self.num_episodes += 1
                    self.episodes.append((t, self._episode_return, self._episode_length))
                    recent.append(self._episode_return)
                    self._obs = None
                    if logger:
                        wall = self._elapsed + time.perf_counter() - start
                        logger.episode(t, self._episode_return, self._episode_length, wall)
                if t % log_interval == 0:
                    now = time.perf_counter()
                    sps = (t - last_log_step) / max(now - last_log_time, 1e-9)
                    last_log_time, last_log_step = now, t
                    if logger:
                        logger.metrics([t, self._elapsed + now - start,
                                        float(np.mean(losses)) if losses else "",
                                        float(np.mean(q_means)) if q_means else "", self.epsilon, sps,
                                        self.num_episodes])
                    losses.clear()
                    q_means.clear()
                    bar.set_postfix(ret=f"{np.mean(recent):.1f}" if recent else "-", sps=f"{sps:.0f}",
                                    refresh=False)
                # at an episode end (the env's state is not saved), after the metrics row: a checkpoint at a
                # row's step must not hold the statistics logged in it
                if logger and self._obs is None and t >= next_checkpoint:
                    self._elapsed += time.perf_counter() - start
                    start = time.perf_counter()
                    self.save(Path(run_dir) / "checkpoint.pt")
                    next_checkpoint = (t // checkpoint_every + 1) * checkpoint_every
                if t % 100 == 0:
                    bar.update(100)
                if callback is not None and callback(self) is False:
                    break
        finally:
            self._elapsed += time.perf_counter() - start
            bar.close()
            if logger:
                logger.close()
        if run_dir:
            self.save(Path(run_dir) / "checkpoint.pt")
        return self

    def evaluate(self, n_episodes: int = 10, seed: int | None = None) -> np.ndarray:
        """Returns of deterministic episodes on a separate env (default seeds: 10**6 + config seed + i)."""
        return evaluate_policy(self, n_episodes, 10**6 + self.config.seed if seed is None else seed)

    # -- persistence ---------------------------------------------------------------------------------

    def state_dict(self) -> dict:
        """Everything `save` writes: config, networks, optimizer, counters, RNG states, replay buffer."""
        return {
            "agent": "IQN",
            "format": 1,
            "env_name": self.env_name,
            "env_kwargs": json.dumps(self.env_kwargs),
            "config": asdict(self.config),
            "q_net": self.q_net.state_dict(),
            "target_net": self.target_net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "counters": {
                "num_timesteps": self.num_timesteps,
                "num_episodes": self.num_episodes,
                "n_updates": self.n_updates,
                "elapsed": self._elapsed,
                "in_episode": self._obs is not None,
            },
            "episodes": torch.tensor(self.episodes, dtype=torch.float64).reshape(-1, 3),
            "pending_metrics": {"losses": list(self._pending_losses), "q_means": list(self._pending_q_means)},
            "rng": {
                "agent": rng_state(self.rng),
                "env": rng_state(self.env.unwrapped.np_random),
                "torch": torch.get_rng_state(),
                "taus": self.tau_generator.get_state(),
            },
            "buffer": self.buffer.state_dict(),
        }

    def save(self, path) -> None:
        """Write `state_dict()` atomically; refuses to overwrite a good checkpoint with non-finite weights."""
        check_finite_parameters("IQN", {"q_net": self.q_net}, self.num_timesteps)
        atomic_torch_save(self.state_dict(), path)

    @classmethod
    def load(cls, path, env=None, load_buffer: bool = True, env_kwargs: dict | None = None) -> "IQN":
        """Restore a saved agent. `env` (alias, id or Env) defaults to the one it was trained on; `env_kwargs`
        default to the checkpoint's where `env` does, else to none (`env_kwargs={}`: the env's defaults).

        A checkpoint taken at an episode boundary (the periodic ones are) continues bit-identically; one
        taken mid-episode cannot restore the env's internal state, so the next step starts a new episode.
        """
        state = torch.load(path, weights_only=True)
        if state.get("agent") != "IQN":
            raise ValueError(f"IQN.load: {path} holds a {state.get('agent')!r} checkpoint, not IQN")
        if env is None:
            env = state["env_name"]
            if env_kwargs is None:  # absent in checkpoints from before env_kwargs: none
                env_kwargs = json.loads(state.get("env_kwargs", "{}"))
            if env is None:
                raise ValueError("IQN.load: the checkpoint's env cannot be rebuilt by name; pass env=")
        agent = cls(env, env_kwargs=env_kwargs, **state["config"])
        agent.q_net.load_state_dict(state["q_net"])
        agent.target_net.load_state_dict(state["target_net"])
        agent.optimizer.load_state_dict(state["optimizer"])
        counters = state["counters"]
        agent.num_timesteps = int(counters["num_timesteps"])
        agent.num_episodes = int(counters["num_episodes"])
        agent.n_updates = int(counters["n_updates"])
        agent._elapsed = float(counters["elapsed"])
        agent.episodes = [(int(s), float(r), int(n)) for s, r, n in state["episodes"].tolist()]
        pending = state.get("pending_metrics", {})  # absent in checkpoints from before it was saved
        agent._pending_losses = [float(v) for v in pending.get("losses", [])]
        agent._pending_q_means = [float(v) for v in pending.get("q_means", [])]
        set_rng_state(agent.rng, state["rng"]["agent"])
        set_rng_state(agent.env.unwrapped.np_random, state["rng"]["env"])
        torch.set_rng_state(state["rng"]["torch"])
        agent.tau_generator.set_state(state["rng"]["taus"])
        if load_buffer:
            agent.buffer.load_state_dict(state["buffer"])
        return agent


def main(argv=None) -> None:
    cli_main(IQN, IQNConfig, argv)


if __name__ == "__main__":
    main()
