"""The run folder: config, metrics, checkpoint, plots and the evaluation video.

=====================  ==================================================================
file                   what it holds
=====================  ==================================================================
``config.yaml``        the resolved :class:`~torchrl_safetraj.trainers.config.TrainConfig`
``run.json``           the run's identity (W&B run id)
``metrics.csv``        one row per real episode (:data:`~.hooks.METRIC_COLUMNS`)
``checkpoint/``        TorchRL ``Checkpoint`` after every episode: policy, loss, GP,
                       optimiser, replay buffer, collector, counters and RNG states
``plots.png``          the paper's two panels and the evaluation rates for this run
``eval_latest.gif``    the latest evaluation episode
``wandb/``, ``logs/``  the W&B (offline) run, or the CSV logger's files
=====================  ==================================================================

Nothing is created until everything is validated: :meth:`RunDir.check_new` raises a
``ValueError`` before a single file is written.
"""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
import uuid
from pathlib import Path

import yaml

from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.hooks import METRIC_COLUMNS

_TEXT_COLUMNS = {"phase"}
_INT_COLUMNS = {"episode", "env_steps", "total_env_steps", "num_data"}


class RunDir:
    """A run folder (see the module header).

    Examples:
        >>> import tempfile
        >>> root = tempfile.mkdtemp()
        >>> run = RunDir.create(f"{root}/demo", TrainConfig().resolve())
        >>> run.read_config().task, run.read_metrics()
        ('cartpole', [])
        >>> RunDir.check_new(f"{root}/demo")
        Traceback (most recent call last):
        ...
        ValueError: run folder .../demo already exists; continue it with --resume ... or choose another --output-dir or --name.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    config_path = property(lambda self: self.path / "config.yaml")
    info_path = property(lambda self: self.path / "run.json")
    metrics_path = property(lambda self: self.path / "metrics.csv")
    checkpoint_path = property(lambda self: self.path / "checkpoint")
    plot_path = property(lambda self: self.path / "plots.png")
    video_path = property(lambda self: self.path / "eval_latest.gif")

    # -- creation and opening ----------------------------------------------------------
    @staticmethod
    def check_new(path: str | os.PathLike) -> None:
        """Raises ``ValueError`` unless a fresh run folder can be created at ``path``.

        Creates nothing (a probe folder in the nearest existing parent is removed at once).
        """
        path = Path(path)
        if path.exists():
            if not path.is_dir():
                raise ValueError(f"output path {path} exists and is not a directory.")
            if any(path.iterdir()):
                raise ValueError(
                    f"run folder {path} already exists; continue it with --resume {path} or "
                    "choose another --output-dir or --name."
                )
        parent = path
        while not parent.exists():
            parent = parent.parent
        if not parent.is_dir():
            raise ValueError(f"cannot create the run folder {path}: {parent} is not a directory.")
        try:
            os.rmdir(tempfile.mkdtemp(prefix=".safetraj-probe-", dir=parent))
        except OSError as err:
            raise ValueError(
                f"output directory {path} is not writable ({err.strerror} in {parent}); "
                "choose another --output-dir."
            ) from None

    @classmethod
    def create(cls, path: str | os.PathLike, config: TrainConfig) -> RunDir:
        """Creates the folder with ``config.yaml`` and ``run.json`` (after :meth:`check_new`)."""
        cls.check_new(path)
        run = cls(path)
        run.path.mkdir(parents=True, exist_ok=True)
        with open(run.config_path, "w") as f:
            yaml.safe_dump(config.to_dict(), f, sort_keys=False)
        with open(run.info_path, "w") as f:
            json.dump({"wandb_id": uuid.uuid4().hex[:12]}, f)
        return run

    @classmethod
    def open(cls, path: str | os.PathLike, *, need_checkpoint: bool = True) -> RunDir:
        """Opens an existing run folder.

        Raises:
            ValueError: if the folder, its config or (with ``need_checkpoint``) its
                checkpoint is missing.
        """
        run = cls(path)
        if not run.path.is_dir():
            raise ValueError(f"run folder {run.path} does not exist.")
        if not run.config_path.is_file():
            raise ValueError(f"{run.path} is not a safetraj run folder (no config.yaml).")
        if need_checkpoint and not run.checkpoint_path.exists():
            raise ValueError(
                f"run folder {run.path} has no checkpoint yet (it stopped before its first "
                "episode ended); start it again with safetraj train."
            )
        return run

    # -- contents -------------------------------------------------------------------------
    def read_config(self) -> TrainConfig:
        """The run's resolved config."""
        try:
            with open(self.config_path) as f:
                data = yaml.safe_load(f)
        except (OSError, yaml.YAMLError) as err:
            raise ValueError(f"cannot read {self.config_path}: {err}") from None
        return TrainConfig.from_dict(data, source=str(self.config_path)).resolve()

    def info(self) -> dict:
        with open(self.info_path) as f:
            return json.load(f)

    def append_metrics(self, row: dict) -> None:
        """Appends one episode's row to ``metrics.csv`` (writing the header first)."""
        new = not self.metrics_path.exists()
        with open(self.metrics_path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=METRIC_COLUMNS)
            if new:
                writer.writeheader()
            writer.writerow({key: _format(row[key]) for key in METRIC_COLUMNS})

    def read_metrics(self) -> list[dict]:
        """The rows of ``metrics.csv``, numbers parsed (``nan`` where not applicable)."""
        if not self.metrics_path.exists():
            return []
        with open(self.metrics_path, newline="") as f:
            return [_parse(row) for row in csv.DictReader(f)]

    def truncate_metrics(self, num_rows: int) -> None:
        """Keeps the first ``num_rows`` rows (drops rows written after the checkpoint)."""
        rows = self.read_metrics()
        if len(rows) <= num_rows:
            return
        self.metrics_path.unlink()
        for row in rows[:num_rows]:
            self.append_metrics(row)


def _format(value) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)
    return str(value)


def _parse(row: dict) -> dict:
    out = {}
    for key, value in row.items():
        if key in _TEXT_COLUMNS:
            out[key] = value
        elif key in _INT_COLUMNS and value not in ("", "nan"):
            out[key] = int(float(value))
        else:
            out[key] = float(value)
    return out


__all__ = ["RunDir"]
