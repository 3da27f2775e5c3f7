"""Training throughput of dsac agents against their Stable-Baselines3 counterparts.

Env steps per second, learning included, with identical hyperparameters. Runs alternate (ours, SB3,
ours, SB3, ...) in one invocation, so both see the same machine load; the ratio of medians is printed.

    python scripts/bench.py --pair dqn --steps 5000 --repeats 3 --threads 1

Each pair maps a dsac agent and its config to the SB3 / sb3-contrib class and the equivalent keyword
arguments. New agents add a pair in `PAIRS`.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch


def dqn_pair(steps: int):
    """DQN, thesis Table A.1 on CartPole-v1, against SB3 DQN with the same settings."""
    from stable_baselines3 import DQN as SB3DQN

    from dsac import DQN

    def ours(seed):
        return DQN("cartpole", seed=seed, loss="huber")

    def theirs(seed):
        import gymnasium as gym

        return SB3DQN(
            "MlpPolicy", gym.make("CartPole-v1"), learning_rate=2.5e-4, buffer_size=10_000,
            learning_starts=257, batch_size=256, gamma=0.99, train_freq=1, gradient_steps=1,
            target_update_interval=100, exploration_initial_eps=1.0, exploration_final_eps=0.05,
            exploration_fraction=min(1.0, 5000 / steps), max_grad_norm=1e10,
            policy_kwargs=dict(net_arch=[128, 128]), seed=seed, device="cpu", verbose=0,
        )

    return ours, theirs, "CartPole-v1"


PAIRS = {"dqn": dqn_pair}


def time_learn(model, steps: int) -> float:
    start = time.perf_counter()
    model.learn(steps)
    return steps / (time.perf_counter() - start)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pair", choices=sorted(PAIRS), default="dqn")
    parser.add_argument("--steps", type=int, default=5000, help="env steps per timed run")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per side")
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads for both sides")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    ours, theirs, env_name = PAIRS[args.pair](args.steps)
    rates = {"dsac": [], "sb3": []}
    for rep in range(args.repeats):
        rates["dsac"].append(time_learn(ours(rep), args.steps))
        rates["sb3"].append(time_learn(theirs(rep), args.steps))
        print(f"repeat {rep}: dsac {rates['dsac'][-1]:.0f} steps/s, sb3 {rates['sb3'][-1]:.0f} steps/s", flush=True)
    ours_med, theirs_med = statistics.median(rates["dsac"]), statistics.median(rates["sb3"])
    print(f"{args.pair} on {env_name}, {args.steps} steps x {args.repeats}, torch threads {args.threads}: "
          f"dsac {ours_med:.0f} steps/s, sb3 {theirs_med:.0f} steps/s, ratio {ours_med / theirs_med:.2f}x")


if __name__ == "__main__":
    main()
