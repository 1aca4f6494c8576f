"""What a run counts and records: its counters, each real episode's row, each update's row.

:class:`RunState` holds the counters (checkpointed); :class:`EpisodeCheck` refuses a broken
real episode before it is stored; :class:`EpisodeLog` scores each real episode into its metrics
row (``pre_steps_log``); :class:`PolicyEvaluation` puts the stats of
the update that just ended, and the new policy's evaluation, into the row of the episode the
new policy runs next (``post_steps_log``). Where each runs: :mod:`.stages`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDictBase
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_safetraj.tasks.base import Task
from torchrl_safetraj.trainers.evaluate import episode_metrics
from torchrl_safetraj.trainers.metrics import UPDATE_COLUMNS, UpdateStats
from torchrl_safetraj.trainers.run_dir import RunError

if TYPE_CHECKING:
    from torchrl_safetraj.trainers.refit import ModelRefit


def state_copy(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """A copy of ``module.state_dict()`` that later steps cannot change."""
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


class RunState(TrainerHookBase):
    """Counters of the run, checkpointed with the Trainer.

    Args:
        random_episodes: ``J``.
        episodes: ``E``; the run ends after ``J + E`` real episodes.
    """

    def __init__(self, *, random_episodes: int, episodes: int) -> None:
        self.random_episodes = random_episodes
        self.episodes = episodes
        self.episodes_done = 0
        self.total_env_steps = 0
        self.wall_time_before = 0.0  # seconds run by earlier processes (resume)
        self.started = time.perf_counter()
        self.update: dict[str, float] = {}  # stats of the update before the next episode

    @property
    def total_episodes(self) -> int:
        return self.random_episodes + self.episodes

    @property
    def next_episode(self) -> int:
        """Index of the next real episode; random ones are ``-J .. -1``, learned ``0 ..``."""
        return self.episodes_done - self.random_episodes

    @property
    def collecting_random(self) -> bool:
        return self.episodes_done < self.random_episodes

    @property
    def updating(self) -> bool:
        """Whether the policy is optimised after the episode just collected."""
        return self.random_episodes <= self.episodes_done < self.total_episodes

    def wall_time(self) -> float:
        return self.wall_time_before + time.perf_counter() - self.started

    def state_dict(self) -> dict[str, Any]:
        return {
            "episodes_done": self.episodes_done,
            "total_env_steps": self.total_env_steps,
            "wall_time": self.wall_time(),
            "update": dict(self.update),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Loads the counters; the saved update must hold update columns only.

        Raises:
            ValueError: if it holds another key (a checkpoint of another version, e.g. its
                ``gp_fit_s``): the checkpoint load refuses it (``RunCheckpoints.load``).
        """
        update = dict(state_dict["update"])
        unknown = sorted(set(update) - set(UPDATE_COLUMNS))
        if unknown:
            raise ValueError(
                f"the saved update holds {unknown}, which are not update columns of this "
                "version's metrics.csv"
            )
        self.episodes_done = int(state_dict["episodes_done"])
        self.total_env_steps = int(state_dict["total_env_steps"])
        self.wall_time_before = float(state_dict["wall_time"])
        self.started = time.perf_counter()
        self.update = update

    def register(self, trainer: Trainer, name: str = "run_state") -> None:
        trainer.register_module(name, self)


#: transitions the first model fit needs (``transition_pairs``)
MIN_TRANSITIONS = 2


class EpisodeCheck(TrainerHookBase):
    """Refuses a real episode before it is stored (``batch_process``), with a
    :class:`~.run_dir.RunError` that says what to do.

    Refused: an episode with non-finite observations or rewards (nothing of it is stored,
    logged or checkpointed), and a warm-up that leaves the model fewer than the
    :data:`MIN_TRANSITIONS` a fit needs (random episodes end at their first violation).

    Args:
        state: the :class:`RunState`.
        replay_buffer: all real transitions so far.
        run_path: the run folder (named in the message).
    """

    def __init__(self, *, state: RunState, replay_buffer, run_path: Path) -> None:
        self.state = state
        self.replay_buffer = replay_buffer
        self.run_path = run_path

    def __call__(self, batch: TensorDictBase) -> None:
        state = self.state
        data = len(self.replay_buffer) + batch.shape[0]
        if state.episodes_done + 1 == state.random_episodes and data < MIN_TRANSITIONS:
            raise RunError(
                f"the {state.random_episodes} random episode(s) gave {data} real "
                f"transition(s) (an episode ends at its first violation), fewer than the "
                f"{MIN_TRANSITIONS} the model's first fit needs; start the run again with more "
                f"--random-episodes (or a constraint the start states keep)"
            )
        for key in ("observation", ("next", "observation"), ("next", "reward")):
            values = batch.get(key)
            bad = ~torch.isfinite(values.reshape(values.shape[0], -1)).all(-1)
            if bad.any():
                steps = bad.nonzero().flatten().tolist()
                phase = "random" if state.collecting_random else "policy"
                raise RunError(
                    f"real episode {state.next_episode} ({phase}) has non-finite "
                    f"{'/'.join(key) if isinstance(key, tuple) else key} values at step(s) "
                    f"{', '.join(map(str, steps[:5]))}{', ...' if len(steps) > 5 else ''}: "
                    f"the env returned NaN or inf. Nothing of this episode was stored; "
                    f"{self.run_path} keeps its checkpoint after {state.episodes_done} "
                    f"episode(s). Fix the env, then continue with safetraj train --resume "
                    f"{self.run_path}"
                )

    def register(self, trainer: Trainer, name: str = "episode_check") -> None:
        trainer.register_op("batch_process", self)


