"""IQNSAC: implicit quantile network soft actor-critic for Box (IQNSAC) and Discrete (DiscreteIQNSAC) actions.

Thesis Sec. 3.6, Algorithm 3.4, in the "v from q" form the thesis used for its results (Sec. 4.1,
implementation note 3). The critic is an implicit quantile network (note 1, a Hadamard product):

    q(s, a, tau) = q_c(q_s(s, a) * q_q(tau))      continuous: q_s takes state and action, q_c has 1 output
                                                  (Table A.23); discrete: q_s takes the state, q_c has |A|
                                                  outputs (Tables A.6, A.15, A.20)

Every env step t, after `learning_starts`:

    a_t ~ pi(s_t, phi)                                                           (line 4)
    tau_i, tau'_j ~ U(0, 1), i = 1..N, j = 1..N' (per minibatch, `tau_sampling`)  (line 8)
    L_alpha = -alpha (log pi(a' | s) + H), a' ~ pi(s) reparametrised             (lines 7, 12)
    target atoms T_j = r + gamma (1 - d) (q^-(s', a'', tau'_j) - alpha log pi(a'' | s')),
                 a'' ~ pi(s', phi^-)                                             (line 9, "v from q")
    L_q  = sum_i (1/N') sum_j rho^kappa_{tau_i}(T_j - q(s, a, tau_i))            (line 9)
    L_pi = alpha log pi(a' | s) - (1/K) sum_k q(s, a', beta(tau-hat_k))          (line 11)
    one Adam step each (means over the minibatch); every C steps Polyak updates of theta^- (tau) and
    phi^- (tau_pi)                                                               (lines 13-20, notes 2-3)

Discrete actions follow Sec. 3.6's last paragraph exactly as dsac.qrsac does: L_pi = pi . (alpha log pi
- q_beta), L_alpha on the exact entropy, and the target is the mixture over a'' ~ pi(. | s') of the
next-state soft-value distributions, regressed onto exactly by weighting the atoms of every a'' with
pi(a'' | s') (`discrete_target="mixture"`, default) or by one sampled a'' (`"sample"`, the thesis).

Risk-sensitive policies (thesis Sec. 2.3.1 carried over to the actor): `risk` distorts the fractions the
actor evaluates the critic at, beta(tau): the actor then improves against q_beta(s, a) = E_tau[q(s, a,
beta(tau))] (e.g. `cvar:0.25`, the mean of the worst quarter of the soft return). The critic loss keeps
undistorted taus, so the critic still learns the whole distribution. Distortions (IQN paper):
neutral: tau; cvar:eta: eta tau; wang:eta: Phi(Phi^-1(tau) + eta) (eta < 0 averse);
cpw:eta (eta >= 0.28): tau^eta / (tau^eta + (1 - tau)^eta)^(1/eta); pow:eta: tau^(1/(1+|eta|)) for eta >= 0,
1 - (1 - tau)^(1/(1+|eta|)) for eta < 0 (eta < 0 averse).

Several critics: `critic_rule` single / min_mean / truncate:k exactly as dsac.qrsac (the atoms of the
K critics are evaluated at the same tau'). The thesis presets use `single` (the tables list one critic);
`pendulum` uses `truncate:2` with 2 critics (TQC's remedy against the single critic's overestimation).

Choices where the thesis is silent or ambiguous (each a config field or documented here, and tested):
- Actor fractions: Algorithm 3.4 line 11 evaluates the actor at the midpoints tau-hat_k, not at sampled
  taus; `actor_taus="midpoints"` (default) uses K = `num_quantile_samples` midpoints (a deterministic
  quadrature of E_tau), `"sampled"` K fresh taus ~ U(0, 1) per transition (IQN's acting rule).
- Fractions: Algorithm 3.4 line 8 samples tau_1..N and tau'_1..N' once per minibatch and shares them by
  all transitions (`tau_sampling="batch"`, default; q_q then runs on N + N' + K rows, not B times that);
  the IQN paper draws them per transition (`"transition"`). The per-step formulas above hold for both.
- q_q on the raw tau: Linear(1, E) - ReLU - Linear(E, E), the thesis tables (`tau_embedding="mlp"`);
  `"cosine"`: the IQN paper's ReLU(Linear(cos(pi i tau), i = 0..63)). q_s ends in a linear layer of width
  `embedding_dim` (the tables end q_s and q_q in Linear layers); `state_hidden_sizes` are the hidden
  widths before it (may be empty: Table A.23's q_s is one Linear), `final_hidden_sizes` those of q_c.
- The remaining choices (tau_pi copy, kappa = 1, the critics' Adam epsilon, loss sums, log pi of the env
  action, warm-up, order of the updates, no critic weight gradients in the actor step, batched critics,
  `terminated` only) are those of dsac.qrsac.
- `precision="bf16"` runs the network passes of the updates under bf16 autocast with fp32 master
  weights and fp32 losses (quantile losses, sorting, log-probabilities); fp32 is the default. Learning in
  bf16 is not verified: the same autocast tried in dsac.iqn (not kept) ended CartPole seed 0 at a last-20
  mean of 157 after 50k steps (78 with the output layer in fp32; seed 1: 106), against 424 and 379 in fp32.

All randomness of training (warm-up actions, policy noise, taus, sampled a'', replay sampling) comes from
the agent's own generators, which `state_dict` saves, so a saved agent continues bit-identically.

Run: python -m dsac.iqnsac --env lanekeeping --total-steps 100000   (the class follows the action space)
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import copy
import csv
import dataclasses
import inspect
import json
import math
import os
import sys
import time
import warnings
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
class IQNSACConfig:
    """IQNSAC hyperparameters (Box actions). Defaults: thesis Table A.23 (continuous lane keeping)."""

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
    """Polyak coefficient of the slow policy copy that samples a'' for the target (thesis `tau_pi`);
    1 = none."""
    alpha: float = 1.0
    """Initial (or, with learn_alpha=False, fixed) entropy temperature (thesis `alpha`)."""
    learn_alpha: bool = True
    """Tune alpha towards the target entropy (Sec. 3.4, thesis `learn_alpha`)."""
    alpha_lr: float = 1.5e-4
    """Adam step size of log alpha (thesis `lr_alpha`)."""
    target_entropy: float | None = -1.0
    """Target entropy in nats of env actions (thesis `H`); None: -dim(A)."""
    actor_hidden_sizes: tuple[int, ...] = (256, 256)
    """Widths of the hidden ReLU layers of the policy net (not listed in Table A.23)."""
    num_tau_samples: int = 25
    """Number N of sampled fractions tau of the online critic per transition (thesis `quantile_samples`)."""
    num_tau_prime_samples: int = 25
    """Number N' of sampled fractions tau' of the target atoms per transition (thesis `quantile_samples`)."""
    num_quantile_samples: int = 25
    """Number K of fractions at which the actor evaluates the critic (midpoints or samples, `actor_taus`)."""
    tau_embedding: str = "mlp"
    """q_q on tau: 'mlp' (Linear(1, E)-ReLU-Linear(E, E), the thesis) or 'cosine' (64 cosines, IQN paper)."""
    embedding_dim: int = 256
    """Width E of q_s's output, q_q's output and q_c's input (the Hadamard product)."""
    state_hidden_sizes: tuple[int, ...] = ()
    """Hidden ReLU widths of q_s before its Linear(., E) output; may be empty (thesis `q_states_net`)."""
    final_hidden_sizes: tuple[int, ...] = (256,)
    """Hidden ReLU widths of q_c between the product and the output; may be empty (thesis `q_final_net`)."""
    kappa: float = 1.0
    """Huber threshold of the quantile Huber loss; 0: plain quantile regression loss."""
    n_critics: int = 1
    """Number of implicit quantile critics (1 for critic_rule='single')."""
    critic_rule: str = "single"
    """How several critics combine: 'single', 'min_mean' or 'truncate:k' (drop the top k atoms per critic)."""
    risk: str = "neutral"
    """Distortion of the actor's fractions: 'neutral', 'cvar:eta', 'wang:eta', 'cpw:eta' or 'pow:eta'."""
    actor_taus: str = "midpoints"
    """Fractions of the actor loss: 'midpoints' (Algorithm 3.4 line 11) or 'sampled' (K taus ~ U(0, 1))."""
    tau_sampling: str = "batch"
    """'batch': one set of taus, tau' per minibatch (Algorithm 3.4 line 8);
    'transition': one per transition."""
    max_grad_norm: float | None = None
    """Clip each network's gradient norm to this value; None disables clipping (the thesis does not clip)."""
    precision: str = "fp32"
    """Arithmetic of the updates: 'fp32' or 'bf16' (autocast, fp32 master weights and losses)."""
    seed: int = 0
    """Seed of the network initialisation, the policy noise, the taus, replay sampling and the env."""
    device: str = "cpu"
    """Torch device."""


