"""SAC: soft actor-critic with a tanh-squashed Gaussian policy, twin critics and automatic temperature.

Thesis Sec. 3.3-3.4, Algorithm 3.1 (after Haarnoja et al., 2018), in the "v from q" form the thesis used
for its results (Sec. 4.1, implementation note 3). Every env step t, after `learning_starts`:

    a_t ~ pi(s_t, phi): a = loc + scale * tanh(u), u ~ N(mu(s), sigma(s))     (line 4; scaled to the Box)
    store (s_t, a_t, r_t, s_{t+1}, terminated_t) in B                          (line 5)
    a'_i ~ pi(s_i, phi) by the reparametrisation trick                         (line 7)
    L_alpha = mean_i -alpha (log pi(a'_i | s_i) + H)                           (line 11, Sec. 3.4)
    y_i     = r_i + gamma (1 - d_i) (min_k q_k(s'_i, a''_i, theta^-) - alpha log pi(a''_i | s'_i)),
              a''_i ~ pi(s'_i, phi^-)                                          (line 8, "v from q")
    L_q     = sum_k mean_i 1/2 (y_i - q_k(s_i, a_i, theta))^2                  (line 8)
    L_pi    = mean_i (alpha log pi(a'_i | s_i) - min_k q_k(s_i, a'_i, theta))  (line 10)
    one Adam step each on L_alpha, L_q, L_pi                                   (lines 12-15)
    every C steps: theta^- <- tau theta + (1 - tau) theta^-,
                   phi^-   <- tau_pi phi + (1 - tau_pi) phi^-                  (lines 17-18, note 2)

With `value_net=True` the separate value network of Algorithm 3.1 is used instead: the critic target is
y_i = r_i + gamma (1 - d_i) v(s'_i, psi^-) (line 8), v is fitted by L_v = mean_i 1/2 (min_k q_k(s_i, a'_i)
- alpha log pi(a'_i | s_i) - v(s_i, psi))^2 (line 9), and the Polyak update moves psi^- (line 18); the
critics then have no target copy.

Choices where the thesis is silent or ambiguous (each is a config field or documented here, and tested):
- `tau_pi` (note 2: "a Polyak update is in some cases beneficial also for the policy parameters"): read
  as a slowly moving copy phi^- of the policy, Polyak-averaged with `tau_pi` every C steps, that samples
  the next actions a'' of the critic target (and, with `value_net=True`, the actions of the L_v target).
  The policy that acts and that L_pi trains is always phi. `tau_pi=1` is plain SAC (phi^- = phi; no copy).
- log pi is the density of the action the env receives: the tanh-squashed Gaussian followed by the affine
  map onto [low, high], Jacobian included (what torch's TransformedDistribution gives). `target_entropy`
  is therefore in nats of env actions; the default is -dim(A). SB3 measures entropy on [-1, 1]^n instead,
  a difference of sum_j log(scale_j): the `pendulum` preset (scale 2) sets -1 + log 2 to equal SB3's -1.
- The critics see the action rescaled to [-1, 1]^n (better conditioned for any bounds).
- The temperature is parametrised as log alpha (alpha stays positive); its loss is the thesis's
  -alpha (log pi + H) with alpha = exp(log alpha). The alpha used in the other losses of a step is the
  value before that step's alpha update (as SB3). `learn_alpha=False` keeps alpha fixed.
- Order within a gradient step (as SB3): alpha, then critics, then the actor against the updated critics.
  The actor step back-propagates through the critics' inputs only (no critic weight gradients).
- Before `learning_starts`, actions are drawn uniformly from the Box (as SB3). Gradient steps (and
  target updates) start once the buffer also holds a full batch (SB3 samples with replacement earlier).
- A time-limit truncation bootstraps: d_i is gymnasium's `terminated`, never `truncated`.
- The critics are one ensemble evaluated in a single batched pass (stacked weights, torch.baddbmm);
  `n_critics=2` is the twin minimum of Sec. 3.4, `n_critics=1` a single critic.
- `precision="bf16"` runs the forward and backward passes of the update under bf16 autocast with fp32
  master weights and fp32 losses; fp32 is the default. On an AVX512-BF16 CPU bf16 trained Pendulum-v1
  as fp32 did (seeds 0 and 1 passed -250 at the first evaluation, step 5000: -150.9 and -171.8 against
  -148 and -173) at 1.75x SB3's steps/s (fp32: 1.23x). On an x86 CPU without AVX512 it is 17x slower than
  fp32 (`bf16_autocast` warns). It stays opt-in: the network outputs are bf16 (8-bit mantissa), so a q of
  ~100 is resolved to ~0.5, too coarse for tasks with close action values.

All randomness of training (uniform warm-up actions, policy noise, replay sampling) comes from the agent's
own generators, which `state_dict` saves, so two agents in one process stay independent and a saved agent
continues bit-identically.

Run: python -m dsac.sac --env pendulum --total-steps 20000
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
class SACConfig:
    """SAC hyperparameters. Defaults: thesis Table A.21 (continuous lane keeping)."""

    learning_rate: float = 1.5e-4
    """Adam step size of the actor, the critics and the value net (thesis `lr`)."""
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
    """Polyak coefficient of the critic (or value net) target (thesis `tau`); 1 = hard copy."""
    tau_pi: float = 0.005
    """Polyak coefficient of the slow policy copy that samples a' for the target (thesis `tau_pi`); 1 = plain
    SAC."""
    alpha: float = 1.0
    """Initial (or, with learn_alpha=False, fixed) entropy temperature (thesis `alpha`)."""
    learn_alpha: bool = True
    """Tune alpha towards the target entropy (Sec. 3.4, thesis `learn_alpha`)."""
    alpha_lr: float = 1.5e-4
    """Adam step size of log alpha (thesis `lr_alpha`)."""
    target_entropy: float | None = None
    """Target entropy in nats of env actions (thesis `H`); None: -dim(A)."""
    actor_hidden_sizes: tuple[int, ...] = (256, 256)
    """Widths of the hidden ReLU layers of the policy net (not listed in Table A.21)."""
    critic_hidden_sizes: tuple[int, ...] = (256, 256, 256)
    """Widths of the hidden ReLU layers of each critic and of the value net (thesis `q1_net`, `q2_net`)."""
    n_critics: int = 2
    """Number of critics; the target and the actor loss use their minimum (2 = twin critics)."""
    value_net: bool = False
    """Fit a separate value net v(s, psi) with a target copy (Algorithm 3.1) instead of v from q."""
    max_grad_norm: float | None = None
    """Clip each network's gradient norm to this value; None disables clipping (the thesis does not clip)."""
    precision: str = "fp32"
    """Arithmetic of the updates: 'fp32' or 'bf16' (autocast, fp32 master weights and losses)."""
    seed: int = 0
    """Seed of the network initialisation, the policy noise, the warm-up actions, replay sampling and the
    env."""
    device: str = "cpu"
    """Torch device."""


