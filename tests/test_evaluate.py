"""scripts/evaluate.py: the final policies' episodes, with the driving envs' end cause and distance."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import evaluate  # noqa: E402

from dsac import DQN  # noqa: E402


def test_evaluate_replays_the_checkpoints_greedy_policy_and_reports_where_it_ended(tmp_path):
    root = tmp_path / "exp"
    for seed in (0, 1):
        run_dir = root / "lanekeeping-relative" / "dqn" / f"seed{seed}"
        agent = DQN("lanekeeping-relative", seed=seed, buffer_size=500, learning_starts=100, batch_size=16,
                    hidden_sizes=(16,), exploration_steps=200)
        agent.learn(300, run_dir=run_dir)
        spec = {"env": "lanekeeping-relative", "algo": "dqn", "tag": "", "seed": seed, "total_steps": 300}
        (run_dir / "spec.json").write_text(json.dumps(spec))
        (run_dir / "done.json").write_text(json.dumps({"total_steps": 300}))
    (root / "stray").mkdir()  # no checkpoint: not a run

    assert evaluate.main([str(root), "--episodes", "2", "--seed", "500"]) == 0
    rows = list(csv.DictReader(open(root / "plots" / "evaluation.csv")))
    assert [(r["seed"], r["env_seed"]) for r in rows] == [("0", "500"), ("0", "501"), ("1", "500"),
                                                         ("1", "501")]
    agent = DQN.load(root / "lanekeeping-relative" / "dqn" / "seed1" / "checkpoint.pt")
    again = evaluate.rollout(agent, agent.env, 501, deterministic=True)
    assert float(rows[3]["return"]) == pytest.approx(again["return"])
    assert int(rows[3]["length"]) == again["length"]
    for row in rows:
        assert float(row["distance"]) > 0
        # an untrained policy leaves the lane or overturns well before the 1000-step limit
        assert row["terminated"] == "True" and row["cause"] in ("off_lane", "lateral_accel"), row
        assert int(row["length"]) < 1000
    table = evaluate.summary([{**r, "return": float(r["return"]), "length": int(r["length"]),
                               "terminated": r["terminated"] == "True", "distance": float(r["distance"])}
                              for r in rows])
    assert "| lanekeeping-relative | dqn | 2 x 2 |" in table
    assert evaluate.main([str(root), "--algos", "sac"]) == 1      # nothing to evaluate
    assert [r.variant for r in evaluate.find_runs(root, None, None, ["dqn"])] == ["dqn", "dqn"]
    assert evaluate.find_runs(root, None, None, ["dqn [tau=0.5]"]) == []
    with pytest.raises(SystemExit, match=r"variant\(s\) \['dqn \[tau=0.5\]'\]"):
        evaluate.main([str(root), "--variants", "dqn", "dqn [tau=0.5]"])
    with pytest.raises(SystemExit, match="--episodes"):
        evaluate.main([str(root), "--episodes", "0"])


def test_evaluate_plays_on_the_runs_own_env_kwargs_unless_told_otherwise(tmp_path):
    """A run trained on a changed reward is scored on it by default, and on the env's defaults with
    --env-kwargs '{}' (docs/results.md section 3 scores its zero-band runs so)."""
    root = tmp_path / "exp"
    run_dir = root / "cruisecontrol" / "dqn" / "env.config.speed_reward_scale=30" / "seed0"
    wide = {"config": {"speed_reward_scale": 30.0, "duration": 100}}  # short episodes: some end in 300 steps
    DQN("cruisecontrol", env_kwargs=wide, buffer_size=500, learning_starts=100, batch_size=16,
        hidden_sizes=(16,), exploration_steps=200).learn(300, run_dir=run_dir)
    spec = {"env": "cruisecontrol", "algo": "dqn", "tag": "env.config.speed_reward_scale=30", "seed": 0,
            "total_steps": 300}
    (run_dir / "spec.json").write_text(json.dumps(spec))
    (run_dir / "done.json").write_text(json.dumps({"total_steps": 300}))
    returns = {}
    for name, extra in (("own", []), ("default", ["--env-kwargs", "{}"])):
        assert evaluate.main([str(root), "--episodes", "1", "--out", str(tmp_path / name), *extra]) == 0
        returns[name] = float(next(csv.DictReader(open(tmp_path / name / "evaluation.csv")))["return"])
    for name, kwargs in (("own", None), ("default", {})):
        agent = DQN.load(run_dir / "checkpoint.pt", env_kwargs=kwargs)
        assert agent.env.unwrapped.config["speed_reward_scale"] == (30.0 if kwargs is None else 10.0)
        assert returns[name] == pytest.approx(evaluate.rollout(agent, agent.env, 10_000, True)["return"])
    assert returns["own"] != returns["default"]
    for bad in ("{config", "[]"):
        with pytest.raises(SystemExit, match="--env-kwargs must be a JSON object"):
            evaluate.main([str(root), "--env-kwargs", bad])


class Scripted:
    """A stand-in agent: brake (level -1) for `wait` steps, then full throttle (+1)."""

    def __init__(self, wait: int):
        self.wait, self.calls = wait, 0

    def predict(self, obs, deterministic=True):
        self.calls += 1
        return (0 if self.calls <= self.wait else 6), None  # SB3's (action, state)


@pytest.mark.parametrize("wait", [0, 150])
def test_rollout_measures_the_standstill_before_the_brake_line_and_the_speed_at_it(wait):
    import envs
    from envs.controllers import run_episode

    env = envs.make("cruisecontrol")
    infos = []
    policy = Scripted(wait)
    run_episode(env, lambda obs: policy.predict(obs)[0], seed=3, on_step=infos.append)
    result = evaluate.rollout(Scripted(wait), env, 3, deterministic=True)
    # the episode starts at rest: it stands while braking, and a step or so more while the throttle builds
    assert wait <= result["standstill"] <= wait + 3
    crossing = next(i for i, info in enumerate(infos) if info["past_brake_line"])
    assert result["line_speed"] == pytest.approx(infos[crossing]["speed"]) and result["line_speed"] > 15
    assert infos[crossing - 1]["past_brake_line"] is False
    assert result["cause"] == "collision"  # full throttle into the barrier
    table = evaluate.summary([{**result, "env": "cruisecontrol", "algo": "dqn", "tag": "", "run_dir": "r"}])
    assert table.strip().endswith(f"| {int(wait > evaluate.STANDSTILL_STEPS)} |")


def test_brake_line_stats_count_only_steps_at_rest_before_the_line():
    at = [dict(speed=v, past_brake_line=past) for v, past in
          [(0.0, False), (0.2, False), (3.0, False), (0.1, False), (0.4, False), (0.3, False), (12.0, True),
           (0.0, True), (0.0, True), (0.0, True), (0.0, True)]]
    assert evaluate.brake_line_stats(at) == {"standstill": 3, "line_speed": 12.0}
    assert evaluate.brake_line_stats([dict(speed=0.0, past_brake_line=False)] * 5) == {"standstill": 5,
                                                                                       "line_speed": ""}
    assert evaluate.brake_line_stats([dict(speed=0.0, cause=None)]) == {"standstill": "", "line_speed": ""}


def test_record_steps_writes_every_step_and_the_action_shares_of_each_run(tmp_path, capsys):
    """--record-steps: steps.csv has one row per step of every episode, whose rewards add up to the episode's
    return, whose first observation is the env's reset observation, and whose action shares are printed."""
    import envs

    root = tmp_path / "exp"
    run_dir = root / "lanekeeping-relative" / "dqn" / "seed0"
    DQN("lanekeeping-relative", seed=0, buffer_size=500, learning_starts=100, batch_size=16,
        hidden_sizes=(16,), exploration_steps=200).learn(300, run_dir=run_dir)
    (run_dir / "spec.json").write_text(json.dumps({"env": "lanekeeping-relative", "algo": "dqn", "tag": "",
                                                   "seed": 0, "total_steps": 300}))
    (run_dir / "done.json").write_text(json.dumps({"total_steps": 300}))
    capsys.readouterr()
    assert evaluate.main([str(root), "--episodes", "2", "--record-steps", "--out", str(tmp_path / "o")]) == 0
    printed = capsys.readouterr().out
    episodes = list(csv.DictReader(open(tmp_path / "o" / "evaluation.csv")))
    steps = list(csv.DictReader(open(tmp_path / "o" / "steps.csv")))
    names = envs.make("lanekeeping-relative").unwrapped.OBS_NAMES
    assert list(steps[0]) == ["env", "algo", "tag", "seed", "episode", "env_seed", "step",
                              *[f"obs.{n}" for n in names], "action", "reward", "distance"]
    for episode in episodes:
        mine = [s for s in steps if s["episode"] == episode["episode"]]
        assert [int(s["step"]) for s in mine] == list(range(int(episode["length"])))
        assert sum(float(s["reward"]) for s in mine) == pytest.approx(float(episode["return"]))
        assert float(mine[-1]["distance"]) == pytest.approx(float(episode["distance"]))
    # the first row holds the reset observation; the actions are the checkpoint's greedy choices
    agent = DQN.load(run_dir / "checkpoint.pt")
    obs, _ = agent.env.reset(seed=int(steps[0]["env_seed"]))
    assert [float(steps[0][f"obs.{n}"]) for n in names] == pytest.approx(obs.tolist())
    assert int(steps[0]["action"]) == agent.predict(obs, deterministic=True)[0]
    later = steps[5]
    assert int(later["action"]) == agent.predict(np.array([float(later[f"obs.{n}"]) for n in names],
                                                          dtype=np.float32), deterministic=True)[0]
    counts = Counter(int(s["action"]) for s in steps)
    row = next(line for line in printed.splitlines() if line.startswith("| dqn seed 0 |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert int(cells[1]) == len(steps)
    header = next(line for line in printed.splitlines()
                  if line.startswith("| lanekeeping-relative | steps |"))
    assert header.count("[%]") == 9  # all 9 steering increments, also those never chosen
    assert [float(c) for c in cells[2:-1]] == pytest.approx(
        [round(100 * counts[a] / len(steps), 1) for a in range(9)], abs=0.051)
    assert int(cells[-1]) == max(evaluate.longest_repeat([int(s["action"]) for s in steps
                                                          if s["episode"] == e["episode"]]) for e in episodes)


def test_longest_repeat_and_the_continuous_action_summary():
    assert evaluate.longest_repeat([]) == 0
    assert evaluate.longest_repeat([4]) == 1
    assert evaluate.longest_repeat([1, 1, 2, 2, 2, 1, 3, 3]) == 3
    assert evaluate.longest_repeat([0, 1, 0, 1]) == 1

    import envs

    class Sine:  # a scripted continuous policy: steer = 0.5 sin(t / 5)
        t = 0

        def predict(self, obs, deterministic=True):
            self.t += 1
            return np.array([0.5 * np.sin(self.t / 5)], dtype=np.float32), None

    env = envs.make("lanekeeping")
    steps = []
    result = evaluate.rollout(Sine(), env, 7, True, steps)
    assert len(steps) == result["length"] and [s["step"] for s in steps] == list(range(result["length"]))
    assert "action" not in steps[0] and steps[0]["action.0"] == pytest.approx(0.5 * np.sin(0.2))
    assert steps[1]["obs.previous_steer"] != 0.0  # what the policy saw after its first steer
    table = evaluate.action_summary([{**s, "env": "lanekeeping", "algo": "sac", "tag": "", "seed": 0,
                                      "episode": 0} for s in steps])
    want = [0.5 * np.sin(t / 5) for t in range(1, result["length"] + 1)]
    assert f"| sac seed 0 | {len(steps)} | {np.mean(want):.3f} ({np.std(want):.3f}) |" in table
    discrete = [{"env": "e", "algo": "dqn", "tag": "", "seed": 1, "episode": e, "action": a}
                for e, a in [(0, 2), (0, 2), (0, 5), (1, 5), (1, 5), (1, 5)]]
    assert "| dqn seed 1 | 6 | 33.3 | 66.7 | 3 |" in evaluate.action_summary(discrete)
    listed = evaluate.action_summary(discrete, {"e": 6})
    assert listed.splitlines()[0].count("[%]") == 6
    assert "| dqn seed 1 | 6 | 0.0 | 0.0 | 33.3 | 0.0 | 0.0 | 66.7 | 3 |" in listed


# ---- videos: --gif / --mp4 (docs/videos.md) ---------------------------------------------------------------
TINY_SAC = ["-m", "dsac.sac", "--env", "lanekeeping", "--total-steps", "300", "--learning-starts", "100",
            "--batch-size", "32", "--buffer-size", "300", "--actor-hidden-sizes", "16",
            "--critic-hidden-sizes", "16", "--eval-episodes", "0", "--no-progress", "--threads", "1"]


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    """A run dir of a tiny SAC trained for 300 steps on lanekeeping through the agent CLI."""
    run_dir = tmp_path_factory.mktemp("video") / "sac"
    subprocess.run([sys.executable, *TINY_SAC, "--run-dir", str(run_dir)], cwd=ROOT, check=True,
                   capture_output=True, timeout=600)
    assert (run_dir / "checkpoint.pt").is_file()
    return run_dir


def gif_frames(path) -> tuple[list[np.ndarray], list[int]]:
    """The frames (RGB arrays) of an animated GIF and their durations [ms]."""
    from PIL import Image

    frames, durations = [], []
    with Image.open(path) as im:
        for k in range(im.n_frames):
            im.seek(k)
            frames.append(np.asarray(im.convert("RGB")))
            durations.append(im.info["duration"])
    return frames, durations


def end_band(frame: np.ndarray) -> int:
    """Red text pixels on the bottom band, where only the last frame names why the episode ended."""
    bottom = frame[-18:].astype(int)
    return int(((bottom[..., 0] > 200) & (bottom[..., 1] < 140) & (bottom[..., 2] < 140)).sum())


def test_gif_renders_the_checkpoints_greedy_episode_one_frame_per_step(sac_run, tmp_path, capsys):
    import dsac

    out = tmp_path / "clips" / "sac.gif"
    assert evaluate.main([str(sac_run), "--gif", str(out), "--episode-seed", "7"]) == 0
    agent = dsac.load(sac_run, load_buffer=False)
    again = evaluate.rollout(agent, agent.env, 7, deterministic=True)  # the same greedy episode, unrendered
    frames, durations = gif_frames(out)
    assert len(frames) == again["length"] + 1  # the reset frame, then one per step
    assert frames[0].shape == (240, 360, 3)  # 600 x 400 scaled by 0.6
    assert set(durations) == {100}  # 10 fps, real time
    # the overlay (step, speed, return so far) changes from frame to frame on its top band
    assert all((a[:34] != b[:34]).any() for a, b in zip(frames[:-1], frames[1:], strict=True))
    assert end_band(frames[-1]) > 20 and max(end_band(f) for f in frames[:-1]) == 0
    printed = capsys.readouterr().out
    assert f"{again['length']} steps, return {again['return']:.1f}, end {again['cause']};" in printed
    assert again["cause"] in ("off_lane", "lateral_accel", "heading")  # an untrained policy leaves the lane
    # --every, --scale and --fps
    assert evaluate.main([str(sac_run), "--gif", str(out), "--episode-seed", "7", "--every", "5", "--scale",
                          "0.25", "--fps", "4"]) == 0
    frames, durations = gif_frames(out)
    assert len(frames) == 1 + again["length"] // 5 + (again["length"] % 5 > 0)
    assert frames[0].shape == (100, 150, 3) and set(durations) == {250}


def test_the_reference_controller_and_random_actions_render_with_the_same_overlay(sac_run, tmp_path,
                                                                                   monkeypatch):
    import envs
    import envs.viz as viz
    from envs.controllers import make_controller, run_episode

    drawn = []  # (overlay lines, end line) of every frame
    draw = viz.draw_overlay
    monkeypatch.setattr(viz, "draw_overlay", lambda frame, lines, end=None, **kw: (
        drawn.append((list(lines), end)), draw(frame, lines, end, **kw))[1])
    out = tmp_path / "reference.gif"
    assert evaluate.main([str(sac_run), "--gif", str(out), "--policy", "reference", "--episode-seed", "3",
                          "--max-steps", "40", "--every", "4"]) == 0
    assert len(gif_frames(out)[0]) == len(drawn) == 11  # the reset frame, then steps 4, 8, ..., 40
    assert drawn[0][0][0] == "lanekeeping: reference controller  step 0/1000"
    env = envs.make("lanekeeping")
    infos = []
    ref = run_episode(env, make_controller("lanekeeping"), seed=3, max_steps=40, on_step=infos.append)
    last, end = drawn[-1]
    assert last[0].endswith("step 40/1000") and f"speed {infos[-1]['speed']:5.1f} m/s" in last[1]
    assert f"return {ref['return']:7.1f}" in last[1]
    assert end == f"end: max steps at step 40, return {ref['return']:.1f}"
    assert all(e is None for _, e in drawn[:-1])
    drawn.clear()
    # random actions on the run's env; a driving env's name also works as ROOT for these two policies
    assert evaluate.main([str(sac_run), "--gif", str(out), "--policy", "random", "--max-steps", "5"]) == 0
    assert drawn[0][0][0].startswith("lanekeeping: random actions  step 0/")
    drawn.clear()
    assert evaluate.main(["combined", "--policy", "reference", "--gif", str(out), "--max-steps", "6"]) == 0
    assert len(gif_frames(out)[0]) == 7 and "(target" in drawn[0][0][1]  # combined has a target speed


def test_bad_video_input_is_one_line_and_exit_status_2(sac_run, tmp_path, capsys, monkeypatch):
    import envs.viz as viz

    def one_line(argv, *words):
        capsys.readouterr()
        assert evaluate.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("evaluate: "), err
        for word in words:
            assert word in err, err

    gif = str(tmp_path / "x.gif")
    one_line([str(tmp_path), "--gif", gif], "no checkpoint.pt")
    one_line(["no-such-env", "--policy", "reference", "--gif", gif], "unknown env", "lanekeeping-relative")
    one_line(["cartpole", "--policy", "reference", "--gif", gif], "driving envs only")
    one_line([str(sac_run), "--gif", str(tmp_path / "x.png")], ".gif")
    one_line([str(sac_run), "--gif", gif, "--every", "0"], "--every")
    monkeypatch.setattr(viz, "mp4_writer_problem", lambda: "writing .mp4 needs imageio-ffmpeg: pip install "
                                                            "imageio-ffmpeg (or write a .gif)")
    one_line([str(sac_run), "--mp4", str(tmp_path / "x.mp4")], "pip install imageio-ffmpeg")
    assert not (tmp_path / "x.gif").exists() and not (tmp_path / "x.mp4").exists()
    # and from the shell: exit status 2 with one line
    done = subprocess.run([sys.executable, "scripts/evaluate.py", str(tmp_path / "missing"), "--gif", gif],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr


def test_mp4_where_imageio_ffmpeg_is_installed_else_says_what_to_install(sac_run, tmp_path):
    from envs.viz import mp4_writer_problem

    problem = mp4_writer_problem()
    if problem is not None:
        assert "pip install" in problem and "imageio-ffmpeg" in problem and "\n" not in problem
        pytest.skip(problem)
    import imageio.v3 as iio

    out, gif = tmp_path / "sac.mp4", tmp_path / "sac.gif"
    assert evaluate.main([str(sac_run), "--mp4", str(out), "--gif", str(gif), "--max-steps", "10",
                          "--fps", "5"]) == 0
    video = iio.imread(out, plugin="FFMPEG")  # (frames, H, W, 3), decoded by the ffmpeg binary
    frames, _ = gif_frames(gif)
    assert video.shape[0] == len(frames) == 11  # the reset frame, then steps 1..10, in both files
    assert video.shape[1:3] == frames[0].shape[:2]  # 240 x 360 is even: no padding by the encoder
    assert iio.immeta(out, plugin="FFMPEG")["fps"] == 5
    # lossy, but the same pictures: each decoded frame is closest to the GIF frame of the same step
    err = np.array([[np.abs(v.astype(float) - f.astype(float)).mean() for f in frames] for v in video])
    assert (err.argmin(axis=1) == np.arange(len(frames))).all() and err.diagonal().max() < 8