@dataclass
class DiscreteIQNSACConfig:
    """Discrete IQNSAC hyperparameters. Defaults: thesis Table A.6 (CartPole-v1) and C = 10 (see presets)."""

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
    num_tau_samples: int = 25
    """Number N of sampled fractions tau of the online critic per transition (thesis `quantile_samples`)."""
    num_tau_prime_samples: int = 25
    """Number N' of sampled fractions tau' of the target atoms per transition (thesis `quantile_samples`)."""
    num_quantile_samples: int = 25
    """Number K of fractions at which the actor evaluates the critic (midpoints or samples, `actor_taus`)."""
    tau_embedding: str = "mlp"
    """q_q on tau: 'mlp' (Linear(1, E)-ReLU-Linear(E, E), the thesis) or 'cosine' (64 cosines, IQN paper)."""
    embedding_dim: int = 128
    """Width E of q_s's output, q_q's output and q_c's input (the Hadamard product)."""
    state_hidden_sizes: tuple[int, ...] = (128,)
    """Hidden ReLU widths of q_s before its Linear(., E) output; may be empty (thesis `q_states_net`)."""
    final_hidden_sizes: tuple[int, ...] = ()
    """Hidden ReLU widths of q_c between the product and the |A| outputs; may be empty
    (thesis `q_final_net`)."""
    kappa: float = 1.0
    """Huber threshold of the quantile Huber loss; 0: plain quantile regression loss."""
    n_critics: int = 1
    """Number of implicit quantile critics (1 for critic_rule='single')."""
    critic_rule: str = "single"
    """How several critics combine: 'single', 'min_mean' or 'truncate:k' (drop the top k atoms per critic)."""
    discrete_target: str = "mixture"
    """'mixture': weight the target atoms of every a'' by pi(a'' | s'); 'sample': one a'' ~ pi
    (the thesis)."""
    risk: str = "neutral"
    """Distortion of the actor's fractions: 'neutral', 'cvar:eta', 'wang:eta', 'cpw:eta' or 'pow:eta'."""
    actor_taus: str = "midpoints"
    """Fractions of the actor loss: 'midpoints' (Algorithm 3.4 line 11) or 'sampled' (K taus ~ U(0, 1))."""
    tau_sampling: str = "batch"
    """'batch': one set of taus, tau' per minibatch (Algorithm 3.4 line 8);
    'transition': one per transition."""
    max_grad_norm: float | None = None
    """Clip each network's gradient norm to this value; None disables clipping (the thesis does not clip)."""
    precision: str = "fp32"
    """Arithmetic of the updates: 'fp32' or 'bf16' (autocast, fp32 master weights and losses)."""
    seed: int = 0
    """Seed of the network initialisation, the policy noise, the taus, replay sampling and the env."""
    device: str = "cpu"
    """Torch device."""


# Presets keyed by `envs` alias. Explicit overrides win over a preset. All thesis presets use
# critic_rule='single' (one critic, as the thesis's tables); `pendulum` uses TQC's truncation.
# IQNSAC: thesis Tables A.23 (lane keeping, continuous) and A.26 (combined); for Pendulum-v1 SB3's usual
# SAC settings (lr 1e-3, 256-wide nets) with 2 critics, truncate:2 and 8 fractions (CPU budget).
PRESETS: dict[str, dict] = {
    "lanekeeping": dict(target_update_interval=1, target_entropy=-1.0, num_tau_samples=25,
                        num_tau_prime_samples=25, num_quantile_samples=25, embedding_dim=256,
                        state_hidden_sizes=(), final_hidden_sizes=(256,), critic_rule="single", n_critics=1),
    "combined": dict(target_update_interval=5, target_entropy=-1.0, buffer_size=100_000, num_tau_samples=25,
                     num_tau_prime_samples=25, num_quantile_samples=25, embedding_dim=512,
                     state_hidden_sizes=(512, 512), final_hidden_sizes=(512,), critic_rule="single",
                     n_critics=1),
    "pendulum": dict(
        learning_rate=1e-3, alpha_lr=1e-3, buffer_size=1_000_000, learning_starts=100, batch_size=256,
        target_update_interval=1, tau=0.005, tau_pi=1.0, alpha=1.0, target_entropy=-1.0 + math.log(2.0),
        actor_hidden_sizes=(256, 256), num_tau_samples=8, num_tau_prime_samples=8, num_quantile_samples=8,
        embedding_dim=128, state_hidden_sizes=(256,), final_hidden_sizes=(128,), n_critics=2,
        critic_rule="truncate:2",
    ),
}

# DiscreteIQNSAC: thesis Tables A.6 (CartPole-v1), A.9 (cruise control) and A.15 (lane keeping relative).
# CartPole's C is not in Table A.6 (Fig. 4.4 sweeps it): 10. At C = 20 the thesis sees Discrete IQNSAC "drop
# it again after the initial high", and ours reached a last-20 mean of 400 within 50k steps on 2 of seeds
# 0-2 (mixture target: seed 2 stayed near 200-280; "sample": seed 1 failed), against all three at C = 10.
DISCRETE_PRESETS: dict[str, dict] = {
    "cartpole": dict(target_update_interval=10, target_entropy=0.4, alpha=0.12, learning_rate=2.5e-4,
                     alpha_lr=1e-4, tau=0.05, tau_pi=0.005, actor_hidden_sizes=(256, 256), num_tau_samples=25,
                     num_tau_prime_samples=25, num_quantile_samples=25, embedding_dim=128,
                     state_hidden_sizes=(128,), final_hidden_sizes=()),
    "cruisecontrol": dict(target_update_interval=4, target_entropy=0.5, alpha=1.0, learning_rate=1.5e-4,
                          alpha_lr=1e-4, tau=0.005, tau_pi=0.005, actor_hidden_sizes=(128, 128),
                          num_tau_samples=10, num_tau_prime_samples=10, num_quantile_samples=10,
                          embedding_dim=512, state_hidden_sizes=(512,), final_hidden_sizes=(512,)),
    "lanekeeping-relative": dict(target_update_interval=4, target_entropy=0.5, alpha=1.0,
                                 learning_rate=1.5e-4, alpha_lr=1e-4, tau=0.005, tau_pi=0.005,
                                 actor_hidden_sizes=(128, 128), num_tau_samples=10, num_tau_prime_samples=10,
                                 num_quantile_samples=10, embedding_dim=512, state_hidden_sizes=(512, 512),
                                 final_hidden_sizes=(512, 512)),
}

