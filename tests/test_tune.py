"""scripts/tune.py: search spaces, pruning, and for real: two worker processes on one sqlite study."""

from __future__ import annotations

import contextlib
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import optuna
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "tune.py"
sys.path.insert(0, str(ROOT / "scripts"))
import tune  # noqa: E402

TINY = ["--set", "buffer_size=400", "--set", "learning_starts=64", "--set", "batch_size=32",
        "--set", "hidden_sizes=[16,16]", "--set", "exploration_steps=200"]


def command(storage: str, out: Path, n_trials: int, *extra: str) -> list[str]:
    return [sys.executable, str(SCRIPT), "--algo", "dqn", "--env", "cartpole", "--n-trials", str(n_trials),
            "--total-steps", "300", "--eval-every", "100", "--eval-episodes", "1", "--storage", storage,
            "--out", str(out), "--pruner-startup-trials", "1", "--quiet", *TINY, *extra]


def test_every_algorithm_has_a_search_space():
    assert set(tune.SEARCH_SPACES) == {"dqn", "qrdqn", "iqn", "sac", "discrete_sac", "qrsac", "iqnsac"}


@pytest.mark.parametrize("algo", sorted(tune.SEARCH_SPACES))
def test_search_spaces_sample_and_respect_fixed_fields(algo):
    discrete = SimpleNamespace(action_space=gym.spaces.Discrete(4))
    box = SimpleNamespace(action_space=gym.spaces.Box(-1, 1, (3,)))
    for env in (discrete, box):
        study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
        trial = study.ask()
        s = tune.Space(trial, fixed={"learning_rate": 0.123, "gamma": 0.5})
        tune.SEARCH_SPACES[algo](s, env)
        assert "learning_rate" not in s.config and "gamma" not in s.config  # fixed: not searched
        assert "learning_rate" not in trial.params and "gamma" not in trial.params
        assert json.loads(json.dumps(s.config)) == s.config  # JSON-able
        if "target_entropy" in s.config:
            if env is discrete:
                assert 0 < s.config["target_entropy"] <= 0.98 * math.log(4)
            else:
                assert -4.0 * 3 <= s.config["target_entropy"] <= -0.25 * 3
    if algo in ("qrdqn", "qrsac"):
        assert "n_quantiles" in s.config
    if algo in ("iqn", "iqnsac"):
        iqn_fields = {"num_tau_samples", "num_tau_prime_samples", "num_quantile_samples", "embedding_dim"}
        assert iqn_fields <= set(s.config)


def test_layers_from_width_and_depth():
    trial = optuna.trial.FixedTrial({"hidden_sizes_width": 64, "hidden_sizes_depth": 3})
    s = tune.Space(trial, fixed={})
    assert s.layers("hidden_sizes") == [64, 64, 64]
    assert tune.Space(trial, fixed={"hidden_sizes": [8]}).layers("hidden_sizes") == [8]


def test_agent_class():
    from dsac.dqn import DQN

    assert tune.agent_class("dqn", gym.make("CartPole-v1")) is DQN


def test_pruning_on_intermediate_evaluations(tmp_path, monkeypatch):
    """Trial 0 evaluates to 100; later trials to 0 and are pruned at their first report (median 100)."""
    from dsac.dqn import DQN

    calls = []

    def fake_evaluate(self, n_episodes=10, seed=None):
        calls.append(self.num_timesteps)
        return np.full(n_episodes, 100.0 if len(calls) <= 3 else 0.0)

    monkeypatch.setattr(DQN, "evaluate", fake_evaluate)
    storage = f"sqlite:///{tmp_path / 'p.db'}"
    args = tune.build_parser().parse_args(command(storage, tmp_path / "out", 3, "--objective", "final")[2:])
    tune.run_worker(args)
    study = optuna.load_study(study_name="dqn-cartpole", storage=storage)
    states = [t.state for t in sorted(study.trials, key=lambda t: t.number)]
    assert states == [optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED,
                      optuna.trial.TrialState.PRUNED]
    assert calls[:3] == [100, 200, 300]  # evaluated every --eval-every steps from the learn callback
    assert study.trials[0].intermediate_values == {100: 100.0, 200: 100.0, 300: 100.0}
    assert study.best_value == 100.0
    best = json.loads((tmp_path / "out" / "best.json").read_text())
    assert best == study.best_trial.user_attrs["config"] and "seed" not in best
    assert best["hidden_sizes"] == [16, 16] and best["buffer_size"] == 400


