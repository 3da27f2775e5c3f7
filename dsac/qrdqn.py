"""QR-DQN: distributional DQN with N fixed quantiles, trained by quantile regression.

Thesis Algorithm 2.1, Sec. 2.2 (after Dabney et al., 2018b). The network theta(s) has |A| * N outputs,
theta_i(s, a) the quantile of Z(s, a) at the midpoint tau_i = (2i - 1) / (2N), i = 1..N. Every env step t:

    q(s, a) = (1/N) sum_i theta_i(s, a)                          (the mean of the quantiles)
    a_t     = epsilon-greedy w.r.t. q(s_t, ., xi)                 (line 3; see `act_with_target`)
    store (s_t, a_t, r_t, s_{t+1}, terminated_t) in B            (line 4)
    a*      = argmax_a q(s', a, xi^-)                             (line 6; `double_q`: xi)
    T theta_j = r + gamma (1 - d) theta_j(s', a*, xi^-)           (line 7)
    L       = mean over the minibatch of sum_i (1/N) sum_j rho^kappa_{tau_i}(T theta_j - theta_i(s, a, xi))
                                                                  (line 8; `quantile_huber_loss`)
    Adam step on L                                                (line 9)
    every C steps: xi^- <- xi                                     (lines 11-12)

Choices where the thesis is silent or ambiguous (each is a config field or documented behaviour):
- Line 3 acts with the target network xi^-, as Algorithm 1.4 does for DQN; default `act_with_target=False`
  (the online network, as Dabney et al. and sb3-contrib), `True` is the thesis's reading.
- kappa is not given in the thesis tables; `kappa=1` as Dabney et al. and sb3-contrib. `kappa=0` is the
  pure quantile regression loss rho_tau (thesis: rho^0 := rho_tau). The Huber part is divided by kappa
  (as in the IQN paper), which makes kappa=1 identical to sb3-contrib's loss.
- The loss sums over the N online quantiles and averages over the N target samples and the batch (the
  1/N of line 8 is the 1/N' of the target samples; N' = N here).
- A time-limit truncation bootstraps: d is gymnasium's `terminated`, never `truncated`.
- Adam's epsilon is 0.01 / batch_size (`adam_eps=None`), the QR-DQN paper's 0.01 / 32 at its batch of 32,
  scaled with the batch as sb3-contrib does. torch's 1e-8 made the CartPole preset (C = 100, 50k steps,
  line 6 as written) diverge on 2 of 6 seeds: after the policy reached 500 the mean quantile climbed past
  1 / (1 - gamma) = 100, the largest possible return, and the return fell to 65-245 (seeds 2 and 4; the
  other four ended at 448-475). With 0.01 / 256 seeds 0, 1, 2 and 4 ended at 500.0, 460.9, 479.6 and 486.1,
  sb3-contrib's range (470-500 on seeds 0-4). It is an empirical choice, not a tuned optimum: 0.01 / 32
  (8x larger) left seed 2 at 198.0. (A plausible reason for the 1e-8 drift: Adam then rescales even
  vanishing gradients to full lr-sized steps once the TD errors are small.)
- a* is the argmax of the target network's mean, as line 6 writes (`double_q=False`, default, as
  sb3-contrib). `double_q=True` chooses a* with the online network and reads its atoms from the target
  (double Q-learning, van Hasselt et al. 2016); with epsilon 1e-8 it had stopped the divergence above
  (seeds 0-4: 430-493).

Run: python -m dsac.qrdqn --env cartpole --total-steps 50000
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
class QRDQNConfig:
    """QR-DQN hyperparameters. Defaults: thesis Table A.2 (CartPole-v1), with C = 100."""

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
    hidden_sizes: tuple[int, ...] = (128, 128)
    """Widths of the hidden ReLU layers of the quantile network (thesis `q_net`, SB3 `net_arch`)."""
    n_quantiles: int = 25
    """Number N of quantiles per action, at the midpoints (2i - 1) / (2N) (thesis `nr_quantiles`)."""
    kappa: float = 1.0
    """Huber threshold of the quantile Huber loss; 0: plain quantile regression loss (thesis kappa)."""
    max_grad_norm: float | None = None
    """Clip the gradient norm to this value; None disables clipping (the thesis does not clip)."""
    double_q: bool = False
    """a* from the online network's mean (double Q-learning); False: the target network's
    (Alg. 2.1 line 6)."""
    act_with_target: bool = False
    """Act greedily w.r.t. the target network, as Algorithm 2.1 line 3 writes; False: online network."""
    seed: int = 0
    """Seed of the network initialisation, exploration, replay sampling and the env."""
    device: str = "cpu"
    """Torch device."""


# Presets keyed by `envs` alias: thesis Tables A.2 (CartPole-v1), A.11 (cruise control), A.17 (lane keeping
# relative). Explicit overrides win over a preset.
PRESETS: dict[str, dict] = {
    "cartpole": dict(target_update_interval=100, n_quantiles=25),
    "cruisecontrol": dict(target_update_interval=2000, exploration_steps=20_000, hidden_sizes=(512, 512, 512),
                          n_quantiles=25),
    "lanekeeping-relative": dict(target_update_interval=50, exploration_steps=40_000,
                                 hidden_sizes=(512, 512, 512), n_quantiles=25),
}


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


def quantile_midpoints(n: int, device=None) -> torch.Tensor:
    """(n,) fractions tau_i = (2i - 1) / (2n), i = 1..n (thesis Sec. 2.2.1, the quantile midpoints)."""
    return (torch.arange(n, dtype=torch.float32, device=device) * 2.0 + 1.0) / (2.0 * n)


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


def qrdqn_loss(
    quantiles: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor,
    next_quantiles_target: torch.Tensor,
    terminated: torch.Tensor,
    gamma: float,
    kappa: float = 1.0,
    next_quantiles_online: torch.Tensor | None = None,
) -> torch.Tensor:
    """QR-DQN loss of thesis Algorithm 2.1 lines 6-8.

    quantiles: (B, A, N) online theta(s, ., xi); actions: (B,) int64; rewards, terminated: (B,);
    next_quantiles_target: (B, A, N) target-network theta(s', ., xi^-), treated as a constant.
    a* = argmax_a mean_j theta_j(s', a, xi^-); T theta_j = r + gamma (1 - d) theta_j(s', a*, xi^-);
    returns quantile_huber_loss(theta(s, a), T theta, midpoints, kappa). With next_quantiles_online (B, A, N)
    (double Q-learning), a* = argmax_a mean_j theta_j(s', a, xi) instead.
    """
    if quantiles.ndim != 3 or next_quantiles_target.shape != quantiles.shape:
        raise ValueError(
            f"qrdqn_loss: quantiles and next_quantiles_target must both be (batch, actions, N), got "
            f"{tuple(quantiles.shape)} and {tuple(next_quantiles_target.shape)}"
        )
    b, _, n = quantiles.shape
    current = quantiles.gather(1, actions.long().view(b, 1, 1).expand(b, 1, n)).squeeze(1)  # (B, N)
    with torch.no_grad():
        chooser = next_quantiles_target if next_quantiles_online is None else next_quantiles_online
        a_star = chooser.mean(dim=2).argmax(dim=1)  # (B,)
        index = a_star.view(b, 1, 1).expand(b, 1, n)
        next_theta = next_quantiles_target.gather(1, index).squeeze(1)  # (B, N)
        target = rewards.unsqueeze(1) + (gamma * (1.0 - terminated)).unsqueeze(1) * next_theta  # (B, N)
    return quantile_huber_loss(current, target, quantile_midpoints(n, quantiles.device), kappa)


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


class QRDQN:
    """QR-DQN agent (thesis Algorithm 2.1). `QRDQN(env, env_kwargs=None, **overrides)`; see `QRDQNConfig` for
    the fields."""

    METRICS = ("step", "time", "loss", "q_mean", "epsilon", "steps_per_s", "episodes")

    def __init__(self, env, env_kwargs: dict | None = None, **overrides):
        self.env_kwargs = check_env_kwargs("QRDQN", env_kwargs)
        self.env, self.env_name, alias = resolve_env("QRDQN", env, self.env_kwargs)
        self.config = cfg = make_config("QRDQN", QRDQNConfig, PRESETS, alias, overrides)
        self._validate()
        self.device = torch.device(cfg.device)
        n_obs = int(np.prod(self.env.observation_space.shape))
        self.n_actions = n_actions = int(self.env.action_space.n)
        torch.manual_seed(cfg.seed)
        self.q_net = MLP(n_obs, cfg.hidden_sizes, n_actions * cfg.n_quantiles).to(self.device)
        self.target_net = copy.deepcopy(self.q_net).requires_grad_(False)
        adam_eps = cfg.adam_eps if cfg.adam_eps is not None else 0.01 / cfg.batch_size
        self.optimizer = torch.optim.Adam(self.q_net.parameters(), lr=cfg.learning_rate, eps=adam_eps,
                                          fused=True)
        self.buffer = ReplayBuffer(cfg.buffer_size, self.env.observation_space.shape, n_actions=n_actions,
                                   seed=cfg.seed, device=self.device)
        self.rng = np.random.default_rng(cfg.seed)  # exploration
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
            raise ValueError(f"QRDQN: needs a Discrete action space, got {space}")
        obs_space = self.env.observation_space
        if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
            raise ValueError(f"QRDQN: needs a flat Box observation space, got {obs_space}")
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
            (len(cfg.hidden_sizes) > 0 and all(int(h) >= 1 for h in cfg.hidden_sizes),
             f"hidden_sizes must be positive widths, got {cfg.hidden_sizes}"),
            (isinstance(cfg.n_quantiles, int) and cfg.n_quantiles >= 1,
             f"n_quantiles must be an integer >= 1, got {cfg.n_quantiles!r}"),
            (math.isfinite(cfg.kappa) and cfg.kappa >= 0, f"kappa must be finite and >= 0, got {cfg.kappa}"),
            (cfg.max_grad_norm is None or cfg.max_grad_norm > 0,
             f"max_grad_norm must be > 0 or None, got {cfg.max_grad_norm}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"QRDQN: {message}")

    # -- acting --------------------------------------------------------------------------------------

    @property
    def epsilon(self) -> float:
        """Linear decay from exploration_initial_eps to exploration_final_eps over exploration_steps."""
        cfg = self.config
        frac = min(1.0, self.num_timesteps / cfg.exploration_steps) if cfg.exploration_steps else 1.0
        return cfg.exploration_initial_eps + frac * (cfg.exploration_final_eps - cfg.exploration_initial_eps)

    def quantiles(self, obs, net: nn.Module | None = None) -> torch.Tensor:
        """theta(s, ., xi): (B, A, N) quantiles for a batch of observations (B, obs_dim), without gradient."""
        net = self.q_net if net is None else net
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
            return net(x.reshape(-1, x.shape[-1])).view(-1, self.n_actions, self.config.n_quantiles)

    def _greedy(self, obs: np.ndarray, net: nn.Module) -> np.ndarray:
        return self.quantiles(obs, net).mean(dim=2).argmax(dim=1).cpu().numpy()  # argmax_a q(s, a)

    def predict(self, obs, deterministic: bool = True):
        """Greedy action (int) for one observation, or an int64 array for a batch (B, obs_dim).

        deterministic=False acts epsilon-greedily with the current epsilon.
        """
        arr, batched = check_observation("QRDQN", obs, self.env.observation_space)
        actions = self._greedy(arr, self.q_net)
        if not deterministic:
            explore = self.rng.random(len(actions)) < self.epsilon
            actions = np.where(explore, self.rng.integers(self.n_actions, size=len(actions)), actions)
        return actions if batched else int(actions[0])

    def _act(self, obs: np.ndarray) -> int:
        """Algorithm 2.1 line 3: epsilon-greedy w.r.t. the online (or, optionally, the target) network."""
        if self.rng.random() < self.epsilon:
            return int(self.rng.integers(self.n_actions))
        net = self.target_net if self.config.act_with_target else self.q_net
        return int(self._greedy(obs, net)[0])

    # -- learning ------------------------------------------------------------------------------------

    def _train_step(self) -> tuple[float, float]:
        """One gradient step on a replay minibatch (Algorithm 2.1 lines 5-9). Returns (loss, mean q)."""
        cfg = self.config
        batch = self.buffer.sample(cfg.batch_size)
        shape = (cfg.batch_size, self.n_actions, cfg.n_quantiles)
        with torch.no_grad():
            next_quantiles = self.target_net(batch.next_obs).view(shape)  # (B, A, N)
            next_online = self.q_net(batch.next_obs).view(shape) if cfg.double_q else None  # (B, A, N)
        quantiles = self.q_net(batch.obs).view(shape)  # (B, A, N)
        loss = qrdqn_loss(quantiles, batch.actions, batch.rewards, next_quantiles, batch.terminated,
                          cfg.gamma, cfg.kappa, next_online)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(self.q_net.parameters(), cfg.max_grad_norm)
        self.optimizer.step()
        self.n_updates += 1
        loss_value = loss.item()
        if not math.isfinite(loss_value):
            raise FloatingPointError(f"QRDQN: non-finite loss {loss_value} at step {self.num_timesteps}")
        return loss_value, quantiles.detach().mean().item()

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
            raise ValueError(f"QRDQN.learn: total_steps must be >= 0, got {total_steps}")
        from tqdm.auto import tqdm

        cfg = self.config
        run_config = asdict(cfg) | {"agent": "QRDQN", "env": self.env_name, "env_kwargs": self.env_kwargs}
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
                    raise ValueError(f"QRDQN: at step {self.num_timesteps}: {err}") from None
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
                if t % cfg.target_update_interval == 0:  # Algorithm 2.1 lines 11-12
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
            "agent": "QRDQN",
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
            },
            "buffer": self.buffer.state_dict(),
        }

    def save(self, path) -> None:
        """Write `state_dict()` atomically; refuses to overwrite a good checkpoint with non-finite weights."""
        check_finite_parameters("QRDQN", {"q_net": self.q_net}, self.num_timesteps)
        atomic_torch_save(self.state_dict(), path)

    @classmethod
    def load(cls, path, env=None, load_buffer: bool = True, env_kwargs: dict | None = None) -> "QRDQN":
        """Restore a saved agent. `env` (alias, id or Env) defaults to the one it was trained on; `env_kwargs`
        default to the checkpoint's where `env` does, else to none (`env_kwargs={}`: the env's defaults).

        A checkpoint taken at an episode boundary (the periodic ones are) continues bit-identically; one
        taken mid-episode cannot restore the env's internal state, so the next step starts a new episode.
        """
        state = torch.load(path, weights_only=True)
        if state.get("agent") != "QRDQN":
            raise ValueError(f"QRDQN.load: {path} holds a {state.get('agent')!r} checkpoint, not QRDQN")
        if env is None:
            env = state["env_name"]
            if env_kwargs is None:  # absent in checkpoints from before env_kwargs: none
                env_kwargs = json.loads(state.get("env_kwargs", "{}"))
            if env is None:
                raise ValueError("QRDQN.load: the checkpoint's env cannot be rebuilt by name; pass env=")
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
        if load_buffer:
            agent.buffer.load_state_dict(state["buffer"])
        return agent


def main(argv=None) -> None:
    cli_main(QRDQN, QRDQNConfig, argv)


if __name__ == "__main__":
    main()