# Thesis Table A.20, "lower capacity" Discrete IQNSAC on lane keeping relative: not tied to an alias,
# apply it as overrides: DiscreteIQNSAC("lanekeeping-relative", **LOWER_CAPACITY).
LOWER_CAPACITY: dict = dict(DISCRETE_PRESETS["lanekeeping-relative"], state_hidden_sizes=(512,),
                            final_hidden_sizes=(512,), max_grad_norm=1.0)

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # clamp of the policy's log standard deviation (as SB3)
N_COSINES = 64  # cosine features of tau_embedding='cosine' (IQN paper)


# ----------------------------------------------------------------------------------------------------
# Networks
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


# Copied from dsac.sac.narrow_rhs
def narrow_rhs(b: torch.Tensor) -> torch.Tensor:
    """`b` as a column-major copy when it is narrow (< 16 columns) and row-major, else unchanged.

    On CPU, torch.bmm with a narrow row-major right operand takes a slow path (about 8x slower for a
    (2, 256, 256) @ (2, 256, 1) product); the same product with a column-major operand is fast.
    """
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
    @torch.amp.custom_fwd(device_type="cpu")
    def forward(ctx, x, weight, bias):
        ctx.save_for_backward(x, weight)
        return torch.baddbmm(bias, x, narrow_rhs(weight))

    @staticmethod
    @torch.amp.custom_bwd(device_type="cpu")
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:  # (n, B, in); an outer product when out = 1, also slow as a bmm
            w_t = weight.transpose(1, 2)
            grad_x = grad * w_t if w_t.shape[1] == 1 else torch.bmm(grad, narrow_rhs(w_t))
        if ctx.needs_input_grad[1]:
            grad_w = torch.bmm(x.transpose(1, 2), narrow_rhs(grad))  # (n, in, out)
        if ctx.needs_input_grad[2]:
            grad_b = grad.sum(dim=1, keepdim=True)  # (n, 1, out)
        return grad_x, grad_w, grad_b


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


class EnsembleIQN(nn.Module):
    """`n` implicit quantile critics in one batched pass: q(x, tau) = q_c(q_s(x) * q_q(tau)) (note 1).

    x: (B, in) (state, or state and action); taus: (B, T) fractions per row, or (1, T) shared by all rows
    (q_q then runs on T rows only). forward returns (n, B, T, out).
    q_s: in -> state_hidden_sizes -> E (linear output); q_q: 'mlp' 1 -> E -> E (linear output) or 'cosine'
    ReLU(Linear(cos(pi i tau), i < 64)); q_c: E -> final_hidden_sizes -> out. `params` replaces the module's
    own tensors (e.g. detached ones), in the order of `parameters()`.
    """

    def __init__(self, n: int, in_dim: int, state_hidden_sizes: tuple[int, ...], embedding_dim: int,
                 final_hidden_sizes: tuple[int, ...], out_dim: int, tau_embedding: str = "mlp"):
        super().__init__()
        self.n, self.embedding_dim, self.tau_embedding = n, embedding_dim, tau_embedding
        self.state_net = EnsembleMLP(n, in_dim, tuple(state_hidden_sizes), embedding_dim)
        if tau_embedding == "cosine":
            self.tau_net = EnsembleMLP(n, N_COSINES, (), embedding_dim)
            self.register_buffer("frequencies", math.pi * torch.arange(N_COSINES, dtype=torch.float32))
        else:
            self.tau_net = EnsembleMLP(n, 1, (embedding_dim,), embedding_dim)
        self.final_net = EnsembleMLP(n, embedding_dim, tuple(final_hidden_sizes), out_dim)

    def forward(self, x: torch.Tensor, taus: torch.Tensor, params=None) -> torch.Tensor:
        b, (bt, t) = x.shape[0], taus.shape
        p = list(self.parameters()) if params is None else list(params)
        n_s, n_t = len(self.state_net.params), len(self.tau_net.params)
        h_s = self.state_net(x, p[:n_s])  # (n, B, E)
        if self.tau_embedding == "cosine":
            features = torch.cos(taus.reshape(bt * t, 1) * self.frequencies)  # (Bt T, 64), Bt = B or 1
            h_t = torch.relu(self.tau_net(features, p[n_s:n_s + n_t]))  # (n, Bt T, E)
        else:
            h_t = self.tau_net(taus.reshape(bt * t, 1), p[n_s:n_s + n_t])  # (n, Bt T, E)
        if len(p) - n_s - n_t == 2:
            # q_c is one linear layer: sum_e W_eo s_be t_te = ((s_b * W_.o) . t_t), the same function without
            # the (n, B, T, E) product tensor (A times smaller for |A| outputs: the CartPole presets).
            weight, bias = p[-2], p[-1]  # (n, E, out), (n, 1, out)
            scaled = (h_s.unsqueeze(2) * weight.transpose(1, 2).unsqueeze(1))  # (n, B, out, E)
            if bt == 1:  # (n, B out, E) @ (n, E, T) -> (n, B, out, T)
                out = torch.bmm(scaled.reshape(self.n, -1, self.embedding_dim), h_t.transpose(1, 2))
            else:  # (n B, out, E) @ (n B, E, T) -> (n B, out, T)
                out = torch.bmm(scaled.reshape(self.n * b, -1, self.embedding_dim),
                                h_t.view(self.n * b, t, self.embedding_dim).transpose(1, 2))
            return out.view(self.n, b, -1, t).transpose(2, 3) + bias.unsqueeze(1)  # (n, B, T, out)
        # (n, B, T, E), the Hadamard product
        h = h_s.unsqueeze(2) * h_t.view(self.n, bt, t, self.embedding_dim)
        out = self.final_net(h.reshape(self.n, b * t, self.embedding_dim), p[n_s + n_t:])  # (n, B T, out)
        return out.view(self.n, b, t, -1)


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
    """The context manager of the update passes: bf16 autocast for precision='bf16', else a no-op.

    Warns on an x86 CPU without AVX512, where torch's bf16 matmuls are slow: on an AVX2 EPYC, one
    thread, a 256 x 256 matmul took 39.5 ms in bf16 against 0.8 in fp32, and SAC on Pendulum ran at
    4.7 steps/s against 79.3.
    """
    if precision != "bf16":
        return contextlib.nullcontext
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


# Copied from dsac.sac.temperature_loss
def temperature_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """L_alpha of Algorithm 3.1 line 11 (Sec. 3.4): mean_i -alpha (log pi(a'_i | s_i) + H),
    alpha = exp(log_alpha).

    log_prob: (B,), treated as a constant. d L / d alpha = (entropy estimate) - H: descending it raises
    alpha when the policy's entropy is below the target and lowers it when above.
    """
    return -(log_alpha.exp() * (log_prob.detach() + target_entropy)).mean()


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
    return total / (b * target.shape[1])


# ----------------------------------------------------------------------------------------------------
# Risk distortions of the actor's fractions (thesis Sec. 2.3.1, IQN paper Sec. 3.1)
# ----------------------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------------------
# Losses (pure functions; K critics, batch B, N online fractions, M target atoms, A discrete actions)
# ----------------------------------------------------------------------------------------------------


# Copied from dsac.qrsac.parse_critic_rule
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


# Copied from dsac.qrsac.combine_target_atoms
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


# Copied from dsac.qrsac.critic_mean
def critic_mean(q_mean: torch.Tensor, rule: str) -> torch.Tensor:
    """The q value the actor maximises, from the K critics' means over taus q_mean (K, *batch).

    single: the critic; min_mean: the minimum over critics; truncate: the mean over critics (TQC).
    """
    if rule == "min_mean":
        return q_mean.min(dim=0).values
    return q_mean.mean(dim=0)