# Presets keyed by `envs` alias: thesis Tables A.21 (lane keeping, continuous) and A.24 (combined); for
# Pendulum-v1 SB3's usual SAC settings (rl-zoo: lr 1e-3 everywhere, 256-256 nets, SB3's SAC defaults).
# Explicit overrides win over a preset.
PRESETS: dict[str, dict] = {
    "lanekeeping": dict(target_update_interval=1, target_entropy=-1.0),
    "combined": dict(target_update_interval=5, target_entropy=-1.0),  # H = -1, not -dim(A) = -2
    "pendulum": dict(
        learning_rate=1e-3, alpha_lr=1e-3, buffer_size=1_000_000, learning_starts=100, batch_size=256,
        target_update_interval=1, tau=0.005, tau_pi=1.0, alpha=1.0, target_entropy=-1.0 + math.log(2.0),
        actor_hidden_sizes=(256, 256), critic_hidden_sizes=(256, 256),
    ),
}

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # clamp of the policy's log standard deviation (as SB3)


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


def narrow_rhs(b: torch.Tensor) -> torch.Tensor:
    """`b` as a column-major copy when it is narrow (< 16 columns) and row-major, else unchanged.

    On CPU, torch.bmm with a narrow row-major right operand takes a slow path (about 8x slower for a
    (2, 256, 256) @ (2, 256, 1) product); the same product with a column-major operand is fast.
    """
    if b.shape[-1] < 16 and b.stride(-1) == 1:
        return b.transpose(-1, -2).contiguous().transpose(-1, -2)
    return b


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


