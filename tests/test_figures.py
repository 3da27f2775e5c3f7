"""Every figure command documented in docs/results.md runs on the tracked runs and makes its figure.

The commands are parsed from the markdown (code blocks, continued lines joined, and the inline
`python scripts/plot.py ...` of a list item), run in-process with `--out` into tmp_path (fewer bootstrap
replicates and plotted points: the figures' content is what is checked, not their CIs), and must write
their curves (and metrics) PNG per env. `FIGURES` ties each figure of docs/figures/ to the one documented
command that makes it and to the variants it shows, so a command that picks up other runs (the tagged DQN
variants that `--algos dqn qrdqn` once took in) fails here.

    python tests/test_figures.py   # remakes docs/figures/ from the documented commands (full replicates)
"""

from __future__ import annotations

import csv
import re
import shlex
import shutil
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
import plot  # noqa: E402

# docs/figures/<name> -> (a string in exactly one documented plot command, the file it writes, the
# variants it draws).
DQN_C, SAC_C = (1, 20, 50, 100), (1, 2, 10, 20)  # the target-update intervals of sections 1 and 2
STABILITY_DQN = {f"{a} [target_update_interval={c}]" for a in ("dqn", "qrdqn", "iqn") for c in DQN_C}
STABILITY_SAC = {f"{a} [target_update_interval={c}]" for a in ("discrete_sac", "qrsac", "iqnsac")
                 for c in SAC_C}
FIGURES = {
    "stability-dqn-family.png": ("--panel-by tag --algos dqn qrdqn iqn --reps", "curves_cartpole.png",
                                 STABILITY_DQN),
    "stability-sac-family.png": ("--panel-by tag --algos discrete_sac qrsac iqnsac --reps",
                                 "curves_cartpole.png", STABILITY_SAC),
    "stability-dqn-family-aggregates.png": ("--aggregate docs/figures/stability-dqn-family-aggregates.png",
                                            "stability-dqn-family-aggregates.png", STABILITY_DQN),
    "stability-sac-family-aggregates.png": ("--aggregate docs/figures/stability-sac-family-aggregates.png",
                                            "stability-sac-family-aggregates.png", STABILITY_SAC),
    "cruisecontrol.png": ("--compare discrete_sac:qrdqn --compare qrsac:qrdqn", "curves_cruisecontrol.png",
                          {"dqn", "qrdqn", "discrete_sac", "qrsac"}),
    "cruisecontrol-dqn-family.png": ("--envs cruisecontrol --algos dqn qrdqn --reps",
                                     "curves_cruisecontrol.png", {"dqn", "qrdqn"}),
    "cruisecontrol-sac-family.png": ("--envs cruisecontrol --algos discrete_sac qrsac --reps",
                                     "curves_cruisecontrol.png", {"discrete_sac", "qrsac"}),
    "cruisecontrol-sac-family-iqnsac.png": ("--envs cruisecontrol --algos discrete_sac qrsac iqnsac",
                                            "curves_cruisecontrol.png", {"discrete_sac", "qrsac", "iqnsac"}),
    "cruisecontrol-dqn-family-iqn.png": ("--envs cruisecontrol --variants dqn qrdqn iqn",
                                         "curves_cruisecontrol.png", {"dqn", "qrdqn", "iqn"}),
    "lanekeeping-relative.png": (
        "--envs lanekeeping-relative --variants dqn qrdqn discrete_sac qrsac --reps",
        "curves_lanekeeping-relative.png", {"dqn", "qrdqn", "discrete_sac", "qrsac"}),
    "lanekeeping-relative-capacity.png": (
        "--envs lanekeeping-relative --algos discrete_sac qrsac iqnsac", "curves_lanekeeping-relative.png",
        {"discrete_sac", "qrsac", "qrsac [critic_hidden_sizes=512-512-512]", "iqnsac",
         "iqnsac [state_hidden_sizes=512,final_hidden_sizes=512,max_grad_norm=1]"}),
    "lanekeeping-relative-iqn.png": ("--envs lanekeeping-relative --variants dqn qrdqn iqn",
                                     "curves_lanekeeping-relative.png", {"dqn", "qrdqn", "iqn"}),
    "lanekeeping-sac-family.png": ("--envs lanekeeping --algos sac qrsac --reps", "curves_lanekeeping.png",
                                   {"sac", "qrsac"}),
    "lanekeeping-iqnsac.png": ("--out results/driving/plots/lanekeeping-iqnsac", "curves_lanekeeping.png",
                               {"sac", "qrsac", "iqnsac"}),
    "lanekeeping-iqnsac-deeper.png": ("--out results/driving/plots/lanekeeping-deeper",
                                      "curves_lanekeeping.png",
                                      {"sac", "qrsac", "iqnsac", "iqnsac [state_hidden_sizes=256-256]"}),
    "combined-sac-family.png": ("--envs combined --variants sac qrsac --reps", "curves_combined.png",
                                {"sac", "qrsac"}),
    "combined-iqnsac.png": ("--envs combined --variants sac qrsac iqnsac", "curves_combined.png",
                            {"sac", "qrsac", "iqnsac"}),
    "combined-metrics.png": ("--envs combined --variants sac qrsac iqnsac", "metrics_combined.png",
                             {"sac", "qrsac", "iqnsac"}),
    "combined-qrsac-alpha.png": ("--out results/driving/plots/combined-alpha", "curves_combined.png",
                                 {"qrsac", "qrsac [alpha=0.1]"}),
    "combined-qrsac-alpha-metrics.png": ("--out results/driving/plots/combined-alpha", "metrics_combined.png",
                                         {"qrsac", "qrsac [alpha=0.1]"}),
    "combined-sac-alpha.png": ("--out results/driving/plots/combined-sac-alpha", "curves_combined.png",
                               {"sac", "sac [alpha=0.1]", "qrsac [alpha=0.1]"}),
    "combined-sac-alpha-metrics.png": ("--out results/driving/plots/combined-sac-alpha",
                                       "metrics_combined.png",
                                       {"sac", "sac [alpha=0.1]", "qrsac [alpha=0.1]"}),
}
# the aggregate figures (plot.py --aggregate docs/figures/<name>), one per driving section
SECTION_VARIANTS = {
    "cruisecontrol": {"dqn", "qrdqn", "iqn", "discrete_sac", "qrsac", "iqnsac",
                      "dqn [target_update_interval=500]", "dqn [advantage_learning=0.9]"},
    "lanekeeping-relative": {"dqn", "qrdqn", "iqn", "discrete_sac", "qrsac", "iqnsac",
                             "dqn [target_update_interval=500]", "qrsac [critic_hidden_sizes=512-512-512]",
                             "iqnsac [state_hidden_sizes=512,final_hidden_sizes=512,max_grad_norm=1]"},
    "lanekeeping": {"sac", "qrsac", "iqnsac", "iqnsac [state_hidden_sizes=256-256]"},
    "combined": {"sac", "qrsac", "iqnsac", "sac [alpha=0.1]", "qrsac [alpha=0.1]"},
}
FIGURES.update({f"{env}-aggregates.png": (f"--aggregate docs/figures/{env}-aggregates.png",
                                          f"{env}-aggregates.png", variants)
                for env, variants in SECTION_VARIANTS.items()})
