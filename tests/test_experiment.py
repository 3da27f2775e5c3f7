"""scripts/experiment.py: the grid, and for real: kill an experiment mid-run, re-run it, compare results.

The integration tests run tiny DQN configs on CartPole with two worker processes (the reference agent;
every agent keeps the same CLI and run-directory contract).
"""

from __future__ import annotations

import csv
import dataclasses
import fcntl
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "experiment.py"
sys.path.insert(0, str(ROOT / "scripts"))
import experiment  # noqa: E402
import mkl_intel_path  # noqa: E402

TINY = ["--set", "buffer_size=400", "--set", "learning_starts=64", "--set", "batch_size=32",
        "--set", "hidden_sizes=[16,16]", "--set", "target_update_interval=20",
        "--set", "exploration_steps=200"]
STEPS = 2500


@pytest.mark.parametrize("seeds, problem", [
    (0, "count of runs < 1"), ("0", "count of runs < 1"), ("4-2", "is empty"),
    ("1,1", r"seed\(s\) \[1\] twice"),
    ("1,0-2", "twice"), ("a", "is not a seed"), ("-1", "is not a seed"), ("1,,2", "is not a seed"),
    ([1.5], "must be integers"), (True, "must be integers"), ([], "names no seed")])
def test_parse_seeds_refuses_what_launches_nothing_or_twice(seeds, problem):
    """`--seeds 0` launched no run and reported success; a repeated seed would run one dir twice at once."""
    with pytest.raises(ValueError, match=problem):
        experiment.parse_seeds(seeds)


