"""scripts/plot.py: the pure functions against hand-computed values, and the figures of a fake experiment."""

from __future__ import annotations

import csv
import json
import shlex
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.text import Text

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import plot  # noqa: E402


def test_expand_to_steps():
    # episode 1 ends at step 2 with return 10, episode 2 at step 5 with return 20 (the thesis's example)
    np.testing.assert_array_equal(plot.expand_to_steps([2, 5], [10, 20]), [10, 10, 20, 20, 20])
    np.testing.assert_array_equal(plot.expand_to_steps([20, 50], [2, 3]), [2] * 20 + [3] * 30)
    assert len(plot.expand_to_steps([], [])) == 0
    with pytest.raises(ValueError):
        plot.expand_to_steps([5, 5], [1, 2])  # not increasing
    with pytest.raises(ValueError):
        plot.expand_to_steps([1, 2], [1])


def test_moving_average_trailing_with_partial_start():
    np.testing.assert_allclose(plot.moving_average([1, 2, 3, 4, 5], 2), [1, 1.5, 2.5, 3.5, 4.5])
    np.testing.assert_allclose(plot.moving_average([1, 2, 3, 4, 5], 3), [1, 1.5, 2, 3, 4])
    np.testing.assert_allclose(plot.moving_average([3, 1], 1), [3, 1])
    np.testing.assert_allclose(plot.moving_average([2, 4, 6], 100), [2, 3, 4])
    x = np.random.default_rng(0).normal(size=300)
    brute = [x[max(0, t - 49):t + 1].mean() for t in range(300)]
    np.testing.assert_allclose(plot.moving_average(x, 50), brute, atol=1e-12)
    with pytest.raises(ValueError):
        plot.moving_average([1.0], 0)


def test_mean_ci_student_t():
    # two runs: mean [2, 3], sd sqrt(2), se 1, t_{0.975, 1} = 12.7062
    mean, lo, hi = plot.mean_ci([[1, 2], [3, 4]])
    np.testing.assert_allclose(mean, [2, 3])
    np.testing.assert_allclose(hi - mean, [12.7062, 12.7062], atol=1e-3)
    np.testing.assert_allclose(mean - lo, [12.7062, 12.7062], atol=1e-3)
    # one run: no interval
    mean, lo, hi = plot.mean_ci([[5.0, 6.0]])
    np.testing.assert_array_equal(lo, mean)
    np.testing.assert_array_equal(hi, mean)


def test_bootstrap_mean_ci_stays_in_the_runs_range_and_matches_t_for_many_runs():
    # all runs equal: no interval
    mean, lo, hi = plot.bootstrap_mean_ci([[3.0, 4.0]] * 4)
    np.testing.assert_array_equal(lo, mean)
    np.testing.assert_array_equal(hi, mean)
    # 5 runs, 4 at the cap 500 and one at 10 (a CartPole seed that diverged): t reaches far past 500,
    # the bootstrap interval ends at 500 (a resample of the means cannot leave [min, max])
    runs = [[500.0], [500.0], [500.0], [500.0], [10.0]]
    _, _, t_hi = plot.mean_ci(runs)
    mean, lo, hi = plot.bootstrap_mean_ci(runs, reps=4000)
    assert t_hi[0] > 600 and hi[0] == 500.0 and lo[0] >= 10.0
    assert mean[0] == pytest.approx(402.0)
    # P(resample without the 10) = (4/5)^5 = 0.328 > 2.5%: the upper end is 500; the lower one is the
    # 2.5% quantile of 500 - 490 k / 5, k ~ Binomial(5, 1/5): P(k >= 3) = 0.058, P(k >= 4) = 0.0067,
    # so it is the mean with k = 3 ones: 500 - 294 = 206
    assert lo[0] == pytest.approx(206.0)
    # many runs: the percentile bootstrap and the t interval agree (both ~ 1.96 sd / sqrt(n))
    x = np.random.default_rng(3).normal(size=(400, 3)) * [1.0, 5.0, 0.1]
    _, t_lo, t_hi = plot.mean_ci(x)
    _, b_lo, b_hi = plot.bootstrap_mean_ci(x, reps=4000)
    np.testing.assert_allclose(b_hi - b_lo, t_hi - t_lo, rtol=0.1)
    # one run: no interval; same seed, same interval
    mean, lo, hi = plot.bootstrap_mean_ci([[5.0, 6.0]])
    np.testing.assert_array_equal(lo, mean)
    np.testing.assert_array_equal(plot.bootstrap_mean_ci(x, seed=1)[1], plot.bootstrap_mean_ci(x, seed=1)[1])


