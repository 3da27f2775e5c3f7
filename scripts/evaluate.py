"""Roll out the final policies of an experiment and report how and where their episodes end.

    python scripts/evaluate.py results/<experiment> [--envs lanekeeping] [--algos sac qrsac] [--episodes 5]
        [--variants qrsac "qrsac [critic_hidden_sizes=512-512-512]"]

A learning curve says how much return a run collects, not why an episode stops. This loads each run's
`checkpoint.pt` (a finished run's final one) as the agent class named in `config.json`, plays
`--episodes` episodes on env seeds `--seed`, `--seed` + 1, ... (10000 on, away from the small training
seeds), greedy by default (`--stochastic` samples the policy as in training), and records for every
episode its return, length, whether it was terminated or truncated, and the driving envs' `info` fields
`cause` (why it ended: off_lane, lateral_accel, heading, collision with the barrier or the lead car;
"truncated" at the time limit) and `distance` (metres along the route). On cruise control it also
records `standstill`, the longest run of steps at rest (below 0.5 m/s) before the brake line, and
`line_speed`, the speed [m/s] at the first step past the line (docs/results.md section 3, the standstill
trap); both are empty on the other envs, and `line_speed` also where the car never reaches the line.

Each run plays on the env it was trained on, built with the run's own env kwargs (`--env-kwargs` of the
agent CLI); `--env-kwargs JSON` builds it with those instead, e.g. `--env-kwargs '{}'` for the env's defaults,
so a policy trained on a changed reward can be scored on the standard one.

`--record-steps` also writes `<out>/steps.csv`, one row per step of every episode: the observation the
policy saw (`obs.<name>` columns, the env's `OBS_NAMES`), the action it took (`action` for a discrete
space, `action.<i>` for a continuous one), the reward and the distance; and prints how often each run
chose each discrete action (or the mean and spread of each continuous action component) and its longest
run of one discrete action (docs/results.md section 4: greedy IQN policies on lanekeeping-relative that
weave across the lane and seldom or never hold their steer, action 4, steering increment 0).

Videos (docs/videos.md): `--gif out.gif` and/or `--mp4 out.mp4` render instead one episode of one run dir
(ROOT holds `checkpoint.pt`) on a driving env, env seed `--episode-seed` (default `--seed`), greedy unless
`--stochastic`, with an overlay of the step, speed, steer and return so far and, on the last frame, why
the episode ended (info["cause"]; "truncated" at the time limit, "max steps" at `--max-steps`).
`--policy reference` (or `random`) drives the same env, built with the run's env kwargs, on the same seed
with the reference controller (or uniformly random actions) instead, for comparison; with those two ROOT
may also be a driving env's name (`python scripts/evaluate.py combined --policy reference --gif ref.gif`).
`--every N` keeps every N-th frame, `--scale` resizes them (default 0.6: 360 x 240 pixels), `--fps` sets the
playback rate (default 10 / N, real time). `.mp4` needs imageio-ffmpeg. Bad input (no checkpoint, an env that
is not a driving env, no mp4 writer) is one line on stderr and exit status 2.

    python scripts/evaluate.py runs/lanekeeping/sac/seed0 --gif sac.gif [--mp4 sac.mp4] [--episode-seed 10000]
    python scripts/evaluate.py runs/lanekeeping/sac/seed0 --gif ref.gif --policy reference

Writes `<out>/evaluation.csv` (one row per episode) and prints a markdown table per variant: mean return,
mean length, the end causes with their counts and the median distance where terminated episodes ended.
Checkpoints are not tracked in git (results/ keeps only CSV and JSON), so this runs where the runs were
trained. One torch thread by default (`--threads`).
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import sys
from collections import Counter
from pathlib import Path

import gymnasium as gym
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
import plot  # noqa: E402

FIELDS = ("env", "algo", "tag", "seed", "episode", "env_seed", "return", "length", "terminated", "cause",
          "distance", "standstill", "line_speed", "run_dir")
STANDSTILL_SPEED = 0.5  # [m/s]; below it the car stands
STANDSTILL_STEPS = 100  # the summary counts the episodes with a longer standstill before the brake line


def find_runs(root: Path, envs: list[str] | None, algos: list[str] | None,
              variants: list[str] | None = None) -> list[plot.Run]:
    """The runs of `plot.load_runs` (same run-dir layout and metadata, finished runs only) that hold a
    checkpoint; `variants` names them as plot.py does ('qrsac' the preset alone, 'qrsac [tag]')."""
    return [run for run in plot.load_runs(root) if (run.run_dir / "checkpoint.pt").exists() and run.agent
            and (envs is None or run.env in envs) and (algos is None or run.algo in algos)
            and (variants is None or run.variant in variants)]


def brake_line_stats(infos: list[dict]) -> dict:
    """From the infos of an episode's steps: `standstill`, the longest run of steps with speed below
    STANDSTILL_SPEED before the brake line, and `line_speed`, the speed of the first step past it. Empty
    strings where the env has no brake line (no `past_brake_line` in its info) and where it is not reached
    (`line_speed`)."""
    if not infos or "past_brake_line" not in infos[0]:
        return {"standstill": "", "line_speed": ""}
    longest = current = 0
    for info in infos:
        if info["past_brake_line"]:
            break
        current = current + 1 if info["speed"] < STANDSTILL_SPEED else 0
        longest = max(longest, current)
    line_speed = next((float(info["speed"]) for info in infos if info["past_brake_line"]), "")
    return {"standstill": longest, "line_speed": line_speed}


class StepRecorder(gym.Wrapper):
    """Keeps, for every step, the observation the policy acted on, its action, the reward and the info's
    distance (`steps`, cleared on reset); the env itself is unchanged."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.steps: list[dict] = []
        self._obs = None
        names = getattr(env.unwrapped, "OBS_NAMES", ()) or ()
        self._obs_keys = tuple(f"obs.{n}" for n in names)  # the env's names, then indices past them

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.steps, self._obs = [], obs
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        seen = np.asarray(self._obs, dtype=np.float64).ravel()  # (obs_dim,)
        keys = self._obs_keys
        row = {keys[i] if i < len(keys) else f"obs.{i}": float(x) for i, x in enumerate(seen)}
        if isinstance(self.env.action_space, gym.spaces.Discrete):
            row["action"] = int(np.asarray(action).item())
        else:
            row.update({f"action.{i}": float(a) for i, a in enumerate(np.asarray(action).ravel())})
        distance = info.get("distance")
        row.update(reward=float(reward), distance="" if distance is None else float(distance))
        self.steps.append(row)
        self._obs = obs
        return obs, reward, terminated, truncated, info