class Temperature(nn.Module):
    """The entropy temperature, stored as log alpha so that alpha = exp(log alpha) stays positive."""

    def __init__(self, alpha: float):
        super().__init__()
        self.log_alpha = nn.Parameter(torch.tensor(math.log(alpha), dtype=torch.float32))

    def forward(self) -> torch.Tensor:
        return self.log_alpha.exp()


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


def polyak_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target <- tau * online + (1 - tau) * target, parameter-wise, in place (thesis Sec. 3.4)."""
    with torch.no_grad():
        target_params, online_params = list(target.parameters()), list(online.parameters())
        if tau == 1.0:
            for t, o in zip(target_params, online_params, strict=True):
                t.copy_(o)
        else:
            torch._foreach_lerp_(target_params, online_params, tau)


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


def soft_q_target(rewards: torch.Tensor, terminated: torch.Tensor, next_q: torch.Tensor,
                  next_log_prob: torch.Tensor, alpha: torch.Tensor | float, gamma: float) -> torch.Tensor:
    """Critic target of Algorithm 3.1 line 8 in the "v from q" form (implementation note 3).

    rewards, terminated, next_log_prob: (B,); next_q: (K, B) target critics at (s', a''), a'' ~ pi(s').
    Returns y (B,) = r + gamma (1 - d) (min_k q_k(s', a'') - alpha log pi(a'' | s')), without gradient.
    """
    with torch.no_grad():
        next_v = next_q.min(dim=0).values - alpha * next_log_prob  # (B,)
        return rewards + gamma * (1.0 - terminated) * next_v


def critic_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L_q of Algorithm 3.1 line 8, summed over critics: sum_k mean_i 1/2 (y_i - q_k(s_i, a_i))^2.

    q: (K, B) online critics at the replayed (s, a); target: (B,), treated as a constant.
    """
    return 0.5 * (q - target.detach().unsqueeze(0)).pow(2).mean(dim=1).sum()


def actor_loss(log_prob: torch.Tensor, q_pi: torch.Tensor, alpha: torch.Tensor | float) -> torch.Tensor:
    """L_pi of Algorithm 3.1 line 10: mean_i (alpha log pi(a'_i | s_i) - min_k q_k(s_i, a'_i)).

    log_prob: (B,) of the reparametrised a' ~ pi(s); q_pi: (K, B) critics at (s, a'); alpha: constant.
    """
    return (alpha * log_prob - q_pi.min(dim=0).values).mean()


def value_loss(v: torch.Tensor, q_pi: torch.Tensor, log_prob: torch.Tensor,
               alpha: torch.Tensor | float) -> torch.Tensor:
    """L_v of Algorithm 3.1 line 9: mean_i 1/2 (min_k q_k(s_i, a'_i) - alpha log pi(a'_i | s_i) - v(s_i))^2.

    v: (B,) value net at s; q_pi: (K, B) critics at (s, a'); log_prob: (B,); the target is a constant.
    """
    with torch.no_grad():
        target = q_pi.min(dim=0).values - alpha * log_prob  # (B,)
    return 0.5 * (target - v).pow(2).mean()


def temperature_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """L_alpha of Algorithm 3.1 line 11 (Sec. 3.4): mean_i -alpha (log pi(a'_i | s_i) + H),
    alpha = exp(log_alpha).

    log_prob: (B,), treated as a constant. d L / d alpha = (entropy estimate) - H: descending it raises
    alpha when the policy's entropy is below the target and lowers it when above.
    """
    return -(log_alpha.exp() * (log_prob.detach() + target_entropy)).mean()


# ----------------------------------------------------------------------------------------------------
# Helpers of the agent contract, copied verbatim from dsac.dqn.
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


