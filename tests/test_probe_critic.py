"""scripts/probe_critic.py: the value each continuous agent's actor maximises, along a greedy episode."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import probe_critic  # noqa: E402

from dsac import DQN, IQNSAC, QRSAC, SAC  # noqa: E402

COMMON = dict(buffer_size=500, learning_starts=64, batch_size=32, actor_hidden_sizes=(16, 16))
TINY = {
    SAC: dict(COMMON, critic_hidden_sizes=(16, 16)),
    QRSAC: dict(COMMON, critic_hidden_sizes=(16, 16), n_quantiles=8, n_critics=2, critic_rule="min_mean"),
    IQNSAC: dict(COMMON, embedding_dim=16, state_hidden_sizes=(16,), final_hidden_sizes=(16,),
                 num_tau_samples=8, num_tau_prime_samples=6, num_quantile_samples=5),
}


def by_hand(agent, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The actor's objective's q, from the agent's networks directly."""
    x = torch.as_tensor(obs)
    a = (torch.as_tensor(actions) - agent.action_loc) / agent.action_scale
    with torch.no_grad():
        if isinstance(agent, SAC):
            return agent.critic(torch.cat([x, a], -1)).squeeze(-1).min(0).values.numpy()  # (K, B) -> (B,)
        if isinstance(agent, QRSAC):
            return agent.critic(torch.cat([x, a], -1)).mean(-1).min(0).values.numpy()  # (K, B, N) -> (B,)
        n = agent.config.num_quantile_samples
        taus = ((torch.arange(n) + 0.5) / n).unsqueeze(0)  # (1, N): the midpoints, risk-neutral
        return agent.critic(torch.cat([x, a], -1), taus).squeeze(-1).mean(-1).mean(0).numpy()  # (K,B,N,1)


@pytest.mark.parametrize("cls", [SAC, QRSAC, IQNSAC], ids=lambda c: c.__name__)
def test_probe_rates_the_actor_and_the_controller_with_the_actors_objective(tmp_path, cls):
    run_dir = tmp_path / "run"
    cls("lanekeeping", seed=3, **TINY[cls]).learn(150, run_dir=run_dir)
    agent = cls.load(run_dir / "checkpoint.pt")
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (7, 6)).astype(np.float32)
    actions = rng.uniform(-1, 1, (7, 1)).astype(np.float32)
    np.testing.assert_allclose(probe_critic.critic_value(agent, obs, actions), by_hand(agent, obs, actions),
                               rtol=1e-5, atol=1e-5)

    import envs
    from envs.controllers import make_controller

    rows = probe_critic.probe(agent, envs.make("lanekeeping"), make_controller("lanekeeping"), 10000, grid=9)
    replay = envs.make("lanekeeping")
    obs0, _ = replay.reset(seed=10000)
    assert rows[0]["a_pi"] == pytest.approx(float(np.ravel(agent.predict(obs0)[0])[0]))
    assert rows[-1]["end"] in ("off_lane", "lateral_accel", "heading", "truncated")
    grid = np.linspace(-1, 1, 9, dtype=np.float32)
    for r in rows[:3]:
        assert r["q_min"] <= r["q_max"] and r["argmax"] in grid
    # the argmax is the grid action of the largest q, recomputed from the episode's first observation
    q = probe_critic.critic_value(agent, np.repeat(obs0[None], 9, 0), grid[:, None])
    assert rows[0]["argmax"] == pytest.approx(float(grid[q.argmax()]))
    assert rows[0]["q_max"] == pytest.approx(float(q.max()), rel=1e-5)
    assert rows[0]["q_pi"] == pytest.approx(float(probe_critic.critic_value(
        agent, obs0[None], np.array([[rows[0]["a_pi"]]], np.float32))[0]), rel=1e-5)

    probe_critic.main([str(run_dir), "--grid", "5", "--out", str(tmp_path / "out")])
    written = list(csv.DictReader(open(tmp_path / "out" / "probe.csv")))
    assert len(written) == len(rows) and list(written[0]) == list(probe_critic.FIELDS)


def test_probe_refuses_discrete_agents_and_missing_checkpoints(tmp_path):
    agent = DQN("lanekeeping-relative", buffer_size=100, learning_starts=50, batch_size=8, hidden_sizes=(8,))
    with pytest.raises(ValueError, match="probe_critic: DQN is not a continuous-action agent"):
        probe_critic.critic_value(agent, np.zeros((1, 6), np.float32), np.zeros((1, 1), np.float32))
    with pytest.raises(SystemExit, match="no .*checkpoint.pt"):
        probe_critic.main([str(tmp_path)])
    with pytest.raises(SystemExit):
        probe_critic.main([str(tmp_path), "--grid", "1"])
