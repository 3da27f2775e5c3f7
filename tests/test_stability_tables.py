"""docs/results.md's CartPole stability tables (sections 1 and 2) hold the numbers of the tracked runs.

Each row is recomputed from results/stability/cartpole/<algo>/target_update_interval=<C>/seed<s>/episodes.csv
with scripts/plot.py's own functions, over the window the doc names before the table ("steps A-B"), and
compared at the precision the row prints: the five runs' final scores, the IQM, mean ± sd, and the point
estimate of P(X > Y). (The bootstrap CIs are not recomputed: they follow from the same scores.)
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
import plot  # noqa: E402

DOC = REPO / "docs" / "results.md"
ROOT = REPO / "results" / "stability" / "cartpole"
ALGOS = {"DQN": "dqn", "QR-DQN": "qrdqn", "IQN": "iqn", "Discrete SAC": "discrete_sac",
         "Discrete QRSAC": "qrsac", "Discrete IQNSAC": "iqnsac"}
# the header of each table -> what its columns are
TABLES = {
    "| C | DQN IQM [95% CI] | DQN mean ± sd | QR-DQN IQM [95% CI] | QR-DQN mean ± sd | P(QR-DQN > DQN) |":
        "dqn-qrdqn",
    "| C | IQN IQM [95% CI] | mean ± sd | the five runs (seeds 0-4) | P(IQN > DQN) |": "iqn",
    "| agent | C | IQM [95% CI] | mean ± sd | the five runs (seeds 0-4) | P(X > Discrete SAC) |":
        "sac-family",
}


def read_table(header: str) -> tuple[list[list[str]], int, int]:
    """The table's rows (cells stripped) and the (first, last) steps of the final-score window named last
    before it."""
    text = DOC.read_text()
    found = text.count(header + "\n")
    assert found == 1, f"docs/results.md has {found} tables {header!r}"
    before, after = text.split(header + "\n")
    windows = re.findall(r"steps ([\d,]+)-([\d,]+)", before)
    assert windows, f"no 'steps A-B' window before {header!r}"
    first, last = (int(s.replace(",", "")) for s in windows[-1])
    rows = []
    for line in after.splitlines()[1:]:  # after the |---| line
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    assert rows, header
    return rows, first, last


def scores(algo: str, c: int, first: int, last: int) -> np.ndarray:
    """The five runs' final scores (seeds 0-4): mean per-step return over steps first..last."""
    out = []
    for seed in range(5):
        run = ROOT / algo / f"target_update_interval={c}" / f"seed{seed}"
        assert (run / "done.json").exists(), f"{run.relative_to(REPO)} is not a finished tracked run"
        per_step = plot.expand_to_steps(*plot.read_episodes(run / "episodes.csv"))
        out.append(plot.final_score(per_step, last, last - first + 1))
    return np.array(out)


def agrees(printed: str, value: float) -> bool:
    """`printed` is `value` rounded to the digits it shows (500 for 499.96, 9.8 for 9.75)."""
    digits = len(printed.split(".")[1]) if "." in printed else 0
    return abs(float(printed) - value) <= 0.5 * 10.0 ** -digits + 1e-9


def check(cells: dict[str, str], finals: np.ndarray, versus: np.ndarray | None, where: str) -> list[str]:
    """Mismatches between a row's printed cells and the scores (empty when all agree)."""
    bad = []
    got = {"iqm": plot.iqm(finals), "mean": finals.mean(), "sd": finals.std(ddof=1)}
    mean, sd = cells["mean ± sd"].split("±")
    printed = {"iqm": cells["iqm"].split()[0], "mean": mean.strip(), "sd": sd.strip()}
    if "runs" in cells:
        runs = cells["runs"]
        if runs.endswith("(all five)"):
            listed = [runs.split()[0]] * 5
        else:
            listed = [s.strip() for s in runs.split(",")]
        assert len(listed) == 5, f"{where}: {runs!r} is not five runs"
        bad += [f"{where} seed {s}: printed {p}, runs give {v:.2f}"
                for s, (p, v) in enumerate(zip(listed, finals, strict=True)) if not agrees(p, v)]
    if versus is not None:
        got["P"] = plot.probability_of_improvement(finals, versus)
        printed["P"] = cells["P"].split()[0]
    bad += [f"{where} {k}: printed {printed[k]}, runs give {got[k]:.4f}"
            for k in got if not agrees(printed[k], got[k])]
    return bad


@pytest.mark.parametrize("header", list(TABLES), ids=list(TABLES.values()))
def test_stability_table_is_the_tracked_runs(header):
    rows, first, last = read_table(header)
    kind, bad = TABLES[header], []
    for row in rows:
        if kind == "dqn-qrdqn":
            c = int(row[0])
            dqn, qrdqn = scores("dqn", c, first, last), scores("qrdqn", c, first, last)
            bad += check({"iqm": row[1], "mean ± sd": row[2]}, dqn, None, f"DQN C={c}")
            bad += check({"iqm": row[3], "mean ± sd": row[4], "P": row[5]}, qrdqn, dqn, f"QR-DQN C={c}")
        elif kind == "iqn":
            c = int(row[0])
            bad += check({"iqm": row[1], "mean ± sd": row[2], "runs": row[3], "P": row[4]},
                         scores("iqn", c, first, last), scores("dqn", c, first, last), f"IQN C={c}")
        else:
            algo, c = ALGOS[row[0]], int(row[1])
            versus = None if algo == "discrete_sac" else scores("discrete_sac", c, first, last)
            cells = {"iqm": row[2], "mean ± sd": row[3], "runs": row[4]} | ({"P": row[5]} if row[5] else {})
            bad += check(cells, scores(algo, c, first, last), versus, f"{row[0]} C={c}")
    assert len(rows) == {"dqn-qrdqn": 4, "iqn": 4, "sac-family": 12}[kind], f"{kind}: {len(rows)} rows"
    assert not bad, "\n".join(bad)


def test_a_wrong_entry_is_caught():
    """The comparison can fail: a score off by one in its last printed digit, or a wrong P."""
    finals = np.array([500.0, 427.2, 500.0, 335.4, 390.0])
    right = {"iqm": "439.1 [353.6, 500]", "mean ± sd": "430.5 ± 71.3",
             "runs": "500, 427.2, 500, 335.4, 390.0"}
    assert check(right, finals, None, "x") == []
    assert check(right | {"runs": "500, 427.3, 500, 335.4, 390.0"}, finals, None, "x") == [
        "x seed 1: printed 427.3, runs give 427.20"]
    assert check(right | {"mean ± sd": "430.5 ± 70.3"}, finals, None, "x")
    assert check(right | {"P": "0.25 [0, 1]"}, finals, finals, "x")  # P(X > X) = 0.5
    assert check(right | {"P": "0.50 [0, 1]"}, finals, finals, "x") == []