# Copied from dsac.qrsac.quantile_soft_target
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


# Copied from dsac.qrsac.quantile_critic_loss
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


# Copied from dsac.qrsac._WeightedQuantileHuber
class _WeightedQuantileHuber(torch.autograd.Function):
    """sum_bij w_bj rho^kappa_{tau_i}(target_bj - current_bi) with an analytic backward, as `_QuantileHuber`.

    d/d current_bi = -sum_j w_bj |tau_i - 1{delta < 0}| g,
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


# Copied from dsac.qrsac.weighted_quantile_huber_loss
def weighted_quantile_huber_loss(current: torch.Tensor, target: torch.Tensor, weights: torch.Tensor,
                                 taus: torch.Tensor, kappa: float = 1.0) -> torch.Tensor:
    """Quantile Huber loss against weighted target atoms:
    mean_b sum_i sum_j w_bj rho^kappa_{tau_i}(delta_bij).

    current: (B, N) at fractions taus (N,) or (B, N); target, weights: (B, M), constants, each row of
    weights summing to 1 (weights 1/M give `quantile_huber_loss`). delta_bij = target_bj - current_bi.
    """
    b, n = current.shape
    if target.shape != weights.shape or target.shape[0] != b:
        raise ValueError(f"weighted_quantile_huber_loss: target {tuple(target.shape)} and weights "
                         f"{tuple(weights.shape)} must both be (batch={b}, M)")
    if not kappa >= 0:
        raise ValueError(f"weighted_quantile_huber_loss: kappa must be >= 0, got {kappa}")
    total = _WeightedQuantileHuber.apply(current, target.detach(), weights.detach(),
                                         taus.detach().reshape(-1, n, 1), float(kappa))
    return total / b


# Copied from dsac.qrsac.discrete_quantile_critic_loss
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


# Copied from dsac.qrsac.quantile_actor_loss
def quantile_actor_loss(log_prob: torch.Tensor, q_pi: torch.Tensor, alpha: torch.Tensor | float,
                        rule: str) -> torch.Tensor:
    """L_pi of Algorithm 3.3 line 10: mean_b (alpha log pi(a'_b | s_b) - q(s_b, a'_b)), q the critics' mean.

    log_prob: (B,) of the reparametrised a' ~ pi(s); q_pi: (K, B, N) critics' quantiles at (s, a');
    the K means over taus combine by `critic_mean` (rule). alpha: constant.
    """
    return (alpha * log_prob - critic_mean(q_pi.mean(dim=-1), rule)).mean()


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
# Helpers of the agent contract, copied verbatim from dsac.dqn (tests/test_copies.py checks them).
# ----------------------------------------------------------------------------------------------------


# Copied from dsac.dqn.fused_adam_step
def fused_adam_step(optimizer: torch.optim.Adam) -> None:
    """`optimizer.step()` of a fused Adam, calling its fused kernel directly.

    The same update bit for bit (tested), without the ~35 us of Python bookkeeping that `step()` adds
    around a ~20 us kernel: ~4% of a CartPole DQN train step. Falls back to `optimizer.step()` wherever the
    shortcut does not apply (first step, several groups, amsgrad, weight decay, hooks, an older torch).
    """
    group = optimizer.param_groups[0]
    if (len(optimizer.param_groups) != 1 or not optimizer.state or not group.get("fused") or group["amsgrad"]
            or group["weight_decay"] or group["maximize"] or group.get("decoupled_weight_decay")
            or optimizer._optimizer_step_pre_hooks or optimizer._optimizer_step_post_hooks
            or not hasattr(torch, "_fused_adam_")):
        optimizer.step()
        return
    params = group["params"]
    states = [optimizer.state[p] for p in params]
    steps = [state["step"] for state in states]
    torch._foreach_add_(steps, 1)
    beta1, beta2 = group["betas"]
    torch._fused_adam_(params, [p.grad for p in params], [state["exp_avg"] for state in states],
                       [state["exp_avg_sq"] for state in states], [], steps, amsgrad=False, lr=group["lr"],
                       beta1=beta1, beta2=beta2, weight_decay=0.0, eps=group["eps"], maximize=False,
                       grad_scale=None, found_inf=None)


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
# The agents: shared machinery and the two policies (as dsac.qrsac), then the IQN-specific classes
# ----------------------------------------------------------------------------------------------------


# Copied from dsac.qrsac._SoftAgent
class _SoftAgent:
    """What every distributional SAC agent shares: construction, validation, the training loop,
    predict / evaluate and the full-state persistence. Subclasses set NAME, CONFIG, PRESETS, mix in a
    policy (`_GaussianPolicy` or `_SoftmaxPolicy`) and define `_build`, `_checks`, `_train_step`.
    """

    NAME = ""
    CONFIG = None
    PRESETS: dict = {}
    METRICS = ("step", "time", "critic_loss", "actor_loss", "alpha", "entropy", "q_mean", "steps_per_s",
               "episodes")
    MODULES = ("actor", "actor_target", "critic", "critic_target", "temperature")
    OPTIMIZERS = ("actor_optimizer", "critic_optimizer", "alpha_optimizer")

    def __init__(self, env, env_kwargs: dict | None = None, **overrides):
        self.env_kwargs = check_env_kwargs(self.NAME, env_kwargs)
        self.env, self.env_name, alias = resolve_env(self.NAME, env, self.env_kwargs)
        self.config = cfg = make_config(self.NAME, self.CONFIG, self.PRESETS, alias, overrides)
        self._validate()
        self.rule, self.truncate_k = parse_critic_rule(cfg.critic_rule)
        self.device = device = torch.device(cfg.device)
        self.obs_dim = int(np.prod(self.env.observation_space.shape))
        self._setup_actions()
        with torch.random.fork_rng(devices=[]):  # the initialisation leaves torch's global generator alone
            torch.manual_seed(cfg.seed)
            self._build()
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False) if cfg.tau_pi < 1 else None
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.temperature = Temperature(cfg.alpha).to(device)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.learning_rate, fused=True)
        critic_eps = cfg.critic_adam_eps if cfg.critic_adam_eps is not None else 0.01 / cfg.batch_size
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=cfg.learning_rate,
                                                 eps=critic_eps, fused=True)
        self.alpha_optimizer = (torch.optim.Adam(self.temperature.parameters(), lr=cfg.alpha_lr)
                                if cfg.learn_alpha else None)
        self.buffer = self._make_buffer()
        self.rng = np.random.default_rng(cfg.seed)  # warm-up actions
        self.generator = torch.Generator(device=device).manual_seed(cfg.seed)  # policy noise, taus, a''
        self._autocast = bf16_autocast(type(self).__name__, cfg.precision, device)
        self.num_timesteps = 0
        self.num_episodes = 0
        self.n_updates = 0
        self.episodes: list[tuple[int, float, int]] = []  # (step at end, return, length)
        self._obs = None  # None: the next step starts a new episode
        self._episode_return = 0.0
        self._episode_length = 0
        self._elapsed = 0.0  # wall seconds spent in learn(), over all sessions
        # statistics of each update since the last metrics row; checkpointed, so a resume logs it whole
        self._pending_stats: list[tuple[float, ...]] = []
        self._eval_env = None

    def _validate(self) -> None:
        cfg, name = self.config, self.NAME
        self._check_spaces()
        obs_space = self.env.observation_space
        if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
            raise ValueError(f"{name}: needs a flat Box observation space, got {obs_space}")
        sizes_ok = lambda sizes: len(sizes) > 0 and all(int(h) >= 1 for h in sizes)  # noqa: E731
        checks = [
            (cfg.learning_rate > 0, f"learning_rate must be > 0, got {cfg.learning_rate}"),
            (cfg.critic_adam_eps is None or cfg.critic_adam_eps > 0,
             f"critic_adam_eps must be > 0 or None, got {cfg.critic_adam_eps}"),
            (0.0 <= cfg.gamma <= 1.0, f"gamma must be in [0, 1], got {cfg.gamma}"),
            (cfg.batch_size >= 1, f"batch_size must be >= 1, got {cfg.batch_size}"),
            (cfg.buffer_size >= cfg.batch_size,
             f"buffer_size ({cfg.buffer_size}) must be >= batch_size ({cfg.batch_size})"),
            (cfg.learning_starts >= 0, f"learning_starts must be >= 0, got {cfg.learning_starts}"),
            (cfg.train_freq >= 1, f"train_freq must be >= 1, got {cfg.train_freq}"),
            (cfg.gradient_steps >= 1, f"gradient_steps must be >= 1, got {cfg.gradient_steps}"),
            (cfg.target_update_interval >= 1,
             f"target_update_interval must be >= 1, got {cfg.target_update_interval}"),
            (0.0 < cfg.tau <= 1.0, f"tau must be in (0, 1], got {cfg.tau}"),
            (0.0 < cfg.tau_pi <= 1.0, f"tau_pi must be in (0, 1], got {cfg.tau_pi}"),
            (cfg.alpha > 0 and math.isfinite(cfg.alpha), f"alpha must be > 0, got {cfg.alpha}"),
            (cfg.alpha_lr > 0, f"alpha_lr must be > 0, got {cfg.alpha_lr}"),
            (sizes_ok(cfg.actor_hidden_sizes),
             f"actor_hidden_sizes must be positive widths, got {cfg.actor_hidden_sizes}"),
            (math.isfinite(cfg.kappa) and cfg.kappa >= 0, f"kappa must be finite and >= 0, got {cfg.kappa}"),
            (isinstance(cfg.n_critics, int) and cfg.n_critics >= 1,
             f"n_critics must be an integer >= 1, got {cfg.n_critics!r}"),
            (cfg.max_grad_norm is None or cfg.max_grad_norm > 0,
             f"max_grad_norm must be > 0 or None, got {cfg.max_grad_norm}"),
            (cfg.precision in ("fp32", "bf16"), f"precision must be 'fp32' or 'bf16', got {cfg.precision!r}"),
            *self._checks(),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"{name}: {message}")
        try:
            rule, k = parse_critic_rule(cfg.critic_rule)
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from None
        atoms = self._atoms_per_critic()
        if rule == "single" and cfg.n_critics != 1:
            raise ValueError(f"{name}: critic_rule 'single' needs n_critics=1, got {cfg.n_critics}")
        if rule == "min_mean" and cfg.n_critics < 2:
            raise ValueError(f"{name}: critic_rule 'min_mean' needs n_critics >= 2, got {cfg.n_critics}")
        if rule == "truncate" and not k < atoms:
            raise ValueError(f"{name}: critic_rule 'truncate:{k}' must keep atoms: k < {atoms} target atoms "
                             f"per critic")

    # -- acting --------------------------------------------------------------------------------------

    @property
    def alpha(self) -> float:
        """The current entropy temperature."""
        return float(self.temperature.log_alpha.detach().exp())

    def predict(self, obs, deterministic: bool = True):
        """Action for one observation, or a batch of actions for a batch (B, obs_dim).

        deterministic=True: the policy's mode (tanh of the Gaussian mean; the most probable action);
        False: a sample of the policy.
        """
        arr, batched = check_observation(self.NAME, obs, self.env.observation_space)
        with torch.no_grad():
            x = torch.as_tensor(arr, device=self.device).reshape(-1, arr.shape[-1])
            actions = self._predict(x, deterministic)
        return actions if batched else self._single(actions)

    # -- learning ------------------------------------------------------------------------------------

    def _step(self, optimizer, loss: torch.Tensor, module: nn.Module) -> None:
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(module.parameters(), self.config.max_grad_norm)
        fused_adam_step(optimizer)  # optimizer.step(), bit for bit

    def _check_losses(self, loss_q: torch.Tensor, loss_pi: torch.Tensor) -> tuple[float, float]:
        loss_q_value, loss_pi_value = loss_q.item(), loss_pi.item()
        if not (math.isfinite(loss_q_value) and math.isfinite(loss_pi_value)):
            raise FloatingPointError(f"{self.NAME}: non-finite loss (critic {loss_q_value}, actor "
                                     f"{loss_pi_value}) at step {self.num_timesteps}")
        return loss_q_value, loss_pi_value

    def _update_targets(self) -> None:
        """Algorithm 3.3 lines 17-18 with notes 2-3: Polyak updates of theta^- and phi^- every C steps."""
        polyak_update(self.critic_target, self.critic, self.config.tau)
        if self.actor_target is not None:
            polyak_update(self.actor_target, self.actor, self.config.tau_pi)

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
        name = self.NAME
        if total_steps < 0:
            raise ValueError(f"{name}.learn: total_steps must be >= 0, got {total_steps}")
        from tqdm.auto import tqdm

        cfg = self.config
        run_config = asdict(cfg) | {"agent": name, "env": self.env_name, "env_kwargs": self.env_kwargs}
        logger = RunLogger(run_dir, run_config, self.METRICS, self.num_timesteps) if run_dir else None
        end = self.num_timesteps + total_steps
        next_checkpoint = (self.num_timesteps // checkpoint_every + 1) * checkpoint_every
        bar = tqdm(total=total_steps, disable=not progress_bar, unit="step", dynamic_ncols=True)
        recent = deque((r for _, r, _ in self.episodes[-20:]), maxlen=20)
        stats = self._pending_stats  # since the last metrics row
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
                    raise ValueError(f"{name}: at step {self.num_timesteps}: {err}") from None
                self._episode_return += float(reward)
                self._episode_length += 1
                self._obs = np.asarray(next_obs, dtype=np.float32)
                t = self.num_timesteps
                if t >= cfg.learning_starts and len(self.buffer) >= cfg.batch_size:  # replay needs a batch
                    if t % cfg.train_freq == 0:
                        for _ in range(cfg.gradient_steps):
                            stats.append(self._train_step())
                    if t % cfg.target_update_interval == 0:
                        self._update_targets()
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
                        means = [float(v) for v in np.mean(stats, axis=0)] if stats else [""] * 4
                        logger.metrics([t, self._elapsed + now - start, means[0], means[1], self.alpha,
                                        means[2], means[3], sps, self.num_episodes])
                    stats.clear()
                    bar.set_postfix(ret=f"{np.mean(recent):.1f}" if recent else "-", sps=f"{sps:.0f}",
                                    alpha=f"{self.alpha:.3g}", refresh=False)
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

    def _modules(self) -> dict[str, nn.Module]:
        return {n: getattr(self, n) for n in self.MODULES if getattr(self, n) is not None}

    def _optimizers(self) -> dict:
        return {n: getattr(self, n) for n in self.OPTIMIZERS if getattr(self, n) is not None}

    def state_dict(self) -> dict:
        """Everything `save` writes: config, networks, optimizers, counters, RNG states, replay buffer."""
        return {
            "agent": self.NAME,
            "format": 1,
            "env_name": self.env_name,
            "env_kwargs": json.dumps(self.env_kwargs),
            "config": asdict(self.config),
            "modules": {n: m.state_dict() for n, m in self._modules().items()},
            "optimizers": {n: o.state_dict() for n, o in self._optimizers().items()},
            "counters": {
                "num_timesteps": self.num_timesteps,
                "num_episodes": self.num_episodes,
                "n_updates": self.n_updates,
                "elapsed": self._elapsed,
                "in_episode": self._obs is not None,
            },
            "episodes": torch.tensor(self.episodes, dtype=torch.float64).reshape(-1, 3),
            "pending_metrics": [list(s) for s in self._pending_stats],
            "rng": {
                "agent": rng_state(self.rng),
                "env": rng_state(self.env.unwrapped.np_random),
                "torch": self.generator.get_state(),
            },
            "buffer": self.buffer.state_dict(),
        }

    def save(self, path) -> None:
        """Write `state_dict()` atomically; refuses to overwrite a good checkpoint with non-finite weights."""
        check_finite_parameters(self.NAME, self._modules(), self.num_timesteps)
        atomic_torch_save(self.state_dict(), path)

    @classmethod
    def load(cls, path, env=None, load_buffer: bool = True, env_kwargs: dict | None = None):
        """Restore a saved agent. `env` (alias, id or Env) defaults to the one it was trained on; `env_kwargs`
        default to the checkpoint's where `env` does, else to none (`env_kwargs={}`: the env's defaults).

        A checkpoint taken at an episode boundary (the periodic ones are) continues bit-identically; one
        taken mid-episode cannot restore the env's internal state, so the next step starts a new episode.
        """
        name = cls.NAME
        state = torch.load(path, weights_only=True)
        if state.get("agent") != name:
            raise ValueError(f"{name}.load: {path} holds a {state.get('agent')!r} checkpoint, not {name}")
        if env is None:
            env = state["env_name"]
            if env_kwargs is None:  # absent in checkpoints from before env_kwargs: none
                env_kwargs = json.loads(state.get("env_kwargs", "{}"))
            if env is None:
                raise ValueError(f"{name}.load: the checkpoint's env cannot be rebuilt by name; pass env=")
        agent = cls(env, env_kwargs=env_kwargs, **state["config"])
        for key, module in agent._modules().items():
            module.load_state_dict(state["modules"][key])
        for key, optimizer in agent._optimizers().items():
            optimizer.load_state_dict(state["optimizers"][key])
        counters = state["counters"]
        agent.num_timesteps = int(counters["num_timesteps"])
        agent.num_episodes = int(counters["num_episodes"])
        agent.n_updates = int(counters["n_updates"])
        agent._elapsed = float(counters["elapsed"])
        agent.episodes = [(int(s), float(r), int(n)) for s, r, n in state["episodes"].tolist()]
        # absent in checkpoints from before it was saved
        agent._pending_stats = [tuple(float(v) for v in s) for s in state.get("pending_metrics", [])]
        set_rng_state(agent.rng, state["rng"]["agent"])
        set_rng_state(agent.env.unwrapped.np_random, state["rng"]["env"])
        agent.generator.set_state(state["rng"]["torch"])
        if load_buffer:
            agent.buffer.load_state_dict(state["buffer"])
        return agent


# Copied from dsac.qrsac._GaussianPolicy
class _GaussianPolicy:
    """Box actions: SAC's tanh-squashed diagonal Gaussian policy, rescaled to the env's bounds (Sec. 3.3)."""

    def _check_spaces(self) -> None:
        name, space = self.NAME, self.env.action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"{name}: needs a flat Box action space, got {space}")
        if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
            raise ValueError(f"{name}: needs finite Box action bounds to squash into, got low={space.low}, "
                             f"high={space.high}; wrap the env in gymnasium.wrappers.ClipAction or "
                             "RescaleAction")
        if not (space.high > space.low).all():
            raise ValueError(f"{name}: needs Box action bounds with high > low, got low={space.low}, "
                             f"high={space.high}")
        target_entropy = self.config.target_entropy
        if target_entropy is not None and not math.isfinite(target_entropy):
            raise ValueError(f"{name}: target_entropy must be finite or None, got {target_entropy}")

    def _setup_actions(self) -> None:
        space, device = self.env.action_space, self.device
        self.act_dim = int(space.shape[0])
        self._low = np.asarray(space.low, dtype=np.float32)
        self._high = np.asarray(space.high, dtype=np.float32)
        self._loc, self._scale = (self._high + self._low) / 2, (self._high - self._low) / 2
        self.action_loc = torch.as_tensor(self._loc, device=device)
        self.action_scale = torch.as_tensor(self._scale, device=device)
        self.log_scale = torch.log(self.action_scale)
        cfg = self.config
        self.target_entropy = float(-self.act_dim if cfg.target_entropy is None else cfg.target_entropy)

    def _make_buffer(self) -> ReplayBuffer:
        return ReplayBuffer(self.config.buffer_size, self.env.observation_space.shape,
                            action_shape=self.env.action_space.shape, seed=self.config.seed,
                            device=self.device)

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

    def _to_env(self, squashed: np.ndarray) -> np.ndarray:
        """[-1, 1]^d -> the env's Box, clipped against rounding."""
        return np.clip(self._loc + self._scale * squashed, self._low, self._high).astype(np.float32)

    def _predict(self, x: torch.Tensor, deterministic: bool) -> np.ndarray:
        squashed, _ = self._policy(self.actor, x, deterministic=deterministic, with_log_prob=False)
        return self._to_env(squashed.cpu().numpy())  # (B, d) float32

    def _single(self, actions: np.ndarray) -> np.ndarray:
        return actions[0]

    def _act(self, obs: np.ndarray) -> np.ndarray:
        """Algorithm 3.3 line 4: sample from pi(s, phi); uniform on the Box before learning_starts."""
        if self.num_timesteps < self.config.learning_starts:
            return self.rng.uniform(self._low, self._high).astype(np.float32)
        with torch.no_grad():
            squashed, _ = self._policy(self.actor, torch.as_tensor(obs, device=self.device).unsqueeze(0),
                                       with_log_prob=False)
        return self._to_env(squashed.cpu().numpy()[0])

    def _env_actions_to_unit(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.action_loc) / self.action_scale


