"""The agent contract, checked for every agent class that `dsac` exports.

Each agent needs an entry in CASES: the env it is tested on (one of its action space), a tiny config
that makes a run of a few hundred steps cheap, an env of the wrong action space, and a CLI module.
An agent exported by `dsac` without an entry fails `test_every_agent_has_a_case`.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import importlib
import json
import os
import subprocess
import sys
import warnings
from itertools import pairwise

import gymnasium as gym
import numpy as np
import pytest
import torch

import dsac

TINY_DQN = dict(buffer_size=400, learning_starts=64, batch_size=32, hidden_sizes=(16, 16),
                target_update_interval=20, exploration_steps=200)
TINY_SAC = dict(buffer_size=400, learning_starts=64, batch_size=32, actor_hidden_sizes=(16, 16),
                critic_hidden_sizes=(16, 16))
TINY_IQNSAC = dict(buffer_size=400, learning_starts=64, batch_size=32, actor_hidden_sizes=(16, 16),
                   embedding_dim=16, state_hidden_sizes=(16,), final_hidden_sizes=(16,), num_tau_samples=8,
                   num_tau_prime_samples=8, num_quantile_samples=8)

# class name -> (env, tiny overrides, env with an unsupported action space, module)
CASES: dict[str, tuple[str, dict, str, str]] = {
    "DQN": ("cartpole", TINY_DQN, "pendulum", "dsac.dqn"),
    "SAC": ("pendulum", TINY_SAC, "cartpole", "dsac.sac"),
    "DiscreteSAC": ("cartpole", TINY_SAC, "pendulum", "dsac.discrete_sac"),
    "QRDQN": ("cartpole", {**TINY_DQN, "n_quantiles": 8}, "pendulum", "dsac.qrdqn"),
    "IQN": ("cartpole", dict(buffer_size=400, learning_starts=64, batch_size=32, target_update_interval=20,
                             exploration_steps=200, embedding_dim=16, state_hidden_sizes=(16,),
                             tau_hidden_sizes=(16,), num_tau_samples=8, num_tau_prime_samples=8,
                             num_quantile_samples=8), "pendulum", "dsac.iqn"),
    "QRSAC": ("pendulum", {**TINY_SAC, "n_quantiles": 8}, "cartpole", "dsac.qrsac"),
    "DiscreteQRSAC": ("cartpole", {**TINY_SAC, "n_quantiles": 8}, "pendulum", "dsac.qrsac"),
    "IQNSAC": ("pendulum", TINY_IQNSAC, "cartpole", "dsac.iqnsac"),
    "DiscreteIQNSAC": ("cartpole", TINY_IQNSAC, "pendulum", "dsac.iqnsac"),
}

AGENTS = sorted(name for name in dsac.__all__ if name in CASES)
STEPS = 400


def make(name, seed=0, **extra):
    env, tiny, _, _ = CASES[name]
    return getattr(dsac, name)(env, seed=seed, **{**tiny, **extra})


@functools.cache
def reference_run(name):
    """make(name) after 2 * STEPS steps without a run dir, shared by the tests that only read it."""
    return make(name).learn(2 * STEPS)


def flat_state(obj, prefix="", skip=("elapsed",)):
    """Flatten a nested state dict into {path: value}, skipping wall-clock entries."""
    out = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k in skip:
                continue
            out.update(flat_state(v, f"{prefix}/{k}", skip))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            out.update(flat_state(v, f"{prefix}[{i}]", skip))
    else:
        out[prefix] = obj
    return out


def assert_states_equal(a, b, skip=("elapsed",)):
    fa, fb = flat_state(a, skip=skip), flat_state(b, skip=skip)
    assert fa.keys() == fb.keys()
    for key in fa:
        x, y = fa[key], fb[key]
        if isinstance(x, torch.Tensor):
            assert torch.equal(x, y), key
        else:
            assert x == y, key


def network_params(agent):
    state = agent.state_dict()
    return {k: v for k, v in flat_state(state).items() if isinstance(v, torch.Tensor) and "buffer" not in k
            and "rng" not in k and "optimizer" not in k}


def test_every_agent_has_a_case():
    agents = [n for n in dsac.__all__ if n not in ("ReplayBuffer", "load") and not n.endswith("Config")]
    missing = [n for n in agents if n not in CASES]
    assert not missing, f"add contract cases for {missing}"
    assert AGENTS


@pytest.mark.parametrize("name", AGENTS)
def test_constructor_errors(name):
    cls = getattr(dsac, name)
    env, tiny, wrong_env, _ = CASES[name]
    with pytest.raises(TypeError, match=name):
        cls(env, no_such_field=1)
    for bad in (dict(learning_rate=0.0), dict(learning_rate=-1e-3), dict(gamma=1.5), dict(gamma=-0.1),
                dict(buffer_size=16, batch_size=32), dict(batch_size=0)):
        with pytest.raises(ValueError, match=name):
            cls(env, **{**tiny, **bad})
    with pytest.raises(ValueError, match=rf"{name}.*(Discrete|Box)"):
        cls(wrong_env, **tiny)
    with pytest.raises(ValueError, match="cartpole"):  # unknown env lists the aliases
        cls("no-such-env", **tiny)


# per test env: gymnasium.make kwargs that change the task, and how to read them off the built env
ENV_KWARGS = {"cartpole": ({"sutton_barto_reward": True}, lambda env: env.unwrapped._sutton_barto_reward),
              "pendulum": ({"g": 5.0}, lambda env: env.unwrapped.g)}
DEFAULT_ENV_READING = {"cartpole": False, "pendulum": 10.0}


@pytest.mark.parametrize("name", AGENTS)
def test_env_kwargs_build_the_env_the_eval_env_and_the_loaded_one(name, tmp_path):
    env, _, _, _ = CASES[name]
    kwargs, reading = ENV_KWARGS[env]
    agent = make(name, env_kwargs=kwargs)
    assert agent.env_kwargs == kwargs and reading(agent.env) == kwargs[next(iter(kwargs))]
    agent.learn(100)
    agent.evaluate(1)
    assert reading(agent._eval_env) == reading(agent.env)  # evaluated on the task it learns
    path = tmp_path / "agent.pt"
    agent.save(path)
    cls = getattr(dsac, name)
    loaded = cls.load(path)
    assert loaded.env_kwargs == kwargs and reading(loaded.env) == reading(agent.env)
    assert_states_equal(agent.state_dict(), loaded.state_dict(), skip=("elapsed", "in_episode"))
    for default in (cls.load(path, env_kwargs={}), cls.load(path, env=env)):  # the env's own defaults
        assert default.env_kwargs == {} and reading(default.env) == DEFAULT_ENV_READING[env]
    assert reading(make(name).env) == DEFAULT_ENV_READING[env]


@pytest.mark.parametrize("name", AGENTS)
def test_env_kwargs_errors_name_the_agent(name):
    cls = getattr(dsac, name)
    env, tiny, _, _ = CASES[name]
    with pytest.raises(TypeError, match=rf"^{name}: env_kwargs must be a dict, got list"):
        cls(env, env_kwargs=[1], **tiny)
    with pytest.raises(TypeError, match=rf"^{name}: env_kwargs must be JSON data.*use lists for tuples"):
        cls(env, env_kwargs={"x": (1, 2)}, **tiny)  # a checkpoint would give it back as a list
    with pytest.raises(TypeError, match=rf"^{name}: env_kwargs must be JSON data"):
        cls(env, env_kwargs={"x": float("nan")}, **tiny)
    with pytest.raises(TypeError, match=rf"^{name}: env {env!r} refused env_kwargs {{'no_such_kwarg': 1}}"):
        cls(env, env_kwargs={"no_such_kwarg": 1}, **tiny)
    with pytest.raises(TypeError, match=rf"^{name}: env_kwargs apply to an env given by name"):
        cls(gym.make(dsac_env_id(env)), env_kwargs=ENV_KWARGS[env][0], **tiny)


@pytest.mark.parametrize("name", AGENTS)
def test_layer_widths_given_as_a_number_are_refused(name):
    """`critic_hidden_sizes=512` (an easy slip on the CLI or in a grid) is refused with the field's name,
    not a TypeError from deep inside validation; a list is accepted as before."""
    cls = getattr(dsac, name)
    env, tiny, _, _ = CASES[name]
    config_cls = getattr(dsac, f"{name}Config")
    fields = [f.name for f in dataclasses.fields(config_cls) if f.name.endswith("hidden_sizes")]
    assert fields, f"{name} has no *_hidden_sizes field"
    for field in fields:
        with pytest.raises(ValueError, match=rf"{name}: {field} must be a list of layer widths.*got 16"):
            cls(env, **{**tiny, field: 16})
    agent = cls(env, **{**tiny, fields[0]: [16, 16]})
    assert getattr(agent.config, fields[0]) == (16, 16)


@pytest.mark.parametrize("name", AGENTS)
def test_learn_updates_and_predict(name):
    agent = make(name)
    before = {k: v.clone() for k, v in network_params(agent).items()}
    assert agent.learn(STEPS) is agent
    assert agent.num_timesteps == STEPS and agent.n_updates > 0
    after = network_params(agent)
    assert any(not torch.equal(before[k], after[k]) for k in before)
    space = agent.env.observation_space
    obs = space.sample()
    single, state = agent.predict(obs)  # SB3: (action, state), sampled by default
    assert state is None
    assert agent.env.action_space.contains(np.asarray(single, dtype=agent.env.action_space.dtype))
    greedy, _ = agent.predict(obs, deterministic=True)
    assert agent.env.action_space.contains(np.asarray(greedy, dtype=agent.env.action_space.dtype))
    batch, _ = agent.predict(np.stack([obs] * 5), deterministic=True)
    assert len(batch) == 5
    # the same action in a batch as alone (continuous: up to the matmul's rounding, which depends on the rows)
    np.testing.assert_allclose(np.asarray(batch[0], dtype=float), np.asarray(greedy, dtype=float), atol=1e-5)
    with pytest.raises(ValueError, match=name):
        agent.predict(np.zeros(space.shape[0] + 1))
    with pytest.raises(ValueError, match=name):
        agent.predict(np.full(space.shape, np.nan))
    returns = agent.evaluate(2, seed=0)
    assert returns.shape == (2,) and np.isfinite(returns).all()
    assert np.array_equal(returns, agent.evaluate(2, seed=0))


@pytest.mark.parametrize("name", AGENTS)
def test_updates_wait_for_a_batch_when_learning_starts_is_below_batch_size(name):
    """learning_starts=0 (as SB3 allows) with batch_size 32: the first gradient step comes once the buffer
    holds 32 transitions, not at step 1 with a sampling error."""
    agent = make(name, learning_starts=0, batch_size=32)
    agent.learn(100)
    cfg = agent.config
    steps = [t for t in range(1, 101) if t >= 32 and t % cfg.train_freq == 0]
    assert agent.n_updates == len(steps) * cfg.gradient_steps > 0


@pytest.mark.parametrize("name", AGENTS)
def test_learn_and_load_errors_open_with_the_agent_and_method(name, tmp_path):
    """The message starts with '<Agent>.<method>:' exactly: `match=name` alone let 'DiscreteDiscreteSAC.load'
    through, since that contains 'DiscreteSAC'."""
    message = rf"^{name}\.learn: total_timesteps must be an integer >= 0, got -1$"
    with pytest.raises(ValueError, match=message):
        make(name).learn(-1)
    other = AGENTS[(AGENTS.index(name) + 1) % len(AGENTS)]
    path = tmp_path / f"{other}.pt"
    make(other).save(path)
    with pytest.raises(ValueError, match=rf"^{name}\.load: .* holds a {other} checkpoint, not {name}; "):
        getattr(dsac, name).load(path)


@pytest.mark.parametrize("name", AGENTS)
def test_seeding(name):
    a, b, c = (make(name, seed=1).learn(STEPS), make(name, seed=1).learn(STEPS),
               make(name, seed=2).learn(STEPS))
    pa, pb, pc = network_params(a), network_params(b), network_params(c)
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    assert any(not torch.equal(pa[k], pc[k]) for k in pa)
    assert a.episodes == b.episodes


@pytest.mark.parametrize("name", AGENTS)
def test_save_load_round_trip_and_one_update(name, tmp_path):
    agent = make(name).learn(STEPS)
    path = tmp_path / "agent.pt"
    agent.save(path)
    assert not list(tmp_path.glob("*.tmp"))
    torch.load(path, weights_only=True)  # never executes code
    loaded = getattr(dsac, name).load(path)
    # saved mid-episode: the loaded agent starts a new episode (the env's inner state is not saved)
    assert_states_equal(agent.state_dict(), loaded.state_dict(), skip=("elapsed", "in_episode"))
    obs = np.stack([agent.env.observation_space.sample() for _ in range(8)])
    greedy = agent.predict(obs, deterministic=True)[0]
    assert np.array_equal(greedy, loaded.predict(obs, deterministic=True)[0])
    # promise (1): the same update from the same state gives exactly the same parameters
    agent.train(1)
    loaded.train(1)
    assert_states_equal(network_params(agent), network_params(loaded))
    no_buffer = getattr(dsac, name).load(path, load_buffer=False)
    assert len(no_buffer.buffer) == 0


def metrics_rows(run_dir):
    """metrics.csv without its wall-clock columns."""
    header, *rows = [line.split(",") for line in (run_dir / "metrics.csv").read_text().splitlines()]
    keep = [i for i, column in enumerate(header) if column not in ("time", "steps_per_s")]
    return [[row[i] for i in keep] for row in rows]


@pytest.mark.parametrize("name", AGENTS)
def test_bit_identical_continuation(name, tmp_path):
    total = 2 * STEPS
    reference = reference_run(name)
    # an episode boundary somewhere in the middle
    ends = [s for s, _, _ in reference.episodes if STEPS // 2 <= s <= total - 50]
    assert ends, "no episode ended in the window; lengthen the test run"
    k = ends[0]
    # a metrics row every `log` steps, with the checkpoint between two rows: the row after it averages
    # updates from before and after the resume
    log = next(n for n in (37, 41, 43) if k % n)
    logged = make(name).learn(total, run_dir=tmp_path / "ref", log_interval=log)
    first = make(name).learn(k, run_dir=tmp_path / "cut", log_interval=log)
    first.save(tmp_path / "k.pt")
    resumed = getattr(dsac, name).load(tmp_path / "k.pt").learn(total - k, run_dir=tmp_path / "cut",
                                                                log_interval=log)
    assert resumed.num_timesteps == total
    assert resumed.episodes == reference.episodes == logged.episodes
    assert_states_equal(logged.state_dict(), resumed.state_dict())
    # logging (and its interval) changes nothing but the statistics waiting for the next row
    assert_states_equal(reference.state_dict(), logged.state_dict(), skip=("elapsed", "pending_metrics"))
    assert len(metrics_rows(tmp_path / "ref")) == total // log
    assert metrics_rows(tmp_path / "cut") == metrics_rows(tmp_path / "ref")


class Killed(Exception):
    """Raised by a callback: the run ends as a killed one does, without learn's final checkpoint."""


