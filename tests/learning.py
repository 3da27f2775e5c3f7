"""Helpers of the slow learning tests, shared by the agents' test files (import as `learning`)."""

import math

import numpy as np


def last20(episodes) -> float:
    """Mean return of the last 20 training episodes, from `agent.episodes` ((step, return, length) tuples)."""
    return float(np.mean([r for _, r, _ in episodes[-20:]]))


def last20_reaches(agent, threshold: float, max_steps: int) -> tuple[float, int]:
    """Train until the last-20 mean reaches `threshold`, at most `max_steps` more steps.

    Returns (last-20 mean, env steps done).
    """

    def keep_going(a):
        return not (len(a.episodes) >= 20 and last20(a.episodes) >= threshold)

    agent.learn(max_steps, callback=keep_going)
    return last20(agent.episodes), agent.num_timesteps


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