def rollout(agent, env, env_seed: int, deterministic: bool, steps: list[dict] | None = None) -> dict:
    """One episode (`envs.controllers.run_episode`): return, length, terminated, the last info's cause
    and distance (if any), and the standstill and speed at the brake line (`brake_line_stats`). With a
    `steps` list, appends to it one row per step (`StepRecorder`; `step` counts from 0)."""
    from envs.controllers import run_episode
    from envs.viz import end_cause

    infos = []
    recorder = StepRecorder(env) if steps is not None else None
    out = run_episode(recorder or env, lambda obs: agent.predict(obs, deterministic=deterministic)[0],
                      seed=env_seed, on_step=infos.append)
    if recorder is not None:
        steps.extend({"step": t, **row} for t, row in enumerate(recorder.steps))
    info = out["info"]
    cause = end_cause(info, out["terminated"], out["truncated"])
    distance = info.get("distance")
    return {"return": float(out["return"]), "length": out["length"], "terminated": bool(out["terminated"]),
            "cause": cause, "distance": "" if distance is None else float(distance),
            **brake_line_stats(infos)}


def evaluate(runs: list[plot.Run], episodes: int, seed: int, deterministic: bool,
             env_kwargs: dict | None = None, steps: list[dict] | None = None) -> list[dict]:
    """Rows of `episodes` episodes per run; `env_kwargs` (None: each run's own) build the envs. With a
    `steps` list, appends to it the rows of every step (`rollout`), keyed like the episode rows."""
    import dsac

    rows = []
    for run in runs:
        agent_cls = getattr(dsac, run.agent)
        agent = agent_cls.load(run.run_dir / "checkpoint.pt", load_buffer=False)
        if env_kwargs is not None:
            agent = agent_cls.load(run.run_dir / "checkpoint.pt", env=agent.env_name, load_buffer=False,
                                   env_kwargs=env_kwargs)
        for episode in range(episodes):
            key = {"env": run.env, "algo": run.algo, "tag": run.tag, "seed": run.seed, "episode": episode,
                   "env_seed": seed + episode}
            episode_steps = [] if steps is not None else None
            result = rollout(agent, agent.env, seed + episode, deterministic, episode_steps)
            rows.append({**key, **result, "run_dir": str(run.run_dir)})
            if steps is not None:
                steps.extend({**key, **row} for row in episode_steps)
        print(f"evaluate: {run.run_dir}: mean return "
              f"{statistics.fmean(r['return'] for r in rows[-episodes:]):.1f}", file=sys.stderr)
    return rows


