"""Runs that stop safely and explain themselves (issue 54, item 6).

(a) fault injection: a CLI run killed at random moments (SIGKILL, SIGTERM, SIGINT, a double SIGINT) and
    re-run after each kill ends bit for bit where an uninterrupted run ends (episodes.csv without its time
    column, metrics.csv, every tensor of the final checkpoint);
(b) a table of bad inputs (CLI and class API): one line, exit code 2 for the CLI, no file of the run dir
    lost or changed;
(c) the user's env is the env: wrappers and make arguments are kept for evaluation and load.
Harness bugs found are kept as strict xfails (their reasons say what is wrong); none are open.
"""

from __future__ import annotations

import copy
import errno
import hashlib
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.wrappers import TransformReward

sys.path.insert(0, str(Path(__file__).resolve().parent))
import oracle  # noqa: E402  (tests/oracle.py: checkpoint_hash, csv_hash)

import dsac  # noqa: E402
from dsac.dqn import DQN, CheckpointError, cli_main, evaluate_policy, rng_state  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(buffer_size=300, learning_starts=64, batch_size=32, hidden_sizes=(16, 16),
             target_update_interval=20, exploration_steps=300)
CLI_CONFIG = {**SMALL, "seed": 5}


# ----------------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------------


def tree_hashes(path: Path) -> dict[str, str] | None:
    """relative path -> sha256 of every file under `path` (folders as 'dir'); None if `path` is absent."""
    if not path.exists():
        return None
    if path.is_file():
        return {".": hashlib.sha256(path.read_bytes()).hexdigest()}
    out = {}
    for p in sorted(path.rglob("*")):
        rel = str(p.relative_to(path))
        out[rel] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def run_hashes(run_dir: Path) -> dict[str, str]:
    return {"checkpoint": oracle.checkpoint_hash(run_dir / "checkpoint.pt"),
            "episodes": oracle.csv_hash(run_dir / "episodes.csv", ("time",)),
            "metrics": oracle.csv_hash(run_dir / "metrics.csv", ("time", "steps_per_s"))}


def cli_command(run_dir: Path, config: Path, steps: int, *extra: str) -> list[str]:
    return [sys.executable, "-m", "dsac.dqn", "--env", "cartpole", "--total-steps", str(steps),
            "--run-dir", str(run_dir), "--config", str(config), "--checkpoint-every", "100",
            "--eval-episodes", "0", "--no-progress", "--threads", "1", *extra]


def nonempty_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


# ----------------------------------------------------------------------------------------------------
# (a) fault injection
# ----------------------------------------------------------------------------------------------------


def _episodes_state(path: Path) -> tuple[int | None, int]:
    """(inode of episodes.csv or None, step of its last complete row or 0). A run opening the run dir
    rewrites the file (os.replace: a new inode), so a new inode says the new process is in learn()."""
    try:
        inode = os.stat(path).st_ino
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        return None, 0
    for line in reversed(lines[1:]):
        fields = line.split(",")
        if len(fields) == 4:  # a complete row (step, return, length, time)
            try:
                return inode, int(fields[0])
            except ValueError:
                pass
    return inode, 0


def _launch_and_kill(cmd, run_dir: Path, kind: str, gap: int, jitter: float, logs: Path, k: int):
    """Start `cmd`; once it has run `gap` env steps past where it started (episodes.csv rows), wait `jitter`
    seconds and send `kind`. Returns (returncode, stdout, stderr, killed: bool)."""
    episodes = run_dir / "episodes.csv"
    inode0, _ = _episodes_state(episodes)
    out_path, err_path = logs / f"{k}.out", logs / f"{k}.err"
    with open(out_path, "w") as out, open(err_path, "w") as err:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=err,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
        start_step, deadline, killed = None, time.monotonic() + 240, False
        try:
            while proc.poll() is None and time.monotonic() < deadline:
                inode, last = _episodes_state(episodes)
                if inode is not None and inode != inode0:
                    start_step = last if start_step is None else start_step
                    if last >= start_step + gap:
                        break
                time.sleep(0.01)
            if proc.poll() is None:
                time.sleep(jitter)
                sig = {"KILL": signal.SIGKILL, "TERM": signal.SIGTERM}.get(kind, signal.SIGINT)
                proc.send_signal(sig)
                if kind == "INT2":  # a second Ctrl-C soon after the first: stop at once
                    time.sleep(0.02)  # (two SIGINTs pending together are delivered as one)
                    if proc.poll() is None:
                        proc.send_signal(signal.SIGINT)
                killed = True
            rc = proc.wait(timeout=240)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return rc, out_path.read_text(), err_path.read_text(), killed


