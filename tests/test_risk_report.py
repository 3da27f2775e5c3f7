"""scripts/risk_report.py: per-run metrics from evaluation rows; variants compared within their setting."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import risk_report  # noqa: E402

NET = "critic_hidden_sizes=256-256"
LATE = "critic_hidden_sizes=256-256,env.config.brake_line_range=780-870"


def rows(tag: str, seed: int, crashes: int, episodes: int = 4, ret: float = 100.0) -> list[dict]:
    """`episodes` evaluation rows of one run, the first `crashes` of them ending in a collision."""
    return [{"env": "cruisecontrol", "algo": "qrsac", "tag": tag, "seed": str(seed), "episode": str(i),
             "return": str(ret), "length": "400" if i < crashes else "1000",
             "terminated": str(i < crashes), "cause": "collision" if i < crashes else "None",
             "distance": "900" if i < crashes else "860", "standstill": "0", "line_speed": "10"}
            for i in range(episodes)]


def write_csv(path: Path, data: list[dict]) -> str:
    """`data` as an evaluation.csv at `path`; returns the path as a string."""
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(data[0]))
        writer.writeheader()
        writer.writerows(data)
    return str(path)


def test_setting_and_variant_of_a_tag():
    assert risk_report.risk_of(f"{NET},risk=cvar:0.25") == "cvar:0.25"
    assert risk_report.risk_of(NET) == "neutral"
    assert risk_report.setting_of(f"{NET},risk=cvar:0.25") == NET
    assert risk_report.setting_of("critic_hidden_sizes=256-256,env.config.brake_line_range=780-870,"
                                  "risk=wang:-0.75") == LATE


def test_per_run_metrics():
    (run,) = risk_report.per_run(rows(f"{NET},risk=neutral", 0, crashes=1))
    assert run["crash_rate"] == 0.25 and run["crash_collision"] == 0.25
    assert run["distance"] == pytest.approx((900 + 3 * 860) / 4)
    assert run["speed"] == pytest.approx((900 / 40 + 3 * 860 / 100) / 4)  # 0.1 s per step


def test_settings_are_never_pooled():
    """Two settings of one agent: each variant is compared with the reference of its own setting. Pooled,
    the late-line neutral runs (all crashing) would make CVaR on the fixed line look safer than neutral."""
    data = []
    for seed in range(3):
        data += rows(f"{NET},risk=neutral", seed, crashes=0)
        data += rows(f"{NET},risk=cvar:0.25", seed, crashes=0)
        data += rows(f"{LATE},risk=neutral", seed, crashes=4)
        data += rows(f"{LATE},risk=cvar:0.25", seed, crashes=1)
    summary = risk_report.summarise(risk_report.per_run(data), "neutral", reps=200)
    assert sorted(summary) == sorted([
        f"cruisecontrol qrsac [{NET}] neutral", f"cruisecontrol qrsac [{NET}] cvar:0.25",
        f"cruisecontrol qrsac [{LATE}] neutral", f"cruisecontrol qrsac [{LATE}] cvar:0.25"])
    fixed = summary[f"cruisecontrol qrsac [{NET}] cvar:0.25"]
    late = summary[f"cruisecontrol qrsac [{LATE}] cvar:0.25"]
    assert fixed["p_crashes_less"][0] == 0.5  # all ties with its own neutral runs
    assert late["p_crashes_less"][0] == 1.0  # every late-line CVaR run crashes less than its neutral ones
    assert late["crash_rate"][0] == 0.25 and late["pooled_crash_rate"] == 0.25
    assert summary[f"cruisecontrol qrsac [{LATE}] neutral"]["crash_rate"][0] == 1.0


def test_one_setting_keeps_plain_labels():
    data = [r for seed in range(2) for v in ("neutral", "wang:-0.75")
            for r in rows(f"{NET},risk={v}", seed, crashes=1)]
    summary = risk_report.summarise(risk_report.per_run(data), "neutral", reps=100)
    assert sorted(summary) == ["cruisecontrol qrsac neutral", "cruisecontrol qrsac wang:-0.75"]


def test_main_reads_one_csv_per_group(tmp_path):
    """The groups' evaluation.csv files together: one summary, the settings apart."""
    import json

    paths = []
    for k, tag in enumerate((NET, LATE)):
        data = [r for seed in range(2) for v in ("neutral", "cvar:0.25")
                for r in rows(f"{tag},risk={v}", seed, crashes=k)]
        paths.append(write_csv(tmp_path / f"group{k}.csv", data))
    out = tmp_path / "summary.json"
    figure = tmp_path / "f.png"
    assert risk_report.main([*paths, "--json", str(out), "--reps", "50", "--figure", str(figure)]) == 0
    summary = json.loads(out.read_text())["greedy"]["summary"]
    assert len(summary) == 4 and summary[f"cruisecontrol qrsac [{LATE}] neutral"]["crash_rate"][0] == 0.25
    assert figure.stat().st_size > 0


def test_a_run_counted_twice_or_unequal_episode_counts_are_one_line_and_exit_2(tmp_path, capsys):
    """Two CSVs that both hold one run's evaluation would count its episodes twice in the pooled rate and
    its score twice in the IQM; runs evaluated with different --episodes would not be comparable."""
    both = rows(f"{NET},risk=neutral", 0, 1) + rows(f"{NET},risk=cvar:0.25", 0, 1)
    first = write_csv(tmp_path / "a.csv", both)
    again = write_csv(tmp_path / "b.csv", rows(f"{NET},risk=neutral", 0, 1))
    assert risk_report.main([first, again, "--reps", "20"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"risk_report: cruisecontrol qrsac [{NET},risk=neutral] seed 0 has episode 0 twice: is "
                   "its evaluation in two of the CSVs?")
    longer = write_csv(tmp_path / "c.csv", rows(f"{NET},risk=neutral", 1, 1, episodes=6))
    assert risk_report.main([first, longer, "--reps", "20"]) == 2
    assert "unequal numbers of episodes (4, 6)" in capsys.readouterr().err
    assert risk_report.main([str(tmp_path / "missing.csv")]) == 2
    assert capsys.readouterr().err.startswith("risk_report: ")
