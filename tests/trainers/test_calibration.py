"""Coverage of the certified bound and its reliability plot, from run folders."""

from __future__ import annotations

import dataclasses
import math

import pytest

from torchrl_safetraj.cli import main
from torchrl_safetraj.trainers import calibration, plots
from torchrl_safetraj.trainers.calibration import calibration_points, coverage
from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.metrics import METRIC_COLUMNS
from torchrl_safetraj.trainers.run_dir import RunDir


def make_run(path, pairs, **config):
    """A run folder: a random episode, then one policy episode per ``(bound, rate)``."""
    run = RunDir.create(path, TrainConfig(eval_episodes=100, **config).resolve())
    for episode, (bound, rate) in enumerate([(math.nan, math.nan), *pairs], start=-1):
        row = {key: math.nan for key in METRIC_COLUMNS}
        row.update(episode=episode, phase="policy", env_steps=1, total_env_steps=1)
        row.update({"return": 0.0, "violation": 0, "success_rate": 0.0})
        row.update(violation_bound=bound, violation_rate=rate)
        run.append_metrics(row)
    return run


def test_coverage_counts_the_policies_whose_rate_is_at_most_their_bound(tmp_path):
    runs = [
        make_run(tmp_path / "a", [(0.5, 0.2), (0.1, 0.3), (0.003, 0.0)]),
        make_run(tmp_path / "b", [(0.2, 0.2)], seed=1, safety="none"),
    ]
    points = calibration_points(runs)
    assert [(p.experiment, p.seed, p.episode) for p in points] == [
        ("cartpole-rejection", 0, 0),
        ("cartpole-rejection", 0, 1),
        ("cartpole-rejection", 0, 2),
        ("cartpole-none", 1, 0),
    ]
    assert [p.covered for p in points] == [True, False, True, True]  # equal counts as covered
    # 30 of 100 at a bound of 0.1 is a tail of 2e-7; 13 of 100 would be 0.2, not significant
    assert [p.significant_miss for p in points] == [False, True, False, False]
    assert not dataclasses.replace(points[1], rate=0.13).significant_miss
    assert coverage(points) == 0.75 and points[0].rollouts == 100
    table = calibration.calibration_summary(points)
    assert "cartpole-rejection | 3 | 0.667 | 1 | 0.201 | 0.167 | 0/1: 0.30 > 0.100" in table
    assert "cartpole-none | 1 | 1.000 |" in table and "all | 4 | 0.750 |" in table


def test_runs_without_a_gate_are_refused_by_name(tmp_path):
    run = make_run(tmp_path / "plain", [(math.nan, 0.1)])
    with pytest.raises(ValueError, match=r"no certified policy in .*plain: run with --max-vio"):
        calibration_points([run])


def test_plot_calibration_cli_prints_the_coverage_and_writes_the_png(tmp_path, capsys):
    sweep = tmp_path / "sweep"
    make_run(sweep / "r0", [(0.5, 0.2), (0.1, 0.3)])
    make_run(sweep / "r1", [(0.9, 0.1)], seed=1)
    assert main(["plot", str(sweep), "--calibration"]) == 0
    out = capsys.readouterr().out
    assert "all | 3 | 0.667 |" in out
    assert (sweep / "calibration.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_run_plot_draws_the_bound_beside_the_real_rate(tmp_path, monkeypatch):
    figures = []
    monkeypatch.setattr(plots.plt, "close", figures.append)  # keep the figure to inspect it
    run = make_run(tmp_path / "a", [(0.5, 0.2), (0.1, 0.3)])
    plots.plot_runs([run], tmp_path / "panels.png")
    rate_axis = figures[0].axes[2]
    (bound,) = [line for line in rate_axis.lines if "violation bound" in line.get_label()]
    assert list(bound.get_ydata()) == pytest.approx([math.nan, 0.5, 0.1], nan_ok=True)