def test_env_kwargs_build_every_trial_and_belong_to_the_study(tmp_path, monkeypatch):
    """--env-kwargs reach the trained and the evaluated env, name the default study and are recorded in it;
    a worker with other env kwargs is refused, and best_trial.json names them for the agent CLI."""
    storage = f"sqlite:///{tmp_path / 'e.db'}"
    kwargs = {"sutton_barto_reward": True}
    argv = command(storage, tmp_path / "out", 1, "--env-kwargs", json.dumps(kwargs))[2:]
    args = tune.build_parser().parse_args(argv)
    assert args.env_kwargs == kwargs
    name = tune.study_name(args)
    assert name.startswith("dqn-cartpole-env") and name != tune.study_name(
        tune.build_parser().parse_args(command(storage, tmp_path / "out", 1)[2:]))
    from dsac.dqn import DQN

    seen = []
    evaluate = DQN.evaluate

    def spy(self, *a, **k):
        seen.append((self.env_kwargs, self.env.unwrapped._sutton_barto_reward))
        returns = evaluate(self, *a, **k)
        seen.append(self._eval_env.unwrapped._sutton_barto_reward)
        return returns

    monkeypatch.setattr(DQN, "evaluate", spy)
    tune.run_worker(args)
    assert seen[:2] == [(kwargs, True), True]
    study = optuna.load_study(study_name=name, storage=storage)
    assert study.user_attrs["env_kwargs"] == kwargs and len(study.trials) == 1
    # the Sutton-Barto reward pays 0 per step and -1 at the fall: no evaluation is positive
    assert study.best_value <= 0
    assert json.loads((tmp_path / "out" / "best_trial.json").read_text())["env_kwargs"] == kwargs
    other = tune.build_parser().parse_args([*argv, "--study-name", name, "--env-kwargs", "{}"])
    with pytest.raises(SystemExit, match="tunes on env_kwargs"):
        tune.run_worker(other)
    proc = subprocess.run(command(storage, tmp_path / "out", 1, "--env-kwargs", "[1]"), cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--env-kwargs: must be a JSON object ({...})" in proc.stderr


def test_timeout_starts_no_trial_after_it(tmp_path):
    storage = f"sqlite:///{tmp_path / 't.db'}"
    started = time.time()
    limit_s = 20  # the worker's start-up took up to 8 s on a loaded machine, the first trial 4 s
    proc = subprocess.run(command(storage, tmp_path / "out", 1000, "--timeout", str(limit_s / 60)), cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    trials = optuna.load_study(study_name="dqn-cartpole", storage=storage).trials
    assert 1 <= len(trials) < 1000
    # every trial started before the limit (optuna checks it before asking for a trial, whose start the
    # storage records a moment later); the one running then finished (or was pruned)
    starts = [t.datetime_start.timestamp() - started for t in trials]
    assert max(starts) < limit_s + 2, starts
    finished = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    assert all(t.state in finished for t in trials), [t.state for t in trials]
    for bad in ("0", "inf"):
        proc = subprocess.run(command(storage, tmp_path / "out", 1, "--timeout", bad), cwd=ROOT,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and "--timeout must be a finite number of minutes > 0" in proc.stderr


@pytest.fixture(scope="module")
def two_worker_study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tune")
    storage = f"sqlite:///{tmp / 'tune.db'}"
    out = tmp / "out"
    procs = [subprocess.Popen(command(storage, out, 3), cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for _ in range(2)]
    outputs = [p.communicate(timeout=300)[0] for p in procs]
    for p, text in zip(procs, outputs, strict=True):
        assert p.returncode == 0, text
    return storage, out, outputs


@pytest.mark.xdist_group("two_worker_study")  # one pytest-xdist worker builds the study once
def test_two_workers_share_one_study_without_duplicates(two_worker_study):
    storage, out, _ = two_worker_study
    study = optuna.load_study(study_name="dqn-cartpole", storage=storage)
    numbers = [t.number for t in study.trials]
    assert sorted(numbers) == list(range(6))  # 2 workers x 3 trials, distinct numbers
    assert len({t._trial_id for t in study.trials}) == 6
    ok = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    assert all(t.state in ok for t in study.trials), [t.state for t in study.trials]
    assert all(t.user_attrs["config"]["buffer_size"] == 400 for t in study.trials)
    assert (out / "best.json").exists() and (out / "trials.csv").exists()

    # resumable: a new worker joins the same study and adds its trials
    subprocess.run(command(storage, out, 1), cwd=ROOT, check=True, timeout=300, capture_output=True)
    study = optuna.load_study(study_name="dqn-cartpole", storage=storage)
    assert sorted(t.number for t in study.trials) == list(range(7))


@pytest.mark.xdist_group("two_worker_study")  # one pytest-xdist worker builds the study once
def test_best_json_is_accepted_by_the_agent_cli(two_worker_study, tmp_path):
    _, out, _ = two_worker_study
    best = json.loads((out / "best.json").read_text())
    subprocess.run([sys.executable, "-m", "dsac.dqn", "--env", "cartpole", "--config", str(out / "best.json"),
                    "--total-steps", "150", "--run-dir", str(tmp_path / "run"), "--eval-episodes", "1",
                    "--seed", "3", "--no-progress"], cwd=ROOT, check=True, timeout=120, capture_output=True)
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["seed"] == 3
    for key, value in best.items():
        assert config[key] == value, key


def running_trials(storage: str, n: int, proc, timeout_s: float = 120.0) -> int:
    """Wait (while `proc` lives, at most `timeout_s`) for `n` RUNNING trials in the study; how many it has."""
    import time

    deadline = time.time() + timeout_s
    running = []
    while time.time() < deadline and len(running) < n and proc.poll() is None:
        time.sleep(0.2)
        try:
            study = optuna.load_study(study_name="dqn-cartpole", storage=storage)
            running = study.get_trials(states=(optuna.trial.TrialState.RUNNING,))
        except Exception:  # noqa: BLE001 - the study is not created yet
            pass
    return len(running)


def test_a_killed_worker_is_resumed(tmp_path):
    """SIGKILL a worker mid-trial: the next worker marks the stale trial FAIL and reruns its parameters."""
    import signal
    import time

    storage = f"sqlite:///{tmp_path / 'crash.db'}"
    beat = ["--heartbeat-s", "1", "--grace-s", "2"]
    long_trial = command(storage, tmp_path / "out", 1, *beat)
    long_trial[long_trial.index("--total-steps") + 1] = "1000000"
    proc = subprocess.Popen(long_trial, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    assert running_trials(storage, 1, proc) == 1, "the worker never started a trial"
    time.sleep(1.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    time.sleep(2.5)  # past the grace period
    subprocess.run(command(storage, tmp_path / "out", 1, *beat), cwd=ROOT, check=True, timeout=300,
                   capture_output=True)
    study = optuna.load_study(study_name="dqn-cartpole", storage=storage)
    trials = sorted(study.trials, key=lambda t: t.number)
    assert [t.state for t in trials][0] == optuna.trial.TrialState.FAIL
    assert trials[1].state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    assert trials[1].params == trials[0].params  # the failed trial's parameters, tried again
    assert len(trials) == 2


def running_process(pid: int, wait_s: float = 5.0) -> bool:
    """Whether `pid` is still a live process after up to `wait_s` (a zombie, dead but not reaped, is not)."""
    import time

    deadline = time.time() + wait_s
    while True:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        stat = Path(f"/proc/{pid}/stat")
        with contextlib.suppress(OSError):
            if stat.read_text().rsplit(")", 1)[1].split()[0] in ("Z", "X"):
                return False
        if time.time() > deadline:
            return True
        time.sleep(0.05)


def test_deferred_interrupt_raises_at_the_end_of_its_block():
    """SIGINT inside the block: the block runs to its end, then KeyboardInterrupt; the handler is restored;
    an exception of the block gives way to the interrupt; without a signal nothing happens."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can be set in the main thread only")
    before = signal.getsignal(signal.SIGINT)
    reached = []
    with pytest.raises(KeyboardInterrupt):
        with tune.deferred_interrupt():
            os.kill(os.getpid(), signal.SIGINT)
            reached.append("after the signal")  # a storage commit here is not cut
    assert reached == ["after the signal"]
    assert signal.getsignal(signal.SIGINT) is before
    with pytest.raises(KeyboardInterrupt):
        with tune.deferred_interrupt():
            os.kill(os.getpid(), signal.SIGINT)
            raise optuna.TrialPruned("pruned")  # the interrupt wins: the worker stops
    with tune.deferred_interrupt():
        reached.append("no signal")
    assert reached[-1] == "no signal" and signal.getsignal(signal.SIGINT) is before


def test_fail_trials_of_fails_only_the_stopped_workers_running_trials(tmp_path):
    """The launcher's clean-up after its workers died: FAIL their RUNNING trials, none of anyone else's."""
    import socket

    storage = f"sqlite:///{tmp_path / 'own.db'}"
    study = optuna.create_study(study_name="s", storage=storage)
    here = socket.gethostname()
    workers = [{"host": here, "pid": 101}, {"host": here, "pid": 202}, {"host": "elsewhere", "pid": 101},
               None, {"host": here, "pid": 101}]
    trials = []
    for worker in workers:
        trial = study.ask()
        if worker is not None:
            trial.set_user_attr("worker", worker)
        trials.append(trial)
    study.tell(trials[4], 1.0)  # finished by its worker: stays COMPLETE
    assert tune.fail_trials_of(storage, "s", {101, 303}) == 1
    states = [t.state for t in optuna.load_study(study_name="s", storage=storage).trials]
    R, F = optuna.trial.TrialState.RUNNING, optuna.trial.TrialState.FAIL
    assert states == [F, R, R, R, optuna.trial.TrialState.COMPLETE], states
    assert tune.fail_trials_of(storage, "s", {202}, host=here) == 1
    assert tune.fail_trials_of(storage, "s", {202}) == 0  # nothing left of that worker's
    with pytest.raises(KeyError):
        tune.fail_trials_of(storage, "no such study", {101})


@pytest.mark.parametrize("sig", ["SIGINT", "SIGKILL"])
def test_stopping_the_launcher_stops_its_workers(tmp_path, sig):
    """`tune.py --workers 2 --malloc-reuse`: each worker logs its allocator line. `kill -INT <launcher>`
    alone (Ctrl-C would signal every worker too) ends the command within seconds, its two running trials
    marked FAIL; after `kill -9 <launcher>` no worker outlives it (they would train for hours)."""
    import platform
    import signal

    storage = f"sqlite:///{tmp_path / 'int.db'}"
    cmd = command(storage, tmp_path / "out", 1, "--workers", "2", "--malloc-reuse")
    cmd[cmd.index("--total-steps") + 1] = "1000000"  # hours: only a stop ends these trials
    # SIGINT as in a terminal: a shell's background job (`cmd &`, as under nohup) would ignore it
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        assert running_trials(storage, 2, proc) == 2, "the workers never ran two trials"
        proc.send_signal(getattr(signal, sig))
        out, _ = proc.communicate(timeout=60)  # the workers hold the pipe open while they live
    finally:
        if proc.poll() is None:  # it hangs: kill it, fail above
            proc.kill()
            proc.communicate(timeout=30)
    malloc_lines = [line for line in out.splitlines() if line.startswith("tune: worker ")]
    assert len(malloc_lines) == 2, out
    if sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc":
        assert all("M_MMAP_THRESHOLD 32 MiB" in line for line in malloc_lines), malloc_lines
    for line in malloc_lines:  # "tune: worker <pid>: malloc: ..."
        assert not running_process(int(line.split()[2].rstrip(":"))), line
    if sig == "SIGINT":
        assert proc.returncode == 130, out
        assert "tune: interrupted" in out, out
        states = [t.state for t in optuna.load_study(study_name="dqn-cartpole", storage=storage).trials]
        assert states == [optuna.trial.TrialState.FAIL] * 2, states


@pytest.mark.parametrize("algo", sorted(tune.SEARCH_SPACES))
def test_search_spaces_fit_the_agents_configs(algo):
    """With the agent's config fields known, every searched field is one of them (for both action spaces)."""
    import importlib

    try:
        importlib.import_module(f"dsac.{algo}")
    except ImportError:
        pytest.skip(f"dsac.{algo} is not written yet")
    for env in (gym.make("CartPole-v1"), gym.make("Pendulum-v1")):
        try:
            cls = tune.agent_class(algo, env)
        except ValueError:
            continue  # a module with agents of one action space only
        fields = tune.config_fields(cls)
        assert fields, cls
        s = tune.Space(optuna.create_study().ask(), {}, fields)
        tune.SEARCH_SPACES[algo](s, env)
        assert s.config and set(s.config) <= fields, (cls.__name__, set(s.config) - fields)
        assert "learning_rate" in s.config