# Copied from dsac.qrsac._SoftmaxPolicy
class _SoftmaxPolicy:
    """Discrete actions: the softmax policy pi(s) = softmax(h(s, phi)) of Sec. 3.5."""

    def _check_spaces(self) -> None:
        name, space = self.NAME, self.env.action_space
        if not isinstance(space, gym.spaces.Discrete):
            raise ValueError(f"{name}: needs a Discrete action space, got {space}")
        if int(space.n) < 2:
            raise ValueError(f"{name}: needs at least 2 discrete actions, got {space}")
        cfg = self.config
        if not (math.isfinite(cfg.target_entropy) and 0.0 <= cfg.target_entropy < math.log(int(space.n))):
            raise ValueError(f"{name}: target_entropy must be in [0, log |A|) = "
                             f"[0, {math.log(int(space.n)):.4g}) nats, got {cfg.target_entropy}")
        if cfg.discrete_target not in ("mixture", "sample"):
            raise ValueError(f"{name}: discrete_target must be 'mixture' or 'sample', "
                             f"got {cfg.discrete_target!r}")

    def _setup_actions(self) -> None:
        self.n_actions = int(self.env.action_space.n)
        self.target_entropy = float(self.config.target_entropy)

    def _make_buffer(self) -> ReplayBuffer:
        return ReplayBuffer(self.config.buffer_size, self.env.observation_space.shape,
                            n_actions=self.n_actions, seed=self.config.seed, device=self.device)

    def _sample(self, probs: torch.Tensor) -> torch.Tensor:
        """One action per row of probs (B, A), drawn with the agent's generator: (B,) int64."""
        return torch.multinomial(probs, 1, generator=self.generator).squeeze(1)

    def _predict(self, x: torch.Tensor, deterministic: bool) -> np.ndarray:
        logits = self.actor(x)  # (B, A)
        actions = logits.argmax(dim=1) if deterministic else self._sample(torch.softmax(logits, dim=1))
        return actions.cpu().numpy()

    def _single(self, actions: np.ndarray) -> int:
        return int(actions[0])

    def _act(self, obs: np.ndarray) -> int:
        """Sample from pi(s, phi); uniformly random actions before learning_starts."""
        if self.num_timesteps < self.config.learning_starts:
            return int(self.rng.integers(self.n_actions))
        with torch.no_grad():
            probs = torch.softmax(self.actor(torch.as_tensor(obs, device=self.device).unsqueeze(0)), dim=1)
        return int(self._sample(probs)[0])


