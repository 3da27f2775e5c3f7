"""The table and the Pareto figure of docs/results.md, "Beyond the thesis: risk-sensitive driving".

    python scripts/risk_report.py results/risk/evaluation/greedy/evaluation.csv [more greedy CSVs] \
        [--sampled results/risk/evaluation/sampled/evaluation.csv [more]] [--reference neutral] \
        [--figure docs/figures/risk-pareto.png] [--json results/risk/evaluation/summary.json] [--reps 2000]

Reads the per-episode rows that `scripts/evaluate.py` writes (evaluation.csv) and reduces each run to
its mean return, crash rate (the share of its episodes that end before the time limit, `terminated`),
the share of each end cause (`info["cause"]`), mean distance driven [m], mean speed [m/s] (distance over
the episode's duration, length x the env's 1 / policy_frequency) and, on cruise control, the mean speed
at the brake line. A variant is a run's `risk=` value in its override tag; the rest of the tag is the
run's setting (the same for every variant of an agent in one experiment group, e.g. its network size or an
env variant such as `env.config.brake_line_range=780-870`). Runs of different settings are never pooled:
where an (env, algo) has more than one setting, each setting gets its own rows (labelled with it) and its
own figure panels, and its variants are compared with its own reference. Across the runs of a variant: the IQM
of each per-run value with a stratified-bootstrap 95% CI (`plot.stratified_bootstrap_ci`, one task),
and against the `--reference` variant P(variant crashes less than the reference), i.e. P(reference
crash rate > variant crash rate) over run pairs, ties counting one half, and P(variant return >
reference return), each with its bootstrap CI; after the crash rate's IQM, the rate pooled over all the
variant's episodes. Prints one markdown table per policy (greedy, sampled)
and writes the figure (return against crash rate, one point per run and variant) and a JSON summary.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
import plot  # noqa: E402


def risk_of(tag: str) -> str:
    """'critic_hidden_sizes=256-256,risk=cvar:0.25' -> 'cvar:0.25'; no risk= in the tag: 'neutral'."""
    m = re.search(r"(?:^|,)risk=([^,]+)", tag or "")
    return m.group(1) if m else "neutral"


def setting_of(tag: str) -> str:
    """The tag without its risk= part ('critic_hidden_sizes=256-256,risk=cvar:0.25' ->
    'critic_hidden_sizes=256-256')."""
    return ",".join(p for p in (tag or "").split(",") if p and not p.startswith("risk="))


def env_dt(env: str) -> float:
    """Seconds per env step: 1 / the driving env's policy_frequency (0.1 s)."""
    import gymnasium as gym

    import envs

    e = gym.make(envs.ALIASES.get(env, env))
    freq = e.unwrapped.config["policy_frequency"]
    e.close()
    return 1.0 / float(freq)