def kill_at(step: int):
    def callback(agent):
        if agent.num_timesteps >= step:
            raise Killed
    return callback


@pytest.mark.parametrize("name", AGENTS)
def test_a_periodic_checkpoint_at_a_metrics_row_resumes_to_the_same_rows(name, tmp_path):
    # Cruise-control episodes last 1000 steps, as many as a metrics row: the periodic checkpoint often falls
    # on a row's step. It must be written after that row, or the statistics logged in it would be logged
    # again in the next row of the resumed run.
    ends = [s for s, _, _ in make(name).learn(STEPS // 2).episodes if STEPS // 4 <= s]
    assert ends, "no episode ended in the window; lengthen the test run"
    k = ends[0]  # after learning_starts: the row at k averages updates
    total = 2 * k
    make(name).learn(total, run_dir=tmp_path / "ref", log_interval=k)  # rows at k and 2k
    with pytest.raises(Killed):
        make(name).learn(total, run_dir=tmp_path / "cut", log_interval=k, checkpoint_every=k,
                         callback=kill_at(k + 5))
    resumed = getattr(dsac, name).load(tmp_path / "cut" / "checkpoint.pt")
    assert resumed.num_timesteps == k
    resumed.learn(total - k, run_dir=tmp_path / "cut", log_interval=k)
    assert len(metrics_rows(tmp_path / "ref")) == total // k >= 2
    assert metrics_rows(tmp_path / "cut") == metrics_rows(tmp_path / "ref")


class HugeReward(gym.Wrapper):
    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        return obs, 1e38, terminated, truncated, info


class NanObservation(gym.Wrapper):
    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return np.full_like(obs, np.nan), reward, terminated, truncated, info


@pytest.mark.parametrize("name", AGENTS)
def test_non_finite_loss_and_observation(name, tmp_path):
    env, tiny, _, _ = CASES[name]
    cls = getattr(dsac, name)
    agent = cls(HugeReward(gym.make(dsac_env_id(env))), **tiny)
    with pytest.raises(FloatingPointError, match=rf"{name}.*step \d+"):
        agent.learn(STEPS, run_dir=tmp_path, checkpoint_every=10**9)
    agent = cls(NanObservation(gym.make(dsac_env_id(env))), **tiny)
    with pytest.raises(ValueError, match=rf"{name}.*obs"):
        agent.learn(10)


def dsac_env_id(alias):
    import envs

    return envs.resolve(alias)


@pytest.mark.parametrize("name", AGENTS)
def test_cli_run_dir_and_resume(name, tmp_path):
    env, tiny, _, module = CASES[name]
    run_dir = tmp_path / "run"
    flags = []
    for key, value in tiny.items():
        flags.append("--" + key.replace("_", "-"))
        flags += [str(v) for v in value] if isinstance(value, tuple) else [str(value)]
    base = [sys.executable, "-m", module, "--env", env, "--run-dir", str(run_dir), "--no-progress",
            "--checkpoint-every", "100", "--eval-episodes", "1", "--threads", "1", *flags]
    out = subprocess.run([*base, "--total-steps", "300"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "final evaluation return" in out.stdout
    for f in ("config.json", "episodes.csv", "metrics.csv", "checkpoint.pt", "learning_curve.png"):
        assert (run_dir / f).exists(), f
    config = json.loads((run_dir / "config.json").read_text())
    assert config["batch_size"] == tiny["batch_size"]
    header = (run_dir / "episodes.csv").read_text().splitlines()[0]
    assert header == "step,return,length,time"
    out = subprocess.run([*base, "--total-steps", "500"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "resuming" in out.stdout
    steps = [int(line.split(",")[0]) for line in (run_dir / "episodes.csv").read_text().splitlines()[1:]]
    assert steps == sorted(steps) and len(steps) == len(set(steps))
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["counters"]["num_timesteps"] == 500


def test_cli_eval_episodes_zero_skips_the_evaluation_and_negative_is_refused(tmp_path):
    # cli_main is one function copied into every agent file (test_copies), so DQN stands for all
    env, tiny, _, module = CASES["DQN"]
    flags = [x for k, v in tiny.items() for x in ("--" + k.replace("_", "-"), str(v))
             if not isinstance(v, tuple)]
    base = [sys.executable, "-m", module, "--env", env, "--run-dir", str(tmp_path / "run"), "--no-progress",
            "--threads", "1", "--total-steps", "50", *flags]
    out = subprocess.run([*base, "--eval-episodes", "0"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "no final evaluation" in out.stdout and "nan" not in out.stdout + out.stderr
    out = subprocess.run([*base, "--eval-episodes", "-1"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 2 and "--eval-episodes must be >= 0" in out.stderr


def test_cli_env_kwargs_build_the_run_and_a_resume_with_others_is_refused(tmp_path, capsys):
    # cli_main is one function copied into every agent file (test_copies), so DQN stands for all
    import dsac.dqn

    env, tiny, _, _ = CASES["DQN"]
    flags = [x for k, v in tiny.items() for x in ("--" + k.replace("_", "-"), str(v))
             if not isinstance(v, tuple)]
    run_dir = tmp_path / "run"

    def argv(steps, *extra):
        return ["--env", env, "--run-dir", str(run_dir), "--no-progress", "--eval-episodes", "1",
                "--total-steps", str(steps), *flags, *extra]

    dsac.dqn.main(argv(150, "--env-kwargs", '{"sutton_barto_reward": true}'))
    assert json.loads((run_dir / "config.json").read_text())["env_kwargs"] == {"sutton_barto_reward": True}
    with open(run_dir / "episodes.csv") as f:  # the Sutton-Barto reward: 0 per step, -1 at the fall
        assert {float(r["return"]) for r in csv.DictReader(f)} <= {0.0, -1.0}
    for other in ('{"sutton_barto_reward": false}', "{}"):  # another task is never resumed into this run
        with pytest.raises(SystemExit) as refused:
            dsac.dqn.main(argv(300, "--env-kwargs", other))
        assert refused.value.code == 2
        err = capsys.readouterr().err
        assert "holds a run that this command does not match (env_kwargs: run " in err, err
    dsac.dqn.main(argv(300))  # without --env-kwargs: the run's own
    assert "resuming" in capsys.readouterr().out
    agent = dsac.DQN.load(run_dir / "checkpoint.pt")
    assert agent.num_timesteps == 300 and agent.env_kwargs == {"sutton_barto_reward": True}
    for bad, message in (("{sutton", "--env-kwargs must be a JSON object, got"),
                         ("[1]", "JSON object ({...})")):
        with pytest.raises(SystemExit) as refused:
            dsac.dqn.main(argv(10, "--env-kwargs", bad, "--fresh"))
        assert refused.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.parametrize("module,env,kind", [("dsac.qrsac", "pendulum", "QRSAC"),
                                             ("dsac.iqnsac", "cartpole", "DiscreteIQNSAC")])
def test_cli_of_a_two_class_module_builds_its_env_with_the_env_kwargs(module, env, kind, tmp_path):
    """dsac.qrsac / dsac.iqnsac pick the class from the action space of the env built with --env-kwargs."""
    name = kind
    _, tiny, _, _ = CASES[name]
    flags = []
    for key, value in tiny.items():
        flags.append("--" + key.replace("_", "-"))
        flags += [str(v) for v in value] if isinstance(value, tuple) else [str(value)]
    kwargs, reading = ENV_KWARGS[env]
    out = subprocess.run([sys.executable, "-m", module, "--env", env, "--run-dir", str(tmp_path), "--threads",
                          "1", "--no-progress", "--eval-episodes", "1", "--total-steps", "100",
                          "--env-kwargs", json.dumps(kwargs), *flags],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    agent = getattr(dsac, name).load(tmp_path / "checkpoint.pt")
    assert agent.env_kwargs == kwargs and reading(agent.env) == kwargs[next(iter(kwargs))]


def test_cli_time_limit_stops_at_an_episode_end_and_the_resumed_run_is_the_uninterrupted_one(
        tmp_path, monkeypatch, capsys):
    # cli_main is one function copied into every agent file (test_copies), so DQN stands for all
    import dsac.dqn

    env, tiny, _, _ = CASES["DQN"]
    flags = [x for k, v in tiny.items() for x in ("--" + k.replace("_", "-"), str(v))
             if not isinstance(v, tuple)]
    total = 3000

    def argv(run_dir, *extra):
        return ["--env", env, "--run-dir", str(run_dir), "--no-progress", "--checkpoint-every", "1000",
                "--eval-episodes", "1", "--total-steps", str(total), *flags, *extra]

    def rows(path, keep):
        with open(path, newline="") as f:
            return [[row[i] for i in keep] for row in csv.reader(f)]

    callbacks = []  # what cli_main passes to learn: nothing without a limit (no call per env step)
    learn = dsac.dqn.DQN.learn

    def spy(self, *args, **kwargs):
        callbacks.append(kwargs.get("callback"))
        return learn(self, *args, **kwargs)

    monkeypatch.setattr(dsac.dqn.DQN, "learn", spy)
    dsac.dqn.main(argv(tmp_path / "ref"))
    cut = tmp_path / "cut"
    with pytest.raises(SystemExit) as stop:
        dsac.dqn.main(argv(cut, "--time-limit", "0.005"))  # 0.3 s: thousands of steps take longer
    assert stop.value.code == os.EX_TEMPFAIL == 75
    assert f"run this to resume from {cut / 'checkpoint.pt'}: python -m " in capsys.readouterr().out
    assert callbacks[0] is None and callable(callbacks[1])
    step = torch.load(cut / "checkpoint.pt", weights_only=True)["counters"]["num_timesteps"]
    assert 0 < step < total
    assert int(rows(cut / "episodes.csv", [0])[-1][0]) == step  # stopped where an episode ended
    assert (cut / "learning_curve.png").exists()  # refreshed with the checkpoint
    assert not (cut / "evaluation.json").exists()  # no final evaluation yet
    dsac.dqn.main(argv(cut))  # resumes
    ref = tmp_path / "ref"
    assert rows(cut / "episodes.csv", [0, 1, 2]) == rows(ref / "episodes.csv", [0, 1, 2])
    assert rows(cut / "metrics.csv", [0, 2, 3, 4, 6]) == rows(ref / "metrics.csv", [0, 2, 3, 4, 6])
    weights = [torch.load(d / "checkpoint.pt", weights_only=True)["modules"]["q_net"] for d in (ref, cut)]
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])

    with pytest.raises(SystemExit) as stop:  # no time left: nothing is trained
        dsac.dqn.main(argv(tmp_path / "none", "--time-limit", "0"))
    assert stop.value.code == 75 and not (tmp_path / "none" / "checkpoint.pt").exists()
    assert "run this to start it (the limit ran out before training began" in \
        capsys.readouterr().out
    with pytest.raises(SystemExit) as bad:
        dsac.dqn.main(argv(tmp_path / "bad", "--time-limit", "nan"))
    assert bad.value.code == 2


@pytest.mark.parametrize("name", AGENTS)
def test_cli_help_lists_every_field(name):
    """`--env X --help` shows the options of X's agent class (one class, also in a two-class file)."""
    env, _, _, module = CASES[name]
    out = subprocess.run([sys.executable, "-m", module, "--env", env, "--help"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0
    assert f"hyperparameters of {name} " in out.stdout
    others = [n for n, case in CASES.items() if case[3] == module and n != name]
    assert all(f"hyperparameters of {n} " not in out.stdout for n in others)
    for field in vars(getattr(dsac, name)(env).config):
        assert "--" + field.replace("_", "-") in out.stdout, field
    assert "at the end (0: no final evaluation)" in " ".join(out.stdout.split())  # argparse wraps lines


# agent -> (config field, optimizer attribute, default epsilon; None = 0.01 / batch_size) of the quantile
# critics
ADAM_EPS = {
    "QRDQN": ("adam_eps", "optimizer", None),
    "IQN": ("adam_eps", "optimizer", None),
    "QRSAC": ("critic_adam_eps", "critic_optimizer", 1e-8),
    "DiscreteQRSAC": ("critic_adam_eps", "critic_optimizer", 1e-8),
    "IQNSAC": ("critic_adam_eps", "critic_optimizer", 1e-8),
    "DiscreteIQNSAC": ("critic_adam_eps", "critic_optimizer", 1e-8),
}


@pytest.mark.parametrize("name", sorted(ADAM_EPS))
def test_quantile_critic_adam_eps(name):
    field, attr, default = ADAM_EPS[name]
    eps = lambda agent: getattr(agent, attr).param_groups[0]["eps"]  # noqa: E731
    batch = CASES[name][1]["batch_size"]
    assert eps(make(name)) == (0.01 / batch if default is None else default)
    # None is the QR-DQN / IQN papers' 0.01 / 32 at their batch of 32, scaled with the batch (sb3-contrib)
    assert eps(make(name, **{field: None})) == 0.01 / batch
    full = getattr(dsac, name)(CASES[name][0])
    assert eps(full) == (0.01 / full.config.batch_size if default is None else default)
    assert eps(make(name, **{field: 1e-6})) == 1e-6
    if attr == "critic_optimizer":  # the actor keeps torch's default
        assert make(name, **{field: None}).actor_optimizer.param_groups[0]["eps"] == 1e-8
    for bad in (0.0, -1e-8):
        with pytest.raises(ValueError, match=f"^{name}.*{field}"):
            make(name, **{field: bad})


BF16_AGENTS = [n for n in AGENTS
               if "precision" in {f.name for f in dataclasses.fields(getattr(dsac, n + "Config"))}]


@pytest.mark.parametrize("name", BF16_AGENTS)
def test_bf16_on_a_cpu_without_avx512_warns_by_name(name, monkeypatch):
    """Without AVX512 torch's bf16 matmuls are slow (50x fp32 at 256 x 256 on an AVX2 EPYC)."""
    monkeypatch.setattr(torch.cpu, "_is_avx2_supported", lambda: True)
    monkeypatch.setattr(torch.cpu, "_is_avx512_supported", lambda: False)
    message = rf"^{name}: precision='bf16' on a CPU without AVX512.*precision='fp32'"
    with pytest.warns(UserWarning, match=message):
        make(name, precision="bf16")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make(name)  # fp32: silent
        monkeypatch.setattr(torch.cpu, "_is_avx512_supported", lambda: True)
        agent = make(name, precision="bf16")  # AVX512: silent
    with agent._autocast():
        assert torch.get_autocast_dtype("cpu") == torch.bfloat16 and torch.is_autocast_enabled("cpu")


@pytest.mark.parametrize("name", BF16_AGENTS)
def test_bf16_on_a_gpu_without_bf16_is_refused_by_name(name, monkeypatch):
    """A CUDA card before Ampere has no bf16: one line naming the agent and the card, not a slow emulation."""
    module = sys.modules[getattr(dsac, name).__module__]
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: False)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "Tesla V100")
    with pytest.raises(ValueError, match=rf"^{name}: precision='bf16' needs a GPU with bf16.*Tesla V100"):
        module.bf16_autocast(name, "bf16", torch.device("cuda"))
    assert module.bf16_autocast(name, "fp32", torch.device("cuda"))() is not None  # fp32: a no-op context


@pytest.mark.parametrize("module_name", ["sac", "discrete_sac", "qrsac", "iqnsac"])
def test_ensemble_linear_backward_keeps_the_forward_autocast_state(module_name):
    """EnsembleLinear records the autocast state of its input's device type and runs its backward under it:
    under CPU bf16 autocast its gradients are the bf16 products autograd gives for baddbmm there."""
    module = importlib.import_module(f"dsac.{module_name}")
    gen = torch.Generator().manual_seed(0)
    shapes = ((2, 8, 5), (2, 5, 3), (2, 1, 3))
    x, w, b = (torch.randn(*shape, generator=gen, requires_grad=True) for shape in shapes)
    grads = []
    for fn in (module.EnsembleLinear.apply, torch.baddbmm):
        args = (x, w, b) if fn is not torch.baddbmm else (b, x, w)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = fn(*args)
        assert y.dtype == torch.bfloat16
        grads.append(torch.autograd.grad(y.float().square().sum(), (x, w, b)))
    for ours, autograd in zip(*grads, strict=True):
        assert ours.dtype == torch.float32
        torch.testing.assert_close(ours, autograd, atol=0.05, rtol=0.02)


# ----------------------------------------------------------------------------------------------------
# Tests that catch a broken agent (scripts/mutate.py plants each bug they are meant to catch)
# ----------------------------------------------------------------------------------------------------


class EndsAtFive(gym.Wrapper):
    """Every episode lasts 5 steps: odd episodes end terminated, even ones truncated (a time limit)."""

    episode = 0

    def reset(self, **kwargs):
        self.t, self.episode = 0, self.episode + 1
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, _, _, info = self.env.step(action)  # neither CartPole nor Pendulum ends within 5 steps
        self.t += 1
        end = self.t == 5
        return obs, reward, end and self.episode % 2 == 1, end and self.episode % 2 == 0, info


@pytest.mark.parametrize("name", AGENTS)
def test_terminations_and_truncations_are_stored_as_such(name):
    """d in every target is gymnasium's `terminated`: a time-limit truncation is stored as not terminal (it
    bootstraps), a termination as terminal."""
    env, tiny, _, _ = CASES[name]
    agent = getattr(dsac, name)(EndsAtFive(gym.make(dsac_env_id(env))), **tiny)
    agent.learn(40)
    assert [n for _, _, n in agent.episodes] == [5] * 8
    expected = [1.0 if i % 10 == 4 else 0.0 for i in range(40)]  # episodes 1, 3, 5, 7 terminate
    assert agent.buffer.terminated[:40].tolist() == expected


@pytest.mark.parametrize("name", AGENTS)
def test_evaluate_is_the_deterministic_rollout(name):
    """evaluate's returns are those of greedy episodes on a fresh env, seed + i each, rolled out by hand."""
    import copy

    import envs

    agent = copy.deepcopy(reference_run(name))
    agent.num_timesteps = 0  # epsilon 1 for the DQN family: a sampled action would differ from the greedy
    returns = agent.evaluate(2, seed=7)
    manual = []
    env = envs.make(CASES[name][0])
    for i in range(2):
        obs, _ = env.reset(seed=7 + i)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(agent.predict(obs, deterministic=True)[0])
            total += float(reward)
            done = terminated or truncated
        manual.append(total)
    assert returns.tolist() == manual
    assert all(r != 0 for r in manual)


def grad_norms(agent, steps):
    """{optimizer name: [total gradient norm at each optimizer step]} over `agent.learn(steps)`."""
    norms: dict = {}
    for key, optimizer in agent._optimizers().items():
        if optimizer is None:
            continue

        def hook(opt, args, kwargs, key=key):
            grads = [p.grad.detach().flatten() for g in opt.param_groups for p in g["params"]
                     if p.grad is not None]
            norms.setdefault(key, []).append(torch.linalg.vector_norm(torch.cat(grads)).item())

        optimizer.register_step_pre_hook(hook)
    agent.learn(steps)
    return norms


@pytest.mark.parametrize("name", AGENTS)
def test_max_grad_norm_clips_every_optimizer_step(name):
    limit = 1e-3
    unclipped = grad_norms(make(name), 100)
    assert max(max(v) for v in unclipped.values()) > 10 * limit  # the limit does bind
    clipped = grad_norms(make(name, max_grad_norm=limit), 100)
    assert clipped.keys() == unclipped.keys() and all(clipped.values())
    for key, values in clipped.items():
        assert max(values) <= limit * (1 + 1e-3), (key, max(values))


@pytest.mark.parametrize("name", AGENTS)
def test_train_freq_and_gradient_steps_above_one(name):
    """tune.py samples train_freq and gradient_steps > 1: train(gradient_steps) every train_freq steps."""
    agent = make(name, learning_starts=40, train_freq=3, gradient_steps=2)
    calls, train = [], agent.train

    def spy(n):
        calls.append((agent.num_timesteps, n))
        return train(n)

    agent.train = spy
    agent.learn(100)
    steps = [t for t in range(40, 101) if t % 3 == 0]
    assert calls == [(t, 2) for t in steps]
    assert agent.n_updates == 2 * len(steps)


EPSILON_AGENTS = [n for n in AGENTS if isinstance(getattr(getattr(dsac, n), "epsilon", None), property)]


@pytest.mark.parametrize("name", EPSILON_AGENTS)
def test_epsilon_decays_linearly(name):
    agent = make(name, exploration_steps=100, exploration_initial_eps=1.0, exploration_final_eps=0.1)
    for step, eps in ((0, 1.0), (50, 0.55), (100, 0.1), (10_000, 0.1)):
        agent.num_timesteps = step
        assert agent.epsilon == pytest.approx(eps)


@pytest.mark.parametrize("name", [n for n in AGENTS if n not in EPSILON_AGENTS])
def test_actions_before_learning_starts_are_uniform_whatever_the_networks(name):
    """The SAC family acts uniformly at random before learning_starts: the same actions with networks
    scrambled, and spread over the whole action space."""
    a, b = make(name), make(name)
    with torch.no_grad():
        for module in b._modules().values():
            for p in module.parameters():
                p.mul_(50.0).add_(3.0)
    n = CASES[name][1]["learning_starts"] - 1
    a.learn(n)
    b.learn(n)
    assert a.n_updates == 0
    assert np.array_equal(a.buffer.actions[:n], b.buffer.actions[:n])
    space = a.env.action_space
    if isinstance(space, gym.spaces.Box):
        actions = a.buffer.actions[:n]
        assert (actions.min(axis=0) < space.low / 2).all() and (actions.max(axis=0) > space.high / 2).all()
    else:
        assert set(a.buffer.actions[:n].astype(int).tolist()) == set(range(space.n))


def target_pairs(agent):
    """(target name, online name) of each target network of the agent."""
    modules = agent._modules()
    if "target_net" in modules:
        return [("target_net", "q_net")]
    return [(k, k.removesuffix("_target")) for k in modules if k.endswith("_target")]


@pytest.mark.parametrize("name", AGENTS)
def test_target_networks_follow_every_c_steps_with_tau(name):
    """Every target_update_interval steps (once updates run): a hard copy (DQN family) or Polyak averaging
    target <- tau online + (1 - tau) target (tau_pi for the actor); unchanged in between."""
    fields = {f.name for f in dataclasses.fields(getattr(dsac, f"{name}Config"))}
    extra = {"tau": 0.3, "tau_pi": 0.6} if "tau" in fields else {}
    agent = make(name, target_update_interval=5, **extra)
    agent.learn(69)  # updates from step 64 on
    pairs = target_pairs(agent)
    assert pairs
    modules = agent._modules()
    old = {t: [p.clone() for p in modules[t].parameters()] for t, _ in pairs}
    agent.learn(1)  # step 70: a multiple of C
    for t, o in pairs:
        tau = 1.0 if not extra else extra["tau_pi" if t == "actor_target" else "tau"]
        for before, new, online in zip(old[t], modules[t].parameters(), modules[o].parameters(), strict=True):
            assert torch.allclose(new, tau * online + (1 - tau) * before, atol=1e-6), t
        assert any(not torch.equal(a, b) for a, b in zip(old[t], modules[t].parameters(), strict=True)), t
    now = {t: [p.clone() for p in modules[t].parameters()] for t, _ in pairs}
    agent.learn(1)  # step 71: not a multiple
    for t, _ in pairs:
        assert all(torch.equal(a, b) for a, b in zip(now[t], modules[t].parameters(), strict=True)), t


# key of a check message (its first word) -> (bad overrides, the message after "<Agent>: ") of each check with
# that key, in the order the agent checks them
CONFIG_ERRORS: dict[str, list[tuple[dict, str]]] = {
    "learning_rate": [(dict(learning_rate=0.0), "learning_rate must be > 0")],
    "gamma": [(dict(gamma=1.5), r"gamma must be in \[0, 1\]")],
    "batch_size": [(dict(batch_size=0), "batch_size must be >= 1")],
    "buffer_size": [(dict(buffer_size=16), r"buffer_size \(16\) must be >= batch_size")],
    "learning_starts": [(dict(learning_starts=-1), "learning_starts must be >= 0")],
    "train_freq": [(dict(train_freq=0), "train_freq must be >= 1")],
    "gradient_steps": [(dict(gradient_steps=0), "gradient_steps must be >= 1")],
    "target_update_interval": [(dict(target_update_interval=0), "target_update_interval must be >= 1")],
    "max_grad_norm": [(dict(max_grad_norm=0.0), "max_grad_norm must be > 0")],
    "exploration_initial_eps": [(dict(exploration_initial_eps=1.5), "exploration_initial_eps must be in")],
    "exploration_final_eps": [(dict(exploration_final_eps=-0.1), "exploration_final_eps must be in")],
    "exploration_steps": [(dict(exploration_steps=-1), "exploration_steps must be >= 0")],
    "loss": [(dict(loss="l1"), "loss must be 'mse' or 'huber'")],
    "advantage_learning": [(dict(advantage_learning=1.0), "advantage_learning must be in")],
    "adam_eps": [(dict(adam_eps=0.0), "adam_eps must be > 0")],
    "critic_adam_eps": [(dict(critic_adam_eps=0.0), "critic_adam_eps must be > 0")],
    "n_quantiles": [(dict(n_quantiles=0), "n_quantiles must be")],
    "kappa": [(dict(kappa=-1.0), "kappa must be")],
    "num_tau_samples": [(dict(num_tau_samples=0), "num_tau_samples must be")],
    "num_tau_prime_samples": [(dict(num_tau_prime_samples=0), "num_tau_prime_samples must be")],
    "num_quantile_samples": [(dict(num_quantile_samples=0), "num_quantile_samples must be")],
    "num_cosines": [(dict(num_cosines=0), "num_cosines must be")],
    "embedding_dim": [(dict(embedding_dim=0), "embedding_dim must be")],
    "tau_embedding": [(dict(tau_embedding="bogus"), "tau_embedding must be")],
    "tau": [(dict(tau=0.0), r"tau must be in \(0, 1\]")],
    "tau_pi": [(dict(tau_pi=1.5), r"tau_pi must be in \(0, 1\]")],
    "alpha": [(dict(alpha=0.0), "alpha must be > 0")],
    "alpha_lr": [(dict(alpha_lr=0.0), "alpha_lr must be")],
    "target_entropy": [(dict(target_entropy=float("inf")), "target_entropy must be")],
    "target_entropy_ratio": [(dict(target_entropy_ratio=1.0), "target_entropy_ratio must be")],
    "n_critics": [(dict(n_critics=0), "n_critics must be")],
    "precision": [(dict(precision="fp16"), "precision must be 'fp32' or 'bf16'")],
    "actor_taus": [(dict(actor_taus="bogus"), "actor_taus must be")],
    "tau_sampling": [(dict(tau_sampling="bogus"), "tau_sampling must be")],
    "discrete_target": [(dict(discrete_target="bogus"), "discrete_target must be")],
    "critic_rule": [(dict(critic_rule="single", n_critics=2), "critic_rule 'single' needs n_critics=1"),
                    (dict(critic_rule="min_mean", n_critics=1),
                     "critic_rule 'min_mean' needs n_critics >= 2"),
                    (dict(critic_rule="truncate:8"), "critic_rule 'truncate:8' must keep atoms")],
    **{field: [({field: (0,)}, f"{field} must be")]
       for field in ("hidden_sizes", "actor_hidden_sizes", "critic_hidden_sizes", "state_hidden_sizes",
                     "tau_hidden_sizes", "final_hidden_sizes")},
}


@pytest.mark.parametrize("name", AGENTS)
def test_every_config_check_refuses_its_bad_value(name, monkeypatch):
    """Each (ok, message) check of the agent's config (recorded from its check_config calls) has a bad value
    in CONFIG_ERRORS, which the agent refuses with that message: a removed or loosened check fails here, and
    so does a new check without an entry."""
    import importlib

    module = importlib.import_module(CASES[name][3])
    original, messages = module.check_config, []

    def record(agent_name, checks):
        messages.extend(m for _, m in checks)
        return original(agent_name, checks)

    monkeypatch.setattr(module, "check_config", record)
    make(name)
    monkeypatch.setattr(module, "check_config", original)
    keys = [m.split()[0] for m in messages if not m.startswith("needs ")]  # "needs": the env's action bounds
    counts = {k: keys.count(k) for k in keys}
    missing = [k for k, c in counts.items() if len(CONFIG_ERRORS.get(k, [])) != c]
    assert not missing, f"add bad values of {missing} to CONFIG_ERRORS"
    for key in counts:
        for bad, message in CONFIG_ERRORS[key]:
            with pytest.raises(ValueError, match=rf"^{name}: {message}"):
                make(name, **bad)


def test_cli_checkpoint_every_sets_the_periodic_checkpoints(tmp_path, monkeypatch):
    # cli_main is one function copied into every agent file (test_copies), so DQN stands for all
    import dsac.dqn

    env, tiny, _, _ = CASES["DQN"]
    flags = [x for k, v in tiny.items() for x in ("--" + k.replace("_", "-"), str(v))
             if not isinstance(v, tuple)]
    saved, save = [], dsac.dqn.DQN.save

    def spy(self, path):
        saved.append(self.num_timesteps)
        save(self, path)

    monkeypatch.setattr(dsac.dqn.DQN, "save", spy)
    monkeypatch.setattr(dsac.dqn, "plot_learning_curve", lambda *args, **kwargs: None)
    dsac.dqn.main(["--env", env, "--run-dir", str(tmp_path / "run"), "--no-progress", "--eval-episodes", "0",
                   "--total-steps", "400", "--checkpoint-every", "100", "--learning-rate", "1e-3", *flags])
    assert len(saved) >= 4 and saved[-1] == 400  # at the first episode end after 100, 200, 300; at the end
    assert all(b - a < 200 for a, b in pairwise(saved))
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["learning_rate"] == 1e-3 and config["run"]["checkpoint_every"] == 100


def test_learning_curve_of_a_run_without_a_finished_episode_says_so_without_warnings(tmp_path):
    """A checkpoint before the first episode end refreshes learning_curve.png from a header-only
    episodes.csv: a picture that says so, no numpy or matplotlib warning; with episodes, their curve."""
    from PIL import Image

    (tmp_path / "episodes.csv").write_text("step,return,length,time\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        empty = dsac.dqn.plot_learning_curve(tmp_path, "empty")
    blank = np.asarray(Image.open(empty).convert("L"))
    rows = [(100 * (i + 1), float(i % 7), 100, 0.1 * i) for i in range(30)]
    with open(tmp_path / "episodes.csv", "w", newline="") as f:
        csv.writer(f).writerows([("step", "return", "length", "time"), *rows])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        full = np.asarray(Image.open(dsac.dqn.plot_learning_curve(tmp_path, "thirty")).convert("L"))
    assert blank.shape == full.shape
    # the text sits in the middle of an otherwise empty plot; the curves cover much more of the axes
    assert (blank < 128).sum() < (full < 128).sum()
    h, w = blank.shape
    middle = blank[h // 2 - 10: h // 2 + 10, w // 3: 2 * w // 3]
    assert (middle < 128).any()