class _ImplicitCritic:
    """What both IQNSAC classes share: the IQN config checks, the critic, and the fractions."""

    def _checks(self) -> list:
        cfg = self.config
        widths_ok = lambda sizes: all(int(h) >= 1 for h in sizes)  # noqa: E731  (may be empty)
        checks = [
            (isinstance(cfg.num_tau_samples, int) and cfg.num_tau_samples >= 1,
             f"num_tau_samples must be an integer >= 1, got {cfg.num_tau_samples!r}"),
            (isinstance(cfg.num_tau_prime_samples, int) and cfg.num_tau_prime_samples >= 1,
             f"num_tau_prime_samples must be an integer >= 1, got {cfg.num_tau_prime_samples!r}"),
            (isinstance(cfg.num_quantile_samples, int) and cfg.num_quantile_samples >= 1,
             f"num_quantile_samples must be an integer >= 1, got {cfg.num_quantile_samples!r}"),
            (cfg.tau_embedding in ("mlp", "cosine"), f"tau_embedding must be 'mlp' or 'cosine', got "
                                                     f"{cfg.tau_embedding!r}"),
            (isinstance(cfg.embedding_dim, int) and cfg.embedding_dim >= 1,
             f"embedding_dim must be an integer >= 1, got {cfg.embedding_dim!r}"),
            (widths_ok(cfg.state_hidden_sizes), f"state_hidden_sizes must be positive widths, got "
                                                f"{cfg.state_hidden_sizes}"),
            (widths_ok(cfg.final_hidden_sizes), f"final_hidden_sizes must be positive widths, got "
                                                f"{cfg.final_hidden_sizes}"),
            (cfg.actor_taus in ("midpoints", "sampled"), f"actor_taus must be 'midpoints' or 'sampled', got "
                                                         f"{cfg.actor_taus!r}"),
            (cfg.tau_sampling in ("batch", "transition"),
             f"tau_sampling must be 'batch' or 'transition', got {cfg.tau_sampling!r}"),
        ]
        try:
            parse_risk(cfg.risk)
        except ValueError as err:
            checks.append((False, str(err)))
        return checks

    def _atoms_per_critic(self) -> int:
        return self.config.num_tau_prime_samples

    def _make_critic(self, in_dim: int, out_dim: int) -> EnsembleIQN:
        cfg = self.config
        self.actor_midpoints = distort(quantile_midpoints(cfg.num_quantile_samples, self.device), cfg.risk)
        return EnsembleIQN(cfg.n_critics, in_dim, cfg.state_hidden_sizes, cfg.embedding_dim,
                           cfg.final_hidden_sizes, out_dim, cfg.tau_embedding).to(self.device)

    def _sample_taus(self, b: int, n: int) -> torch.Tensor:
        """Fractions ~ U(0, 1) from the agent's generator (Algorithm 3.4 line 8): (1, n) shared by the
        minibatch (`tau_sampling="batch"`) or (B, n), one row per transition."""
        rows = 1 if self.config.tau_sampling == "batch" else b
        return torch.rand((rows, n), generator=self.generator, device=self.device)

    def _actor_taus(self, b: int) -> torch.Tensor:
        """(1, K) or (B, K) distorted fractions beta(tau) of the actor loss: the midpoints (shared) or fresh
        samples (`actor_taus`)."""
        if self.config.actor_taus == "midpoints":
            return self.actor_midpoints.unsqueeze(0)
        return distort(self._sample_taus(b, self.config.num_quantile_samples), self.config.risk)

    @staticmethod
    def _loss_taus(taus: torch.Tensor) -> torch.Tensor:
        """The fractions as the losses take them: (N,) when shared by the minibatch, else (B, N)."""
        return taus[0] if taus.shape[0] == 1 else taus


