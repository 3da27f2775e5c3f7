"""The slow learning tests' helpers (tests/learning.py), checked on hand-made episode lists."""

import math

from learning import best_last20, last20, last20_reaches_per_seed, reached_on_majority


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
