"""The paper's two panels: episode alignment across runs and the PNG."""

from __future__ import annotations

import math

import numpy as np
import pytest

from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.hooks import METRIC_COLUMNS
from torchrl_safetraj.trainers.plots import episode_table, plot_runs
from torchrl_safetraj.trainers.run_dir import RunDir


def make_run(path, returns, violations, **config):
    run = RunDir.create(path, TrainConfig(**config).resolve())
    for episode, (ret, vio) in enumerate(zip(returns, violations, strict=True), start=-1):
        row = {key: math.nan for key in METRIC_COLUMNS}
        row.update(episode=episode, phase="policy", env_steps=1, total_env_steps=1)
        row.update({"return": ret, "violation": vio})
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


def test_plot_runs_refuses_runs_without_episodes(tmp_path):
    empty = RunDir.create(tmp_path / "e", TrainConfig().resolve())
    with pytest.raises(ValueError, match="no finished episode to plot"):
        plot_runs([empty], tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()