def summary(rows: list[dict]) -> str:
    """Markdown: per (env, algo, tag) the mean return and length, end causes, the median distance at
    which terminated episodes ended (time-limit truncations left out; '-' when none terminated) and, on
    cruise control, the episodes standing more than STANDSTILL_STEPS steps in a row before the brake line."""
    lines = ["| env | algo | runs x episodes | mean return | mean length | ends (cause: count) | "
             f"median end of terminated episodes [m] | standstills over {STANDSTILL_STEPS} steps |",
             "|---|---|---|---|---|---|---|---|"]
    variants = sorted({(r["env"], r["algo"], r["tag"]) for r in rows})
    for env, algo, tag in variants:
        group = [r for r in rows if (r["env"], r["algo"], r["tag"]) == (env, algo, tag)]
        causes = Counter(r["cause"] or "-" for r in group)
        ends = [r["distance"] for r in group if r["terminated"] and r["distance"] != ""]
        n_runs = len({r["run_dir"] for r in group})
        stands = [int(r["standstill"]) for r in group if r.get("standstill", "") != ""]
        lines.append(f"| {env} | {algo + (f' [{tag}]' if tag else '')} | {n_runs} x {len(group) // n_runs} | "
                     f"{statistics.fmean(r['return'] for r in group):.1f} | "
                     f"{statistics.fmean(r['length'] for r in group):.0f} | "
                     f"{', '.join(f'{c}: {n}' for c, n in causes.most_common())} | "
                     f"{f'{statistics.median(ends):.0f}' if ends else '-'} | "
                     f"{sum(n > STANDSTILL_STEPS for n in stands) if stands else '-'} |")
    return "\n".join(lines) + "\n"


def longest_repeat(actions: list) -> int:
    """The longest run of one action in a row (0 for none)."""
    longest = current = 0
    for i, action in enumerate(actions):
        current = current + 1 if i and action == actions[i - 1] else 1
        longest = max(longest, current)
    return longest