class IQNSAC(_ImplicitCritic, _GaussianPolicy, _SoftAgent):
    """IQNSAC agent for Box actions (thesis Algorithm 3.4). `IQNSAC(env, env_kwargs=None, **overrides)`; see
    `IQNSACConfig`."""

    NAME = "IQNSAC"
    CONFIG = IQNSACConfig
    PRESETS = PRESETS

    def _build(self) -> None:
        cfg = self.config
        self.actor = MLP(self.obs_dim, cfg.actor_hidden_sizes, 2 * self.act_dim).to(self.device)
        self.critic = self._make_critic(self.obs_dim + self.act_dim, 1)

    def quantiles(self, obs, actions, taus) -> torch.Tensor:
        """q(s, a, tau) of every critic: (K, B, T) for obs (B, obs_dim), env actions (B, d),
        taus (B or 1, T)."""
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs, dtype=np.float32),
                                device=self.device).reshape(-1, self.obs_dim)
            a = torch.as_tensor(np.asarray(actions, dtype=np.float32),
                                device=self.device).reshape(-1, self.act_dim)
            t = torch.as_tensor(taus, dtype=torch.float32, device=self.device)
            t = t.reshape(-1, t.shape[-1])
            return self.critic(torch.cat([x, self._env_actions_to_unit(a)], dim=-1), t).squeeze(-1)

    def _train_step(self) -> tuple[float, float, float, float]:
        """One gradient step (Algorithm 3.4 lines 6-16).

        Returns (critic loss, actor loss, entropy, mean q).
        """
        cfg = self.config
        batch = self.buffer.sample(cfg.batch_size)
        obs, next_obs = batch.obs, batch.next_obs
        b = obs.shape[0]
        actions = self._env_actions_to_unit(batch.actions)  # (B, d)
        alpha = self.temperature().detach()
        with self._autocast():
            a_pi, log_pi = self._policy(self.actor, obs)  # (B, d), (B,): line 7
        if self.alpha_optimizer is not None:  # line 12
            self._step(self.alpha_optimizer, temperature_loss(self.temperature.log_alpha, log_pi,
                                                              self.target_entropy), self.temperature)
        taus = self._sample_taus(b, cfg.num_tau_samples)  # (1 or B, N): line 8
        taus_next = self._sample_taus(b, cfg.num_tau_prime_samples)  # (1 or B, N')
        slow_actor = self.actor_target if self.actor_target is not None else self.actor
        with torch.no_grad():  # line 9: the target atoms
            with self._autocast():
                a_next, log_next = self._policy(slow_actor, next_obs)
                next_atoms = self.critic_target(torch.cat([next_obs, a_next], dim=-1), taus_next)
            next_atoms = next_atoms.squeeze(-1).float()  # (K, B, N')
            atoms = combine_target_atoms(next_atoms, self.rule, self.truncate_k)  # (B, M)
            target = quantile_soft_target(batch.rewards, batch.terminated, atoms, log_next, alpha, cfg.gamma)
        with self._autocast():
            # (K, B, N), the same taus
            z = self.critic(torch.cat([obs, actions], dim=-1), taus).squeeze(-1).float()
        loss_q = quantile_critic_loss(z, target, self._loss_taus(taus), cfg.kappa)
        self._step(self.critic_optimizer, loss_q, self.critic)  # line 13
        # no critic weight gradients in the actor step
        frozen = [p.detach() for p in self.critic.parameters()]
        with self._autocast():
            z_pi = self.critic(torch.cat([obs, a_pi], dim=-1), self._actor_taus(b), params=frozen)
        z_pi = z_pi.squeeze(-1).float()  # (K, B, K'), against q_beta
        loss_pi = quantile_actor_loss(log_pi, z_pi, alpha, self.rule)  # line 11, against q_beta
        self._step(self.actor_optimizer, loss_pi, self.actor)  # line 15
        self.n_updates += 1
        loss_q_value, loss_pi_value = self._check_losses(loss_q, loss_pi)
        return loss_q_value, loss_pi_value, -log_pi.detach().mean().item(), z.detach().mean().item()


