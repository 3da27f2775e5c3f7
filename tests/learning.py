"""Helpers of the slow learning tests, shared by the agents' test files (import as `learning`).

The DQN family's CartPole tests (DQN, QR-DQN, IQN) ask whether the agent learns: on a majority of seeds 0-4,
does the last-20 mean reach the bound within 50k steps? Not every seed, and not at the last step: these
agents learn CartPole and then collapse on some runs (docs/results.md section 1; SB3's DQN does too), and
which runs collapse depends on the CPU's float kernels, so a seeded run is one sample per CPU family, not
one per seed. An agent that does not learn stays far below the bounds (a random policy averages about 22).
How the final policy compares is the job of the SB3 / sb3-contrib comparisons, which run both sides on the
same machine.

The CartPole comparisons with SB3 and sb3-contrib (DQN, QR-DQN) fail only on evidence that ours is worse
(`not_worse`): a one-sided Mann-Whitney test of "ours + margin is not below theirs" at alpha = 0.05. They
used to ask mean(ours) >= mean(theirs) - sd(theirs). That bound uses only the other side's spread, so one
collapsed seed out of five failed it whenever the other side's five runs happened to lie close together.
On an AMD EPYC, QR-DQN's comparison failed that way: ours 500.0, 460.9, 479.7, 223.9, 486.1; sb3-contrib's
500.0, 470.5, 491.4, 482.9, 492.2, so the bound was 477.7. A rank test does not let one run's size decide.
Under equal distributions it fails at most 5% of the time. With 5 runs a side it fails when ours + margin
beats theirs in at most 4 of the 25 pairs, for example an agent that does not learn (p = 1/252). The SAC and
TQC comparisons (Pendulum, 2 seeds a side) keep their mean - spread bound: with 2 runs a side the smallest
p of a rank test is 1/6, so it could never fail.
"""

import math

import numpy as np
from scipy import stats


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


# A CartPole comparison's margin: 2% of the maximum return (500). Resampling 5-vs-5 comparisons from 15 runs
# a side of QR-DQN and sb3-contrib (README), it failed 1% of comparisons between equal sides and 50% when
# ours was 50 worse on every run; a margin of 25 failed 0.1% and 38%.
CARTPOLE_MARGIN = 10.0


def not_worse(ours, theirs, margin: float, alpha: float = 0.05) -> tuple[bool, float]:
    """Non-inferiority by ranks: False iff the data show ours is worse than theirs by more than `margin`.

    One-sided Mann-Whitney U test of H0 "ours + margin is not stochastically smaller than theirs" against
    "it is", with the exact permutation distribution (ties included).
    Returns (passed, p), where passed is p >= alpha.
    """
    ours, theirs = np.asarray(ours, dtype=float), np.asarray(theirs, dtype=float)
    if ours.ndim != 1 or theirs.ndim != 1 or len(ours) < 2 or len(theirs) < 2:
        raise ValueError(f"not_worse needs two 1-d samples of 2 or more runs, got shapes {ours.shape} and "
                         f"{theirs.shape}")
    if not (np.isfinite(ours).all() and np.isfinite(theirs).all()):
        raise ValueError(f"not_worse got non-finite results: ours {ours}, theirs {theirs}")
    exact = stats.PermutationMethod(n_resamples=np.inf)  # all C(n+m, n) splits: 252 for 5 and 5
    p = float(stats.mannwhitneyu(ours + margin, theirs, alternative="less", method=exact).pvalue)
    return p >= alpha, p