class SAC:
    """SAC agent (thesis Algorithm 3.1). `SAC(env, env_kwargs=None, **overrides)`; see `SACConfig` for the
    fields."""

    METRICS = ("step", "time", "critic_loss", "actor_loss", "alpha", "entropy", "q_mean", "steps_per_s",
               "episodes")

    def __init__(self, env, env_kwargs: dict | None = None, **overrides):
        self.env_kwargs = check_env_kwargs("SAC", env_kwargs)
        self.env, self.env_name, alias = resolve_env("SAC", env, self.env_kwargs)
        self.config = cfg = make_config("SAC", SACConfig, PRESETS, alias, overrides)
        self._validate()
        self.device = device = torch.device(cfg.device)
        space = self.env.action_space
        obs_dim = int(np.prod(self.env.observation_space.shape))
        self.act_dim = act_dim = int(space.shape[0])
        self._low = np.asarray(space.low, dtype=np.float32)
        self._high = np.asarray(space.high, dtype=np.float32)
        loc, scale = (self._high + self._low) / 2, (self._high - self._low) / 2
        self._loc, self._scale = loc, scale
        self.action_loc = torch.as_tensor(loc, device=device)
        self.action_scale = torch.as_tensor(scale, device=device)
        self.log_scale = torch.log(self.action_scale)
        self.target_entropy = float(-act_dim if cfg.target_entropy is None else cfg.target_entropy)
        torch.manual_seed(cfg.seed)
        self.actor = MLP(obs_dim, cfg.actor_hidden_sizes, 2 * act_dim).to(device)
        self.critic = EnsembleMLP(cfg.n_critics, obs_dim + act_dim, cfg.critic_hidden_sizes, 1).to(device)
        if cfg.value_net:
            self.value = MLP(obs_dim, cfg.critic_hidden_sizes, 1).to(device)
            self.value_target = copy.deepcopy(self.value).requires_grad_(False)
            self.critic_target = None
        else:
            self.value = self.value_target = None
            self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False) if cfg.tau_pi < 1 else None
        self.temperature = Temperature(cfg.alpha).to(device)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.learning_rate, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=cfg.learning_rate, fused=True)
        self.value_optimizer = (torch.optim.Adam(self.value.parameters(), lr=cfg.learning_rate, fused=True)
                                if cfg.value_net else None)
        self.alpha_optimizer = (torch.optim.Adam(self.temperature.parameters(), lr=cfg.alpha_lr)
                                if cfg.learn_alpha else None)
        self.buffer = ReplayBuffer(cfg.buffer_size, self.env.observation_space.shape,
                                   action_shape=space.shape, seed=cfg.seed, device=device)
        self.rng = np.random.default_rng(cfg.seed)  # warm-up actions
        self.generator = torch.Generator(device=device).manual_seed(cfg.seed)  # policy noise
        self._autocast = bf16_autocast("SAC", cfg.precision, device)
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
        cfg, space = self.config, self.env.action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"SAC: needs a flat Box action space, got {space}")
        if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
            raise ValueError(f"SAC: needs finite Box action bounds to squash into, got low={space.low}, "
                             f"high={space.high}; wrap the env in gymnasium.wrappers.ClipAction or "
                             "RescaleAction")
        if not (space.high > space.low).all():
            raise ValueError(f"SAC: needs Box action bounds with high > low, got low={space.low}, "
                             f"high={space.high}")
        obs_space = self.env.observation_space
        if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
            raise ValueError(f"SAC: needs a flat Box observation space, got {obs_space}")
        sizes_ok = lambda sizes: len(sizes) > 0 and all(int(h) >= 1 for h in sizes)  # noqa: E731
        checks = [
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
            (0.0 < cfg.tau <= 1.0, f"tau must be in (0, 1], got {cfg.tau}"),
            (0.0 < cfg.tau_pi <= 1.0, f"tau_pi must be in (0, 1], got {cfg.tau_pi}"),
            (cfg.alpha > 0 and math.isfinite(cfg.alpha), f"alpha must be > 0, got {cfg.alpha}"),
            (cfg.alpha_lr > 0, f"alpha_lr must be > 0, got {cfg.alpha_lr}"),
            (cfg.target_entropy is None or math.isfinite(cfg.target_entropy),
             f"target_entropy must be finite or None, got {cfg.target_entropy}"),
            (sizes_ok(cfg.actor_hidden_sizes), f"actor_hidden_sizes must be positive widths, got "
                                               f"{cfg.actor_hidden_sizes}"),
            (sizes_ok(cfg.critic_hidden_sizes), f"critic_hidden_sizes must be positive widths, got "
                                                f"{cfg.critic_hidden_sizes}"),
            (cfg.n_critics >= 1, f"n_critics must be >= 1, got {cfg.n_critics}"),
            (cfg.max_grad_norm is None or cfg.max_grad_norm > 0,
             f"max_grad_norm must be > 0 or None, got {cfg.max_grad_norm}"),
            (cfg.precision in ("fp32", "bf16"), f"precision must be 'fp32' or 'bf16', got {cfg.precision!r}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"SAC: {message}")

    # -- the policy ----------------------------------------------------------------------------------

    @property
    def alpha(self) -> float:
        """The current entropy temperature."""
        return float(self.temperature.log_alpha.detach().exp())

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

    def predict(self, obs, deterministic: bool = True):
        """Action (float32 array (d,)) for one observation, or (B, d) for a batch (B, obs_dim).

        deterministic=True returns loc + scale * tanh(mean); False samples from the policy.
        """
        arr, batched = check_observation("SAC", obs, self.env.observation_space)
        with torch.no_grad():
            x = torch.as_tensor(arr, device=self.device).reshape(-1, arr.shape[-1])
            squashed, _ = self._policy(self.actor, x, deterministic=deterministic, with_log_prob=False)
        actions = self._to_env(squashed.cpu().numpy())
        return actions if batched else actions[0]

    def _act(self, obs: np.ndarray) -> np.ndarray:
        """Algorithm 3.1 line 4: sample from pi(s, phi); uniform on the Box before learning_starts."""
        if self.num_timesteps < self.config.learning_starts:
            return self.rng.uniform(self._low, self._high).astype(np.float32)
        with torch.no_grad():
            squashed, _ = self._policy(self.actor, torch.as_tensor(obs, device=self.device).unsqueeze(0),
                                       with_log_prob=False)
        return self._to_env(squashed.cpu().numpy()[0])

    # -- learning ------------------------------------------------------------------------------------

    def _step(self, optimizer, loss: torch.Tensor, module: nn.Module) -> None:
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(module.parameters(), self.config.max_grad_norm)
        optimizer.step()

    def _train_step(self) -> tuple[float, float, float, float]:
        """One gradient step (Algorithm 3.1 lines 6-15).

        Returns (critic loss, actor loss, entropy, mean q).
        """
        cfg = self.config
        batch = self.buffer.sample(cfg.batch_size)
        obs, next_obs = batch.obs, batch.next_obs
        actions = (batch.actions - self.action_loc) / self.action_scale  # (B, d) in [-1, 1]
        alpha = self.temperature().detach()
        with self._autocast():
            a_pi, log_pi = self._policy(self.actor, obs)  # (B, d), (B,): line 7
        if self.alpha_optimizer is not None:  # lines 11 and 15
            self._step(self.alpha_optimizer, temperature_loss(self.temperature.log_alpha, log_pi,
                                                              self.target_entropy), self.temperature)
        slow_actor = self.actor_target if self.actor_target is not None else self.actor
        with self._autocast():
            with torch.no_grad():  # line 8: the target
                if cfg.value_net:
                    next_v = self.value_target(next_obs).squeeze(-1).float()  # (B,)
                    target = batch.rewards + cfg.gamma * (1.0 - batch.terminated) * next_v
                else:
                    a_next, log_next = self._policy(slow_actor, next_obs)
                    next_q = self.critic_target(torch.cat([next_obs, a_next], dim=-1)).squeeze(-1)  # (K, B)
                    target = soft_q_target(batch.rewards, batch.terminated, next_q.float(), log_next,
                                           alpha, cfg.gamma)
            q = self.critic(torch.cat([obs, actions], dim=-1)).squeeze(-1).float()  # (K, B)
            loss_q = critic_loss(q, target)
        self._step(self.critic_optimizer, loss_q, self.critic)  # line 12
        with self._autocast():
            frozen = [p.detach() for p in self.critic.params]  # no critic weight gradients in the actor step
            q_pi = self.critic(torch.cat([obs, a_pi], dim=-1), params=frozen).squeeze(-1).float()  # (K, B)
            loss_pi = actor_loss(log_pi, q_pi, alpha)
            if cfg.value_net:  # line 9
                if self.actor_target is None:
                    q_v, log_v = q_pi.detach(), log_pi.detach()
                else:
                    with torch.no_grad():
                        a_v, log_v = self._policy(self.actor_target, obs)
                        q_v = self.critic(torch.cat([obs, a_v], dim=-1)).squeeze(-1).float()
                loss_v = value_loss(self.value(obs).squeeze(-1).float(), q_v, log_v, alpha)
        if cfg.value_net:
            self._step(self.value_optimizer, loss_v, self.value)  # line 13
        self._step(self.actor_optimizer, loss_pi, self.actor)  # line 14
        self.n_updates += 1
        loss_q_value, loss_pi_value = loss_q.item(), loss_pi.item()
        if not (math.isfinite(loss_q_value) and math.isfinite(loss_pi_value)):
            raise FloatingPointError(f"SAC: non-finite loss (critic {loss_q_value}, actor {loss_pi_value}) "
                                     f"at step {self.num_timesteps}")
        return loss_q_value, loss_pi_value, -log_pi.detach().mean().item(), q.detach().mean().item()

    def _update_targets(self) -> None:
        """Algorithm 3.1 lines 17-18 and implementation note 2 (every C steps)."""
        cfg = self.config
        if cfg.value_net:
            polyak_update(self.value_target, self.value, cfg.tau)
        else:
            polyak_update(self.critic_target, self.critic, cfg.tau)
        if self.actor_target is not None:
            polyak_update(self.actor_target, self.actor, cfg.tau_pi)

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
            raise ValueError(f"SAC.learn: total_steps must be >= 0, got {total_steps}")
        from tqdm.auto import tqdm

        cfg = self.config
        run_config = asdict(cfg) | {"agent": "SAC", "env": self.env_name, "env_kwargs": self.env_kwargs}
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
                    raise ValueError(f"SAC: at step {self.num_timesteps}: {err}") from None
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
        names = ("actor", "actor_target", "critic", "critic_target", "value", "value_target", "temperature")
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}

    def _optimizers(self) -> dict:
        names = ("actor_optimizer", "critic_optimizer", "value_optimizer", "alpha_optimizer")
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}

    def state_dict(self) -> dict:
        """Everything `save` writes: config, networks, optimizers, counters, RNG states, replay buffer."""
        return {
            "agent": "SAC",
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
        check_finite_parameters("SAC", self._modules(), self.num_timesteps)
        atomic_torch_save(self.state_dict(), path)

    @classmethod
    def load(cls, path, env=None, load_buffer: bool = True, env_kwargs: dict | None = None) -> "SAC":
        """Restore a saved agent. `env` (alias, id or Env) defaults to the one it was trained on; `env_kwargs`
        default to the checkpoint's where `env` does, else to none (`env_kwargs={}`: the env's defaults).

        A checkpoint taken at an episode boundary (the periodic ones are) continues bit-identically; one
        taken mid-episode cannot restore the env's internal state, so the next step starts a new episode.
        """
        state = torch.load(path, weights_only=True)
        if state.get("agent") != "SAC":
            raise ValueError(f"SAC.load: {path} holds a {state.get('agent')!r} checkpoint, not SAC")
        if env is None:
            env = state["env_name"]
            if env_kwargs is None:  # absent in checkpoints from before env_kwargs: none
                env_kwargs = json.loads(state.get("env_kwargs", "{}"))
            if env is None:
                raise ValueError("SAC.load: the checkpoint's env cannot be rebuilt by name; pass env=")
        agent = cls(env, env_kwargs=env_kwargs, **state["config"])
        for name, module in agent._modules().items():
            module.load_state_dict(state["modules"][name])
        for name, optimizer in agent._optimizers().items():
            optimizer.load_state_dict(state["optimizers"][name])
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


def main(argv=None) -> None:
    cli_main(SAC, SACConfig, argv)


if __name__ == "__main__":
    main()
