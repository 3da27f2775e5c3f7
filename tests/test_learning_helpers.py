"""The slow learning tests' helpers (tests/learning.py), checked on hand-made episode lists."""

import math

import numpy as np
import pytest
from learning import (
    CARTPOLE_MARGIN,
    best_last20,
    last20,
    last20_reaches_per_seed,
    not_worse,
    reached_on_majority,
)


def episodes_of(returns):
    return [(10 * (i + 1), float(r), 10) for i, r in enumerate(returns)]


def test_best_last20_is_the_best_window_not_the_last():
    returns = list(range(1, 26)) + [0] * 20  # peak window: episodes 6-25, mean 15.5; the last 20 are 0
    assert best_last20(episodes_of(returns)) == 15.5
    assert last20(episodes_of(returns)) == 0.0


def test_best_last20_needs_20_episodes():
    assert best_last20(episodes_of([500] * 19)) == -math.inf
    assert best_last20(episodes_of([500] * 20)) == 500.0


def test_majority_is_more_than_half():
    assert reached_on_majority({0: 450, 1: 451, 2: 10}, 450)
    assert not reached_on_majority({0: 450, 1: 10}, 450)  # a tie is not a majority
    assert not reached_on_majority({0: 449.9, 1: 10, 2: 500}, 450)
    assert reached_on_majority({0: 500, 1: 10, 2: 500, 3: 500, 4: 10}, 450)


class Climber:
    """A fake agent whose episode returns climb by `rate` per episode, one 100-step episode per call."""

    def __init__(self, rate):
        self.rate, self.episodes, self.num_timesteps = rate, [], 0

    def learn(self, total_timesteps, callback=None):
        while self.num_timesteps < total_timesteps:
            self.num_timesteps += 100
            self.episodes.append((self.num_timesteps, self.rate * len(self.episodes), 100))
            if callback is not None and not callback(self):
                break
        return self


def test_last20_reaches_per_seed_stops_each_run_at_the_bound():
    reached = last20_reaches_per_seed(lambda seed: Climber(rate=seed), (0, 1, 2), 30, 10_000)
    assert reached[0] == 0.0  # never climbs: runs all 100 episodes
    assert reached[1] == 30.5  # episodes 21-40 (returns 21-40) are the first window >= 30
    assert reached[2] == 31.0  # returns 2 * (6..25)
    assert reached_on_majority(reached, 30)


EPYC_QRDQN = [500.0, 460.9, 479.65, 223.9, 486.05]  # ours, seeds 0-4 (README: the failed comparison)
EPYC_SB3_CONTRIB = [500.0, 470.45, 491.4, 482.9, 492.2]


def test_not_worse_p_value_by_hand():
    # ours + 0 = [1, 2] below both of [3, 4]: U = 0, the lowest of C(4, 2) = 6 equally likely splits
    assert not_worse([1, 2], [3, 4], margin=0) == (True, pytest.approx(1 / 6))
    # [1, 4] against [2, 3]: U = 2 (4 beats both); splits with U <= 2: U = 0, 1, 2 -> 1 + 1 + 2 = 4 of 6
    assert not_worse([1, 4], [2, 3], margin=0)[1] == pytest.approx(4 / 6)
    # a tie counts one half: [1, 3] against [3, 4] has U = 0.5; of the six splits of {1, 3, 3, 4} only the
    # two that take 1 and a 3 are as low, so p = 2 / 6
    assert not_worse([1, 3], [3, 4], margin=0)[1] == pytest.approx(2 / 6)


def test_not_worse_fails_an_agent_that_does_not_learn():
    passed, p = not_worse([22.0, 25.0, 19.5, 30.0, 21.0], EPYC_SB3_CONTRIB, margin=25)
    assert not passed and p == pytest.approx(1 / 252)


def test_not_worse_fails_only_beyond_the_margin():
    theirs = np.array(EPYC_SB3_CONTRIB)
    assert not not_worse(theirs - 40, theirs, margin=25)[0]  # worse by 40 on every seed
    assert not_worse(theirs - 20, theirs, margin=25)[0]  # worse by 20: within the margin
    assert not_worse(theirs - 40, theirs, margin=50)[0]
    assert not_worse(theirs, theirs, margin=0)[0]


def test_one_collapsed_seed_no_longer_fails_the_comparison():
    # the old bound, mean(theirs) - sd(theirs) = 477.7, failed these five runs (mean 430.1)
    assert np.mean(EPYC_QRDQN) < np.mean(EPYC_SB3_CONTRIB) - np.std(EPYC_SB3_CONTRIB)
    passed, p = not_worse(EPYC_QRDQN, EPYC_SB3_CONTRIB, margin=CARTPOLE_MARGIN)
    assert passed and p == pytest.approx(0.5)
    # five runs a side show only so much: four collapses and a 470 fail (ours + 10 wins 1 of the 25 pairs,
    # p = 2/252), four collapses and a 500 pass (5 of 25 pairs; 19 of the 252 splits have U <= 5)
    passed, p = not_worse([470.0, 223.9, 180.0, 250.0, 150.0], EPYC_SB3_CONTRIB, margin=CARTPOLE_MARGIN)
    assert not passed and p == pytest.approx(2 / 252)
    passed, p = not_worse([500.0, 223.9, 180.0, 250.0, 150.0], EPYC_SB3_CONTRIB, margin=CARTPOLE_MARGIN)
    assert passed and p == pytest.approx(19 / 252)


@pytest.mark.parametrize(
    "ours, theirs", [([1.0], [1.0, 2.0]), ([[1.0, 2.0]], [1.0, 2.0]), ([1.0, np.nan], [1.0, 2.0])]
)
def test_not_worse_rejects_bad_samples(ours, theirs):
    with pytest.raises(ValueError, match="^not_worse"):
        not_worse(ours, theirs, margin=1)
