"""Random-action throughput of the driving stand-ins (steps/s), optionally vs stock highway-env.

    python scripts/bench_envs.py                 # ~2 s per env
    python scripts/bench_envs.py --seconds 5 --stock lane-keeping-v0 racetrack-v0

Each env is built with `envs.make` (i.e. through gymnasium's default wrappers) and stepped with
`env.action_space.sample()`, resetting whenever an episode ends; resets are included in the time.
The second column replays 4096 pre-sampled actions instead, so it shows the env's own cost without
gymnasium's `Box.sample()` (about 20 us per call, most of a continuous env's step time here).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import gymnasium as gym  # noqa: E402

import envs  # noqa: E402

DRIVING = ("lanekeeping-relative", "lanekeeping", "cruisecontrol", "combined")


def bench(env: gym.Env, seconds: float, seed: int = 0, presampled: bool = False) -> tuple[float, int, float]:
    """(steps/s, steps, mean episode length) over about `seconds` of wall time."""
    env.reset(seed=seed)
    env.action_space.seed(seed)
    if presampled:
        actions = [env.action_space.sample() for _ in range(4096)]
        it = iter(range(1 << 62))
        sample = lambda: actions[next(it) & 4095]  # noqa: E731
    else:
        sample = env.action_space.sample
    step = env.step
    steps = episodes = 0
    ep_len = 0
    lengths = []
    t0 = time.perf_counter()
    deadline = t0 + seconds
    while True:
        for _ in range(200):
            _, _, terminated, truncated, _ = step(sample())
            steps += 1
            ep_len += 1
            if terminated or truncated:
                env.reset()
                episodes += 1
                lengths.append(ep_len)
                ep_len = 0
        if time.perf_counter() >= deadline:
            break
    dt = time.perf_counter() - t0
    mean_len = sum(lengths) / len(lengths) if lengths else float(ep_len)
    return steps / dt, steps, mean_len


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=2.0, help="wall time per env")
    p.add_argument("--envs", nargs="*", default=list(DRIVING), help="aliases or gymnasium ids")
    p.add_argument(
        "--stock",
        nargs="*",
        default=[],
        help="stock highway-env ids to compare (e.g. lane-keeping-v0 racetrack-v0)",
    )
    args = p.parse_args(argv)

    def row(name: str, make) -> tuple:
        env = make()
        sps, steps, mean_len = bench(env, args.seconds)
        sps_pre, _, _ = bench(env, args.seconds, presampled=True)
        env.close()
        return name, sps, sps_pre, steps, mean_len

    rows = [row(name, lambda n=name: envs.make(n)) for name in args.envs]
    if args.stock:
        import highway_env  # noqa: F401  (registers the stock envs)

        def make_stock(env_id: str):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return gym.make(env_id)

        rows += [row(env_id, lambda i=env_id: make_stock(i)) for env_id in args.stock]

    print(f"{'env':<24} {'steps/s':>10} {'presampled':>11} {'steps':>8} {'mean ep len':>12}")
    for name, sps, sps_pre, steps, mean_len in rows:
        print(f"{name:<24} {sps:>10.0f} {sps_pre:>11.0f} {steps:>8d} {mean_len:>12.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