def test_cli_refuses_zero_seeds(tmp_path):
    cmd = [sys.executable, str(ROOT / "scripts" / "experiment.py"), "--name", "x", "--algos", "dqn",
           "--envs", "cartpole", "--seeds", "0", "--total-steps", "10", "--results", str(tmp_path)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode != 0 and "for seed 0 alone write '0-0'" in proc.stderr, proc.stderr
    assert not (tmp_path / "x").exists()


def test_parsing():
    assert experiment.parse_seeds(3) == [0, 1, 2]
    assert experiment.parse_seeds("3") == [0, 1, 2]
    assert experiment.parse_seeds("2-4") == [2, 3, 4]
    assert experiment.parse_seeds("1,5,7-8") == [1, 5, 7, 8]
    assert experiment.parse_seeds([4, 9]) == [4, 9]
    assert experiment.parse_seeds("0-0") == [0] and experiment.parse_seeds([0]) == [0]
    assert experiment.parse_grid_values("1,20,50") == [1, 20, 50]
    assert experiment.parse_grid_values("[[64,64],[256]]") == [[64, 64], [256]]
    assert experiment.parse_grid_values("mean,min_mean") == ["mean", "min_mean"]
    assert experiment.parse_value("1e-3") == 1e-3 and experiment.parse_value("true") is True
    assert experiment.parse_value("[16,16]") == [16, 16] and experiment.parse_value("single") == "single"
    assert experiment.parse_assignment("learning-rate=3") == ("learning_rate", "3")
    assert experiment.override_tag({"target_update_interval": 20, "hidden_sizes": [64, 64], "tau": 0.005}) \
        == "target_update_interval=20,hidden_sizes=64-64,tau=0.005"
    assert experiment.expand_grid({}) == [{}]
    assert experiment.expand_grid({"a": [1, 2], "b": ["x", "y"]}) == [
        {"a": 1, "b": "x"}, {"a": 1, "b": "y"}, {"a": 2, "b": "x"}, {"a": 2, "b": "y"}]


def test_progress_never_goes_back_when_a_resumed_run_cuts_its_csv():
    # A run interrupted at step 3200 with its last checkpoint at 3000: on resume episodes.csv is cut back to
    # 3000, then grows again. The bar's total must not fall (it showed a negative rate and ETA before).
    seen = experiment.Progress({"a": 3200, "b": 500})
    increments = [seen.advance("a", s) for s in (3000, 3000, 3100, 3300, 4000)]
    assert increments == [0, 0, 0, 100, 700]
    assert seen.total() == 4000 + 500
    assert seen.advance("c", 50) == 50  # a run not seen before starts from 0


def test_build_runs_dirs_and_order(tmp_path):
    groups = [dict(algos=["dqn", "qrdqn"], envs=["cartpole", "dsac/CruiseControl-v0"], seeds=2,
                   total_steps=100, overrides={"gamma": 0.9}, grid={"target_update_interval": [1, 20]})]
    runs = experiment.build_runs(groups, "exp", tmp_path)
    assert len(runs) == 2 * 2 * 2 * 2
    assert [r.seed for r in runs[:8]] == [0] * 8  # seed-major: every config gets seed 0 first
    dirs = {Path(r.run_dir).relative_to(tmp_path).as_posix() for r in runs}
    assert "exp/cartpole/dqn/target_update_interval=1/seed0" in dirs
    assert "exp/dsac_CruiseControl-v0/qrdqn/target_update_interval=20/seed1" in dirs
    run = next(r for r in runs if r.run_dir.endswith("cartpole/qrdqn/target_update_interval=20/seed1"))
    assert run.overrides == {"gamma": 0.9, "target_update_interval": 20} and run.seed == 1
    # without a grid there is no tag level
    plain = experiment.build_runs([dict(algos=["dqn"], envs=["cartpole"], seeds="3-4", total_steps=10)],
                                  "e", tmp_path)
    assert [Path(r.run_dir).relative_to(tmp_path).as_posix() for r in plain] == [
        "e/cartpole/dqn/seed3", "e/cartpole/dqn/seed4"]
    with pytest.raises(ValueError, match="seeds"):
        experiment.build_runs([dict(algos=["dqn"], envs=["cartpole"], total_steps=10,
                                    overrides={"seed": 1})], "e", tmp_path)


def test_toml_file_with_groups(tmp_path):
    path = tmp_path / "grid.toml"
    path.write_text("""
name = "stability"
envs = ["cartpole"]
seeds = 2
total_steps = 1000
[overrides]
learning_starts = 100
[[group]]
algos = ["dqn", "qrdqn"]
grid = { target_update_interval = [1, 100] }
[[group]]
algos = ["discrete_sac"]
overrides = { tau = 0.01 }
grid = { target_update_interval = [1, 2, 10] }
""")
    data = experiment.load_grid_file(path)
    cli = dict(seeds=None, total_steps=500, overrides={"gamma": 0.5}, grid=None)
    groups = experiment.groups_from(data, cli)
    runs = experiment.build_runs(groups, data["name"], tmp_path)
    assert len(runs) == 2 * (2 * 2 + 3)
    assert all(r.total_steps == 500 for r in runs)  # the CLI value replaces the file's
    sac = next(r for r in runs if r.algo == "discrete_sac")
    assert sac.overrides == {"learning_starts": 100, "gamma": 0.5, "tau": 0.01, "target_update_interval": 1}
    dqn = next(r for r in runs if r.algo == "dqn")
    assert dqn.overrides == {"learning_starts": 100, "gamma": 0.5, "target_update_interval": 1}
    # the same from JSON
    (tmp_path / "grid.json").write_text(json.dumps({k: v for k, v in data.items()}))
    assert experiment.load_grid_file(tmp_path / "grid.json") == data


def test_a_different_config_in_an_existing_run_dir_is_refused(tmp_path):
    spec = dict(algos=["dqn"], envs=["cartpole"], seeds=1, total_steps=10)
    experiment.check_specs(experiment.build_runs([{**spec, "overrides": {"gamma": 0.9}}], "e", tmp_path))
    # a larger step budget is the same run
    experiment.check_specs(experiment.build_runs([{**spec, "total_steps": 99, "overrides": {"gamma": 0.9}}],
                                                 "e", tmp_path))
    with pytest.raises(SystemExit, match="hold other configs"):
        experiment.check_specs(experiment.build_runs([{**spec, "overrides": {"gamma": 0.5}}], "e", tmp_path))


def test_dry_run_names_a_run_dir_that_holds_another_config(tmp_path, capsys):
    # `--set` names no override dir, so a new --set value lands in the preset's run dirs: the dry run must not
    # list them as done (the launch refuses them), it must say so and fail as the launch would
    base = ["--name", "e", "--algos", "dqn", "--envs", "cartpole", "--seeds", "2", "--total-steps", "10",
            "--results", str(tmp_path), "--dry-run"]
    assert experiment.main(base + ["--set", "gamma=0.9"]) == 0
    assert "[new]" in capsys.readouterr().out
    runs = experiment.build_runs([dict(algos=["dqn"], envs=["cartpole"], seeds=2, total_steps=10,
                                       overrides={"gamma": 0.9})], "e", tmp_path)
    experiment.check_specs(runs)
    for r in runs:
        experiment.write_json(Path(r.run_dir) / "done.json", {"total_steps": 10})
    assert experiment.main(base + ["--set", "gamma=0.9"]) == 0
    assert capsys.readouterr().out.count("[done]") == 2
    with pytest.raises(SystemExit, match="hold other configs") as err:
        experiment.main(base + ["--set", "gamma=0.5"])
    assert "gamma': 0.9" in str(err.value) and "gamma': 0.5" in str(err.value)
    out = capsys.readouterr().out
    assert out.count("[holds another config]") == 2 and "[done]" not in out


def test_env_overrides_nest_into_env_kwargs_and_malformed_ones_are_refused(tmp_path):
    assert experiment.split_env_overrides({"gamma": 0.9, "env.config.speed_reward_scale": 30,
                                           "env.config.overspeed_weight": 3.75, "env.render_mode": None}) == (
        {"gamma": 0.9}, {"config": {"speed_reward_scale": 30, "overspeed_weight": 3.75}, "render_mode": None})
    assert experiment.split_env_overrides({"gamma": 0.9}) == ({"gamma": 0.9}, {})
    for bad, message in (({"env.": 1}, "empty name"), ({"env.config..x": 1}, "empty name"),
                         ({"env.config": {"x": 1}, "env.config.x": 2}, "set the same env argument"),
                         ({"env.config.x": 2, "env.config": {}}, "set the same env argument")):
        with pytest.raises(ValueError, match=message):
            experiment.split_env_overrides(bad)
    # a grid over an env kwarg names the run dir; a malformed key is refused when the grid is built
    group = {"algos": ["dqn"], "envs": ["cruisecontrol"], "total_steps": 10,
             "grid": {"env.config.speed_reward_scale": [20, 30]}}
    dirs = [Path(r.run_dir).relative_to(tmp_path) for r in experiment.build_runs([group], "e", tmp_path)]
    assert dirs == [Path("e/cruisecontrol/dqn/env.config.speed_reward_scale=20/seed0"),
                    Path("e/cruisecontrol/dqn/env.config.speed_reward_scale=30/seed0")]
    with pytest.raises(ValueError, match="empty name"):
        experiment.build_runs([{**group, "overrides": {"env..x": 1}}], "e", tmp_path)


def test_env_overrides_reach_the_agent_cli_as_env_kwargs(tmp_path):
    """An env.* override builds the run's env (config.json and the checkpoint keep it), stays out of
    overrides.json (the agent's config fields), and run.log's launch line runs as it stands in a shell."""
    cmd = [sys.executable, str(SCRIPT), "--name", "ek", "--results", str(tmp_path), "--algos", "dqn",
           "--envs", "cartpole", "--total-steps", "300", "--checkpoint-every", "100", "--eval-episodes", "1",
           "--no-progress", "--workers", "1", *TINY, "--grid", "env.sutton_barto_reward=true"]
    proc = subprocess.run(cmd, timeout=300, cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    run_dir = tmp_path / "ek" / "cartpole" / "dqn" / "env.sutton_barto_reward=True" / "seed0"
    assert json.loads((run_dir / "config.json").read_text())["env_kwargs"] == {"sutton_barto_reward": True}
    assert "env.sutton_barto_reward" not in json.loads((run_dir / "overrides.json").read_text())
    import dsac

    agent = dsac.DQN.load(run_dir / "checkpoint.pt", load_buffer=False)
    assert agent.env_kwargs == {"sutton_barto_reward": True} and agent.env.unwrapped._sutton_barto_reward
    # the Sutton-Barto reward is 0 per step and -1 at the failure: every episode returns 0 or -1
    with open(run_dir / "episodes.csv") as f:
        assert {float(r["return"]) for r in csv.DictReader(f)} <= {0.0, -1.0}
    launch = launch_lines(run_dir)[0].split(" ", 3)[3]  # after "--- <date> <time>"
    argv = shlex.split(launch)
    assert argv[argv.index("--env-kwargs") + 1] == '{"sutton_barto_reward": true}'


def command(results: Path, name: str, *extra: str) -> list[str]:
    return [sys.executable, str(SCRIPT), "--name", name, "--results", str(results), "--algos", "dqn",
            "--envs", "cartpole", "--seeds", "2", "--total-steps", str(STEPS), "--checkpoint-every", "250",
            "--eval-episodes", "1", "--workers", "2", "--no-progress", *TINY, *extra]


def episodes(run_dir: Path) -> list[tuple[str, str, str]]:
    """episodes.csv without its wall-clock column."""
    with open(run_dir / "episodes.csv", newline="") as f:
        return [tuple(row[:3]) for row in csv.reader(f)]


def run_dirs(results: Path, name: str) -> list[Path]:
    return [results / name / "cartpole" / "dqn" / f"seed{k}" for k in range(2)]


def launch_lines(run_dir: Path) -> list[str]:
    """The `--- <time> <command>` line each launch of a run writes to its run.log."""
    log = run_dir / "run.log"
    return [line for line in log.read_text().splitlines() if line.startswith("--- ")] if log.exists() else []


def assert_unlocked(dirs: list[Path]) -> None:
    """No process holds a run dir's lock (10 s to let go)."""
    for d in dirs:
        with open(d / ".lock", "w") as lock:
            for _ in range(200):
                try:
                    fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    time.sleep(0.05)
            else:
                pytest.fail(f"a worker of the stopped experiment still holds {d}")


def test_killed_experiment_resumes_to_the_uninterrupted_results(tmp_path):
    # 1. the reference: an uninterrupted experiment
    subprocess.run(command(tmp_path, "ref"), check=True, timeout=300, cwd=ROOT)
    reference = [episodes(d) for d in run_dirs(tmp_path, "ref")]
    assert all(len(e) > 20 and int(e[-1][0]) <= STEPS for e in reference)
    assert reference[0] != reference[1]  # the seeds differ

    # 2. the same experiment, SIGKILLed (the launcher only, as `kill -9 <pid>` does) after a run has passed
    #    a checkpoint and logged episodes after it
    proc = subprocess.Popen(command(tmp_path, "cut"), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)
    dirs = run_dirs(tmp_path, "cut")
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if any((d / "checkpoint.pt").exists() and experiment.last_step(d) >= 1000 for d in dirs):
            break
        time.sleep(0.05)
    assert proc.poll() is None, "finished before it could be killed: " + proc.stdout.read().decode()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    # its workers die with it (PR_SET_PDEATHSIG): each run dir's lock is free again
    assert_unlocked(dirs)
    interrupted = [d for d in dirs if not (d / "done.json").exists()]
    assert interrupted, "no run was interrupted"
    partial_steps = {d: experiment.last_step(d) for d in interrupted}
    # A run killed before its first checkpoint (a worker that started late on a loaded machine) starts over.
    checkpointed = [d for d in interrupted if (d / "checkpoint.pt").exists()]
    assert checkpointed, "no interrupted run had a checkpoint"
    launches_at_kill = {d: launch_lines(d) for d in dirs}

    # 3. re-run: finished runs are skipped, interrupted ones resume from their checkpoint
    out = subprocess.run(command(tmp_path, "cut"), check=True, timeout=300, cwd=ROOT, capture_output=True,
                         text=True).stdout
    assert "2 runs" in out or "1 runs" in out
    resumed = [d for d in interrupted if "resuming" in (d / "run.log").read_text()]
    assert resumed == checkpointed, f"steps at the kill: {partial_steps}, resumed: {resumed}"
    assert [episodes(d) for d in dirs] == reference
    for d in dirs:  # each launch of a run logs its command, then the platform it ran on
        lines = (d / "run.log").read_text().splitlines()
        launches = [i for i, line in enumerate(lines) if line.startswith("--- ")]
        assert len(launches) == len(launches_at_kill[d]) + (d in interrupted), lines
        assert all(lines[i + 1] == experiment.platform_summary() for i in launches), lines
        assert experiment.MALLOC_DEFAULTS == "malloc: glibc defaults"
        assert all(lines[i + 2] == experiment.MALLOC_DEFAULTS for i in launches), lines

    # 4. a third launch skips everything and touches nothing
    mtimes = [(d / "episodes.csv").stat().st_mtime_ns for d in dirs]
    out = subprocess.run(command(tmp_path, "cut"), check=True, timeout=120, cwd=ROOT, capture_output=True,
                         text=True).stdout
    assert "0 runs done, 2 skipped" in out
    assert [(d / "episodes.csv").stat().st_mtime_ns for d in dirs] == mtimes


def sigint_as_in_a_terminal() -> None:
    """preexec_fn: SIGINT back to its default. A shell's background job (`cmd &`, as under `nohup`)
    starts with SIGINT ignored, and so would the launcher started from it: `kill -INT` would do nothing."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def interrupt_when(cmd: list[str], ready, what: str) -> tuple[int, str]:
    """Start `cmd`, wait until `ready()` (at most 240 s), send SIGINT to it alone: (exit code, output).
    Its exit must come within 60 s; if not, it is killed (its workers die with it) and this fails."""
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=sigint_as_in_a_terminal)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and proc.poll() is None and not ready():
            time.sleep(0.05)
        assert proc.poll() is None, f"the {what} ended early: " + proc.stdout.read()
        assert ready(), f"the {what} never got ready"
        os.kill(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    return proc.returncode, out


def test_sigint_to_the_launcher_alone_stops_its_workers(tmp_path):
    """`kill -INT <launcher>` (not Ctrl-C, which signals the whole process group) ends the experiment
    within seconds, not when its running runs finish; a re-run resumes them from their checkpoints."""
    cmd = command(tmp_path, "int", "--total-steps", "1000000")  # hours for these tiny runs
    dirs = run_dirs(tmp_path, "int")
    code, out = interrupt_when(cmd, lambda: all((d / "checkpoint.pt").exists() for d in dirs), "launcher")
    assert code == 130, out
    assert "experiment: interrupted" in out and "Traceback" not in out, out
    assert_unlocked(dirs)
    assert not any((d / "done.json").exists() for d in dirs)
    steps = {d: experiment.last_step(d) for d in dirs}
    time.sleep(1.0)  # a worker that survived the launcher would keep adding episodes
    assert {d: experiment.last_step(d) for d in dirs} == steps
    # a re-run resumes both runs from their checkpoints, and says so in run.log at once (line-buffered)
    def resumed() -> bool:
        return all(experiment.last_step(d) > steps[d] and "resuming" in (d / "run.log").read_text()
                   for d in dirs)

    code, out = interrupt_when(cmd, resumed, "re-run")
    assert code == 130 and "Traceback" not in out, out


def test_platform_line_names_what_decides_the_last_bits():
    import numpy as np
    import torch
    from mkl_intel_path import mkl_code_path
    from threadpoolctl import threadpool_info

    line = experiment.platform_summary()
    assert line.startswith("platform: python ") and "\n" not in line
    assert (f"torch {torch.__version__} (cpu capability {torch.backends.cpu.get_cpu_capability()}, "
            f"mkl {mkl_code_path()} code path)") in line
    assert f"numpy {np.__version__} (blas " in line and f"({os.cpu_count()} cores)" in line
    kernels = [lib["architecture"] for lib in threadpool_info()
               if lib.get("user_api") == "blas" and lib.get("architecture")]
    assert kernels, "numpy loaded no BLAS that reports its kernel (pip's numpy ships OpenBLAS)"
    assert any(kernel in line for kernel in kernels), (kernels, line)
    # numpy's BLAS only: scipy's wheel loads an OpenBLAS of its own, which a run's process may not import
    import scipy.stats  # noqa: F401

    assert experiment.platform_summary() == line
    blas_part = line.split("(blas ", 1)[1].split(")", 1)[0]
    numpy_version = np.__config__.CONFIG["Build Dependencies"]["blas"].get("version")  # numpy's own record
    if numpy_version:
        assert f" {numpy_version} " in f" {blas_part} ", (numpy_version, line)
    others = {lib.get("version") for lib in threadpool_info() if lib.get("user_api") == "blas"}
    others -= {numpy_version, None}
    assert not any(f" {v} " in f" {blas_part} " for v in others), (others, line)


MALLOC_PROBE = """
import resource, sys
import torch
torch.set_num_threads(1)
if sys.argv[1] == "reuse":
    sys.path.insert(0, "scripts")
    import experiment
    print(experiment.reuse_freed_memory())
torch.manual_seed(0)
nn = torch.nn
net = nn.Sequential(nn.Linear(64, 512), nn.ReLU(), nn.Linear(512, 512), nn.ReLU(), nn.Linear(512, 7))
x = torch.randn(2560, 64)  # batch 256 x 10 taus, as Discrete IQNSAC's critic on cruise control
faults = []
for step in range(100):  # forward and backward: 5 MiB activations and gradients, freed after each step
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    net(x).square().mean().backward()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(*faults[50:], resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_reuse_freed_memory_ends_the_page_faults_of_repeated_updates():
    tensor_pages = 2560 * 512 * 4 // os.sysconf("SC_PAGE_SIZE")  # one activation
    window = 50  # steps 51-100
    reuse_steps_max = 4  # steps that may still grow the heap when freed memory is kept for reuse
    faulting_steps = 5 * reuse_steps_max  # what the defaults must show in one process

    def probe(mode: str) -> tuple[int, int, int]:
        """(steps of 51-100 that fault in half an activation or more, their faults, peak RSS in KiB) of
        MALLOC_PROBE in a fresh process."""
        proc = subprocess.run([sys.executable, "-c", MALLOC_PROBE, mode], cwd=ROOT, capture_output=True,
                              text=True, timeout=120, check=True)
        if mode == "reuse":
            assert proc.stdout.startswith("malloc: glibc ") and "M_TRIM_THRESHOLD 1 GiB" in proc.stdout
        *faults, peak = map(int, proc.stdout.split()[-window - 1:])
        return sum(f >= tensor_pages // 2 for f in faults), sum(faults), peak

    # glibc's defaults hand freed activations back to the OS, and most steps fault them in again (measured:
    # 29-42 of the 50 steps, up to 7616 faults in one step). Not always: glibc's adaptive mmap threshold
    # can keep them in the heap, depending on the heap's layout, and under pytest -n 2 some processes
    # measured 0. So the defaults get up to five fresh processes, of which one must show faults in at least
    # faulting_steps steps.
    default = []
    while len(default) < 5 and not any(n >= faulting_steps for n, _, _ in default):
        default.append(probe("default"))
    # Kept for reuse, the heap grows over the first steps, then stops. A late step may still grow it by an
    # activation (measured: 0-2 such steps, up to 3840 faults in all), but the faults do not come back
    # step after step.
    reuse_steps, reuse_faults, peak_reuse = probe("reuse")
    assert max(n for n, _, _ in default) >= faulting_steps, default
    assert reuse_steps <= reuse_steps_max and reuse_faults <= 5 * tensor_pages, \
        (reuse_steps, reuse_faults, default)
    # about the same peak memory (measured: 286-302 MB with the defaults, 297-323 MB kept for reuse)
    assert peak_reuse < max(p for _, _, p in default) + 64 * 1024, (peak_reuse, default)  # ru_maxrss: KiB


def test_threads_reach_the_agent_cli_and_bad_counts_are_refused(tmp_path):
    cmd = [sys.executable, str(SCRIPT), "--name", "thr", "--results", str(tmp_path), "--algos", "dqn",
           "--envs", "cartpole", "--total-steps", "300", "--checkpoint-every", "100", "--eval-episodes", "1",
           "--no-progress", *TINY]
    proc = subprocess.run([*cmd, "--workers", "1", "--threads", "2", "--malloc-reuse"], timeout=300,
                          cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    run_dir = tmp_path / "thr" / "cartpole" / "dqn" / "seed0"
    lines = (run_dir / "run.log").read_text().splitlines()
    launch = next(i for i, line in enumerate(lines) if line.startswith("--- "))
    assert lines[launch].endswith("--threads 2 --no-progress"), lines[launch]
    assert lines[launch + 2].startswith("malloc: glibc ") and "freed memory reused" in lines[launch + 2] \
        or not sys.platform.startswith("linux"), lines
    spec = json.loads((run_dir / "spec.json").read_text())
    assert "threads" not in spec and "reuse_memory" not in spec  # per launch: run.log has them
    assert (run_dir / "done.json").exists()
    # More threads than cores in all: a warning (the finished run is skipped, nothing is retrained).
    cores = os.cpu_count() or 1
    proc = subprocess.run([*cmd, "--workers", "1", "--threads", str(cores + 1)], timeout=120, cwd=ROOT,
                          capture_output=True, text=True)
    assert proc.returncode == 0 and "0 runs done, 1 skipped" in proc.stdout
    assert f"1 workers x {cores + 1} threads > {cores} cores" in proc.stderr
    for bad in (["--threads", "0"], ["--workers", "0"]):
        proc = subprocess.run([*cmd, *bad], timeout=60, cwd=ROOT, capture_output=True, text=True)
        assert proc.returncode != 0 and "--threads and --workers must be >= 1" in proc.stderr, bad


@pytest.mark.skipif(not mkl_intel_path.compiler(), reason="no C compiler")
def test_mkl_intel_path_reaches_each_run_and_run_log_names_it(tmp_path):
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"))  # builds the shim afresh
    cmd = [sys.executable, str(SCRIPT), "--name", "mkl", "--results", str(tmp_path), "--algos", "dqn",
           "--envs", "cartpole", "--total-steps", "200", "--checkpoint-every", "100", "--eval-episodes", "1",
           "--no-progress", "--workers", "1", *TINY]
    proc = subprocess.run([*cmd, "--mkl-intel-path"], timeout=300, cwd=ROOT, capture_output=True, text=True,
                          env=env)
    assert proc.returncode == 0, proc.stderr
    run_dir = tmp_path / "mkl" / "cartpole" / "dqn" / "seed0"
    platform_line = (run_dir / "run.log").read_text().splitlines()[1]
    assert platform_line.startswith("platform: ") and ", mkl intel code path)" in platform_line, platform_line
    assert list((tmp_path / "cache" / "dsac").glob("libmkl_intel_path-*.so"))
    assert "mkl_intel_path" not in json.loads((run_dir / "spec.json").read_text())  # per launch: run.log


def test_time_limit_stops_the_runs_and_the_next_launch_continues_them(tmp_path):
    import torch

    base = [sys.executable, str(SCRIPT), "--name", "lim", "--results", str(tmp_path), "--algos", "dqn",
            "--envs", "cartpole", "--checkpoint-every", "10000", "--eval-episodes", "1", "--workers", "1",
            "--no-progress", *TINY]
    first, second = run_dirs(tmp_path, "lim")
    # 20 s leave the worker its start-up (5-11 s with 4 busy threads on 2 cores); 60 s only where the start-up
    # took longer (once beside a two-thread training), so that the first run began after the limit
    for limit_s in (20, 60):
        shutil.rmtree(tmp_path / "lim", ignore_errors=True)
        cmd = [*base, "--seeds", "2", "--total-steps", str(10**6), "--time-limit", str(limit_s / 60)]
        started = time.time()
        proc = subprocess.run(cmd, timeout=300, cwd=ROOT, capture_output=True, text=True)
        assert proc.returncode == experiment.STOPPED == 75, proc.stdout + proc.stderr
        assert "0 runs done, 0 skipped (already done), 0 failed, 2 stopped at the time limit" in proc.stdout
        assert not (first / "done.json").exists() and not (second / "done.json").exists()
        if (first / "checkpoint.pt").exists():
            break
    # the first run (10^6 steps) stopped at an episode end after the limit, with a checkpoint there
    assert (first / "checkpoint.pt").exists(), (first / "run.log").read_text()
    step = torch.load(first / "checkpoint.pt", weights_only=True)["counters"]["num_timesteps"]
    assert 0 < step == experiment.last_step(first)
    assert os.path.getmtime(first / "checkpoint.pt") >= started + limit_s
    (launch,) = launch_lines(first)
    assert " --time-limit " in launch and "stopped at step" in (first / "run.log").read_text()
    # the second one would have started after the limit: it was not started at all
    assert launch_lines(second) == [] and not (second / "checkpoint.pt").exists()

    # the next launch (here: seed 0, to 300 steps past the stop) goes on from the stop
    proc = subprocess.run([*base, "--seeds", "0-0", "--total-steps", str(step + 300)], timeout=300, cwd=ROOT,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"resuming {first} from step {step}" in (first / "run.log").read_text()
    assert experiment.finished(first, step + 300)
    for bad in ("0", "inf", "nan"):  # a limit must leave time, and end
        proc = subprocess.run([*cmd, "--time-limit", bad], timeout=120, cwd=ROOT, capture_output=True,
                              text=True)
        assert proc.returncode == 1 and "--time-limit must be a finite number of minutes > 0" in proc.stderr


def test_failed_run_is_reported_and_the_others_finish(tmp_path):
    cmd = [sys.executable, str(SCRIPT), "--name", "bad", "--results", str(tmp_path), "--algos", "dqn",
           "--envs", "cartpole", "pendulum", "--total-steps", "300", "--checkpoint-every", "100",
           "--eval-episodes", "1", "--workers", "2", "--no-progress", *TINY]
    proc = subprocess.run(cmd, timeout=300, cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 1
    assert "1 runs done, 0 skipped (already done), 1 failed" in proc.stdout
    assert "pendulum" in proc.stdout and "Discrete action space" in proc.stdout
    assert (tmp_path / "bad" / "cartpole" / "dqn" / "seed0" / "done.json").exists()


def test_submitit_local_launcher(tmp_path):
    """--launcher submitit through submitit's local executor (no Slurm here): same futures, same run dirs.
    In the default run (26 s beside two busy cores): while it was slow-marked, a job that could not import
    scripts/mkl_intel_path.py (the launcher's functions travel pickled by value) went unnoticed."""
    pytest.importorskip("submitit")
    cmd = command(tmp_path, "sub", "--launcher", "submitit", "--submitit-cluster", "local", "--poll-s", "1")
    cmd[cmd.index("--seeds") + 1] = "1"
    proc = subprocess.run(cmd, timeout=300, cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    run_dir = tmp_path / "sub" / "cartpole" / "dqn" / "seed0"
    assert (run_dir / "done.json").exists()
    ref_cmd = command(tmp_path, "ref")
    ref_cmd[ref_cmd.index("--seeds") + 1] = "1"
    subprocess.run(ref_cmd, check=True, timeout=300, cwd=ROOT)
    assert episodes(run_dir) == episodes(tmp_path / "ref" / "cartpole" / "dqn" / "seed0")


def _specs(groups, name, results):
    return [(r.run_dir, json.dumps(r.identity(), sort_keys=True), r.total_steps, r.checkpoint_every)
            for r in experiment.build_runs(groups, name, results)]


def _cli_groups(argv):
    return experiment.groups_from({}, experiment.cli_values(experiment.build_parser().parse_args(argv)))


def test_experiment_files_are_the_documented_runs(tmp_path):
    """experiments/*.toml write the same run dirs with the same configs as the commands of
    docs/results.md, so either resumes the other's runs; Fig. 4.7's grids are the LOWER_CAPACITY presets."""
    common = ["--seeds", "5", "--total-steps", "50000", "--checkpoint-every", "5000"]
    data = experiment.load_grid_file(ROOT / "experiments" / "stability.toml")
    from_file = _specs(experiment.groups_from(data, {}), data["name"], tmp_path)
    from_cli = []
    dqn_c, sac_c = "target_update_interval=1,20,50,100", "target_update_interval=1,2,10,20"
    for argv in (["--algos", "dqn", "qrdqn", "--grid", dqn_c],
                 ["--algos", "iqn", "--grid", dqn_c, "--set", "double_q=false"],
                 ["--algos", "discrete_sac", "qrsac", "iqnsac", "--grid", sac_c]):
        from_cli += _specs(_cli_groups([*argv, "--envs", "cartpole", *common]), "stability", tmp_path)
    assert len(from_file) == 120 and sorted(from_file) == sorted(from_cli)

    data = experiment.load_grid_file(ROOT / "experiments" / "driving.toml")
    runs = experiment.build_runs(experiment.groups_from(data, {}), data["name"], tmp_path)
    assert len(runs) == 5 * (6 + 1 + 1 + 1 + 6 + 1 + 1 + 1 + 3 + 1 + 3 + 2)
    driving = set(_specs(experiment.groups_from(data, {}), data["name"], tmp_path))
    cruise = _specs(_cli_groups(["--algos", "dqn", "qrdqn", "discrete_sac", "qrsac",
                                 "--envs", "cruisecontrol", *common]), "driving", tmp_path)
    dqn_c500 = _specs(_cli_groups(["--algos", "dqn", "--envs", "lanekeeping-relative",
                                   "--grid", "target_update_interval=500", *common]), "driving", tmp_path)
    deep_state = _specs(_cli_groups(["--algos", "iqnsac", "--envs", "lanekeeping",
                                     "--grid", "state_hidden_sizes=[[256,256]]", *common]),
                        "driving", tmp_path)
    cruise_c500 = _specs(_cli_groups(["--algos", "dqn", "--envs", "cruisecontrol",
                                      "--grid", "target_update_interval=500", *common]), "driving", tmp_path)
    cruise_al = _specs(_cli_groups(["--algos", "dqn", "--envs", "cruisecontrol",
                                    "--grid", "advantage_learning=0.9", *common]), "driving", tmp_path)
    cruise_band = _specs(_cli_groups(["--algos", "dqn", "--envs", "cruisecontrol",
                                      "--grid", "env.config.speed_reward_scale=30",
                                      "--grid", "env.config.overspeed_weight=3.75", *common]),
                         "driving", tmp_path)
    combined_alpha = _specs(_cli_groups(["--algos", "sac", "qrsac", "--envs", "combined",
                                         "--grid", "alpha=0.1", *common]), "driving", tmp_path)
    assert len(dqn_c500) == len(deep_state) == len(cruise_c500) == len(cruise_al) == len(cruise_band) == 5
    assert len(combined_alpha) == 10
    assert set(cruise) | set(dqn_c500) | set(deep_state) | set(cruise_c500) | set(cruise_al) \
        | set(cruise_band) | set(combined_alpha) <= driving
    import dsac.iqnsac
    import dsac.qrsac

    for module, algo in ((dsac.qrsac, "qrsac"), (dsac.iqnsac, "iqnsac")):
        base = module.DISCRETE_PRESETS["lanekeeping-relative"]
        lower = {k: list(v) if isinstance(v, tuple) else v for k, v in module.LOWER_CAPACITY.items()
                 if base.get(k) != v}
        tagged = [r for r in runs if r.algo == algo and r.env == "lanekeeping-relative" and r.tag]
        assert len(tagged) == 5 and all(r.overrides == lower for r in tagged), (algo, lower)


def test_tracked_results_are_finished_runs_of_the_experiment_files():
    """Each run dir tracked under results/ (the data behind docs/results.md) is a finished run of an
    experiments/*.toml spec: the same config, done.json for its steps, contiguous episodes up to its
    end. An unfinished, stray or edited run dir would let the write-up rest on data no command remakes."""
    listed = subprocess.run(["git", "ls-files", "--", "results"], cwd=ROOT, capture_output=True, text=True)
    if listed.returncode != 0:
        pytest.skip("not a git checkout")
    tracked = sorted({(ROOT / f).parent for f in listed.stdout.split() if f.endswith("/spec.json")})
    assert tracked, "results/ tracks no run dir; docs/results.md refers to tracked runs"
    specs = {}
    for path in sorted((ROOT / "experiments").glob("*.toml")):
        data = experiment.load_grid_file(path)
        for spec in experiment.build_runs(experiment.groups_from(data, {}), data["name"], ROOT / "results"):
            specs[Path(spec.run_dir)] = spec
    for run_dir in tracked:
        name = run_dir.relative_to(ROOT)
        assert run_dir in specs, f"{name} is no run of experiments/*.toml"
        spec, saved = specs[run_dir], json.loads((run_dir / "spec.json").read_text())
        assert {k: saved[k] for k in ("algo", "env", "seed", "overrides")} == json.loads(
            json.dumps(spec.identity())), name
        done = json.loads((run_dir / "done.json").read_text())
        assert done["total_steps"] >= spec.total_steps, name
        config = json.loads((run_dir / "config.json").read_text())
        assert config["seed"] == spec.seed and config["env"] == spec.env, name
        fields, env_kwargs = experiment.split_env_overrides(spec.overrides)
        assert all(config[key] == value for key, value in fields.items()), name
        assert config.get("env_kwargs", {}) == env_kwargs, name  # absent in runs from before env_kwargs
        with open(run_dir / "episodes.csv") as f:
            rows = [(int(r["step"]), int(r["length"])) for r in csv.DictReader(f)]
        ends = [0] + [step for step, _ in rows]
        # an earlier launch that ended mid-episode (its --total-steps T inside an episode) left that episode
        # unfinished: the resumed run starts a new episode at step T + 1, so the only gap allowed is one that
        # ends at such a T
        launches = re.findall(r"^--- .* --total-steps (\d+)", (run_dir / "run.log").read_text(), re.M)
        cuts = {int(t) for t in launches[:-1]}
        starts = [end - length for end, (_, length) in zip(ends[1:], rows, strict=True)]
        assert all(start == ends[i] or (start in cuts and ends[i] < start)
                   for i, start in enumerate(starts)), name
        assert spec.total_steps - 1000 < ends[-1] <= spec.total_steps, name  # episodes last <= 1000 steps


def test_a_stop_signal_stops_a_worker_run_at_a_checkpoint_and_a_relaunch_finishes_it(tmp_path):
    """SIGTERM (Slurm's pre-emption, `kill`) reaching a worker: its run finishes the episode, checkpoints, and
    reports 'stopped' (not failed, not done); the next launch resumes it."""
    import threading

    import torch

    spec = experiment.RunSpec(
        experiment="x", algo="dqn", env="cartpole", seed=0, tag="",
        overrides={"buffer_size": 300, "learning_starts": 64, "batch_size": 32, "hidden_sizes": [16, 16]},
        total_steps=10**6, checkpoint_every=10**6, eval_episodes=0, run_dir=str(tmp_path / "run"))
    previous = signal.signal(signal.SIGTERM, lambda *_: None)  # a late signal must not kill pytest
    try:
        timer = threading.Timer(3.0, os.kill, (os.getpid(), signal.SIGTERM))
        timer.start()
        result = experiment.run_one(spec)
        timer.join()
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert result["status"] == "stopped" and result["signal"] == "SIGTERM", result
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    stopped_at = state["counters"]["num_timesteps"]
    assert 0 < stopped_at < 10**6 and not state["counters"]["in_episode"]  # at an episode end
    assert "SIGTERM: stopped at step" in (tmp_path / "run" / "run.log").read_text()
    assert not (tmp_path / "run" / "done.json").exists()
    resumed = experiment.run_one(dataclasses.replace(spec, total_steps=stopped_at + 100))
    assert resumed["status"] == "done"
    assert "resuming" in (tmp_path / "run" / "run.log").read_text()
