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