def test_iqm():
    assert plot.iqm(np.arange(1, 9)) == 4.5             # drop 2 from each end: mean(3, 4, 5, 6)
    assert plot.iqm(np.arange(1, 11)) == 5.5            # n=10: drop floor(2.5) = 2: mean(3..8)
    assert plot.iqm([1, 2, 3]) == 2.0                   # n=3: nothing dropped
    assert plot.iqm([[1, 100], [2, 3]]) == 2.5          # tasks pooled: [1, 2, 3, 100] -> mean(2, 3)
    x = np.random.default_rng(1).normal(size=37)
    from scipy import stats

    assert plot.iqm(x) == pytest.approx(stats.trim_mean(x, 0.25))


def test_probability_of_improvement():
    assert plot.probability_of_improvement([1, 2, 3], [2]) == 0.5
    # 3 > 1, 3 > 2, 3 = 3 (one half), 4 > each: (2.5 + 3) / 6
    assert plot.probability_of_improvement([3, 4], [1, 2, 3]) == pytest.approx(5.5 / 6)
    assert plot.probability_of_improvement([0, 0], [1, 1]) == 0.0
    # two tasks: mean of the per-task probabilities (1 and 0)
    assert plot.probability_of_improvement([[5], [6]], [[1], [2]]) == 1.0
    assert plot.probability_of_improvement([np.array([5.0]), np.array([0.0])],
                                           [np.array([1.0]), np.array([1.0])]) == 0.5


def test_stratified_bootstrap_ci():
    # identical scores: every replicate equals the point estimate
    assert plot.stratified_bootstrap_ci(plot.iqm, np.full(6, 3.0), reps=50) == (3.0, 3.0, 3.0)
    # the interval holds the point estimate and shrinks with more runs
    rng = np.random.default_rng(0)
    small = rng.normal(size=8)
    big = rng.normal(size=200)
    p1, lo1, hi1 = plot.stratified_bootstrap_ci(plot.iqm, small, reps=500)
    p2, lo2, hi2 = plot.stratified_bootstrap_ci(plot.iqm, big, reps=500)
    assert lo1 <= p1 <= hi1 and lo2 <= p2 <= hi2
    assert hi2 - lo2 < hi1 - lo1
    # stratified: a task whose runs all agree contributes no variance; separated sets give P = 1 always
    p, lo, hi = plot.stratified_bootstrap_ci(plot.probability_of_improvement, [np.arange(5) + 10.0],
                                             [np.arange(5) * 1.0], reps=100)
    assert (p, lo, hi) == (1.0, 1.0, 1.0)


def test_final_score_and_counterparts():
    per_step = np.array([1.0, 1.0, 2.0, 2.0, 4.0])
    assert plot.final_score(per_step, end=5, window=2) == 3.0
    assert plot.final_score(per_step, end=4, window=3) == pytest.approx(5 / 3)
    assert plot.counterpart("qrdqn") == "dqn" and plot.counterpart("iqn") == "dqn"
    assert plot.counterpart("qrsac", "QRSAC") == "sac"
    assert plot.counterpart("iqnsac", "DiscreteIQNSAC") == "discrete_sac"
    assert plot.counterpart("sac") is None and plot.counterpart("dqn") is None


