"""scripts/evaluate.py: the final policies' episodes, with the driving envs' end cause and distance."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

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
        return 0 if self.calls <= self.wait else 6


@pytest.mark.parametrize("wait", [0, 150])
def test_rollout_measures_the_standstill_before_the_brake_line_and_the_speed_at_it(wait):
    import envs
    from envs.controllers import run_episode

    env = envs.make("cruisecontrol")
    infos = []
    policy = Scripted(wait)
    run_episode(env, lambda obs: policy.predict(obs), seed=3, on_step=infos.append)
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
