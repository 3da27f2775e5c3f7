"""Helpers of the slow learning tests, shared by the agents' test files (import as `learning`).

The DQN family's CartPole tests (DQN, QR-DQN, IQN) ask whether the agent learns: on a majority of seeds 0-4,
does the last-20 mean reach the bound within 50k steps? Not every seed, and not at the last step: these
agents learn CartPole and then collapse on some runs (docs/results.md section 1; SB3's DQN does too), and
which runs collapse depends on the CPU's float kernels, so a seeded run is one sample per CPU family, not
one per seed. An agent that does not learn stays far below the bounds (a random policy averages about 22).
How the final policy compares is the job of the SB3 / sb3-contrib comparisons, which run both sides on the
same machine.
"""

import math

import numpy as np


def last20(episodes) -> float:
    """Mean return of the last 20 training episodes, from `agent.episodes` ((step, return, length) tuples)."""
    return float(np.mean([r for _, r, _ in episodes[-20:]]))


def best_last20(episodes) -> float:
    """Highest last-20 mean along the run: the mean of the best window of 20 consecutive training episodes."""
    returns = np.array([r for _, r, _ in episodes], dtype=float)
    if len(returns) < 20:
        return -math.inf
    windows = np.lib.stride_tricks.sliding_window_view(returns, 20).mean(axis=1)  # (n_episodes - 19,)
    return float(windows.max())


def reached_on_majority(values: dict, threshold: float) -> bool:
    """True iff more than half of the runs (seed -> value) have value >= threshold."""
    return 2 * sum(v >= threshold for v in values.values()) > len(values)


def last20_reaches(agent, threshold: float, max_steps: int) -> tuple[float, int]:
    """Train until the last-20 mean reaches `threshold`, at most `max_steps` more steps.

    Returns (last-20 mean, env steps done).
    """

    def keep_going(a):
        return not (len(a.episodes) >= 20 and last20(a.episodes) >= threshold)

    agent.learn(max_steps, callback=keep_going)
    return last20(agent.episodes), agent.num_timesteps


def last20_reaches_per_seed(make_agent, seeds, threshold: float, max_steps: int) -> dict:
    """`last20_reaches` for `make_agent(seed)` on each seed: seed -> last-20 mean when it stopped."""
    reached = {}
    for seed in seeds:
        agent = make_agent(seed)
        mean, steps = last20_reaches(agent, threshold, max_steps)
        print(f"{type(agent).__name__} seed {seed}: last-20 mean {mean:.1f} at step {steps}")
        reached[seed] = mean
    return reached


def eval_reaches(agent, threshold: float, max_steps: int, every: int = 2000, start: int = 6000):
    """Train `start` steps, then `every` steps at a time, with a 5-episode deterministic evaluation after
    each chunk, until an evaluation reaches `threshold` or `max_steps` are done.

    Returns (best evaluation mean, env steps done).
    """
    best = -math.inf
    while agent.num_timesteps < max_steps:
        agent.learn(start if agent.num_timesteps == 0 else every)
        best = max(best, float(agent.evaluate(5).mean()))
        if best >= threshold:
            break
    return best, agent.num_timesteps