def action_summary(steps: list[dict], n_actions: dict[str, int] | None = None) -> str:
    """Markdown, one table per env: per run (algo, tag, seed) the number of steps and, for a discrete
    action space, the share [%] of steps on each action and the longest run of one action within an
    episode; for a continuous one, the mean and standard deviation of each component. `n_actions` (env ->
    size of its Discrete space) lists every action, those never chosen at 0.0; without it, those seen."""
    tables = []
    for env in sorted({s["env"] for s in steps}):
        group = [s for s in steps if s["env"] == env]
        by_run: dict[tuple, list[dict]] = {}  # (algo, tag, seed) -> that run's rows, in order
        for s in group:
            by_run.setdefault((s["algo"], s["tag"], int(s["seed"])), []).append(s)
        if "action" in group[0]:
            actions = sorted({int(s["action"]) for s in group}
                             | set(range((n_actions or {}).get(env, 0))))
            lines = [f"| {env} | steps | " + " | ".join(f"action {a} [%]" for a in actions)
                     + " | longest repeat |", "|---" * (len(actions) + 3) + "|"]
        else:
            dims = sorted(k for k in group[0] if k.startswith("action."))
            lines = [f"| {env} | steps | " + " | ".join(f"{d} mean (std)" for d in dims) + " |",
                     "|---" * (len(dims) + 2) + "|"]
        for (algo, tag, seed), mine in sorted(by_run.items()):
            name = f"{algo}{f' [{tag}]' if tag else ''} seed {seed}"
            if "action" in group[0]:
                counts = Counter(int(s["action"]) for s in mine)
                by_episode: dict = {}  # episode -> its actions, in order
                for s in mine:
                    by_episode.setdefault(s["episode"], []).append(int(s["action"]))
                repeat = max(longest_repeat(a) for a in by_episode.values())
                shares = " | ".join(f"{100 * counts[a] / len(mine):.1f}" for a in actions)
                lines.append(f"| {name} | {len(mine)} | {shares} | {repeat} |")
            else:
                stats = " | ".join(f"{np.mean([float(s[d]) for s in mine]):.3f} "
                                   f"({np.std([float(s[d]) for s in mine]):.3f})" for d in dims)
                lines.append(f"| {name} | {len(mine)} | {stats} |")
        tables.append("\n".join(lines))
    return "\n\n".join(tables) + "\n"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n".join(__doc__.strip().splitlines()[2:]))
    p.add_argument("root", help="experiment folder (results/<experiment>) or one run dir")
    p.add_argument("--envs", nargs="+", help="only these envs")
    p.add_argument("--algos", nargs="+", help="only these algorithms")
    p.add_argument("--variants", nargs="+", metavar="VARIANT",
                   help="only these variants, named as in plot.py's summary.md: 'dqn' the preset alone, "
                        "'dqn [target_update_interval=500]' one override tag")
    p.add_argument("--episodes", type=int, default=5, help="episodes per run (default 5)")
    p.add_argument("--seed", type=int, default=10_000, help="env seed of the first episode (default 10000)")
    p.add_argument("--stochastic", action="store_true", help="sample the policy instead of acting greedily")
    p.add_argument("--env-kwargs", default=None, metavar="JSON",
                   help="build every run's env with these gymnasium.make kwargs (a JSON object; '{}': the "
                        "env's defaults) instead of the run's own")
    p.add_argument("--record-steps", action="store_true",
                   help="also write <out>/steps.csv (observation, action, reward, distance of every step) "
                        "and print the action shares of each run")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--out", default=None, help="folder of evaluation.csv (default <root>/plots)")
    video = p.add_argument_group("videos (one episode of one run dir, or of an env's reference controller)")
    video.add_argument("--gif", metavar="PATH", help="render the episode into this animated GIF")
    video.add_argument("--mp4", metavar="PATH",
                       help="render the episode into this MP4 (needs imageio-ffmpeg)")
    video.add_argument("--policy", choices=POLICIES, default="agent",
                       help="who drives: the run's agent (default), the env's reference controller, or "
                            "uniformly random actions, on the same env and seed")
    video.add_argument("--episode-seed", type=int, default=None,
                       help="env seed of the episode (default --seed)")
    video.add_argument("--max-steps", type=int, default=None,
                       help="stop the episode after this many steps (default: the env's time limit)")
    video.add_argument("--every", type=int, default=1, help="keep every n-th frame (default 1: all)")
    video.add_argument("--scale", type=float, default=0.6, help="resize the 600 x 400 frames (default 0.6)")
    video.add_argument("--fps", type=float, default=None, help="frames per second (default 10 / --every)")
    return p


POLICIES = ("agent", "reference", "random")


def _fail(message: str) -> int:
    """One line on stderr, exit status 2 (bad input to the video options)."""
    print(f"evaluate: {message}", file=sys.stderr)
    return 2


def _checkpoint(root: Path) -> Path | None:
    """The checkpoint file of `root` (a run dir holding checkpoint.pt, or a .pt file), or None."""
    if root.is_file():
        return root
    return root / "checkpoint.pt" if (root / "checkpoint.pt").is_file() else None