def _fake_run(root: Path, env: str, algo: str, seed: int, episodes, tag: str = "", agent: str | None = None):
    run_dir = root / env / algo / tag / f"seed{seed}" if tag else root / env / algo / f"seed{seed}"
    run_dir.mkdir(parents=True)
    with open(run_dir / "episodes.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["step", "return", "length", "time"])
        step = 0
        for length, ret in episodes:
            step += length
            writer.writerow([step, ret, length, 0.0])
    (run_dir / "config.json").write_text(json.dumps({"agent": agent or algo.upper(), "seed": seed}))
    return run_dir


def test_plot_cli_on_a_fake_experiment(tmp_path):
    root = tmp_path / "exp"
    for seed in range(4):
        # dqn returns 10 per episode; qrdqn better (20 + seed); iqn equal to dqn; a different length run
        _fake_run(root, "cartpole", "dqn", seed, [(10, 10.0)] * 30)
        _fake_run(root, "cartpole", "qrdqn", seed, [(10, 20.0 + seed)] * 31)
        _fake_run(root, "cartpole", "iqn", seed, [(10, 10.0)] * 30)
        _fake_run(root, "pendulum", "sac", seed, [(20, -100.0 - seed)] * 10, tag="tau=0.01")
        _fake_run(root, "pendulum", "qrsac", seed, [(20, -50.0)] * 10, tag="tau=0.01", agent="QRSAC")
    assert plot.main([str(root), "--window", "50", "--reps", "200"]) == 0
    out = root / "plots"
    for name in ("curves_cartpole.png", "curves_pendulum.png", "aggregates.png", "summary.md",
                 "final_scores.csv"):
        assert (out / name).stat().st_size > 0, name
    summary = (out / "summary.md").read_text()
    assert "## cartpole (first 300 steps)" in summary          # common end: the shorter dqn runs
    assert "| dqn | DQN | 4 | 10 [10, 10] |" in summary
    assert "| qrsac [tau=0.01] | QRSAC | 4 |" in summary       # the agent class from config.json
    assert "| qrdqn > dqn | 4 vs 4 | 1.000 [1.000, 1.000] |" in summary
    assert "| iqn > dqn | 4 vs 4 | 0.500 [0.500, 0.500] |" in summary
    assert "| qrsac [tau=0.01] > sac [tau=0.01] | 4 vs 4 | 1.000" in summary
    assert "## all 2 envs" not in summary                       # no variant is in both envs
    rows = list(csv.DictReader(open(out / "final_scores.csv")))
    assert len(rows) == 20
    qrdqn = sorted(float(r["final_score"]) for r in rows if r["algo"] == "qrdqn")
    assert qrdqn == [20.0, 21.0, 22.0, 23.0]
    # --panel-by algo draws one panel per algorithm
    assert plot.main([str(root), "--window", "50", "--reps", "50", "--panel-by", "algo", "--envs", "pendulum",
                      "--ci", "t", "--out", str(tmp_path / "p2")]) == 0
    assert (tmp_path / "p2" / "curves_pendulum.png").exists()


def test_overall_row_normalises_by_the_fixed_scores_of_envs_scores(tmp_path):
    from envs.scores import SCORES, normalise

    root = tmp_path / "exp"
    for seed in range(3):
        for env in ("cruisecontrol", "combined"):
            lo, hi = SCORES[env]["random"], SCORES[env]["reference"]
            _fake_run(root, env, "dqn", seed, [(5, lo + 0.1 * seed * (hi - lo))] * 4)
            _fake_run(root, env, "qrdqn", seed, [(5, lo + (0.5 + 0.1 * seed) * (hi - lo))] * 4)
        _fake_run(root, "cartpole", "dqn", seed, [(5, 10.0 * seed)] * 4)  # no fixed scores: left out
    assert plot.main([str(root), "--window", "5", "--reps", "100"]) == 0
    summary = (root / "plots" / "summary.md").read_text()
    assert ("## all 2 envs (combined, cruisecontrol; scores normalised by envs.scores: random policy 0, "
            "reference controller 1)") in summary
    assert "| qrdqn > dqn | 6 vs 6 | 1.000" in summary
    # fixed numbers: 0.1 * seed and 0.5 + 0.1 * seed on both envs, whatever else is loaded
    assert "| dqn | DQN | 6 | 0.1 [" in summary and "| qrdqn | QRDQN | 6 | 0.6 [" in summary
    assert normalise("cruisecontrol", SCORES["cruisecontrol"]["random"]) == 0.0
    assert normalise("cruisecontrol", SCORES["cruisecontrol"]["reference"]) == 1.0
    with pytest.raises(KeyError):
        normalise("cartpole", 1.0)


def test_variants_sort_by_algorithm_then_numbers_in_natural_order():
    variants = ["iqn [target_update_interval=2]", "dqn [target_update_interval=100]", "qrdqn [lr=1e-3]",
                "dqn [target_update_interval=1]", "qrdqn [lr=2.5e-4]", "dqn [target_update_interval=20]",
                "dqn"]
    assert sorted(variants, key=plot._variant_key) == [
        "dqn", "dqn [target_update_interval=1]", "dqn [target_update_interval=20]",
        "dqn [target_update_interval=100]", "qrdqn [lr=2.5e-4]", "qrdqn [lr=1e-3]",
        "iqn [target_update_interval=2]"]


def test_curve_panels_by_algorithm_or_by_override_tag(tmp_path):
    root = tmp_path / "exp"
    for seed in range(2):
        for algo in ("iqn", "dqn"):
            for c in (100, 1, 20):
                _fake_run(root, "cartpole", algo, seed, [(10, float(c))] * 5,
                          tag=f"target_update_interval={c}")
    runs = plot.load_runs(root)
    data = plot.analyse_env("cartpole", runs, window=10, final_window=10, points=20)
    tags = [f"target_update_interval={c}" for c in (1, 20, 100)]
    assert plot.curve_panels(data, "tag") == {t: [f"dqn [{t}]", f"iqn [{t}]"] for t in tags}
    assert plot.curve_panels(data, "algo") == {a: [f"{a} [{t}]" for t in tags] for a in ("dqn", "iqn")}
    assert list(plot.curve_panels(data, "none")) == [""]
    # The env is named once, in the suptitle: a panel title says what tells the panels apart.
    one = plot.curves_figure(data, 10, 0.95, "none", "x: ", reps=20)
    assert "cartpole" in one.get_suptitle() and [ax.get_title() for ax in one.axes] == [""]
    by_tag = plot.curves_figure(data, 10, 0.95, "tag", "x: ", reps=20)
    assert [ax.get_title() for ax in by_tag.axes] == tags
    import matplotlib.pyplot as plt  # a dependency of plot.py, imported by the figures above

    plt.close(one)
    plt.close(by_tag)
    assert plot.main([str(root), "--window", "10", "--reps", "20", "--panel-by", "tag"]) == 0
    assert (root / "plots" / "curves_cartpole.png").stat().st_size > 0


def test_wrap_label_breaks_after_commas_and_spaces():
    assert plot.wrap_label("ab [x=1,y=2]", 8) == "ab [x=1,\ny=2]"
    assert plot.wrap_label("short", 8) == "short"
    assert plot.wrap_label("averyverylongpiece,b", 8) == "averyverylongpiece,\nb"  # a long piece stays whole
    tag = "iqnsac [state_hidden_sizes=512,final_hidden_sizes=512,max_grad_norm=1] (n=5)"
    lines = plot.wrap_label(tag).split("\n")
    assert "".join(lines).replace(" ", "") == tag.replace(" ", "")  # nothing lost or added
    assert len(lines) > 1 and max(map(len, lines)) <= plot.LABEL_WIDTH


def _text_boxes(fig):
    """(name, axes, window extent) of every drawn text of a figure, a legend as one box."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    # The suptitle through public API: the figure-level text (no axes) that get_suptitle() names.
    suptitles = fig.findobj(lambda a: isinstance(a, Text) and a.axes is None
                            and a.get_text() == fig.get_suptitle() != "")
    assert len(suptitles) == 1, f"expected one suptitle, found {len(suptitles)}"
    boxes = [("suptitle", None, suptitles[0].get_window_extent(renderer))]
    for ax in fig.axes:
        if not ax.get_visible():
            continue
        texts = [ax.title, ax.xaxis.label, ax.yaxis.label, ax.xaxis.get_offset_text()]
        lo, hi = sorted(ax.get_xlim())
        texts += [t for t in ax.get_xticklabels() if lo <= t.get_position()[0] <= hi]
        lo, hi = sorted(ax.get_ylim())
        texts += [t for t in ax.get_yticklabels() if lo <= t.get_position()[1] <= hi]
        boxes += [(repr(t.get_text()), ax, t.get_window_extent(renderer)) for t in texts
                  if t.get_visible() and t.get_text().strip()]
        if ax.get_legend() is not None:
            boxes.append(("legend", ax, ax.get_legend().get_window_extent(renderer)))
    return boxes


def _overlap(a, b) -> bool:
    """Two window extents share more than a pixel in both directions."""
    return min(a.x1, b.x1) - max(a.x0, b.x0) > 1 and min(a.y1, b.y1) - max(a.y0, b.y0) > 1


def _layout_problems(fig) -> list[str]:
    """Texts cut off by the figure's edge, texts on top of each other, texts over another panel's plot."""
    boxes = _text_boxes(fig)
    width, height = fig.canvas.get_width_height()
    problems = [f"{name} leaves the figure" for name, _, b in boxes
                if b.x0 < -1 or b.y0 < -1 or b.x1 > width + 1 or b.y1 > height + 1]
    panels = [ax for ax in fig.axes if ax.get_visible()]
    for i, (name, own_ax, box) in enumerate(boxes):
        problems += [f"{name} overlaps {other}" for other, _, b in boxes[i + 1:] if _overlap(box, b)]
        problems += [f"{name} lies over another panel" for ax in panels
                     if ax is not own_ax and own_ax is not None and _overlap(box, ax.get_window_extent())]
    return problems


def test_figures_keep_long_override_tags_readable(tmp_path):
    """Variants with long override tags (Fig. 4.7's Table A.20 grid) get wrapped tick labels and a legend
    beside the axes: no text leaves the figure, covers another text, or lies over another panel."""
    root = tmp_path / "exp"
    long_tag = "state_hidden_sizes=512,final_hidden_sizes=512,max_grad_norm=1"
    for seed in range(3):
        _fake_run(root, "lanekeeping-relative", "discrete_sac", seed, [(100, 900.0 + seed)] * 50,
                  agent="DiscreteSAC")
        _fake_run(root, "lanekeeping-relative", "qrsac", seed, [(100, 800.0 + seed)] * 50,
                  tag="critic_hidden_sizes=512-512-512", agent="DiscreteQRSAC")
        _fake_run(root, "lanekeeping-relative", "iqnsac", seed, [(100, 700.0 + seed)] * 50, tag=long_tag,
                  agent="DiscreteIQNSAC")
    data = plot.analyse_env("lanekeeping-relative", plot.load_runs(root), window=500, final_window=500,
                            points=50)
    extra = [(f"iqnsac [{long_tag}]", "qrsac [critic_hidden_sizes=512-512-512]")]
    figures = {
        "curves": plot.curves_figure(data, 500, 0.95, "none", "Fig. 4.7: ", reps=50),
        "curves by algo": plot.curves_figure(data, 500, 0.95, "algo", "Fig. 4.7: ", reps=50),
        "aggregates": plot.aggregates_figure(plot.aggregate([data], 50, 0.95, extra), 0.95, "Fig. 4.7: "),
    }
    for name, fig in figures.items():
        assert _layout_problems(fig) == [], name
        for ax in fig.axes:  # the labels take room beside the plots, not from them
            assert ax.get_window_extent().width / fig.dpi > 3.5, name
        assert fig.get_figwidth() < 12 * len(fig.axes), name  # wrapped, not stretched to the labels' length
    legend = figures["curves"].axes[0].get_legend()
    assert any("\n" in t.get_text() for t in legend.get_texts())
    import matplotlib.pyplot as plt  # a dependency of plot.py, imported by the figures above

    for fig in figures.values():
        plt.close(fig)


def test_unfinished_experiment_runs_are_skipped_unless_asked_for(tmp_path, capsys):
    root = tmp_path / "exp"
    for seed in range(3):
        run_dir = _fake_run(root, "cartpole", "dqn", seed, [(10, 10.0)] * (30 if seed < 2 else 3))
        (run_dir / "spec.json").write_text(json.dumps({"env": "cartpole", "algo": "dqn", "tag": "",
                                                       "seed": seed, "total_steps": 300}))
        if seed < 2:
            (run_dir / "done.json").write_text(json.dumps({"total_steps": 300}))
    _fake_run(root, "cartpole", "qrdqn", 0, [(10, 20.0)] * 3)  # no spec.json: an agent CLI's run, kept

    assert sorted((r.algo, r.seed) for r in plot.load_runs(root)) == [("dqn", 0), ("dqn", 1), ("qrdqn", 0)]
    assert "dqn/seed2: unfinished" in capsys.readouterr().err
    assert len(plot.load_runs(root, include_unfinished=True)) == 4
    # a done.json short of the spec's total_steps (a longer re-launch) is unfinished too
    (root / "cartpole" / "dqn" / "seed1" / "done.json").write_text(json.dumps({"total_steps": 200}))
    assert sorted((r.algo, r.seed) for r in plot.load_runs(root)) == [("dqn", 0), ("qrdqn", 0)]

    assert plot.main([str(root), "--window", "10", "--reps", "20", "--algos", "dqn"]) == 0
    rows = list(csv.DictReader(open(root / "plots" / "final_scores.csv")))
    assert [(r["seed"], r["steps_used"]) for r in rows] == [("0", "300")]
    assert plot.main([str(root), "--window", "10", "--reps", "20", "--algos", "dqn",
                      "--include-unfinished"]) == 0
    rows = list(csv.DictReader(open(root / "plots" / "final_scores.csv")))
    assert [(r["seed"], r["steps_used"]) for r in rows] == [("0", "30"), ("1", "30"), ("2", "30")]


def test_variants_filter_and_unknown_variant_names_are_errors(tmp_path, capsys):
    root = tmp_path / "exp"
    for seed in range(2):
        _fake_run(root, "cartpole", "dqn", seed, [(10, 10.0)] * 5)
        _fake_run(root, "cartpole", "qrdqn", seed, [(10, 20.0)] * 5)
        _fake_run(root, "cartpole", "qrdqn", seed, [(10, 30.0)] * 5, tag="lr=1e-3")
    out = tmp_path / "p"
    # the preset alone: the tagged qrdqn is neither drawn nor scored
    assert plot.main([str(root), "--window", "10", "--reps", "20", "--out", str(out),
                      "--variants", "dqn", "qrdqn"]) == 0
    rows = list(csv.DictReader(open(out / "final_scores.csv")))
    assert sorted((r["algo"], r["tag"]) for r in rows) == [("dqn", "")] * 2 + [("qrdqn", "")] * 2
    assert plot.main([str(root), "--window", "10", "--reps", "20", "--out", str(out),
                      "--variants", "qrdqn", "qrdqn [lr=1e-3]", "--compare", "qrdqn [lr=1e-3]:qrdqn"]) == 0
    assert "| qrdqn [lr=1e-3] > qrdqn | 2 vs 2 | 1.000" in (out / "summary.md").read_text()
    capsys.readouterr()
    # a misspelt variant, a compared variant that --variants left out, and a --compare without ':'
    assert plot.main([str(root), "--window", "10", "--out", str(out), "--variants", "qrdqn [lr=1e-4]"]) == 2
    err = capsys.readouterr().err
    assert "qrdqn [lr=1e-4]" in err and "present: ['dqn', 'qrdqn', 'qrdqn [lr=1e-3]']" in err
    assert plot.main([str(root), "--window", "10", "--out", str(out), "--variants", "dqn",
                      "--compare", "qrdqn:dqn"]) == 2
    assert "variant(s) ['qrdqn']" in capsys.readouterr().err
    assert plot.main([str(root), "--window", "10", "--out", str(out), "--compare", "qrdqn>dqn"]) == 2
    assert "is not X:Y" in capsys.readouterr().err


def _write_metrics(run_dir: Path, header: list[str], rows: list[list]) -> None:
    with open(run_dir / "metrics.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(rows)


def test_metric_band_by_hand():
    a = {"step": np.array([1000.0, 2000.0, 3000.0]), "alpha": np.array([0.8, 0.4, 0.2])}
    b = {"step": np.array([1000.0, 2000.0, 3000.0, 4000.0]), "alpha": np.array([0.6, np.nan, 0.1, 0.05])}
    steps, mean, lo, hi = plot.metric_band([a, b], "alpha", end=10_000)
    assert steps.tolist() == [1000, 2000, 3000]  # 4000: only b logged it
    assert np.allclose(mean, [0.7, 0.4, 0.15]) and np.allclose(lo, [0.6, 0.4, 0.1])
    assert np.allclose(hi, [0.8, 0.4, 0.2])  # 2000: b's nan leaves a alone
    steps, mean, _, _ = plot.metric_band([a, b], "alpha", end=2500)  # the curves' common end
    assert steps.tolist() == [1000, 2000]
    c = {"step": np.array([1000.0, 2000.0]), "alpha": np.array([np.nan, 0.3])}
    assert plot.metric_band([c], "alpha", end=10_000)[0].tolist() == [2000]  # all-nan steps are dropped


def test_metrics_figure_and_table(tmp_path, capsys):
    root = tmp_path / "exp"
    header = ["step", "time", "critic_loss", "alpha", "entropy"]
    for seed in range(3):
        for algo, agent, rate in (("sac", "SAC", 0.5), ("qrsac", "QRSAC", 0.6)):
            run_dir = _fake_run(root, "combined", algo, seed, [(500, 10.0 * seed)] * 10, agent=agent)
            rows = [[k * 1000, k, "" if k == 1 else 0.1 * k, rate ** k, 1.3 - 0.1 * k - 0.01 * seed]
                    for k in range(1, 6)]
            _write_metrics(run_dir, header, rows[:4] if (algo, seed) == ("qrsac", 2) else rows)
        dqn_dir = _fake_run(root, "combined", "dqn", seed, [(500, 5.0)] * 10, agent="DQN")
        _write_metrics(dqn_dir, ["step", "time", "loss", "epsilon"], [[1000, 1.0, 0.5, 0.9]])
    out = tmp_path / "p"
    assert plot.main([str(root), "--window", "500", "--reps", "20", "--out", str(out),
                      "--metrics", "alpha", "entropy", "critic_loss"]) == 0
    assert (out / "metrics_combined.png").stat().st_size > 0
    rows = list(csv.DictReader(open(out / "metrics_combined.csv")))
    # dqn logs none of the three; qrsac's seed 2 stops at 4000, so qrsac has 4 steps, sac 5 (loss: 4, 3)
    counts = {(c, v): sum(r["column"] == c and r["variant"] == v for r in rows)
              for c in ("alpha", "entropy", "critic_loss") for v in ("sac", "qrsac", "dqn")}
    assert counts == {("alpha", "sac"): 5, ("alpha", "qrsac"): 4, ("alpha", "dqn"): 0,
                      ("entropy", "sac"): 5, ("entropy", "qrsac"): 4, ("entropy", "dqn"): 0,
                      ("critic_loss", "sac"): 4, ("critic_loss", "qrsac"): 3, ("critic_loss", "dqn"): 0}
    row = next(r for r in rows if (r["variant"], r["column"], r["step"]) == ("sac", "entropy", "2000"))
    assert (row["n"], float(row["mean"]), float(row["min"]), float(row["max"])) == ("3", 1.09, 1.08, 1.1)
    row = next(r for r in rows if (r["variant"], r["column"], r["step"]) == ("qrsac", "alpha", "3000"))
    assert float(row["mean"]) == pytest.approx(0.216)

    data = plot.analyse_env("combined", plot.load_runs(root), window=500, final_window=500, points=50)
    fig = plot.metrics_figure(data, plot.metrics_table(data, ["alpha", "entropy"]), "combined: ")
    assert [ax.get_title() for ax in fig.axes] == ["alpha", "entropy"]
    assert [ax.get_yscale() for ax in fig.axes] == ["log", "linear"]  # alpha spans 0.6 to 0.5^5 = 0.031
    assert len(fig.axes[0].get_lines()) == 2  # sac and qrsac; dqn logs no alpha
    assert _layout_problems(fig) == []
    import matplotlib.pyplot as plt

    plt.close(fig)
    # a column no run logs is an error naming what the runs do log
    capsys.readouterr()
    assert plot.main([str(root), "--window", "500", "--reps", "20", "--out", str(out),
                      "--metrics", "alpah"]) == 2
    err = capsys.readouterr().err
    assert "'alpah'" in err and "combined" in err and "'alpha', 'critic_loss', 'entropy'" in err


def _documented_plot_commands() -> list[tuple[str, list[str]]]:
    """Every `python scripts/plot.py ...` command of README.md and docs/results.md, as argv lists."""
    repo = Path(__file__).resolve().parents[1]
    commands = []
    for doc in ("README.md", "docs/results.md"):
        text = (repo / doc).read_text().replace("\\\n", " ")  # join continued lines
        for line in text.splitlines():
            line = line.split("  #")[0].strip()
            if line.startswith("python scripts/plot.py "):
                commands.append((doc, shlex.split(line)[2:]))
    return commands


def test_documented_plot_commands_parse_and_name_tracked_variants():
    repo = Path(__file__).resolve().parents[1]
    commands = _documented_plot_commands()
    assert len(commands) >= 8
    for doc, argv in commands:
        args = plot.build_parser().parse_args(argv)  # a stale flag exits here
        root = repo / args.root
        assert root.is_dir(), (doc, argv, "its runs are not tracked")
        runs = [r for r in plot.load_runs(root) if not args.envs or r.env in args.envs]
        present = {r.variant for r in runs}
        named = list(args.variants or []) + [v for c in args.compare for v in c.split(":", 1)]
        # an env without tracked runs yet (its section says so) names nothing to check
        if runs:
            assert set(named) <= present, (doc, argv, sorted(set(named) - present))


def _rliable_library():
    """rliable.library, or a skip. Its `arch` dependency (7.2) fails to import with pandas 3 in
    `arch.univariate`, which rliable does not use: a stand-in for that one module lets `arch.bootstrap`
    load."""
    import types

    pytest.importorskip("rliable")
    try:
        import rliable.library as rly
    except TypeError:
        for name in [k for k in sys.modules if k == "arch" or k.startswith("arch.")] + ["rliable.library"]:
            sys.modules.pop(name, None)
        univariate, mean = types.ModuleType("arch.univariate"), types.ModuleType("arch.univariate.mean")
        mean.arch_model, univariate.mean = None, mean
        sys.modules.update({"arch.univariate": univariate, "arch.univariate.mean": mean})
        try:
            import rliable.library as rly
        except Exception as e:
            pytest.skip(f"rliable.library does not import: {e!r}")
    return rly


def test_estimators_match_rliable():
    """IQM and P(X > Y) equal rliable.metrics' to rounding on (runs, tasks) score matrices; the
    stratified-bootstrap percentile CIs agree with rliable.library.get_interval_estimates within a
    statistical tolerance (the two draw different resamples: rliable's StratifiedBootstrap takes its
    indices from numpy's global RNG, whatever random_state it is given)."""
    metrics = pytest.importorskip("rliable.metrics")
    rng = np.random.default_rng(0)
    x = rng.normal(1.0, 1.0, size=(10, 3)) + np.array([0.0, 5.0, 10.0])  # 10 runs x 3 tasks
    y = rng.normal(0.5, 1.0, size=(12, 3)) + np.array([0.0, 5.0, 10.0])  # 12 runs: another run count
    y[:3] = x[:3]  # ties count one half in both
    assert plot.iqm(x) == pytest.approx(metrics.aggregate_iqm(x), rel=1e-12)
    assert plot.iqm(y[:, :1]) == pytest.approx(metrics.aggregate_iqm(y[:, :1]), rel=1e-12)
    assert plot.probability_of_improvement(x, y) == pytest.approx(metrics.probability_of_improvement(x, y),
                                                                  abs=1e-12)
    assert plot.probability_of_improvement(y, x) == pytest.approx(metrics.probability_of_improvement(y, x),
                                                                  abs=1e-12)

    rly = _rliable_library()
    reps = 4000
    np.random.seed(0)  # rliable's resamples
    points, cis = rly.get_interval_estimates(
        {"x": x, "x,y": (x, y)}, lambda *s: np.array([metrics.aggregate_iqm(s[0])]) if len(s) == 1 else
        np.array([metrics.probability_of_improvement(*s)]), reps=reps)
    ours = {"x": plot.stratified_bootstrap_ci(plot.iqm, x, reps=reps, seed=1),
            "x,y": plot.stratified_bootstrap_ci(plot.probability_of_improvement, x, y, reps=reps, seed=1)}
    for key, (p, lo, hi) in ours.items():
        assert p == pytest.approx(float(points[key][0]), abs=1e-12), key
        # Monte-Carlo error of a 2.5% / 97.5% quantile of R resamples: sqrt(p (1 - p) / R) / f(q), about
        # 2.7 sigma / sqrt(R) = 0.04 sigma for R = 4000 (sigma: the bootstrap distribution's sd, a CI of
        # width 3.9 sigma), so two independent estimates differ by about 0.06 sigma = 1.5% of the width;
        # 8% is over 5 such sds, and still catches a wrong resampling scheme (pooled instead of stratified
        # or paired instead of independent moves the bounds by 20-50% of the width here).
        width = hi - lo
        assert width > 0, key
        assert lo == pytest.approx(float(cis[key][0][0]), abs=0.08 * width), key
        assert hi == pytest.approx(float(cis[key][1][0]), abs=0.08 * width), key


def test_select_runs_matches_algorithms_exactly_unless_a_tag_is_asked_for(tmp_path):
    root = tmp_path / "exp"
    for seed in range(2):
        _fake_run(root, "cruisecontrol", "dqn", seed, [(10, 10.0)] * 5)
        _fake_run(root, "cruisecontrol", "dqn", seed, [(10, 11.0)] * 5, tag="target_update_interval=500")
        _fake_run(root, "cruisecontrol", "qrdqn", seed, [(10, 20.0)] * 5)
    runs = plot.load_runs(root)

    def variants(**kw):
        return sorted({r.variant for r in plot.select_runs(runs, **kw)})

    assert variants(algos=["dqn", "qrdqn"]) == ["dqn", "qrdqn"]  # the documented Fig. 4.5 DQN-family command
    tagged = "dqn [target_update_interval=500]"
    assert variants(algos=["dqn"], compare=[(tagged, "dqn")]) == ["dqn", tagged]
    assert variants(algos=["dqn"], variants=[tagged]) == [tagged]
    assert variants(algos=["dqn"], panel_by="tag") == ["dqn", tagged]  # a sweep drawn by tag
    assert variants() == ["dqn", tagged, "qrdqn"]
    assert variants(envs=["combined"]) == []


def test_fixed_styles_step_ticks_and_reference_lines(tmp_path):
    # one colour per algorithm, whatever else is in the figure; a tag is a shade of its algorithm's colour
    assert plot.style("qrsac") == plot.STYLES["qrsac"]
    assert plot.style("iqn")["color"] != plot.style("iqnsac")["color"]
    tagged = plot.style("dqn [lr=1e-3]")
    assert tagged == plot.style("dqn [lr=1e-3]") and tagged["ls"] != "-"
    assert tagged["color"] not in {st["color"] for st in plot.STYLES.values() if st["ls"] == "-"}
    discrete = ("dqn", "qrdqn", "iqn", "discrete_sac", "qrsac", "iqnsac")  # the algorithms of one env
    assert len({plot.STYLES[a]["color"] for a in discrete}) == 6
    assert [plot.step_label(x) for x in (0, 500, 2500, 10000, 50000, 1.5e6)] == [
        "0", "500", "2.5k", "10k", "50k", "1.5M"]
    root = tmp_path / "exp"
    for seed in range(2):
        _fake_run(root, "cruisecontrol", "qrdqn", seed, [(1000, 500.0 + seed)] * 12)
        _fake_run(root, "cruisecontrol", "iqn", seed, [(1000, 400.0 + seed)] * 12)
    data = plot.analyse_env("cruisecontrol", plot.load_runs(root), window=2000, final_window=2000, points=50)
    fig = plot.curves_figure(data, 2000, 0.95, "none", "", reps=20)
    ax = fig.axes[0]
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert lines["QRDQN (n=2)"].get_color() == plot.STYLES["qrdqn"]["color"]
    assert lines["IQN (n=2)"].get_color() == plot.STYLES["iqn"]["color"]
    from envs.scores import SCORES

    ref = [lbl for lbl in lines if lbl.startswith("reference controller")]
    rnd = [lbl for lbl in lines if lbl.startswith("random policy")]
    assert len(ref) == len(rnd) == 1
    assert lines[ref[0]].get_ydata()[0] == SCORES["cruisecontrol"]["reference"]
    assert lines[rnd[0]].get_ydata()[0] == SCORES["cruisecontrol"]["random"]
    fig.canvas.draw()
    assert "10k" in [t.get_text() for t in ax.get_xticklabels()]
    import matplotlib.pyplot as plt

    plt.close(fig)
    out = tmp_path / "agg.png"
    assert plot.main([str(root), "--window", "2000", "--reps", "20", "--aggregate", str(out)]) == 0
    assert out.stat().st_size > 0 and not (root / "plots").exists()  # the aggregate figure alone