class EpisodeLog(TrainerHookBase):
    """Scores each real episode and hands its metrics row to ``write``.

    The row joins the episode's own metrics with the stats of the policy update that
    preceded it (empty for the random episodes). When the last episode is in, the Trainer
    is asked to stop (``Trainer.request_stop``).

    Args:
        state: the :class:`RunState`.
        task: the task.
        write: called with each row (a dict over :data:`~.metrics.METRIC_COLUMNS`).
        trainer: the Trainer asked to stop (:meth:`register` sets it too); ``None``: the
            Trainer stops at its ``total_frames``.
    """

    def __init__(
        self,
        *,
        state: RunState,
        task: Task,
        write: Callable[[dict], None],
        trainer: Trainer | None = None,
    ) -> None:
        self.state = state
        self.task = task
        self.write = write
        self.trainer = trainer

    def __call__(self, batch: TensorDictBase) -> None:
        state = self.state
        row = {"episode": state.next_episode}
        row["phase"] = "random" if state.collecting_random else "policy"
        row.update(episode_metrics(self.task, batch))
        state.total_env_steps += row["env_steps"]
        row["total_env_steps"] = state.total_env_steps
        row["wall_time_s"] = state.wall_time()
        for key in UPDATE_COLUMNS:
            row[key] = state.update.get(key, math.nan)
        state.episodes_done += 1
        state.update = {}
        self.write(row)
        if state.episodes_done >= state.total_episodes and self.trainer is not None:
            self.trainer.request_stop("all episodes done")

    def register(self, trainer: Trainer, name: str = "episode_log") -> None:
        self.trainer = trainer
        trainer.register_op("pre_steps_log", self)


class PolicyEvaluation(TrainerHookBase):
    """After the policy steps: record the update's stats and evaluate the new policy.

    Everything recorded here lands in the metrics row of the episode the new policy runs next.

    Args:
        state: the :class:`RunState`.
        refit: the :class:`~.refit.ModelRefit` hook (start time of the update).
        stats: the update's :class:`~.metrics.UpdateStats`.
        evaluate: called with the index of the episode the new policy will run next; returns
            the columns it scores the policy with (e.g.
            :func:`~torchrl_safetraj.trainers.evaluate.evaluation_metrics`: success and
            violation rates on real rollouts), and may write a GIF. ``None`` leaves those
            columns NaN.
    """

    def __init__(
        self,
        *,
        state: RunState,
        refit: ModelRefit,
        stats: UpdateStats,
        evaluate: Callable[[int], dict[str, float]] | None = None,
    ) -> None:
        self.state = state
        self.refit = refit
        self.stats = stats
        self.evaluate = evaluate

    def __call__(self, batch: TensorDictBase) -> None:
        if not self.state.update:  # no update ran after this episode
            return
        self.state.update["policy_opt_s"] = time.perf_counter() - self.refit.started
        self.state.update.update(self.stats.summary())
        if self.evaluate is not None:
            columns = self.evaluate(self.state.next_episode)
            unknown = sorted(set(columns) - set(UPDATE_COLUMNS))
            if unknown:
                raise ValueError(
                    f"PolicyEvaluation: evaluate returned {unknown}, which are not update "
                    f"columns of METRIC_COLUMNS; expected some of {list(UPDATE_COLUMNS)} (add a "
                    "new column to METRIC_COLUMNS after 'expected_return')."
                )
            self.state.update.update(columns)

    def register(self, trainer: Trainer, name: str = "policy_evaluation") -> None:
        trainer.register_op("post_steps_log", self)


__all__ = [
    "MIN_TRANSITIONS",
    "EpisodeCheck",
    "EpisodeLog",
    "PolicyEvaluation",
    "RunState",
    "state_copy",
]
