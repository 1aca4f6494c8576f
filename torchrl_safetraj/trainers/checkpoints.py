"""A run's checkpoints: written at hook boundaries, read back to resume, inside an update too.

A checkpoint is written after every real episode and before the update that follows it (the
random episodes are never lost to a crash in the first update), every ``checkpoint_interval``
seconds inside an update (after a policy step), and after the update. Each is the Trainer's
own :class:`~torchrl.checkpoint.Checkpoint` (the one passed as ``Trainer(checkpoint=...)``, on
which the Trainer registers its components and modules), written by the run folder
(:meth:`~.run_dir.RunDir.save_checkpoint`: verified, the previous one kept) and loaded with
the public ``Trainer.load_from_file``. :class:`UpdateProgress` records what continuing a cut
off update needs. Where each write runs among the hooks: :data:`~.stages.RUN_HOOKS`.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from tensordict import TensorDict, TensorDictBase
from torchrl.checkpoint import Checkpoint, CheckpointError
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer, TensorDictRoundRobinWriter
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_safetraj.trainers.bookkeeping import RunState
from torchrl_safetraj.trainers.metrics import UpdateStats
from torchrl_safetraj.trainers.refit import ModelRefit
from torchrl_safetraj.trainers.run_dir import RunDir, RunError
from torchrl_safetraj.trainers.search_rules import UpdateGuard


class UpdateProgress(TrainerHookBase):
    """Where the policy update after the latest real episode stands (checkpointed).

    This records which of the checkpoints of :mod:`.checkpoints` one is, and what continuing
    an update needs: the steps done, their :class:`~.metrics.UpdateStats`, the seconds spent,
    the start states of the loss and the parameters :class:`~.search_rules.UpdateGuard` would
    undo a step to (:meth:`restore` puts them back).

    Args:
        state: the run's :class:`~.bookkeeping.RunState`.
        stats: the update's statistics.
        refit: the :class:`~.refit.ModelRefit` hook (start states, start time).
        guard: the :class:`~.search_rules.UpdateGuard` (its undo point).

    Examples:
        >>> state = RunState(random_episodes=1, episodes=2)
        >>> state.episodes_done = 1  # the random episode is in: the first update is due
        >>> update = UpdateProgress(state=state, stats=UpdateStats(), refit=None, guard=None)
        >>> update.pending
        True
        >>> update.start(); update.finish(); update.pending
        False
    """

    def __init__(
        self, *, state: RunState, stats: UpdateStats, refit: ModelRefit, guard: UpdateGuard
    ):
        self.state = state
        self.stats = stats
        self.refit = refit
        self.guard = guard
        self.running = False  # between the GP fit and the end of the policy steps
        self.finished_after = -1  # episodes done when the latest update ended
        self.resumed: dict[str, Any] | None = None  # an update cut off in a checkpoint

    @property
    def pending(self) -> bool:
        """Whether the update after the latest episode has not run (or not to its end)."""
        return self.state.updating and self.finished_after != self.state.episodes_done

    def start(self) -> None:
        self.running = True

    def finish(self, batch: TensorDictBase | None = None) -> None:
        """Marks the update done (``post_steps_log``; ``batch`` is not used)."""
        if self.running:
            self.running, self.finished_after = False, self.state.episodes_done

    def restore(self) -> None:
        """Puts the statistics, the guard's undo point and the refit's start states and
        start time back where the loaded checkpoint (:attr:`resumed`) left them."""
        resumed = self.resumed
        vars(self.stats).update(resumed["stats"])
        guard = self.guard
        guard.last_kept = resumed["last_kept"]
        guard.infeasible_in_a_row, guard.empty_in_a_row = resumed.get("in_a_row", (0, 0))
        batch_size = [self.refit.model_env.batch_size[0]]
        self.refit.start = TensorDict(resumed["start"], batch_size=batch_size)
        self.refit.started = time.perf_counter() - float(resumed["elapsed_s"])

    def state_dict(self) -> dict[str, Any]:
        running = self.running
        return {
            "finished_after": self.finished_after,
            "running": running,
            "stats": dict(vars(self.stats)) if running else {},
            "elapsed_s": time.perf_counter() - self.refit.started if running else 0.0,
            "start": self.refit.start.to_dict() if running else {},
            "last_kept": self.guard.last_kept if running else None,
            "in_a_row": (self.guard.infeasible_in_a_row, self.guard.empty_in_a_row)
            if running
            else (0, 0),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.finished_after = int(state_dict["finished_after"])
        self.running = False
        self.resumed = dict(state_dict) if state_dict["running"] else None

    def register(self, trainer: Trainer, name: str = "update_progress") -> None:
        trainer.register_module(name, self)


class RunCheckpoints:
    """Writes the checkpoints of a run into its folder, and loads one into the Trainer.

    Args:
        run: the run folder.
        checkpoint: the Trainer's ``Checkpoint`` (the Trainer registers its components on it).
        state: the run's :class:`~.bookkeeping.RunState`.
        replay_buffer: the run's replay buffer (its capacity goes into the metadata).
        update: the :class:`UpdateProgress`.
        interval: seconds between the checkpoints inside an update.
    """

    def __init__(
        self,
        *,
        run: RunDir,
        checkpoint: Checkpoint,
        state: RunState,
        replay_buffer: TensorDictReplayBuffer,
        update: UpdateProgress,
        interval: float,
    ) -> None:
        self.run = run
        self.checkpoint = checkpoint
        self.state = state
        self.replay_buffer = replay_buffer
        self.update = update
        self.interval = interval
        self.saved_at = time.monotonic()

    def save(self) -> None:
        """Writes the checkpoint now."""
        metadata = {
            "episodes_done": self.state.episodes_done,
            "update_steps": self.update.stats.steps if self.update.running else 0,
            "replay_capacity": self.replay_buffer.storage.max_size,
        }
        self.run.save_checkpoint(self.checkpoint, metadata=metadata)
        self.saved_at = time.monotonic()

    def before_update(self, batch: TensorDictBase) -> None:
        """``pre_steps_log``: the checkpoint before an update (none follows the last episode:
        :meth:`after_batch` writes that one)."""
        if self.state.updating:
            self.save()

    def in_update(self) -> None:
        """``post_optim``: a checkpoint once ``interval`` seconds have passed since the last."""
        if time.monotonic() - self.saved_at >= self.interval:
            self.save()

    def after_batch(self, batch: TensorDictBase | None) -> None:
        """``post_steps_log``, last: the checkpoint after an episode and its update."""
        self.save()

    def load(self, trainer: Trainer, path: Path) -> None:
        """Loads the checkpoint at ``path`` into ``trainer``; a run extended with more
        episodes loads its replay buffer at the saved size, then moves it into the larger one.

        Raises:
            RunError: if the checkpoint lacks a component of this run (another version).
        """
        buffer = self.replay_buffer
        size = buffer.storage.max_size
        saved = self.run.checkpoint_metadata(path).get("replay_capacity", size)
        if saved != size:
            _replace_storage(buffer, saved)
        try:
            trainer.load_from_file(path)
        except CheckpointError as err:
            raise RunError(
                f"cannot resume from {path}: {err}; it was written by another version of "
                "torchrl_safetraj or with other options: start a new run (its config.yaml is a "
                "--config file)."
            ) from err
        if saved != size:
            data = buffer[:]
            _replace_storage(buffer, size)
            buffer.extend(data)


def _replace_storage(buffer: TensorDictReplayBuffer, size: int) -> None:
    """Gives ``buffer`` an empty storage of ``size`` transitions and a fresh writer."""
    buffer.set_storage(LazyTensorStorage(size))
    buffer.set_writer(TensorDictRoundRobinWriter())


__all__ = ["RunCheckpoints", "UpdateProgress"]
