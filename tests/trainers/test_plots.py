"""The paper's two panels and the rates: episode alignment across runs and the PNG."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from torchrl_safetraj.trainers import plots
from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.metrics import METRIC_COLUMNS
from torchrl_safetraj.trainers.plots import episode_table, plot_runs, plot_summary, run_scores
from torchrl_safetraj.trainers.run_dir import RunDir


def make_run(path, returns, violations, rates=None, **config):
    """A run folder whose episodes ``-1, 0, ..`` have these returns, violations and
    ``(success_rate, violation_rate)`` pairs (NaN without ``rates``)."""
    run = RunDir.create(path, TrainConfig(**config).resolve())
    rates = [(math.nan, math.nan)] * len(returns) if rates is None else rates
    for episode, (ret, vio, (success_rate, violation_rate)) in enumerate(
        zip(returns, violations, rates, strict=True), start=-1
    ):
        row = {key: math.nan for key in METRIC_COLUMNS}
        row.update(episode=episode, phase="policy", env_steps=1, total_env_steps=1)
        row.update({"return": ret, "violation": vio})
        row.update(success_rate=success_rate, violation_rate=violation_rate)
        run.append_metrics(row)
    return run


def test_episode_table_pads_shorter_runs_with_nan(tmp_path):
    a = make_run(tmp_path / "a", [0.0, 1.0, 2.0], [1, 0, 0])
    b = make_run(tmp_path / "b", [0.5, 3.0], [1, 1], seed=1)
    episodes, values = episode_table([a, b], "return")
    np.testing.assert_array_equal(episodes, [-1, 0, 1])
    np.testing.assert_array_equal(values, [[0.0, 1.0, 2.0], [0.5, 3.0, np.nan]])


def test_plot_runs_writes_a_png_per_experiment_groups(tmp_path):
    runs = [
        make_run(tmp_path / "r0", [0.0, 1.0], [1, 0]),
        make_run(tmp_path / "r1", [0.2, 2.0], [1, 1], seed=1),
        make_run(tmp_path / "p0", [0.1, 0.5], [0, 0], safety="penalty"),
    ]
    out = plot_runs(runs, tmp_path / "panels.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_runs_draws_the_mean_rates_of_each_experiment(tmp_path, monkeypatch):
    figures = []
    monkeypatch.setattr(plots.plt, "close", figures.append)  # keep the figure to inspect it
    nan = math.nan
    runs = [
        make_run(tmp_path / "a", [0.0, 1.0, 2.0], [0, 0, 1], [(nan, nan), (0.2, 0.1), (0.4, 0.3)]),
        make_run(tmp_path / "b", [0.0, 1.0], [0, 0], [(nan, nan), (0.6, 0.0)], seed=1),
    ]
    plot_runs(runs, tmp_path / "panels.png")
    (figure,) = figures
    lines = {line.get_label(): line.get_ydata() for line in figure.axes[2].get_lines()}
    assert set(lines) == {"cartpole-rejection: success rate", "cartpole-rejection: violation rate"}
    np.testing.assert_allclose(lines["cartpole-rejection: success rate"], [nan, 0.4, 0.4])
    np.testing.assert_allclose(lines["cartpole-rejection: violation rate"], [nan, 0.05, 0.3])


def test_a_metrics_file_of_another_version_is_refused_not_plotted(tmp_path):
    run = make_run(tmp_path / "old", [0.0, 1.0], [0, 0])
    rows = run.read_metrics()
    run.metrics_path.unlink()  # rewrite metrics.csv without the rate columns
    with open(run.metrics_path, "w", newline="") as f:
        columns = [c for c in METRIC_COLUMNS if not c.endswith("_rate")]
        writer = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    with pytest.raises(ValueError, match=r"lacks the columns \['success_rate', 'violation_rate'\]"):
        plot_runs([run], tmp_path / "old.png")
    assert not (tmp_path / "old.png").exists()


def test_plot_runs_refuses_runs_without_episodes(tmp_path):
    empty = RunDir.create(tmp_path / "e", TrainConfig().resolve())
    with pytest.raises(ValueError, match="no finished episode to plot"):
        plot_runs([empty], tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def drawn_figure(runs, path, monkeypatch):
    """The figure :func:`plot_runs` drew (``plt.close`` patched to keep it)."""
    figures = []
    monkeypatch.setattr(plots.plt, "close", figures.append)
    plot_runs(runs, path)
    (figure,) = figures
    return figure


def test_violations_are_one_bar_per_experiment_summed_over_its_runs(tmp_path, monkeypatch):
    runs = [
        make_run(tmp_path / "r0", [0.0, 1.0, 2.0], [1, 1, 0]),
        make_run(tmp_path / "r1", [0.0, 1.0, 2.0], [1, 0, 0], seed=1),
        make_run(tmp_path / "n0", [0.0, 1.0], [1, 1], safety="none"),
    ]
    figure = drawn_figure(runs, tmp_path / "panels.png", monkeypatch)
    bars = {}
    for patch in figure.axes[1].patches:
        bars.setdefault(patch.get_facecolor(), []).append(
            (patch.get_x() + patch.get_width() / 2, patch.get_height())
        )
    # sorted experiment names: cartpole-none left of the episode, cartpole-rejection right
    none, rejection = sorted(bars.values(), key=lambda b: b[0][0])
    np.testing.assert_allclose(none, [(-1.2, 1), (-0.2, 1)])
    np.testing.assert_allclose(rejection, [(-0.8, 2), (0.2, 1), (1.2, 0)])


def test_a_single_episode_is_drawn_with_integer_ticks(tmp_path, monkeypatch):
    runs = [
        make_run(tmp_path / "a", [0.1], [1]),
        make_run(tmp_path / "b", [0.3], [0], seed=1),
    ]
    figure = drawn_figure(runs, tmp_path / "one.png", monkeypatch)
    ax_ret, ax_vio, ax_rate, ax_margin = figure.axes
    mean = ax_ret.get_lines()[0]  # then the error bar's caps
    assert mean.get_marker() == "o"
    np.testing.assert_allclose(mean.get_xydata(), [[-1.0, 0.2]])
    np.testing.assert_allclose(ax_ret.collections[0].get_segments()[0], [[-1, 0.1], [-1, 0.3]])
    assert [patch.get_height() for patch in ax_vio.patches] == [1.0]
    for ax in (ax_ret, ax_vio, ax_rate, ax_margin):
        low, high = ax.get_xlim()
        ticks = [tick for tick in ax.get_xticks() if low <= tick <= high]
        assert ticks == [-1.0]


def test_a_run_without_violations_shows_counts_from_zero(tmp_path, monkeypatch):
    figure = drawn_figure(
        [make_run(tmp_path / "safe", [0.1, 0.2], [0, 0])], tmp_path / "s.png", monkeypatch
    )
    low, high = figure.axes[1].get_ylim()
    assert low == 0 and high >= 1


def test_the_margin_panel_draws_each_experiments_closest_approach(tmp_path, monkeypatch):
    a = make_run(tmp_path / "a", [0.0, 1.0, 2.0], [0, 0, 1])
    b = make_run(tmp_path / "b", [0.0, 1.0], [0, 0], seed=1)
    for run, margins in ((a, [0.3, 0.1, -0.02]), (b, [0.2, 0.25])):
        rows = run.read_metrics()
        for row, margin in zip(rows, margins, strict=True):
            row["min_margin"] = margin
        run.metrics_path.unlink()
        for row in rows:
            run.append_metrics(row)
    figure = drawn_figure([a, b], tmp_path / "m.png", monkeypatch)
    lines = {line.get_label(): line for line in figure.axes[3].get_lines()}
    np.testing.assert_allclose(lines["cartpole-rejection"].get_ydata(), [0.2, 0.1, -0.02])
    np.testing.assert_allclose(lines["constraint"].get_ydata(), [0.0, 0.0])


def test_every_experiment_of_an_ablation_gets_its_own_colour(tmp_path, monkeypatch):
    runs = [
        make_run(tmp_path / f"v{i}", [0.0, float(i)], [0, 0], name=f"v{i:02d}-rejection")
        for i in range(13)
    ]
    figure = drawn_figure(runs, tmp_path / "many.png", monkeypatch)
    lines = figure.axes[0].get_lines()
    assert len(lines) == 13
    assert len({line.get_color() for line in lines}) == 13
    assert len(set(plots.experiment_colors(25))) == 25


def scored_run(path, episodes, **config):
    """A run folder whose learned episodes ``0, ..`` have these ``(task_return, success,
    success_rate, violation)``, after one random episode."""
    run = RunDir.create(path, TrainConfig(**config).resolve())
    for episode, values in enumerate([(0.0, 0, math.nan, 1), *episodes], start=-1):
        row = {key: math.nan for key in METRIC_COLUMNS}
        task_return, success, success_rate, violation = values
        row.update(episode=episode, phase="random" if episode < 0 else "policy")
        row.update(env_steps=1, total_env_steps=1, task_return=task_return, success=success)
        row.update(success_rate=success_rate, violation=violation, **{"return": task_return})
        run.append_metrics(row)
    return run


def test_run_scores_summarise_the_learned_episodes(tmp_path):
    run = scored_run(tmp_path / "r", [(1.0, 0, 0.0, 1), (5.0, 1, 0.6, 0), (4.0, 1, 0.9, 1)])
    assert run_scores(run) == {
        "episodes": 3,
        "task_return": 4.0,
        "success_rate": 0.9,
        "first_success": 1,
        "violating": 2,  # the random episode's violation does not count
    }
    never = scored_run(tmp_path / "n", [(1.0, 0, 0.0, 0)], seed=1)
    assert run_scores(never)["first_success"] is None
    random_only = scored_run(tmp_path / "x", [], seed=2)
    with pytest.raises(ValueError, match=r"x has no learned episode to summarise yet"):
        run_scores(random_only)


def test_the_summary_draws_a_row_per_experiment_and_a_dot_per_run(tmp_path, monkeypatch):
    runs = [
        scored_run(tmp_path / "a0", [(1.0, 0, 0.0, 1), (3.0, 1, 0.5, 0)], name="a"),
        scored_run(tmp_path / "a1", [(2.0, 0, 0.1, 1), (5.0, 0, 0.3, 1)], name="a", seed=1),
        scored_run(tmp_path / "b0", [(7.0, 1, 1.0, 0), (6.0, 1, 1.0, 0)], name="b"),
    ]
    figures = []
    monkeypatch.setattr(plots.plt, "close", figures.append)
    assert plot_summary(runs, tmp_path / "summary.png").read_bytes()[:4] == b"\x89PNG"
    (figure,) = figures
    ret, first, rate, violating = figure.axes
    dots = [[c.get_offsets()[:, 0].tolist() for c in ax.collections] for ax in figure.axes]
    rows = [sorted({round(y) for y in c.get_offsets()[:, 1]}) for c in ret.collections]
    assert rows == [[0], [1]]  # experiment "a" on row 0, "b" on row 1
    assert dots[0] == [[3.0, 5.0], [6.0]]
    assert dots[1] == [[1.0, 2.0], [0.0]]  # a1 never succeeded: drawn at "none", episode 2
    assert first.get_xticklabels()[-1].get_text() == "none"
    assert dots[2] == [[0.5, 0.3], [1.0]] and dots[3] == [[1.0, 2.0], [0.0]]
    means = [line.get_xdata()[0] for line in ret.get_lines()]
    assert means == [4.0, 6.0]
    assert [t.get_text() for t in violating.texts] == ["3", "0"]
    assert [t.get_text() for t in ret.get_yticklabels()] == ["a (2)", "b (1)"]
