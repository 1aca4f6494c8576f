"""Logger choice (W&B, TensorBoard, CSV), the CSV fallback and what one metrics row logs."""

from __future__ import annotations

import math

import imageio.v2 as imageio
import numpy as np
import pytest
from torchrl.record.loggers import CSVLogger, TensorboardLogger

import torchrl_safetraj.trainers.logging as run_logging
from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.metrics import METRIC_COLUMNS
from torchrl_safetraj.trainers.run_dir import RunDir


@pytest.fixture
def run(tmp_path) -> RunDir:
    return RunDir.create(tmp_path / "run", TrainConfig(wandb="disabled").resolve())


def test_disabled_wandb_gives_the_csv_logger(run):
    logger = run_logging.make_logger(run.read_config(), run)
    assert isinstance(logger, CSVLogger)


def test_wandb_that_cannot_start_falls_back_to_csv(run, monkeypatch):
    def broken(*args, **kwargs):  # TEST MOCK: a W&B that fails to initialise
        raise RuntimeError("no network")

    monkeypatch.setattr(run_logging, "WandbLogger", broken)
    config = TrainConfig(wandb="online").resolve()
    with pytest.warns(RuntimeWarning, match=r"W&B could not start \(RuntimeError: no network\)"):
        logger = run_logging.make_logger(config, run)
    assert isinstance(logger, CSVLogger)


def test_log_episode_writes_numeric_columns_and_skips_nan(run):
    logger = run_logging.make_logger(run.read_config(), run)
    row = {key: math.nan for key in METRIC_COLUMNS}
    row.update(episode=-1, phase="random", env_steps=13, total_env_steps=13)
    row.update({"return": -0.5, "violation": 1.0, "success": 0.0, "wall_time_s": 0.1})
    row.update({"holds_at_end": 0.0, "success_rate": 0.25, "eval_task_return": 4.5})
    run_logging.log_episode(logger, row, step=0)
    scalars = run.path / "logs" / "cartpole-rejection-seed0" / "scalars"
    logged = {p.stem for p in scalars.iterdir()}
    assert {"return", "violation", "success", "env_steps", "episode"} <= logged
    assert {"holds_at_end", "success_rate", "eval_task_return"} <= logged
    assert "violation_rate" not in logged  # NaN
    assert (scalars / "success_rate.csv").read_text().strip() == "0,0.25"
    assert "expected_return" not in logged and "phase" not in logged  # NaN and text skipped
    assert (scalars / "return.csv").read_text().strip() == "0,-0.5"
    assert (scalars / "episode.csv").read_text().strip() == "0,-1.0"


def test_logger_csv_is_chosen_even_with_wandb_on(run):
    config = TrainConfig(logger="csv", wandb="online").resolve()
    assert isinstance(run_logging.make_logger(config, run), CSVLogger)


def test_logger_tensorboard_writes_event_files_with_scalars_and_media(run):
    config = TrainConfig(logger="tensorboard").resolve()
    logger = run_logging.make_logger(config, run)
    assert isinstance(logger, TensorboardLogger)
    row = {key: math.nan for key in METRIC_COLUMNS}
    row.update(episode=0, phase="policy", env_steps=13, total_env_steps=63)
    row.update({"return": 2.5, "violation": 0.0, "success": 1.0, "wall_time_s": 1.0})
    run_logging.log_episode(logger, row, step=2)
    plot = run.path / "plot.png"
    imageio.imwrite(plot, np.full((8, 12, 4), 200, dtype=np.uint8))  # an RGBA PNG
    frames = np.zeros((3, 8, 12, 3), dtype=np.uint8)
    run_logging.log_media(logger, frames=frames, plot_path=plot, fps=12.5, step=2)
    logger.experiment.flush()
    events = list((run.path / "tensorboard" / config.run_name).glob("events.out.tfevents.*"))
    assert len(events) == 1
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logged = EventAccumulator(str(events[0])).Reload()
    assert [(e.step, e.value) for e in logged.Scalars("return")] == [(2, 2.5)]
    assert "expected_return" not in logged.Tags()["scalars"]  # NaN: skipped
    assert logged.Images("plots")[0].width == 12 and logged.Images("plots")[0].height == 8