def fault_injection(tmp_path: Path, steps: int, kinds: list[str], seed: int) -> dict:
    config = tmp_path / "config.json"
    config.write_text(json.dumps(CLI_CONFIG))
    logs = tmp_path / "logs"
    logs.mkdir()
    reference = tmp_path / "uninterrupted"
    subprocess.run(cli_command(reference, config, steps), cwd=ROOT, check=True, capture_output=True)
    expected = run_hashes(reference)

    rng = np.random.default_rng(seed)
    run_dir = tmp_path / "killed"
    # the first kill falls before the first checkpoint (step >= 100): the run dir then holds results but no
    # checkpoint, which is refused without --fresh; with --fresh the run restarts from step 0
    plan = [("KILL", int(rng.integers(5, 25)), 0.005)] + [(kind, int(rng.integers(15, 70)), 0.03)
                                                          for kind in rng.permutation(kinds)]
    record = {"kills": 0, "graceful": {"TERM": 0, "INT": 0, "INT2": 0}, "fresh": 0, "events": []}
    fresh = False
    for k, (kind, gap, jitter) in enumerate(plan):
        extra = ("--fresh",) if fresh else ()
        rc, out, err, killed = _launch_and_kill(cli_command(run_dir, config, steps, *extra), run_dir, kind,
                                                gap, float(rng.uniform(0.0, jitter)), logs, k)
        record["events"].append((str(kind), gap, rc))
        if fresh:
            assert "--fresh: the old run files are now in" in out and "writing" in out, out
            assert "resuming" not in out, out  # started over
            record["fresh"] += 1
        if not killed:  # finished before its kill moment
            assert rc == 0, (kind, rc, err)
            break
        record["kills"] += 1
        lines = nonempty_lines(err)
        if kind == "KILL":
            assert rc == -signal.SIGKILL, (rc, err)
        elif rc == 128 + (signal.SIGTERM if kind == "TERM" else signal.SIGINT):  # stopped in learn()
            assert len(lines) == 1 and "resume with: python -m dsac.dqn" in lines[0], err
            assert "Traceback" not in err
            if kind == "INT2" and "stopped at once" in lines[0]:
                assert "is intact" in lines[0] or "no checkpoint was written yet" in lines[0], lines[0]
            record["graceful"][kind] += 1
        elif rc == 0:  # the signal fell in learn()'s last moments, after its final step: the run is complete
            state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
            assert state["counters"]["num_timesteps"] == steps and lines == [], (kind, err)
        else:  # the signal fell outside learn() (start-up, or after the loop): the default action
            assert rc in (-signal.SIGTERM, -signal.SIGINT, 1), (kind, rc, err)
        has_results = any((run_dir / f).exists() for f in ("episodes.csv", "metrics.csv", "config.json"))
        fresh = has_results and not (run_dir / "checkpoint.pt").exists()
        if fresh:  # the plain re-run is refused, in one line, and touches nothing
            before = tree_hashes(run_dir)
            code, message = _cli_in_process(cli_command(run_dir, config, steps)[3:])
            assert code == 2 and len(message) == 1 and "no checkpoint.pt" in message[0], message
            assert tree_hashes(run_dir) == before
    else:  # every planned kill happened: the last re-run finishes
        extra = ("--fresh",) if fresh else ()
        rc, out, err, _ = _launch_and_kill(cli_command(run_dir, config, steps, *extra), run_dir, "none",
                                           10**9, 0.0, logs, len(plan))
        assert rc == 0, err
        assert "resuming" in out or fresh, out
    assert run_hashes(run_dir) == expected, record["events"]
    assert record["fresh"] >= 1 and list(run_dir.glob("replaced-*/episodes.csv")), record
    return record


def _cli_in_process(argv: list[str]) -> tuple[int | None, list[str]]:
    """Run `cli_main` in this process: (exit code, stderr's non-empty lines). Any exception propagates."""
    import contextlib
    import io

    err = io.StringIO()
    code = None
    threads = torch.get_num_threads()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            cli_main([DQN], argv)
        except SystemExit as exit_:
            code = exit_.code
        finally:
            torch.set_num_threads(threads)
    return code, nonempty_lines(err.getvalue())


def test_fault_injection_fast(tmp_path):
    """11 kills (the first before any checkpoint) of a 1500-step run; the result equals the uninterrupted
    run bit for bit; graceful stops exit 130 / 143 with one 'resume with' line."""
    start = time.monotonic()
    record = fault_injection(tmp_path, 1500, ["KILL"] * 3 + ["TERM"] * 3 + ["INT"] * 3 + ["INT2"], seed=54)
    assert record["kills"] >= 10, record
    assert record["graceful"]["TERM"] >= 1 and record["graceful"]["INT"] >= 1, record
    print(f"fault injection: {record['kills']} kills in {time.monotonic() - start:.1f} s: {record}")


