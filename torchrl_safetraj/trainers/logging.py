"""Logging through TorchRL's loggers: W&B (offline by default), TensorBoard or CSV.

``--logger wandb`` (the default): one W&B run per seed (named like the run folder, resumed by
id), grouped by experiment (``<task>-<safety>`` unless ``--name`` is given). ``--wandb
offline`` needs no account and no network: ``wandb sync <run folder>/wandb/offline-run-*``
uploads later. ``--wandb disabled``, or a W&B that cannot start, logs to TorchRL's
``CSVLogger`` under ``<run folder>/logs`` instead. ``--logger tensorboard`` writes TorchRL's
``TensorboardLogger`` events under ``<run folder>/tensorboard`` (``tensorboard --logdir``
reads them); ``--logger csv`` is the ``CSVLogger``.
"""

from __future__ import annotations

import math
import os
import warnings

import imageio.v2 as imageio
import numpy as np
import torch
from torchrl.record.loggers import CSVLogger, Logger, TensorboardLogger, WandbLogger

from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.metrics import METRIC_COLUMNS
from torchrl_safetraj.trainers.run_dir import RunDir

PROJECT = "torchrl-safetraj"
_NOT_SCALARS = {"episode", "phase", "deployed"}


def make_logger(config: TrainConfig, run: RunDir) -> Logger:
    """The run's TorchRL logger: ``WandbLogger``, ``TensorboardLogger`` or ``CSVLogger``
    (``config.logger`` and ``config.wandb``, see the module header)."""
    if config.logger == "tensorboard":
        return TensorboardLogger(exp_name=config.run_name, log_dir=str(run.path / "tensorboard"))
    if config.logger == "wandb" and config.wandb != "disabled":
        os.environ.setdefault("WANDB_SILENT", "true")
        try:
            return WandbLogger(
                exp_name=config.run_name,
                offline=config.wandb == "offline",
                save_dir=str(run.path),
                id=run.info()["wandb_id"],
                project=PROJECT,
                group=config.experiment,
                config=config.to_dict(),
                log_env_packages=False,
            )
        except Exception as err:  # no wandb, no network, no account: fall back
            warnings.warn(
                f"W&B could not start ({type(err).__name__}: {err}); logging to CSV in "
                f"{run.path / 'logs'} instead.",
                RuntimeWarning,
                stacklevel=2,
            )
    return CSVLogger(exp_name=config.run_name, log_dir=str(run.path / "logs"))


def log_episode(logger: Logger, row: dict, *, step: int) -> None:
    """Logs one metrics row (all numeric columns, NaN ones skipped) at ``step``."""
    metrics = {
        key: float(row[key])
        for key in METRIC_COLUMNS
        if key not in _NOT_SCALARS and not math.isnan(float(row[key]))
    }
    metrics["episode"] = float(row["episode"])
    logger.log_metrics(metrics, step=step)


def log_media(logger: Logger, *, frames: np.ndarray | None, plot_path, fps: float, step: int):
    """Logs the evaluation video and the plots to W&B or TensorBoard (with the CSV logger
    they stay files in the run folder).

    Args:
        logger: the run's logger.
        frames: ``(T, H, W, 3)`` uint8 evaluation frames, or ``None``.
        plot_path: the PNG of the run's panels, or ``None``.
        fps: frames per second of the video.
        step: the step to log at.
    """
    if not isinstance(logger, (WandbLogger, TensorboardLogger)):
        return
    if frames is not None:
        video = torch.from_numpy(frames).permute(0, 3, 1, 2).unsqueeze(0)  # (1, T, C, H, W)
        try:
            logger.log_video("eval/video", video, step=step, fps=max(1, round(fps)))
        except ImportError:  # moviepy missing: the GIF in the run folder remains
            pass
    if plot_path is None:
        return
    if isinstance(logger, TensorboardLogger):
        image = imageio.imread(plot_path)[..., :3]  # (H, W, 3): RGBA PNG without alpha
        logger.experiment.add_image("plots", image, global_step=step, dataformats="HWC")
        return
    import wandb

    logger.experiment.log({"plots": wandb.Image(str(plot_path))})


__all__ = ["PROJECT", "log_episode", "log_media", "make_logger"]
