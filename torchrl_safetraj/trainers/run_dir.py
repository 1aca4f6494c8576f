"""The run folder: config, metrics, checkpoints, plots and the evaluation video.

=======================  ================================================================
file                     what it holds
=======================  ================================================================
``config.yaml``          the resolved :class:`~torchrl_safetraj.trainers.config.TrainConfig`
``run.json``             the run's identity (W&B run id)
``metrics.csv``          one row per real episode (:data:`~.metrics.METRIC_COLUMNS`)
``checkpoint/``          the newest TorchRL ``Checkpoint``: policy, loss, GP, optimiser,
                         replay buffer, collector, counters and RNG states, with
                         ``files.json`` (size and SHA-256 of every file)
``checkpoint.prev/``     the checkpoint before it, used when the newest is damaged
``.lock``                the PID of the process writing the folder (an ``flock``)
``plots.png``            the paper's two panels and the evaluation rates for this run
``eval_latest.gif``      the latest evaluation episode
``wandb/``, ``logs/``,   the W&B (offline) run, the CSV logger's or TensorBoard's files
``tensorboard/``
=======================  ================================================================

Nothing is created until everything is validated: :meth:`RunDir.check_new` raises a
``ValueError`` before a single file is written. Only one process writes a folder at a time
(:meth:`RunDir.lock`). Every file write is atomic: ``config.yaml``, ``run.json`` and
``metrics.csv`` are written to a temporary file that replaces the old one
(``os.replace``), and a checkpoint is written next to the folder, verified by its file
list, and only then rotated in (:meth:`RunDir.save_checkpoint`). A kill at any moment
leaves the previous files whole.
"""

from __future__ import annotations

import csv
import fcntl
import hashlib
import io
import json
import math
import os
import shutil
import tempfile
import uuid
import warnings
from pathlib import Path
from typing import Any

import yaml
from torchrl.checkpoint import Checkpoint

from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.metrics import METRIC_COLUMNS

_TEXT_COLUMNS = {"phase", "deployed"}
_INT_COLUMNS = {"episode", "env_steps", "interventions", "total_env_steps", "num_data"}
_FILES = "files.json"  # inside a checkpoint: {relative path: [size, sha256]}


#: the value of each option added since the first config.yaml was written, as runs ran before
#: it existed: a folder written without the key reads (and resumes) with that value.
_BEFORE_THE_OPTION = {"gp_inducing": "learned", "gp_refine_iter": 10}