OTHER_TOOLS = {"risk-pareto.png"}  # made by scripts/risk_report.py, not plot.py
FAST = ["--reps", "100", "--points", "200"]  # later flags win over the documented --reps


def documented_plot_commands(doc: Path = REPO / "docs" / "results.md") -> list[str]:
    """Every `python scripts/plot.py ...` command of the markdown, continued lines joined, as one string."""
    text = doc.read_text()
    commands, blocks, prose, inside = [], [], [], False
    for line in text.splitlines():
        if line.strip().startswith("```"):  # a fence, indented in a list item or not
            inside = not inside
            if inside:
                blocks.append([])
        elif inside:
            blocks[-1].append(line)
        else:
            prose.append(line)
    for block in blocks:
        joined = re.sub(r"\\\n\s*", " ", "\n".join(block))
        for line in joined.splitlines():
            line = line.split("  #")[0].strip()
            if line.startswith("python scripts/plot.py "):
                commands.append(line)
    # inline commands in the prose (a list item's `python scripts/plot.py ...`, possibly over two lines)
    for inline in re.findall(r"`(python scripts/plot\.py [^`]+)`", "\n".join(prose)):
        commands.append(" ".join(inline.split()))
    return commands


def figure_command(name: str, commands: list[str]) -> str:
    snippet = FIGURES[name][0]
    # an aggregate figure is made by the command that names it; a curve figure by one without --aggregate
    aggregate = name.endswith("-aggregates.png")
    matches = [c for c in commands if snippet in c
               and (f"--aggregate docs/figures/{name}" in c if aggregate else "--aggregate" not in c)]
    assert len(matches) == 1, f"{name}: {len(matches)} documented commands contain {snippet!r}: {matches}"
    return matches[0]