class DiscreteIQNSAC(_ImplicitCritic, _SoftmaxPolicy, _SoftAgent):
    """Discrete IQNSAC agent (thesis Sec. 3.6).

    `DiscreteIQNSAC(env, env_kwargs=None, **overrides)`; see `DiscreteIQNSACConfig`.
    """

    NAME = "DiscreteIQNSAC"
    CONFIG = DiscreteIQNSACConfig
    PRESETS = DISCRETE_PRESETS

    def _build(self) -> None:
        cfg = self.config
        self.actor = MLP(self.obs_dim, cfg.actor_hidden_sizes, self.n_actions).to(self.device)
        self.critic = self._make_critic(self.obs_dim, self.n_actions)

    def _critic(self, net: nn.Module, obs: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        """(K, B, A, T) quantiles of every critic in `net` for obs (B, obs_dim) at taus (B or 1, T), fp32."""
        with self._autocast():
            out = net(obs, taus)  # (K, B, T, A)
        return out.float().permute(0, 1, 3, 2)

    def quantiles(self, obs, taus) -> torch.Tensor:
        """q(s, ., tau) of every critic: (K, B, A, T) for obs (B, obs_dim) and taus (B, T),
        without gradient."""
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs, dtype=np.float32),
                                device=self.device).reshape(-1, self.obs_dim)
            t = torch.as_tensor(taus, dtype=torch.float32, device=self.device)
            return self._critic(self.critic, x, t.reshape(-1, t.shape[-1]))

    def _train_step(self) -> tuple[float, float, float, float]:
        """One gradient step (Algorithm 3.4 with Algorithm 3.2 lines 8-9).

        Returns (L_q, L_pi, entropy, mean q).
        """
        cfg = self.config
        batch = self.buffer.sample(cfg.batch_size)
        obs, next_obs = batch.obs, batch.next_obs
        b = obs.shape[0]
        alpha = self.temperature().detach()
        with self._autocast():
            logits = self.actor(obs).float()  # (B, A)
        log_probs = torch.log_softmax(logits, dim=-1)
        probs = log_probs.exp()
        if self.alpha_optimizer is not None:  # Algorithm 3.2 line 9
            self._step(self.alpha_optimizer,
                       discrete_temperature_loss(self.temperature.log_alpha, probs, log_probs,
                                                 self.target_entropy), self.temperature)
        taus = self._sample_taus(b, cfg.num_tau_samples)  # (1 or B, N)
        taus_next = self._sample_taus(b, cfg.num_tau_prime_samples)  # (1 or B, N')
        slow_actor = self.actor_target if self.actor_target is not None else self.actor
        with torch.no_grad():  # the target atoms of every next action a''
            with self._autocast():
                next_logits = slow_actor(next_obs).float()  # (B, A)
            next_log_probs = torch.log_softmax(next_logits, dim=-1)
            next_probs = next_log_probs.exp()
            atoms = combine_target_atoms(self._critic(self.critic_target, next_obs, taus_next), self.rule,
                                         self.truncate_k)  # (B, A, M)
            target = quantile_soft_target(batch.rewards, batch.terminated, atoms, next_log_probs, alpha,
                                          cfg.gamma)  # (B, A, M)
            sampled = self._sample(next_probs) if cfg.discrete_target == "sample" else None
        z_all = self._critic(self.critic, obs, taus)  # (K, B, A, N)
        index = batch.actions.view(1, b, 1, 1).expand(z_all.shape[0], b, 1, cfg.num_tau_samples)
        z = z_all.gather(2, index).squeeze(2)  # (K, B, N) at the same taus
        loss_q = discrete_quantile_critic_loss(z, target, next_probs, self._loss_taus(taus), cfg.kappa,
                                               sampled)
        self._step(self.critic_optimizer, loss_q, self.critic)
        with torch.no_grad():  # q_beta(s, .) of the updated critics
            # (B, A)
            q = critic_mean(self._critic(self.critic, obs, self._actor_taus(b)).mean(dim=-1), self.rule)
        loss_pi = discrete_actor_loss(probs, log_probs, q.unsqueeze(0), alpha)  # Algorithm 3.2 line 8
        self._step(self.actor_optimizer, loss_pi, self.actor)
        self.n_updates += 1
        loss_q_value, loss_pi_value = self._check_losses(loss_q, loss_pi)
        entropy = -(probs * log_probs).sum(dim=-1).mean().item()
        return loss_q_value, loss_pi_value, entropy, z.detach().mean().item()


# ----------------------------------------------------------------------------------------------------
# Command line: the class follows the env's action space
# ----------------------------------------------------------------------------------------------------

VARIANTS = {"Box": (IQNSAC, IQNSACConfig), "Discrete": (DiscreteIQNSAC, DiscreteIQNSACConfig)}


def agent_for(env_name: str, env_kwargs: dict | None = None):
    """(agent class, config class) that fits the action space of the env `env_name` (alias or id), built
    with `env_kwargs` (they may change the action space)."""
    env = envs.make(env_name, **(env_kwargs or {}))
    try:
        space = env.action_space
    finally:
        env.close()
    kind = "Discrete" if isinstance(space, gym.spaces.Discrete) \
        else "Box" if isinstance(space, gym.spaces.Box) else None
    if kind is None:
        raise ValueError(f"iqnsac: no agent for the action space {space} of {env_name!r}")
    return VARIANTS[kind]


def main(argv=None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--env", default=None)
    pre.add_argument("--env-kwargs", default=None)
    known, _ = pre.parse_known_args(argv)
    if known.env is None:
        if "-h" in argv or "--help" in argv:  # no env yet: the options of both agents
            for agent_cls, config_cls in VARIANTS.values():
                print(f"=== {agent_cls.__name__} ({agent_cls.__doc__.splitlines()[0]}) ===")
                build_parser(agent_cls, config_cls).print_help()
                print()
            return
        build_parser(IQNSAC, IQNSACConfig).parse_args(argv)  # exits: --env is required
    env_kwargs = None
    try:  # a malformed --env-kwargs is reported by cli_main; the env's defaults pick the class then
        env_kwargs = json.loads(known.env_kwargs) if known.env_kwargs else None
    except json.JSONDecodeError:
        pass
    try:
        agent_cls, config_cls = agent_for(known.env, env_kwargs if isinstance(env_kwargs, dict) else None)
    except (TypeError, ValueError) as err:
        raise SystemExit(f"python -m dsac.iqnsac: {err}") from None
    cli_main(agent_cls, config_cls, argv)


if __name__ == "__main__":
    main()
