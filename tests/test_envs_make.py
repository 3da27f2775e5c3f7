import gymnasium as gym
import pytest

import envs


def test_aliases_and_gym_ids():
    assert envs.make("cartpole").spec.id == "CartPole-v1"
    assert envs.make("CartPole-v1").spec.id == "CartPole-v1"
    assert envs.resolve("pendulum") == "Pendulum-v1"
    assert envs.alias_of("CartPole-v1") == "cartpole" and envs.alias_of("MountainCar-v0") is None
    assert isinstance(envs.make("MountainCar-v0"), gym.Env)


def test_unknown_name_lists_aliases():
    with pytest.raises(ValueError) as err:
        envs.make("cartpol")
    assert "cartpol" in str(err.value)
    for alias in envs.ALIASES:
        assert alias in str(err.value)
