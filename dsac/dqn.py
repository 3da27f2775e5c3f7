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

Not in the thesis: advantage learning (`advantage_learning` = alpha > 0; Bellemare et al., 2016,
"Increasing the action gap"). The target of line 6 loses alpha times the action gap of a_i at s_i under
the target network,

    y_i = r_i + gamma (1 - d_i) max_a' q(s'_i, a', theta^-)
          - alpha (max_b q(s_i, b, theta^-) - q(s_i, a_i, theta^-)),

which keeps the greedy action's value and widens the gaps to the others (at the fixed point, 1 / (1 - alpha)
times the gaps of the Bellman backups: 10x at alpha = 0.9). It tests whether a small action gap is what traps
the cruise-control DQN at rest (docs/results.md section 3). alpha = 0 (default) is Algorithm 1.4 and runs
exactly its code path.

Speed (`cache_target_values`, the same targets up to float rounding): theta^- is fixed for C steps, so
max_a' q(s', a', theta^-) of a stored transition is a constant between two copies. Right after each copy
it is computed once for the whole buffer (and for each new transition as it is stored), instead of one
target forward per minibatch. With the CartPole preset (C=100, batch 256, buffer 10000) that is 10100
rows of target forward per C steps instead of 25600; where it would be more work (small C, large buffer)
the per-minibatch forward is used. With the cache, the target y is computed in numpy (the same bits) and
s' is not read. Acting and each cache entry use a one-row numpy forward on views of the live weights.
numpy's OpenBLAS picks its matmul kernel for the CPU it runs on, and kernels round differently, so a
seeded DQN run repeats bit for bit on one machine but can take another path on a CPU that gets another
kernel (docs/results.md section 3: on cruise control the torch-only QR-DQN repeated across machines,
DQN did not; `OPENBLAS_CORETYPE=Sandybridge` changes DQN's first episode here).

This file is also the reference for the agent contract that every dsac agent follows (constructor
errors, learn / predict / evaluate, bit-identical save / load, run directory, CLI); the helpers marked
"Copied from" in the other agent files are copies of the ones defined here.

Run: python -m dsac.dqn --env cartpole --total-steps 50000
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
    device: str = "cpu"
    """Torch device."""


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
    """TD loss of thesis Algorithm 1.4 line 6.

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


# ----------------------------------------------------------------------------------------------------
# Helpers of the agent contract. Other agent files copy these verbatim ("Copied from dsac.dqn.<name>").
# ----------------------------------------------------------------------------------------------------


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


class DQN:
    """DQN agent (thesis Algorithm 1.4). `DQN(env, env_kwargs=None, **overrides)`; see `DQNConfig` for the
    fields. `env_kwargs` go to `gymnasium.make` with an env name (the eval env and `load` use them too)."""

    METRICS = ("step", "time", "loss", "q_mean", "epsilon", "steps_per_s", "episodes")

    def __init__(self, env, env_kwargs: dict | None = None, **overrides):
        self.env_kwargs = check_env_kwargs("DQN", env_kwargs)
        self.env, self.env_name, alias = resolve_env("DQN", env, self.env_kwargs)
        self.config = cfg = make_config("DQN", DQNConfig, PRESETS, alias, overrides)
        self._validate()
        self.device = torch.device(cfg.device)
        n_obs = int(np.prod(self.env.observation_space.shape))
        n_actions = int(self.env.action_space.n)
        torch.manual_seed(cfg.seed)
        self.q_net = MLP(n_obs, cfg.hidden_sizes, n_actions).to(self.device)
        self.target_net = copy.deepcopy(self.q_net).requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.q_net.parameters(), lr=cfg.learning_rate, fused=True)
        self.buffer = ReplayBuffer(cfg.buffer_size, self.env.observation_space.shape, n_actions=n_actions,
                                   seed=cfg.seed, device=self.device)
        self.rng = np.random.default_rng(cfg.seed)  # exploration
        # max_a' q(s', a', theta^-) per buffer slot, valid for the current target net (`cache_target_values`);
        # used where one pass over the buffer per copy costs fewer rows than a target forward per minibatch
        self._target_values = np.zeros(cfg.buffer_size, dtype=np.float32)
        # with advantage learning: max_b q(s, b, theta^-) - q(s, a, theta^-) per slot, cached alike
        self._target_gaps = np.zeros(cfg.buffer_size if cfg.advantage_learning else 0, dtype=np.float32)
        rows_per_copy = cfg.target_update_interval * cfg.batch_size * cfg.gradient_steps / cfg.train_freq
        self._use_target_cache = cfg.cache_target_values and cfg.buffer_size < rows_per_copy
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
        self._numpy_views: dict = {}  # id(net) -> (parameters, their data pointers, numpy views); `_q_one`

    def _validate(self) -> None:
        cfg, space = self.config, self.env.action_space
        if not isinstance(space, gym.spaces.Discrete):
            raise ValueError(f"DQN: needs a Discrete action space, got {space}")
        obs_space = self.env.observation_space
        if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
            raise ValueError(f"DQN: needs a flat Box observation space, got {obs_space}")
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
            (0.0 <= cfg.exploration_initial_eps <= 1.0, "exploration_initial_eps must be in [0, 1]"),
            (0.0 <= cfg.exploration_final_eps <= 1.0, "exploration_final_eps must be in [0, 1]"),
            (cfg.exploration_steps >= 0, f"exploration_steps must be >= 0, got {cfg.exploration_steps}"),
            (len(cfg.hidden_sizes) > 0 and all(int(h) >= 1 for h in cfg.hidden_sizes),
             f"hidden_sizes must be positive widths, got {cfg.hidden_sizes}"),
            (cfg.loss in ("mse", "huber"), f"loss must be 'mse' or 'huber', got {cfg.loss!r}"),
            (cfg.max_grad_norm is None or cfg.max_grad_norm > 0,
             f"max_grad_norm must be > 0 or None, got {cfg.max_grad_norm}"),
            (0.0 <= cfg.advantage_learning < 1.0,
             f"advantage_learning must be in [0, 1), got {cfg.advantage_learning}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"DQN: {message}")

    # -- acting --------------------------------------------------------------------------------------

    @property
    def epsilon(self) -> float:
        """Linear decay from exploration_initial_eps to exploration_final_eps over exploration_steps."""
        cfg = self.config
        frac = min(1.0, self.num_timesteps / cfg.exploration_steps) if cfg.exploration_steps else 1.0
        return cfg.exploration_initial_eps + frac * (cfg.exploration_final_eps - cfg.exploration_initial_eps)

    def _greedy(self, obs: np.ndarray, net: nn.Module) -> np.ndarray:
        with torch.no_grad():
            q = net(torch.as_tensor(obs, device=self.device).reshape(-1, obs.shape[-1]))  # (B, A)
        return q.argmax(dim=1).cpu().numpy()

    def predict(self, obs, deterministic: bool = True):
        """Greedy action (int) for one observation, or an int64 array for a batch (B, obs_dim).

        deterministic=False acts epsilon-greedily with the current epsilon.
        """
        arr, batched = check_observation("DQN", obs, self.env.observation_space)
        actions = self._greedy(arr, self.q_net)
        if not deterministic:
            explore = self.rng.random(len(actions)) < self.epsilon
            actions = np.where(explore, self.rng.integers(self.env.action_space.n, size=len(actions)),
                               actions)
        return actions if batched else int(actions[0])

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

    def _act(self, obs: np.ndarray) -> int:
        """Algorithm 1.4 line 3: epsilon-greedy w.r.t. the online (or, optionally, the target) network."""
        if self.rng.random() < self.epsilon:
            return int(self.rng.integers(self.env.action_space.n))
        net = self.target_net if self.config.act_with_target else self.q_net
        return int(np.argmax(self._q_one(obs, net)))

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

    # -- learning ------------------------------------------------------------------------------------

    def _train_step(self) -> tuple[float, float]:
        """One gradient step on a replay minibatch (Algorithm 1.4 lines 5-7). Returns (loss, mean q)."""
        cfg = self.config
        buf = self.buffer
        indices = buf.sample_indices(cfg.batch_size)  # (B,)
        if self._use_target_cache:  # y in numpy from the cached max_a' q(s', a', theta^-); s' is not read
            obs = torch.from_numpy(np.take(buf.obs, indices, axis=0)).to(self.device)  # (B, obs_dim)
            actions = torch.from_numpy(np.take(buf.actions, indices)).to(self.device)  # (B,)
            target = dqn_target(np.take(buf.rewards, indices), np.take(self._target_values, indices),
                                np.take(buf.terminated, indices), cfg.gamma)  # (B,)
            if cfg.advantage_learning:
                target = advantage_learning_target(target, np.take(self._target_gaps, indices),
                                                   cfg.advantage_learning)  # (B,)
            target = torch.from_numpy(target).to(self.device)
        else:
            batch = buf.take(indices)
            obs, actions = batch.obs, batch.actions
            with torch.no_grad():
                next_v = self.target_net(batch.next_obs).max(dim=1).values  # (B,)
                target = dqn_target(batch.rewards, next_v, batch.terminated, cfg.gamma)  # (B,)
                if cfg.advantage_learning:
                    gap = action_gap(self.target_net(obs), actions)  # (B,)
                    target = advantage_learning_target(target, gap, cfg.advantage_learning)
        q = self.q_net(obs)  # (B, A)
        loss = dqn_loss(q, actions, target, cfg.loss)
        for p in self.q_net.parameters():  # optimizer.zero_grad(set_to_none=True), without its overhead
            p.grad = None
        loss.backward()
        if cfg.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(self.q_net.parameters(), cfg.max_grad_norm)
        fused_adam_step(self.optimizer)
        self.n_updates += 1
        loss_value = loss.item()
        if not math.isfinite(loss_value):
            raise FloatingPointError(f"DQN: non-finite loss {loss_value} at step {self.num_timesteps}")
        return loss_value, q.detach().mean().item()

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
            raise ValueError(f"DQN.learn: total_steps must be >= 0, got {total_steps}")
        from tqdm.auto import tqdm

        cfg = self.config
        run_config = asdict(cfg) | {"agent": "DQN", "env": self.env_name, "env_kwargs": self.env_kwargs}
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
                    slot = self.buffer.add(self._obs, action, reward, next_obs, terminated)
                except ValueError as err:
                    raise ValueError(f"DQN: at step {self.num_timesteps}: {err}") from None
                self._episode_return += float(reward)
                self._episode_length += 1
                if self._use_target_cache and cfg.advantage_learning:
                    q_target = self._q_one(self._obs, self.target_net)  # (A,) at s_t
                    self._target_gaps[slot] = q_target.max() - q_target[action]
                self._obs = np.asarray(next_obs, dtype=np.float32)
                if self._use_target_cache:
                    self._target_values[slot] = self._q_one(self._obs, self.target_net).max()
                t = self.num_timesteps
                ready = t >= cfg.learning_starts and len(self.buffer) >= cfg.batch_size  # needs a batch
                if ready and t % cfg.train_freq == 0:
                    for _ in range(cfg.gradient_steps):
                        loss, q_mean = self._train_step()
                        losses.append(loss)
                        q_means.append(q_mean)
                if t % cfg.target_update_interval == 0:  # Algorithm 1.4 lines 9-10
                    self.target_net.load_state_dict(self.q_net.state_dict())
                    if self._use_target_cache:
                        self._refresh_target_values()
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
            "agent": "DQN",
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
            "target_values": torch.from_numpy(self._target_values[:self.buffer.size].copy()),
            "target_gaps": torch.from_numpy(self._target_gaps[:self.buffer.size].copy()),
        }

    def save(self, path) -> None:
        """Write `state_dict()` atomically; refuses to overwrite a good checkpoint with non-finite weights."""
        check_finite_parameters("DQN", {"q_net": self.q_net}, self.num_timesteps)
        atomic_torch_save(self.state_dict(), path)

    @classmethod
    def load(cls, path, env=None, load_buffer: bool = True, env_kwargs: dict | None = None) -> "DQN":
        """Restore a saved agent. `env` (alias, id or Env) defaults to the one it was trained on; `env_kwargs`
        default to the checkpoint's where `env` does, else to none (`env_kwargs={}`: the env's defaults).

        A checkpoint taken at an episode boundary (the periodic ones are) continues bit-identically; one
        taken mid-episode cannot restore the env's internal state, so the next step starts a new episode.
        """
        state = torch.load(path, weights_only=True)
        if state.get("agent") != "DQN":
            raise ValueError(f"DQN.load: {path} holds a {state.get('agent')!r} checkpoint, not DQN")
        if env is None:
            env = state["env_name"]
            if env_kwargs is None:  # absent in checkpoints from before env_kwargs: none
                env_kwargs = json.loads(state.get("env_kwargs", "{}"))
            if env is None:
                raise ValueError("DQN.load: the checkpoint's env cannot be rebuilt by name; pass env=")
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
            if "target_values" in state:
                agent._target_values[:agent.buffer.size] = state["target_values"].numpy()
                if agent.config.advantage_learning:
                    agent._target_gaps[:agent.buffer.size] = state["target_gaps"].numpy()
            elif agent._use_target_cache:  # a checkpoint from before the cache
                agent._refresh_target_values()
        return agent


def main(argv=None) -> None:
    cli_main(DQN, DQNConfig, argv)


if __name__ == "__main__":
    main()