@pytest.mark.slow
def test_fault_injection_long(tmp_path):
    """The heavy version: 25 kills of a 4000-step run (the replay buffer wraps many times)."""
    kinds = ["KILL"] * 8 + ["TERM"] * 7 + ["INT"] * 7 + ["INT2"] * 2
    record = fault_injection(tmp_path, 4000, kinds, seed=541)
    assert record["kills"] >= 20, record
    assert record["graceful"]["TERM"] >= 3 and record["graceful"]["INT"] >= 3, record


def _signals_at(monkeypatch, call: int, *signals):
    """Raise `signals` (in this process, one after the other) in the `call`-th `_act` of the next run: inside
    learn()'s loop, where its handlers are installed."""
    real_act, calls = DQN._act, [0]

    def act(self, obs):
        calls[0] += 1
        if calls[0] == call:
            for sig in signals:
                signal.raise_signal(sig)
        return real_act(self, obs)

    monkeypatch.setattr(DQN, "_act", act)


def test_second_signal_stops_at_once_and_keeps_the_checkpoint(base_run, tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    shutil.copytree(base_run / "run", run_dir)
    old = (run_dir / "checkpoint.pt").read_bytes()
    _signals_at(monkeypatch, 20, signal.SIGINT, signal.SIGINT)
    code, lines = _cli_in_process(["--env", "cartpole", "--total-steps", "400", "--run-dir", str(run_dir),
                                   "--checkpoint-every", "100", "--eval-episodes", "0", "--no-progress"])
    assert code == 130 and len(lines) == 1, (code, lines)
    assert "stopped at once at step 219 (second signal)" in lines[0] and "is intact" in lines[0], lines[0]
    assert "resume with: python -m dsac.dqn" in lines[0]
    assert (run_dir / "checkpoint.pt").read_bytes() == old


def test_graceful_stop_then_resume_in_process(base_run, tmp_path, monkeypatch):
    """SIGTERM in learn(): exit 143, one line; running the printed command resumes (not restarts)."""
    run_dir = tmp_path / "run"
    shutil.copytree(base_run / "run", run_dir)
    _signals_at(monkeypatch, 10, signal.SIGTERM)
    argv = ["--env", "cartpole", "--total-steps", "300", "--run-dir", str(run_dir), "--checkpoint-every",
            "100", "--eval-episodes", "0", "--no-progress"]
    code, lines = _cli_in_process(argv)
    assert code == 143 and len(lines) == 1 and "SIGTERM: stopped at step" in lines[0], (code, lines)
    stopped = DQN.load(run_dir).num_timesteps
    assert 210 <= stopped < 300 and f"stopped at step {stopped} of 300 at an episode end" in lines[0]
    monkeypatch.undo()
    resume = shlex.split(lines[0].split("resume with: ", 1)[1])
    assert resume[:3] == ["python", "-m", "dsac.dqn"]
    code, lines = _cli_in_process(resume[3:])
    assert code is None and lines == [], lines
    assert DQN.load(run_dir).num_timesteps == 300 and not list(run_dir.glob("replaced-*"))


def test_resume_command_of_a_fresh_run_drops_fresh(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    _signals_at(monkeypatch, 10, signal.SIGTERM)
    code, lines = _cli_in_process(["--env", "cartpole", "--total-steps", "100", "--run-dir", str(run_dir),
                                   "--fresh", "--eval-episodes", "0", "--no-progress", "--buffer-size", "300",
                                   "--hidden-sizes", "16", "16"])
    assert code == 143 and len(lines) == 1, (code, lines)
    assert "--fresh" not in lines[0].split("resume with: ", 1)[1], lines[0]


# ----------------------------------------------------------------------------------------------------
# (b) bad inputs
# ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def base_run(tmp_path_factory) -> Path:
    """A 200-step run dir (checkpoint at its end) and a QR-DQN checkpoint beside it."""
    root = tmp_path_factory.mktemp("base")
    DQN("cartpole", seed=5, **SMALL).learn(200, run_dir=root / "run", checkpoint_every=100)
    from dsac.qrdqn import QRDQN

    QRDQN("cartpole", seed=0, n_quantiles=8, **SMALL).save(root / "qrdqn.pt")
    (root / "negative-lr.json").write_text(json.dumps({"learning_rate": -1e-3}))
    (root / "invalid.json").write_text("{not json")
    (root / "list.json").write_text("[1, 2]")
    (root / "a-file").write_text("not a run dir")
    return root


def _replace_checkpoint(content):
    def prepare(run_dir: Path, base: Path) -> None:
        ckpt = run_dir / "checkpoint.pt"
        data = content(ckpt, base)
        ckpt.unlink()
        if data is None:
            ckpt.mkdir()
        else:
            ckpt.write_bytes(data)
    return prepare


# id -> (where: "resume" (a copy of the base run), "new" (a path that does not exist: it must stay absent)
# or "file" (--run-dir names a file), extra argv ({base}: the fixture's folder), prepare(run_dir, base) or
# None, substrings of the one line)
CLI_CASES = {
    "negative-lr-flag": ("new", ["--learning-rate", "-1e-3"], None,
                         ["learning_rate must be > 0, got -0.001"]),
    "negative-lr-equals": ("new", ["--learning-rate=-1e-3"], None, ["learning_rate must be > 0, got -0.001"]),
    "negative-lr-config": ("new", ["--config", "{base}/negative-lr.json"], None,
                           ["learning_rate must be > 0, got -0.001"]),
    "gamma-1.5": ("new", ["--gamma", "1.5"], None, ["gamma must be in [0, 1], got 1.5"]),
    "bad-loss": ("new", ["--loss", "bogus"], None, ["loss must be 'mse' or 'huber'"]),
    "zero-width": ("new", ["--hidden-sizes", "0"], None, ["hidden_sizes must be positive widths"]),
    "negative-total-steps": ("new", ["--total-steps", "-5"], None, ["--total-steps must be >= 0"]),
    "misspelt-flag": ("resume", ["--learnig-rate", "1e-3"], None, ["did you mean --learning-rate?"]),
    "abbreviated-flag": ("resume", ["--total-step", "300"], None,
                         ["unrecognized argument --total-step", "did you mean --total-steps?"]),
    "config-missing": ("resume", ["--config", "{base}/no-such.json"], None, ["--config", "no-such.json"]),
    "config-invalid-json": ("resume", ["--config", "{base}/invalid.json"], None,
                            ["--config", "invalid.json", "Expecting"]),
    "config-json-list": ("resume", ["--config", "{base}/list.json"], None, ["must hold a JSON object"]),
    "env-kwargs-not-json": ("resume", ["--env-kwargs", "{bad"], None, ["--env-kwargs must be a JSON object"]),
    "unknown-env": ("new", ["--env", "nosuchenv"], None, ["unknown environment 'nosuchenv'"]),
    "checkpoint-is-directory": ("resume", [], _replace_checkpoint(lambda c, b: None),
                                ["checkpoint.pt is a directory", "--fresh"]),
    "checkpoint-empty": ("resume", [], _replace_checkpoint(lambda c, b: b""), ["is empty", "--fresh"]),
    "checkpoint-truncated": ("resume", [], _replace_checkpoint(lambda c, b: c.read_bytes()[:100]),
                             ["(100 bytes) is not a torch checkpoint", "--fresh"]),
    "checkpoint-half": ("resume", [],
                        _replace_checkpoint(lambda c, b: c.read_bytes()[: c.stat().st_size // 2]),
                        ["is not a torch checkpoint", "--fresh"]),
    "checkpoint-random-bytes": ("resume", [],
                                _replace_checkpoint(lambda c, b: np.random.default_rng(0).bytes(4096)),
                                ["(4096 bytes) is not a torch checkpoint", "--fresh"]),
    "checkpoint-other-agent": ("resume", [], _replace_checkpoint(lambda c, b: (b / "qrdqn.pt").read_bytes()),
                               ["holds a QRDQN checkpoint, not DQN", "--fresh"]),
    "checkpoint-other-env": ("resume", ["--env", "Acrobot-v1"], None,
                             ["does not match", "env: run 'cartpole', command 'Acrobot-v1'", "--fresh"]),
    "changed-env-kwargs": ("resume", ["--env-kwargs", '{"max_episode_steps": 50}'], None,
                           ["env_kwargs: run {}, command {\"max_episode_steps\": 50}"]),
    "changed-hyperparameter": ("resume", ["--learning-rate", "0.01"], None,
                               ["does not match", "learning_rate: run 0.00025, command 0.01"]),
    "changed-two": ("resume", ["--gamma", "0.9", "--batch-size", "16"], None,
                    ["gamma: run 0.99, command 0.9", "batch_size: run 32, command 16"]),
    "results-without-checkpoint": ("resume", [], lambda r, b: (r / "checkpoint.pt").unlink(),
                                   ["holds results", "but no checkpoint.pt", "--fresh"]),
    "run-dir-is-a-file": ("file", [], None, ["is a file, not a directory"]),
    "cuda-without-cuda": ("new", ["--device", "cuda"], None, ["device 'cuda' asked for", "no CUDA GPU"]),
}


@pytest.mark.parametrize("case", list(CLI_CASES))
def test_cli_bad_input(case, base_run, tmp_path):
    where, extra, prepare, expect = CLI_CASES[case]
    if case == "cuda-without-cuda" and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    if where == "resume":
        run_dir = tmp_path / "run"
        shutil.copytree(base_run / "run", run_dir)
        if prepare:
            prepare(run_dir, base_run)
    elif where == "file":
        run_dir = tmp_path / "a-file"
        shutil.copy(base_run / "a-file", run_dir)
    else:
        run_dir = tmp_path / "new-run"
    before = tree_hashes(run_dir)
    argv = ["--env", "cartpole", "--total-steps", "200", "--run-dir", str(run_dir), "--eval-episodes", "0",
            "--no-progress", *[a.replace("{base}", str(base_run)) for a in extra]]
    code, lines = _cli_in_process(argv)
    assert code == 2, (code, lines)
    assert len(lines) == 1, lines
    assert lines[0].startswith("python -m dsac.dqn: error: "), lines[0]
    for text in expect:
        assert text in lines[0], lines[0]
    assert tree_hashes(run_dir) == before  # nothing lost, changed or created (a new run dir stays absent)


def test_cli_read_only_run_dir(base_run, tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root ignores file permissions")
    run_dir = tmp_path / "run"
    shutil.copytree(base_run / "run", run_dir)
    before = tree_hashes(run_dir)
    run_dir.chmod(0o555)
    try:
        code, lines = _cli_in_process(["--env", "cartpole", "--total-steps", "300", "--run-dir", str(run_dir),
                                       "--eval-episodes", "0", "--no-progress"])
    finally:
        run_dir.chmod(0o755)
    assert code == 2 and len(lines) == 1 and "Permission denied" in lines[0], (code, lines)
    assert tree_hashes(run_dir) == before


def test_cli_bad_input_subprocess(base_run, tmp_path):
    """The same at the process level: exit status 2, one stderr line, no traceback (a damaged checkpoint)."""
    run_dir = tmp_path / "run"
    shutil.copytree(base_run / "run", run_dir)
    ckpt = run_dir / "checkpoint.pt"
    ckpt.write_bytes(ckpt.read_bytes()[:100])
    before = tree_hashes(run_dir)
    proc = subprocess.run([sys.executable, "-m", "dsac.dqn", "--env", "cartpole", "--run-dir", str(run_dir),
                           "--learning-rate", "-1e-3", "--no-progress"], cwd=ROOT, capture_output=True,
                          text=True)
    assert proc.returncode == 2, proc.stderr
    lines = nonempty_lines(proc.stderr)
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "is not a torch checkpoint" in lines[0] and str(ckpt) in lines[0], lines[0]
    assert tree_hashes(run_dir) == before


def test_cli_full_disk_keeps_checkpoint(base_run, tmp_path, monkeypatch):
    """A save that fails with ENOSPC mid-write: one line, exit 2, the previous checkpoint intact and
    resumable."""
    run_dir = tmp_path / "run"
    shutil.copytree(base_run / "run", run_dir)
    old = (run_dir / "checkpoint.pt").read_bytes()
    real_save = torch.save

    def full_disk(obj, f, *args, **kwargs):
        Path(f).write_bytes(b"PK\x03\x04 partial")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(f))

    monkeypatch.setattr(torch, "save", full_disk)
    argv = ["--env", "cartpole", "--total-steps", "260", "--run-dir", str(run_dir), "--eval-episodes", "0",
            "--no-progress"]
    code, lines = _cli_in_process(argv)
    assert code == 2 and len(lines) == 1 and "No space left on device" in lines[0], (code, lines)
    assert (run_dir / "checkpoint.pt").read_bytes() == old
    monkeypatch.setattr(torch, "save", real_save)
    saved = torch.load(run_dir / "checkpoint.pt", weights_only=True)["counters"]["num_timesteps"]
    assert DQN.load(run_dir).num_timesteps == saved == 200


class SB3StyleCallback:
    def init_callback(self, model):
        pass

    def __call__(self, *args):
        return True


@pytest.fixture(scope="module")
def small_agent():
    return DQN("cartpole", seed=0, **SMALL)


def _disk_full_save(agent, path, monkeypatch):
    def full_disk(obj, f, *args, **kwargs):
        Path(f).write_bytes(b"PK\x03\x04 partial")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(f))

    monkeypatch.setattr(torch, "save", full_disk)
    agent.save(path)


# id -> (call(agent, base_run, tmp_path, monkeypatch), exception type, substrings of the one-line message);
# the run dir tmp_path/"run" (a copy of the base run plus damaged files) must not change
API_CASES = {
    "sb3-policy-argument": (lambda a, b, t, m: DQN("MlpPolicy", "cartpole"), TypeError,
                            ["no policy argument", "DQN(env, **hyperparameters)"]),
    "sb3-policy-argument-env-object": (lambda a, b, t, m: DQN("MlpPolicy", gym.make("CartPole-v1")),
                                       TypeError, ["no policy argument"]),
    "sb3-callback-object": (lambda a, b, t, m: a.learn(10, callback=SB3StyleCallback()), TypeError,
                            ["SB3's callback objects are not supported"]),
    "reset-num-timesteps-with-run-dir": (lambda a, b, t, m: a.learn(10, reset_num_timesteps=True,
                                                                    run_dir=t / "run"), ValueError,
                                         ["reset_num_timesteps=True", "use a new run dir"]),
    "negative-total-timesteps": (lambda a, b, t, m: a.learn(-5), ValueError,
                                 ["total_timesteps must be an integer >= 0, got -5"]),
    "predict-wrong-shape": (lambda a, b, t, m: a.predict(np.zeros(3, dtype=np.float32)), ValueError,
                            ["observation shape (3,), expected (4,)"]),
    "predict-nan": (lambda a, b, t, m: a.predict(np.array([0.0, np.nan, 0.0, 0.0])), ValueError,
                    ["non-finite value in observation"]),
    "negative-learning-rate": (lambda a, b, t, m: DQN("cartpole", learning_rate=-1e-3), ValueError,
                               ["learning_rate must be > 0, got -0.001"]),
    "unknown-hyperparameter": (lambda a, b, t, m: DQN("cartpole", learnig_rate=1e-3), TypeError,
                               ["unknown hyperparameter(s) ['learnig_rate']"]),
    "cuda-without-cuda": (lambda a, b, t, m: DQN("cartpole", device="cuda"), ValueError, ["no CUDA GPU"]),
    "load-directory-without-checkpoint": (lambda a, b, t, m: DQN.load(t / "run" / "replays"), CheckpointError,
                                          ["is a directory without a checkpoint.pt"]),
    "load-missing": (lambda a, b, t, m: DQN.load(t / "run" / "nothing.pt"), CheckpointError,
                     ["no checkpoint at"]),
    "load-empty": (lambda a, b, t, m: DQN.load(t / "run" / "empty.pt"), CheckpointError, ["is empty"]),
    "load-truncated": (lambda a, b, t, m: DQN.load(t / "run" / "truncated.pt"), CheckpointError,
                       ["is not a torch checkpoint"]),
    "load-other-agent": (lambda a, b, t, m: DQN.load(b / "qrdqn.pt"), CheckpointError,
                         ["holds a QRDQN checkpoint, not DQN"]),
    "load-other-env": (lambda a, b, t, m: DQN.load(t / "run", env="Acrobot-v1"), ValueError,
                       ["Acrobot-v1"]),
    "full-disk-save": (lambda a, b, t, m: _disk_full_save(a, t / "run" / "checkpoint.pt", m), OSError,
                       ["No space left on device"]),
}
XFAIL_API: dict[str, str] = {}  # harness bugs, kept as strict xfails until fixed


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.xfail(strict=True, reason=XFAIL_API[c]))
                                  if c in XFAIL_API else c for c in API_CASES])
