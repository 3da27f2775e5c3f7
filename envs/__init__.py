"""Environments for dsac: short aliases for gymnasium ids, and the driving stand-ins.

`envs.make(name, **kwargs)` accepts an alias from `ALIASES` (``cartpole``, ``pendulum``, the driving
tasks) or any plain gymnasium id (``"MountainCar-v0"``). Unknown names raise a `ValueError` that lists
the aliases, so a typo never silently builds the wrong task.

Importing `envs` registers the four driving tasks with gymnasium under the ``dsac`` namespace
(``dsac/LaneKeepingRelative-v0``, ``dsac/LaneKeeping-v0``, ``dsac/CruiseControl-v0``,
``dsac/Combined-v0``). Registration uses string entry points, so highway-env is only imported when one
of them is built. Spec: docs/envs.md.
"""

from __future__ import annotations

import gymnasium as gym

# alias -> gymnasium id. Agent presets are keyed by these aliases.
ALIASES: dict[str, str] = {
    "cartpole": "CartPole-v1",
    "pendulum": "Pendulum-v1",
    "lanekeeping-relative": "dsac/LaneKeepingRelative-v0",
    "lanekeeping": "dsac/LaneKeeping-v0",
    "cruisecontrol": "dsac/CruiseControl-v0",
    "combined": "dsac/Combined-v0",
}

# gymnasium id -> entry point of the driving stand-ins (envs/driving.py)
DRIVING_ENTRY_POINTS: dict[str, str] = {
    "dsac/LaneKeepingRelative-v0": "envs.driving:LaneKeepingRelativeEnv",
    "dsac/LaneKeeping-v0": "envs.driving:LaneKeepingEnv",
    "dsac/CruiseControl-v0": "envs.driving:CruiseControlEnv",
    "dsac/Combined-v0": "envs.driving:CombinedEnv",
}


def _register() -> None:
    for env_id, entry_point in DRIVING_ENTRY_POINTS.items():
        if env_id not in gym.registry:
            # No max_episode_steps: the envs truncate themselves after config["duration"] steps.
            gym.register(id=env_id, entry_point=entry_point)


_register()


def resolve(name: str) -> str:
    """Return the gymnasium id for an alias or a registered gymnasium id; raise ValueError otherwise."""
    if not isinstance(name, str):
        raise TypeError(f"envs.make: env name must be a string, got {type(name).__name__}")
    if name in ALIASES:
        return ALIASES[name]
    if name in gym.registry:
        return name
    known = ", ".join(sorted(ALIASES))
    raise ValueError(
        f"envs.make: unknown environment {name!r}. Known aliases: {known}; "
        "or pass any registered gymnasium id (e.g. 'CartPole-v1')."
    )


def alias_of(name: str) -> str | None:
    """The alias naming `name` (an alias or a gymnasium id), or None when it has none."""
    if name in ALIASES:
        return name
    for alias, env_id in ALIASES.items():
        if env_id == name:
            return alias
    return None


def make(name: str, **kwargs) -> gym.Env:
    """Build an environment from an alias or a gymnasium id; kwargs go to `gymnasium.make`."""
    return gym.make(resolve(name), **kwargs)


__all__ = ["ALIASES", "DRIVING_ENTRY_POINTS", "alias_of", "make", "resolve"]
