"""What the critic of a continuous-action run says along its greedy episode: is the actor or the critic wrong?

    python scripts/probe_critic.py results/driving/lanekeeping/iqnsac/seed1 [--seed 10000] [--last 40]
        [--grid 401] [--out results/driving/plots/probe-iqnsac-seed1]

When a greedy policy ends an episode where the env's reference controller (`envs.controllers`) would not,
either the actor does not find the critic's best action or the critic does not rate the controller's
action higher. This replays one greedy episode of a run's `checkpoint.pt` (env seed `--seed`) and at every
step records:

- the actor's action a_pi (deterministic: the tanh of the Gaussian mean) and the controller's a_ctrl,
- q(s, a_pi) and q(s, a_ctrl): the value the actor maximises, i.e. SAC's min over its critics (Algorithm 3.1
  line 10), QRSAC's mean over the quantiles (and critics, per `critic_rule`), IQNSAC's mean over the
  `num_quantile_samples` fraction midpoints (a fixed set, so that probes do not vary),
- the critic's own argmax over `--grid` actions evenly spaced in the action space (1-D actions only;
  for more dimensions only the first is swept, the others held at a_pi's).

If the argmax sits on a_pi, the actor has found its critic's optimum and a wrong exit is the critic's.
q(s, a_ctrl) < q(s, a_pi) there is no proof that the critic is wrong: q is the value of acting once and
then following the (stochastic) policy, which may fail after either action. Writes `<out>/probe.csv` (one
row per step) and prints the last `--last` steps. Checkpoints are not tracked in git, so this runs where the
run was trained (as scripts/evaluate.py). One torch thread (`--threads`).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

FIELDS = ("step", "distance", "reward", "a_pi", "a_ctrl", "q_pi", "q_ctrl", "argmax", "q_max", "q_min")


def critic_value(agent, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The value the agent's actor maximises, for obs (B, obs_dim) and env actions (B, d): (B,)."""
    import dsac.qrsac

    name = type(agent).__name__
    if name == "SAC":
        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=torch.float32, device=agent.device)
            a = (torch.as_tensor(actions, dtype=torch.float32, device=agent.device) - agent.action_loc) \
                / agent.action_scale  # (B, d) in [-1, 1]
            q = agent.critic(torch.cat([x, a], dim=-1)).squeeze(-1).float()  # (K, B)
            return q.min(dim=0).values.cpu().numpy()  # Algorithm 3.1 line 10
    if name == "QRSAC":
        q = agent.quantiles(obs, actions).float()  # (K, B, N)
        return dsac.qrsac.critic_mean(q.mean(dim=-1), agent.rule).cpu().numpy()
    if name == "IQNSAC":
        taus = agent.actor_midpoints.unsqueeze(0)  # (1, N): beta(tau_i), the actor's `midpoints` fractions
        q = agent.quantiles(obs, actions, taus).float()  # (K, B, N)
        return dsac.qrsac.critic_mean(q.mean(dim=-1), agent.rule).cpu().numpy()
    raise ValueError(f"probe_critic: {name} is not a continuous-action agent with a critic over (s, a) "
                     f"(SAC, QRSAC or IQNSAC)")


def probe(agent, env, controller, env_seed: int, grid: int) -> list[dict]:
    """One greedy episode; one row per step (see the module docstring)."""
    space = env.action_space
    sweep = np.linspace(space.low[0], space.high[0], grid, dtype=np.float32)  # (G,)
    obs, info = env.reset(seed=env_seed)
    rows, done, step = [], False, 0
    while not done:
        obs = np.asarray(obs, dtype=np.float32)
        a_pi = np.asarray(agent.predict(obs, deterministic=True)[0], dtype=np.float32).reshape(-1)  # (d,)
        a_ctrl = np.asarray(controller(obs), dtype=np.float32).reshape(-1)
        candidates = np.repeat(a_pi[None], grid, axis=0)  # (G, d): the first dimension swept
        candidates[:, 0] = sweep
        q_pair = critic_value(agent, np.stack([obs, obs]), np.stack([a_pi, a_ctrl]))
        q_sweep = critic_value(agent, np.repeat(obs[None], grid, axis=0), candidates)  # (G,)
        row = {"step": step, "distance": info.get("distance", ""), "a_pi": float(a_pi[0]),
               "a_ctrl": float(a_ctrl[0]), "q_pi": float(q_pair[0]), "q_ctrl": float(q_pair[1]),
               "argmax": float(sweep[q_sweep.argmax()]), "q_max": float(q_sweep.max()),
               "q_min": float(q_sweep.min())}
        obs, reward, terminated, truncated, info = env.step(a_pi)
        row["reward"] = float(reward)
        rows.append(row)
        done, step = terminated or truncated, step + 1
    rows[-1]["end"] = info.get("cause") or ("truncated" if truncated else "terminated")
    distance = info.get("distance")
    rows[-1]["end_distance"] = "" if distance is None else f"{distance:.1f} m"
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a run dir with checkpoint.pt and config.json")
    parser.add_argument("--seed", type=int, default=10000,
                        help="env seed of the episode (scripts/evaluate.py's first)")
    parser.add_argument("--grid", type=int, default=401,
                        help="actions swept for the critic's argmax, evenly over the action space (>= 2)")
    parser.add_argument("--last", type=int, default=40, help="steps printed, from the episode's end")
    parser.add_argument("--out", type=Path, help="folder for probe.csv (default: print only)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args(argv)
    if args.grid < 2:
        parser.error(f"--grid must be >= 2, got {args.grid}")
    checkpoint = args.run_dir / "checkpoint.pt"
    if not checkpoint.exists():
        sys.exit(f"probe_critic: no {checkpoint} (checkpoints are not tracked; re-run the experiment here)")
    torch.set_num_threads(args.threads)
    import dsac
    from envs.controllers import make_controller

    config = json.loads((args.run_dir / "config.json").read_text())
    agent = getattr(dsac, config["agent"]).load(checkpoint, load_buffer=False)
    env_name = config["env"]
    rows = probe(agent, agent.env, make_controller(env_name), args.seed, args.grid)  # as scripts/evaluate.py
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        with open(args.out / "probe.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=FIELDS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
    end = rows[-1]
    print(f"{args.run_dir}: {len(rows)} steps, return {sum(r['reward'] for r in rows):.1f}, "
          f"ended by {end['end']} {end['end_distance']}".rstrip())
    print("| step | distance [m] | a_pi | a_ctrl | q(s, a_pi) | q(s, a_ctrl) | critic argmax | q range |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows[-args.last:]:
        d = f"{r['distance']:.1f}" if r["distance"] != "" else ""
        print(f"| {r['step']} | {d} | {r['a_pi']:+.3f} | {r['a_ctrl']:+.3f} | {r['q_pi']:.2f} | "
              f"{r['q_ctrl']:.2f} | {r['argmax']:+.3f} | {r['q_max'] - r['q_min']:.2f} |")


if __name__ == "__main__":
    main()