class RunError(RuntimeError):
    """A run stopped on a condition the user can act on (a full disk, a broken episode).

    The message says what happened, what was kept and how to go on; the ``safetraj`` CLI
    prints it as one line.
    """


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
        >>> run.unlock()
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._lock_file: io.TextIOWrapper | None = None

    config_path = property(lambda self: self.path / "config.yaml")
    info_path = property(lambda self: self.path / "run.json")
    metrics_path = property(lambda self: self.path / "metrics.csv")
    checkpoint_path = property(lambda self: self.path / "checkpoint")
    previous_checkpoint_path = property(lambda self: self.path / "checkpoint.prev")
    lock_path = property(lambda self: self.path / ".lock")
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
            if any(p.name != ".lock" for p in path.iterdir()):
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
        """Creates the folder, takes its lock and writes ``config.yaml`` and ``run.json``.

        Raises:
            ValueError: from :meth:`check_new` (nothing created), or if another process
                takes the new folder first.
        """
        cls.check_new(path)
        run = cls(path)
        run.path.mkdir(parents=True, exist_ok=True)
        run.lock()
        try:
            cls.check_new(path)  # a second creator may have written it before our lock
        except ValueError:
            run.unlock()
            raise
        run.write_config(config)
        _write_atomic(run.info_path, json.dumps({"wandb_id": uuid.uuid4().hex[:12]}))
        return run

    @classmethod
    def open(cls, path: str | os.PathLike, *, need_checkpoint: bool = True) -> RunDir:
        """Opens an existing run folder (reading only; :meth:`lock` it to write).

        Raises:
            ValueError: if the folder, its config or (with ``need_checkpoint``) its
                checkpoint is missing.
        """
        run = cls(path)
        if not run.path.is_dir():
            raise ValueError(f"run folder {run.path} does not exist.")
        if not run.config_path.is_file():
            raise ValueError(f"{run.path} is not a safetraj run folder (no config.yaml).")
        if need_checkpoint and not run.has_checkpoint():
            raise ValueError(
                f"run folder {run.path} has no checkpoint yet (it stopped before its first "
                "episode ended); start it again with safetraj train."
            )
        return run

    # -- the writer's lock -----------------------------------------------------------------
    def lock(self) -> None:
        """Takes the folder's exclusive writer lock, held until :meth:`unlock`, until this
        object is garbage-collected, or until the process exits.

        An ``flock`` on ``.lock``, which holds the writer's PID: the kernel drops it when
        its process dies, so the lock of a killed run is taken over. Taking a lock this
        object already holds does nothing.

        Raises:
            ValueError: if another process holds it (naming its PID).
        """
        if self._lock_file is not None:
            return
        handle = open(self.lock_path, "a+")  # noqa: SIM115  (held open while locked)
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            owner = handle.read().strip() or "unknown"
            handle.close()
            raise ValueError(
                f"run folder {self.path} is being written by another process (PID {owner}); "
                "wait for it to end or stop it, then try again."
            ) from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        self._lock_file = handle

    def unlock(self) -> None:
        """Releases the lock taken by :meth:`lock` (the ``.lock`` file stays)."""
        if self._lock_file is not None:
            self._lock_file.close()
            self._lock_file = None

    # -- config and metrics -------------------------------------------------------------
    def read_config(self) -> TrainConfig:
        """The run's resolved config."""
        try:
            with open(self.config_path) as f:
                data = yaml.safe_load(f)
        except (OSError, yaml.YAMLError) as err:
            raise ValueError(f"cannot read {self.config_path}: {err}") from None
        if isinstance(data, dict):
            if data.get("num_inducing", 0) is None:
                data["num_inducing"] = 0  # written before it was a recipe option: null was exact
            for name, value in _BEFORE_THE_OPTION.items():
                data.setdefault(name, value)  # written before the option: what ran then
        return TrainConfig.from_dict(data, source=str(self.config_path)).resolve()

    def write_config(self, config: TrainConfig) -> None:
        """Replaces ``config.yaml`` (atomically)."""
        _write_atomic(self.config_path, yaml.safe_dump(config.to_dict(), sort_keys=False))

    def info(self) -> dict:
        with open(self.info_path) as f:
            return json.load(f)

    def append_metrics(self, row: dict) -> None:
        """Adds one episode's row to ``metrics.csv`` (the whole file is replaced atomically)."""
        self._write_metrics([*self.read_metrics(), row])

    def check_metrics_columns(self) -> None:
        """Raises a ``ValueError`` unless ``metrics.csv`` (if any) has this version's columns,
        so a run is never continued into a file it would have to rewrite with gaps.

        Examples:
            >>> import tempfile
            >>> run = RunDir(tempfile.mkdtemp())
            >>> _ = run.metrics_path.write_text("episode,phase,return\\n")
            >>> run.check_metrics_columns()
            Traceback (most recent call last):
            ...
            ValueError: ... lacks the columns ...; it was written by another version ...
        """
        if not self.metrics_path.exists():
            return
        with open(self.metrics_path, newline="") as f:
            header = set(next(csv.reader(f), []))
        missing = [key for key in METRIC_COLUMNS if key not in header]
        if missing:
            raise ValueError(
                f"{self.metrics_path} lacks the columns {missing}; it was written by another "
                "version of torchrl_safetraj and cannot be continued: start a new run (its "
                "config.yaml is a --config file)."
            )

    def read_metrics(self) -> list[dict]:
        """The rows of ``metrics.csv``, numbers parsed (``nan`` where not applicable)."""
        if not self.metrics_path.exists():
            return []
        with open(self.metrics_path, newline="") as f:
            return [_parse(row) for row in csv.DictReader(f)]

    def truncate_metrics(self, num_rows: int) -> None:
        """Keeps the first ``num_rows`` rows (drops rows written after the checkpoint)."""
        rows = self.read_metrics()
        if len(rows) > num_rows:
            self._write_metrics(rows[:num_rows])

    def _write_metrics(self, rows: list[dict]) -> None:
        text = io.StringIO(newline="")
        writer = csv.DictWriter(text, fieldnames=METRIC_COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({key: _format(row[key]) for key in METRIC_COLUMNS})
        _write_atomic(self.metrics_path, text.getvalue())

    def save_report(self, name: str, report: dict[str, Any]) -> Path:
        """Writes ``report`` (JSON values) as ``<name>.json`` in the folder, atomically."""
        path = self.path / f"{name}.json"
        _write_atomic(path, json.dumps(report, indent=1))
        return path

    # -- checkpoints ------------------------------------------------------------------------
    def has_checkpoint(self) -> bool:
        return self.checkpoint_path.exists() or self.previous_checkpoint_path.exists()

    def save_checkpoint(self, checkpoint: Checkpoint, *, metadata: dict[str, Any]) -> Path:
        """Writes ``checkpoint`` as the newest checkpoint; the newest so far becomes
        ``checkpoint.prev/``.

        The checkpoint is written to a hidden folder beside the others with its
        ``files.json``, and only then renamed into place, so whenever the process is killed
        ``checkpoint/`` or ``checkpoint.prev/`` is complete; what a killed save left behind
        is removed by the next one (the lock makes it ours). (Its about 90 files are not
        ``fsync``-ed one by one: on this project's machines that doubled the cost of a
        checkpoint; after a power cut the file list tells a damaged newest one.)

        Args:
            checkpoint: the components to save (``Trainer`` components).
            metadata: JSON values stored in its manifest (:meth:`checkpoint_metadata`).

        Returns:
            ``checkpoint/``.

        Raises:
            RunError: if the write fails (a full disk, say); the earlier checkpoints are
                left as they were and nothing of the new one remains.
        """
        for leftover in self.path.glob(".*checkpoint-*"):  # of a save that was killed
            shutil.rmtree(leftover, ignore_errors=True)
        stage = self.path / f".checkpoint-new-{uuid.uuid4().hex[:8]}"
        tomb = self.path / f".checkpoint-old-{uuid.uuid4().hex[:8]}"
        try:
            checkpoint.save(stage, metadata=metadata)
            _write_atomic(stage / _FILES, json.dumps(_file_digests(stage)))
            if self.previous_checkpoint_path.exists():
                os.replace(self.previous_checkpoint_path, tomb)
            if self.checkpoint_path.exists():
                os.replace(self.checkpoint_path, self.previous_checkpoint_path)
            os.replace(stage, self.checkpoint_path)
        except BaseException as err:
            shutil.rmtree(stage, ignore_errors=True)
            if not isinstance(err, OSError):
                raise
            kept = "no earlier checkpoint exists"
            if self.has_checkpoint():
                kept = f"the last checkpoint, {self.latest_checkpoint()}, is intact"
            reason = err.strerror or str(err)
            raise RunError(
                f"cannot write the checkpoint of {self.path} ({reason}); {kept}. Free "
                f"some space and continue with: safetraj train --resume {self.path}"
            ) from err
        finally:
            shutil.rmtree(tomb, ignore_errors=True)
        return self.checkpoint_path

    def latest_checkpoint(self) -> Path:
        """The newest checkpoint whose files are whole (``checkpoint/``, else
        ``checkpoint.prev/``).

        A damaged newest checkpoint (a file truncated, missing or changed) is reported with
        a ``RuntimeWarning`` and the previous one is returned.

        Raises:
            ValueError: if neither is usable (naming what is wrong with each).
        """
        problems = []
        for path in (self.checkpoint_path, self.previous_checkpoint_path):
            problem = _checkpoint_problem(path)
            if problem is None:
                if problems:
                    warnings.warn(  # stacklevel 1: one warning however often it is asked
                        f"checkpoint {problems[0]}; resuming from the previous one, {path}.",
                        RuntimeWarning,
                        stacklevel=1,
                    )
                return path
            problems.append(f"{path} {problem}")
        if not self.has_checkpoint():
            raise ValueError(f"run folder {self.path} has no checkpoint yet.")
        raise ValueError(f"run folder {self.path} has no usable checkpoint: {'; '.join(problems)}.")

    def episodes_done(self) -> int:
        """Real episodes (random ones included) in the newest whole checkpoint."""
        state = Checkpoint.read_component(self.latest_checkpoint(), "trainer_module.run_state")
        return int(state["episodes_done"])

    def checkpoint_metadata(self, path: str | os.PathLike | None = None) -> dict[str, Any]:
        """The metadata saved with a checkpoint (default: :meth:`latest_checkpoint`)."""
        path = self.latest_checkpoint() if path is None else path
        return dict(Checkpoint.manifest(path).get("metadata", {}))


def _write_atomic(path: Path, text: str) -> None:
    """Writes ``text`` to ``path`` through a synced temporary file and ``os.replace``."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _file_digests(root: Path) -> dict[str, list]:
    digests = {}
    for file in sorted(root.rglob("*")):
        if file.is_file() and file.name != _FILES:
            digest = hashlib.sha256(file.read_bytes()).hexdigest()
            digests[file.relative_to(root).as_posix()] = [file.stat().st_size, digest]
    return digests


def _checkpoint_problem(path: Path) -> str | None:
    """What is wrong with the checkpoint at ``path``, or ``None`` if it is whole."""
    if not path.exists():
        return "is missing"
    try:
        Checkpoint.manifest(path)
        if not (path / _FILES).exists():
            return f"has no {_FILES} (written by another version of torchrl_safetraj, or damaged)"
        with open(path / _FILES) as f:
            expected = json.load(f)
    except (OSError, ValueError, RuntimeError) as err:
        return f"cannot be read ({err})"
    actual = _file_digests(path)
    for name, (size, digest) in expected.items():
        if name not in actual:
            return f"is damaged: {name} is missing"
        if actual[name][0] != size:
            return f"is damaged: {name} has {actual[name][0]} bytes, expected {size}"
        if actual[name][1] != digest:
            return f"is damaged: {name} does not match its checksum"
    return None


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


__all__ = ["RunDir", "RunError"]