def video(args, env_kwargs: dict | None) -> int:
    """`--gif` / `--mp4`: render one episode of ROOT's agent (or of the reference controller or random
    actions on its env) with `envs.viz.record_episode` and write it. Returns the exit status."""
    import envs
    from envs.controllers import make_controller
    from envs.viz import mp4_writer_problem, record_episode, save_gif

    if args.mp4 and mp4_writer_problem():
        return _fail(mp4_writer_problem())
    for flag, value, low in (("--every", args.every, 1), ("--max-steps", args.max_steps, 1)):
        if value is not None and value < low:
            return _fail(f"{flag} must be at least {low}, got {value}")
    for flag, value in (("--scale", args.scale), ("--fps", args.fps)):
        if value is not None and not value > 0:
            return _fail(f"{flag} must be positive, got {value}")
    for flag, path in (("--gif", args.gif), ("--mp4", args.mp4)):
        if path and not path.lower().endswith(flag[2:]):
            return _fail(f"{flag} writes a .{flag[2:]} file, got {path!r}")
    root = Path(args.root)
    checkpoint = _checkpoint(root)
    agent = None
    if checkpoint is not None:
        import dsac

        try:
            agent = dsac.load(checkpoint, load_buffer=False, env_kwargs=env_kwargs)
        except (ValueError, OSError, KeyError, RuntimeError) as err:
            first = str(err).splitlines()[0] if str(err) else type(err).__name__
            return _fail(f"cannot load {checkpoint}: {first}")
        env_name, env_kwargs = agent.env_name, agent.env_kwargs
    elif args.policy == "agent" or root.exists():
        hint = "; or pass a driving env's name with --policy reference" if args.policy == "agent" else ""
        return _fail(f"no checkpoint.pt in {root} (--gif/--mp4 render one run dir, of a run that saved a "
                     f"checkpoint){hint}")
    else:
        env_name = args.root
    try:
        env_id = envs.resolve(env_name) if isinstance(env_name, str) else None
    except ValueError:
        return _fail(f"unknown env {env_name!r}: videos render the driving envs "
                     f"({', '.join(a for a, i in envs.ALIASES.items() if i in envs.DRIVING_ENTRY_POINTS)})")
    if env_id not in envs.DRIVING_ENTRY_POINTS:
        return _fail(f"videos render the driving envs only "
                     f"({', '.join(a for a, i in envs.ALIASES.items() if i in envs.DRIVING_ENTRY_POINTS)}), "
                     f"not {env_name!r}")
    alias = envs.alias_of(env_id) or env_id
    try:
        env = envs.make(env_id, render_mode="rgb_array", **(env_kwargs or {}))
    except (TypeError, ValueError) as err:
        return _fail(f"cannot build {alias} with env kwargs {env_kwargs}: {err}")
    seed = args.seed if args.episode_seed is None else args.episode_seed
    if args.policy == "agent":
        policy = lambda obs: agent.predict(obs, deterministic=not args.stochastic)[0]  # noqa: E731
        label = f"{alias}: {agent.NAME} {'sampled' if args.stochastic else 'greedy'}"
    elif args.policy == "reference":
        policy, label = make_controller(alias), f"{alias}: reference controller"
    else:
        env.action_space.seed(seed)
        policy, label = (lambda obs: env.action_space.sample()), f"{alias}: random actions"  # noqa: E731
    frames, episode = record_episode(env, policy, seed=seed, max_steps=args.max_steps, every=args.every,
                                     scale=args.scale, label=label)
    env.close()
    fps = args.fps if args.fps is not None else 10.0 / args.every
    for path in (args.gif, args.mp4):
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            save_gif(frames, path, fps=fps)
            size = Path(path).stat().st_size
            print(f"wrote {path}: {label}, env seed {seed}, {episode['length']} steps, return "
                  f"{episode['return']:.1f}, end {episode['cause']}; {len(frames)} frames at {fps:g} fps, "
                  f"{size / 1e6:.2f} MB")
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.episodes < 1:
        raise SystemExit(f"evaluate: --episodes must be at least 1, got {args.episodes}")
    env_kwargs = None
    if args.env_kwargs is not None:
        try:
            env_kwargs = json.loads(args.env_kwargs)
        except json.JSONDecodeError as err:
            raise SystemExit(f"evaluate: --env-kwargs must be a JSON object, got {args.env_kwargs!r} "
                             f"({err})") from None
        if not isinstance(env_kwargs, dict):
            raise SystemExit(f"evaluate: --env-kwargs must be a JSON object ({{...}}), got "
                             f"{args.env_kwargs!r}")
    import torch

    torch.set_num_threads(args.threads)
    if args.gif or args.mp4:
        return video(args, env_kwargs)
    root = Path(args.root)
    runs = find_runs(root, args.envs, args.algos, args.variants)
    unknown = sorted(set(args.variants or []) - {run.variant for run in runs})
    if unknown:  # a misspelt name would otherwise leave a variant out without a word
        raise SystemExit(f"evaluate: no run dir with checkpoint.pt of variant(s) {unknown} below {root}")
    if not runs:
        print(f"evaluate: no run dir with checkpoint.pt below {root}", file=sys.stderr)
        return 1
    steps = [] if args.record_steps else None
    rows = evaluate(runs, args.episodes, args.seed, deterministic=not args.stochastic, env_kwargs=env_kwargs,
                    steps=steps)
    out = Path(args.out) if args.out else root / "plots"
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "evaluation.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    print(summary(rows), end="")
    print(f"wrote {out / 'evaluation.csv'}")
    if steps is not None:
        fields = list(dict.fromkeys(key for row in steps for key in row))  # union, first-seen order
        with open(out / "steps.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=fields, restval="")
            writer.writeheader()
            writer.writerows(steps)
        print()
        import envs  # our envs fix their action space by class, whatever the config: the defaults tell it

        spaces = {env: envs.make(env).action_space for env in {run.env for run in runs}}
        print(action_summary(steps, {env: int(space.n) for env, space in spaces.items()
                                     if isinstance(space, gym.spaces.Discrete)}), end="")
        print(f"wrote {out / 'steps.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