def test_api_bad_input(case, small_agent, base_run, tmp_path, monkeypatch):
    call, exc_type, expect = API_CASES[case]
    if case == "cuda-without-cuda" and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    run_dir = tmp_path / "run"
    shutil.copytree(base_run / "run", run_dir)
    (run_dir / "replays").mkdir()
    (run_dir / "empty.pt").write_bytes(b"")
    (run_dir / "truncated.pt").write_bytes((run_dir / "checkpoint.pt").read_bytes()[:1000])
    before = tree_hashes(run_dir)
    agent = copy.deepcopy(small_agent)
    with pytest.raises(exc_type) as info:
        call(agent, base_run, tmp_path, monkeypatch)
    message = str(info.value)
    assert len(message.splitlines()) == 1, message
    for text in expect:
        assert text in message, message
    after = tree_hashes(run_dir)
    after.pop("checkpoint.pt.tmp", None)  # a save cut short leaves only its temporary file
    assert after == before


def test_bad_input_count():
    assert len(CLI_CASES) + len(API_CASES) + 2 >= 20  # + read-only run dir, full disk via the CLI


# ----------------------------------------------------------------------------------------------------
# (c) the user's env is the env
# ----------------------------------------------------------------------------------------------------


def _manual_returns(agent, env, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    returns, lengths = np.zeros(n), np.zeros(n, dtype=np.int64)
    for i in range(n):
        obs, _ = env.reset(seed=seed + i)
        done = False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(agent.predict(obs, deterministic=True)[0])
            returns[i] += float(reward)
            lengths[i] += 1
            done = terminated or truncated
    return returns, lengths


@pytest.fixture(scope="module")
def trained_agent():
    """A DQN trained 800 steps on CartPole: a policy that is not constant."""
    return DQN("cartpole", seed=1, **SMALL).learn(800)


def test_wrapped_env_is_used_for_evaluation():
    agent = DQN(TransformReward(gym.make("CartPole-v1"), lambda r: 0.0), seed=0, **SMALL)
    training_rng = rng_state(agent.env.unwrapped.np_random)
    assert np.array_equal(agent.evaluate(2), np.zeros(2))
    assert rng_state(agent.env.unwrapped.np_random) == training_rng  # evaluated on a copy
    assert agent._eval_env is not agent.env
    lengths = evaluate_policy(agent, 2, 10**6)["lengths"]
    assert (lengths > 0).all()  # episodes ran; their rewards were the wrapper's


@pytest.mark.parametrize("how", ["make-object", "name-env-kwargs"])
def test_make_kwargs_are_kept_for_evaluation(how, trained_agent):
    """max_episode_steps=5 (a limit that bites: the greedy policy lasts 9-10 steps on these seeds)."""
    plain = evaluate_policy(trained_agent, 3, 10**6)["lengths"]
    assert (plain > 5).all(), plain
    if how == "make-object":
        agent = DQN(gym.make("CartPole-v1", max_episode_steps=5), seed=1, **SMALL)
    else:
        agent = DQN("CartPole-v1", env_kwargs={"max_episode_steps": 5}, seed=1, **SMALL)
    agent.q_net.load_state_dict(trained_agent.q_net.state_dict())
    limited = evaluate_policy(agent, 3, 10**6)
    assert (limited["lengths"] == 5).all(), limited
    assert limited["causes"] == ["truncated"] * 3
    assert np.array_equal(agent.evaluate(3, seed=10**6), np.full(3, 5.0))


def test_driving_episodes_cut_by_the_time_limit_end_truncated():
    """The driving envs give info["cause"] = None at their time limit: that end is 'truncated' (the
    evaluation.json key), not 'None'; an early end keeps the env's cause."""
    agent = DQN("cruisecontrol", env_kwargs={"max_episode_steps": 5}, seed=1, **SMALL)
    assert evaluate_policy(agent, 2, 10**6)["causes"] == ["truncated"] * 2
    agent = DQN("cruisecontrol", env_kwargs={"config": {"road_length": 20.0, "brake_line": 5.0}}, seed=1,
                **SMALL)
    with torch.no_grad():  # full throttle (the last level) into the barrier
        agent.q_net.layers[-1].weight.zero_()
        agent.q_net.layers[-1].bias.copy_(torch.tensor([0.0] * 6 + [10.0]))
    assert evaluate_policy(agent, 1, 10**6)["causes"] == ["collision"]


def test_make_kwarg_of_the_env_is_kept():
    """An argument of the env itself (CartPole's Sutton-Barto reward: 0 per step, -1 at the fall)."""
    agent = DQN(gym.make("CartPole-v1", sutton_barto_reward=True), seed=0, **SMALL)
    assert np.array_equal(agent.evaluate(2), np.full(2, -1.0))
    by_name = DQN("CartPole-v1", env_kwargs={"sutton_barto_reward": True}, seed=0, **SMALL)
    assert np.array_equal(by_name.evaluate(2), np.full(2, -1.0))


def test_evaluate_on_a_given_env(trained_agent):
    doubled = TransformReward(gym.make("CartPole-v1"), lambda r: 2.0 * r)
    on_own = trained_agent.evaluate(3)
    assert np.array_equal(trained_agent.evaluate(3, env=doubled), 2.0 * on_own)
    zero = TransformReward(gym.make("CartPole-v1"), lambda r: 0.0)
    assert np.array_equal(trained_agent.evaluate(3, env=zero), np.zeros(3))


def test_load_of_an_env_object_agent(tmp_path):
    agent = DQN(TransformReward(gym.make("CartPole-v1"), lambda r: 0.0), seed=0, **SMALL)
    agent.learn(100, run_dir=tmp_path / "run", checkpoint_every=100)
    with pytest.raises(CheckpointError, match=r"trained on an env object .*load\(path, env=\.\.\.\)") as info:
        DQN.load(tmp_path / "run")
    assert len(str(info.value).splitlines()) == 1
    loaded = DQN.load(tmp_path / "run", env=TransformReward(gym.make("CartPole-v1"), lambda r: 0.0),
                      device="cpu")
    assert loaded.num_timesteps == 100
    assert np.array_equal(loaded.evaluate(2), np.zeros(2))  # evaluated on the given env (its wrapper)
    obs = np.random.default_rng(0).normal(size=(16, 4)).astype(np.float32)
    assert np.array_equal(loaded.predict(obs, deterministic=True)[0],
                          agent.predict(obs, deterministic=True)[0])


def test_evaluate_equals_a_manual_rollout(trained_agent):
    seed = 10**6 + trained_agent.config.seed  # evaluate's default seeds
    expected, lengths = _manual_returns(trained_agent, gym.make("CartPole-v1"), 4, seed)
    assert (expected > 0).all() and len(set(lengths.tolist())) > 1, expected  # a non-trivial policy
    assert np.array_equal(trained_agent.evaluate(4), expected)
    other, _ = _manual_returns(trained_agent, gym.make("CartPole-v1"), 3, 123)
    assert np.array_equal(trained_agent.evaluate(3, seed=123), other)


def test_load_honours_device(tmp_path):
    """A checkpoint written on a GPU machine (config device 'cuda') loads with device='cpu'."""
    agent = DQN("cartpole", seed=0, **SMALL)
    agent.save(tmp_path / "checkpoint.pt")
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    state["config"]["device"] = "cuda"
    torch.save(state, tmp_path / "gpu.pt")
    loaded = DQN.load(tmp_path / "gpu.pt", device="cpu")
    assert loaded.device.type == "cpu"


def test_a_cuda_generator_state_loads_on_the_cpu_with_a_warning(tmp_path):
    """Agents that draw from their own torch.Generator save its state; a CUDA generator's (16 bytes of
    Philox seed and offset) cannot be set on a CPU one (5056 bytes), so load() keeps the fresh generator and
    says so in one warning, instead of a RuntimeError from set_state."""
    agent = dsac.SAC("Pendulum-v1", seed=0, buffer_size=300, learning_starts=64, batch_size=32,
                     actor_hidden_sizes=(16, 16), critic_hidden_sizes=(16, 16))
    agent.learn(80)
    agent.save(tmp_path / "checkpoint.pt")
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    state["config"]["device"] = "cuda"
    state["rng"]["torch"] = torch.arange(16, dtype=torch.uint8)  # the shape of a CUDA generator's state
    torch.save(state, tmp_path / "gpu.pt")
    with pytest.warns(UserWarning, match=r"^SAC\.load: .*gpu\.pt was saved on another device type than cpu"):
        loaded = dsac.SAC.load(tmp_path / "gpu.pt", device="cpu")
    for p, q in zip(agent.actor.parameters(), loaded.actor.parameters(), strict=True):
        assert torch.equal(p, q)
    obs, _ = loaded.env.reset(seed=1)
    greedy = [a.predict(obs, deterministic=True)[0] for a in (agent, loaded)]
    assert np.array_equal(*greedy)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = dsac.SAC.load(tmp_path / "checkpoint.pt", device="cpu")  # same device type: silent, exact
    assert torch.equal(again.generator.get_state(), agent.generator.get_state())


def test_a_resume_obeys_device(tmp_path, monkeypatch):
    """`--device` on a resume is not a mismatch: the run is loaded onto that device (not silently dropped)."""
    run_dir = tmp_path / "run"
    base = ["--env", "cartpole", "--run-dir", str(run_dir), "--eval-episodes", "0", "--no-progress",
            "--buffer-size", "300", "--learning-starts", "64", "--batch-size", "32", "--hidden-sizes", "16"]
    assert _cli_in_process([*base, "--total-steps", "100"]) == (None, [])
    seen = []
    original = DQN.load.__func__

    def load(cls, path, *args, **kwargs):
        seen.append(kwargs.get("device"))
        return original(cls, path, *args, **kwargs)

    monkeypatch.setattr(DQN, "load", classmethod(load))
    assert _cli_in_process([*base, "--total-steps", "150", "--device", "cpu"]) == (None, [])
    assert seen == ["cpu"]
    assert DQN.load(run_dir).num_timesteps == 150