def per_run(rows: list[dict]) -> list[dict]:
    """One dict per run (env, algo, tag, seed) of the evaluation rows. ValueError where a run has an episode
    twice (its evaluation in two of the CSVs) or the runs have unequal numbers of episodes."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["env"], r["algo"], r["tag"], int(r["seed"]))].append(r)
    for (env, algo, tag, seed), group in groups.items():
        episodes = [r["episode"] for r in group]
        if len(set(episodes)) < len(episodes):
            twice = next(e for e in episodes if episodes.count(e) > 1)
            raise ValueError(f"{env} {algo} [{tag}] seed {seed} has episode {twice} twice: is its "
                             "evaluation in two of the CSVs?")
    counts = {len(g) for g in groups.values()}
    if len(counts) > 1:
        listed = ", ".join(map(str, sorted(counts)))
        raise ValueError(f"the runs have unequal numbers of episodes ({listed}); evaluate every run with the "
                         "same --episodes")
    dts = {env: env_dt(env) for env in {k[0] for k in groups}}
    causes = sorted({r["cause"] for r in rows if r["terminated"] == "True"})
    runs = []
    for (env, algo, tag, seed), group in sorted(groups.items()):
        n = len(group)
        term = [r for r in group if r["terminated"] == "True"]
        dist = np.array([float(r["distance"]) for r in group])
        length = np.array([int(r["length"]) for r in group])
        line = [float(r["line_speed"]) for r in group if r.get("line_speed", "") != ""]
        runs.append({
            "env": env, "algo": algo, "tag": tag, "seed": seed, "variant": risk_of(tag),
            "setting": setting_of(tag), "episodes": n,
            "return": float(np.mean([float(r["return"]) for r in group])),
            "crash_rate": len(term) / n,
            **{f"crash_{c}": sum(r["cause"] == c for r in term) / n for c in causes},
            "distance": float(dist.mean()),
            "speed": float(np.mean(dist / (length * dts[env]))),
            "line_speed": float(np.mean(line)) if line else float("nan"),
            "standstills": sum(int(r["standstill"] or 0) > 100 for r in group) / n,
        })
    return runs


def variant_key(variant: str) -> tuple[bool, str]:
    """Sort key of a variant: neutral first, then the others by name."""
    return variant != "neutral", variant


def order(variants) -> list[str]:
    return sorted(variants, key=variant_key)


def setting_labels(runs: list[dict]) -> dict[tuple, str]:
    """(env, algo, setting) -> '' where it is the only setting of its (env, algo), else ' [setting]'."""
    settings = defaultdict(set)
    for r in runs:
        settings[(r["env"], r["algo"])].add(r["setting"])
    return {(env, algo, s): (f" [{s}]" if len(group) > 1 else "")
            for (env, algo), group in settings.items() for s in group}


def summarise(runs: list[dict], reference: str, reps: int) -> dict:
    by = defaultdict(list)
    for r in runs:
        by[(r["env"], r["algo"], r["setting"], r["variant"])].append(r)
    labels = setting_labels(runs)
    causes = sorted(k for k in runs[0] if k.startswith("crash_") and k != "crash_rate")
    metrics = ["return", "crash_rate", *causes,
               "distance", "speed", "line_speed", "standstills"]
    out = {}
    keyed = sorted(by.items(), key=lambda kv: (*kv[0][:3], *variant_key(kv[0][3])))
    for (env, algo, setting, variant), group in keyed:
        entry = {"runs": len(group), "seeds": sorted(r["seed"] for r in group),
                 "pooled_crash_rate": sum(r["crash_rate"] * r["episodes"] for r in group)
                 / sum(r["episodes"] for r in group)}  # over all the variant's episodes
        for m in metrics:
            x = np.array([r.get(m, 0.0) for r in group], dtype=float)
            if np.isnan(x).any():
                continue
            entry[m] = plot.stratified_bootstrap_ci(plot.iqm, x, reps=reps)
        ref = by.get((env, algo, setting, reference))
        if ref and variant != reference:
            ref_crash = np.array([r["crash_rate"] for r in ref])
            crash = np.array([r["crash_rate"] for r in group])
            entry["p_crashes_less"] = plot.stratified_bootstrap_ci(plot.probability_of_improvement,
                                                                   ref_crash, crash, reps=reps)
            entry["p_return_higher"] = plot.stratified_bootstrap_ci(
                plot.probability_of_improvement, np.array([r["return"] for r in group]),
                np.array([r["return"] for r in ref]), reps=reps)
        out[f"{env} {algo}{labels[(env, algo, setting)]} {variant}"] = entry
    return out


def fmt(ci, scale=1.0, digits=1) -> str:
    p, lo, hi = (v * scale for v in ci)
    return f"{p:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def table(summary: dict, reference: str) -> str:
    lines = ["| variant | runs | return | crash rate (%) | by cause (%) | distance (m) | speed (m/s) | "
             f"speed at the brake line (m/s) | P(crashes less than {reference}) | P(return > {reference}) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for key, e in summary.items():
        causes = ", ".join(f"{k[6:]} {fmt(v, 100, 0)}" for k, v in e.items()
                           if k.startswith("crash_") and k != "crash_rate") or "-"
        line = fmt(e["line_speed"]) if "line_speed" in e else "-"
        pc = fmt(e["p_crashes_less"], digits=2) if "p_crashes_less" in e else "-"
        pr = fmt(e["p_return_higher"], digits=2) if "p_return_higher" in e else "-"
        lines.append(f"| {key} | {e['runs']} | {fmt(e['return'])} | {fmt(e['crash_rate'], 100, 0)} "
                     f"(pooled {100 * e['pooled_crash_rate']:.1f}) | "
                     f"{causes} | "
                     f"{fmt(e['distance'], digits=0)} | {fmt(e['speed'])} | {line} | {pc} | {pr} |")
    return "\n".join(lines)


def figure(panels: list[dict[str, list[dict]]], path: Path) -> None:
    """One row of panels per dict of `panels` (title -> runs), e.g. a row per setting, a column per policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = order({r["variant"] for row in panels for runs in row.values() for r in runs})
    colors = dict(zip(variants, ["#444444", "#1f77b4", "#d62728", "#2ca02c", "#9467bd"], strict=False))
    markers = dict(zip(variants, ["o", "s", "^", "D", "v"], strict=False))
    n_cols = max(len(row) for row in panels)
    fig, axes = plt.subplots(len(panels), n_cols, figsize=(5.2 * n_cols, 4.2 * len(panels)), squeeze=False)
    cells = [(ax, item) for row_axes, row in zip(axes, panels, strict=True)
             for ax, item in zip(row_axes, row.items(), strict=False)]
    for ax, (title, runs) in cells:
        for v in variants:
            pts = [r for r in runs if r["variant"] == v]
            x = [100 * r["crash_rate"] for r in pts]
            y = [r["return"] for r in pts]
            ax.scatter(x, y, c=colors[v], marker=markers[v], s=46, alpha=0.8, label=v, edgecolors="white")
            for r, xi, yi in zip(pts, x, y, strict=True):
                ax.annotate(str(r["seed"]), (xi, yi), textcoords="offset points", xytext=(4, 3), fontsize=7,
                            color=colors[v])
            if pts:
                ax.scatter([plot.iqm(x)], [plot.iqm(y)], c=colors[v], marker=markers[v], s=160,
                           edgecolors="black", linewidths=1.2, zorder=3)
        ax.set_xlabel("crash rate (% of episodes ending before the time limit)")
        ax.set_ylabel("mean return per episode")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0][0].legend(title="risk (large: IQM; labels: seed)", fontsize=8, title_fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def read(paths: list[str]) -> list[dict]:
    """The rows of every evaluation.csv in `paths` (e.g. one per experiment group), in order."""
    out = []
    for path in paths:
        with open(path, newline="") as f:
            out += list(csv.DictReader(f))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("greedy", nargs="+", help="evaluation.csv file(s) of the greedy episodes")
    p.add_argument("--sampled", nargs="+", help="evaluation.csv file(s) of the sampled-policy episodes "
                                                "(--stochastic)")
    p.add_argument("--reference", default="neutral")
    p.add_argument("--figure", default=None)
    p.add_argument("--json", default=None)
    p.add_argument("--reps", type=int, default=2000)
    args = p.parse_args(argv)
    try:
        policies = {"greedy": per_run(read(args.greedy))}
        if args.sampled:
            policies["sampled"] = per_run(read(args.sampled))
    except (OSError, KeyError, ValueError) as e:
        problem = f"missing column {e}" if isinstance(e, KeyError) else str(e)
        print(f"risk_report: {problem}", file=sys.stderr)
        return 2
    result = {}
    for name, runs in policies.items():
        summary = summarise(runs, args.reference, args.reps)
        print(f"\n{name} policy ({runs[0]['episodes']} episodes per run)\n")
        print(table(summary, args.reference))
        result[name] = {"runs": runs, "summary": summary}
    if args.figure:
        n_eps = {name: runs[0]["episodes"] for name, runs in policies.items()}
        labels = setting_labels(policies["greedy"])
        rows = []
        for key in sorted(labels):  # (env, algo, setting): one row of panels each
            setting = f"\n{key[2]}" if labels[key] else ""  # the setting on a line of its own
            rows.append({f"{key[1]} on {key[0]}: {name} policy, {n_eps[name]} episodes per run{setting}":
                         [r for r in runs if (r["env"], r["algo"], r["setting"]) == key]
                         for name, runs in policies.items()})
        figure(rows, Path(args.figure))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