def run_command(command: str, out: Path, extra=()) -> int:
    """Run a documented command in-process, its outputs into `out` (an --aggregate FILE to out/<name>)."""
    argv = shlex.split(command)[2:]
    args = plot.build_parser().parse_args(argv)
    assert not Path(args.root).is_absolute()
    argv = [str(REPO / args.root)] + [str(out / Path(a).name) if i and argv[i - 1] == "--aggregate" else a
                                      for i, a in enumerate(argv)][1:]
    return plot.main([*argv, "--out", str(out), *extra])


def _variants(out: Path) -> set[str]:
    with open(out / "final_scores.csv", newline="") as f:
        return {f"{r['algo']} [{r['tag']}]" if r["tag"] else r["algo"] for r in csv.DictReader(f)}


def test_every_docs_figure_has_one_documented_command():
    commands = documented_plot_commands()
    linked = set(re.findall(r"\(figures/([\w.-]+\.png)\)", (REPO / "docs" / "results.md").read_text()))
    unknown = linked - OTHER_TOOLS - set(FIGURES)
    assert not unknown, sorted(unknown)
    for name in FIGURES:
        if name in linked or not name.endswith("-aggregates.png"):  # the aggregates: once the docs link them
            figure_command(name, commands)
    assert any("--algos discrete_sac qrsac iqnsac --reps 2000" in c for c in commands)  # the inline one


COMMANDS = documented_plot_commands()


@pytest.mark.parametrize("command", COMMANDS, ids=[f"{i}" for i in range(len(COMMANDS))])
def test_documented_plot_command_makes_its_figures(command, tmp_path):
    args = plot.build_parser().parse_args(shlex.split(command)[2:])
    assert (REPO / args.root).is_dir(), f"{command}: {args.root} is not tracked (docs/results.md, 'Data')"
    assert run_command(command, tmp_path, FAST) == 0, command
    if args.aggregate:
        name = Path(args.aggregate).name
        assert (tmp_path / name).stat().st_size > 0, command
        assert not (tmp_path / "final_scores.csv").exists(), command
        if name in FIGURES:
            pairs = [tuple(c.split(":", 1)) for c in args.compare]
            runs = plot.select_runs(plot.load_runs(REPO / args.root), args.envs, args.algos, args.variants,
                                    pairs, args.panel_by)
            assert {r.variant for r in runs} == FIGURES[name][2], command
        return
    envs = args.envs or []
    for env in envs:
        assert (tmp_path / f"curves_{env}.png").stat().st_size > 0, command
        if args.metrics:
            assert (tmp_path / f"metrics_{env}.png").stat().st_size > 0, command
    for name, (snippet, file, variants) in FIGURES.items():
        if snippet in command and file.startswith(("curves_", "metrics_")):
            assert (tmp_path / file).exists(), (name, command)
            assert _variants(tmp_path) == variants, (name, command)


def test_fixed_scores_are_what_their_command_measures():
    """envs.scores.SCORES (the lines and the normalisation of the driving figures) is the output of
    `python -m envs.scores --episodes 20 --seed 0` (about 5 s), for every driving alias."""
    import envs
    from envs import scores
    from envs.controllers import CONTROLLERS

    driving = {a for a in envs.ALIASES if a in CONTROLLERS}
    assert set(scores.SCORES) == driving
    for alias, row in scores.SCORES.items():
        assert scores.measure(alias, row["n_episodes"], row["seed"]) == row, alias


def regenerate(dest: Path = REPO / "docs" / "figures") -> None:
    """Remake docs/figures/ (the FIGURES entries) from the documented commands, full replicates."""
    import tempfile

    commands = documented_plot_commands()
    done: dict[str, Path] = {}
    for name, (snippet, file, _) in FIGURES.items():
        if not any(snippet in c for c in commands):
            print(f"{name}: no documented command contains {snippet!r}; skipped")
            continue
        command = figure_command(name, commands)
        if command not in done:
            done[command] = Path(tempfile.mkdtemp(prefix="figure-"))
            assert run_command(command, done[command]) == 0, command
        shutil.copyfile(done[command] / file, dest / name)
        print(f"{dest / name} <- {command}")


if __name__ == "__main__":
    regenerate()
