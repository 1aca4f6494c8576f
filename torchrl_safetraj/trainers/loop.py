"""The episodic model-based loop of the paper on :class:`torchrl.trainers.Trainer`, in a folder.

:class:`Run` builds a run's components (:func:`~.experiment.build`), its Trainer, and the
hooks of :data:`~.stages.RUN_HOOKS` in their order; it writes the metrics rows, the logger's
records and the checkpoints (:mod:`.checkpoints`), and resumes a run, inside an update if a
checkpoint cut it off there. Only public TorchRL API: the policy step is an
``OptimizationStepper`` (:class:`~.stepper.PolicyStepper`), the checkpoints are the Trainer's
own ``Checkpoint``, and the rest of a cut off update runs through ``Trainer.optim_steps``.
"""

from __future__ import annotations

import os
import sys

import torch
from torchrl.checkpoint import Checkpoint
from torchrl.record.loggers import Logger, WandbLogger
from torchrl.trainers import ReplayBufferTrainer, Trainer, UpdateWeights

from torchrl_safetraj.trainers.bookkeeping import EpisodeCheck, EpisodeLog, PolicyEvaluation
from torchrl_safetraj.trainers.checkpoints import RunCheckpoints, UpdateProgress
from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.deployment import GateHook, ShieldRefresh
from torchrl_safetraj.trainers.eval_workers import EvaluationWorkers
from torchrl_safetraj.trainers.evaluate import evaluate_policy, evaluation_columns, make_real_env
from torchrl_safetraj.trainers.experiment import build
from torchrl_safetraj.trainers.logging import log_episode, log_media, make_logger
from torchrl_safetraj.trainers.metrics import UpdateStats
from torchrl_safetraj.trainers.plots import plot_runs
from torchrl_safetraj.trainers.progress import Progress
from torchrl_safetraj.trainers.refit import GoalFeedbackLQR, ModelRefit
from torchrl_safetraj.trainers.run_dir import RunDir
from torchrl_safetraj.trainers.schedules import (
    RewardWidthSchedule,
    make_lr_schedule,
    restart_lr_schedule,
)
from torchrl_safetraj.trainers.search_rules import ExplosionGuard, LastSafePolicy, UpdateGuard
from torchrl_safetraj.trainers.selection import BestImaginedPolicy
from torchrl_safetraj.trainers.stages import HookTable
from torchrl_safetraj.trainers.stepper import PolicyStepper


def run_threads(threads: int | None) -> int:
    """The torch thread count of a run: ``threads``; if ``None``, ``$OMP_NUM_THREADS`` when
    set (a Ray worker's share, say), else every core this process may run on."""
    if threads is not None:
        return threads
    if os.environ.get("OMP_NUM_THREADS", "").isdigit():
        return int(os.environ["OMP_NUM_THREADS"])
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


class Run:
    """A training run in its folder: builds the Trainer, its hooks and its logger.

    The run takes the folder's writer lock (:meth:`RunDir.lock`) until :meth:`train` ends.
    Checkpoints are written as :mod:`.checkpoints` says; a resumed run continues from the
    newest whole checkpoint, inside an update if it was cut off there.

    Args:
        config: the resolved config.
        run: the run folder (created, or opened for resume).
        resume: load the folder's checkpoint before training.
        logger: a TorchRL logger (default: :func:`~.logging.make_logger`).
        eval_episodes: real rollouts that score each new policy (the ``success_rate``,
            ``violation_rate``, ``eval_*`` columns of ``metrics.csv``; default: the config's).

    Raises:
        ValueError: if another process writes the folder, or it has no usable checkpoint
            to resume from.
    """

    def __init__(
        self,
        config: TrainConfig,
        run: RunDir,
        *,
        resume: bool = False,
        logger: Logger | None = None,
        eval_episodes: int | None = None,
    ) -> None:
        run.lock()
        threads = run_threads(config.threads)
        torch.set_num_threads(threads)
        self.config = config
        self.run = run
        self.eval_episodes = config.eval_episodes if eval_episodes is None else eval_episodes
        self.exp = exp = build(config)
        self.logger = make_logger(config, run) if logger is None else logger
        state = exp.state
        stats = UpdateStats()
        self.progress = None
        # the evaluation rollouts, on as many processes as the run has threads
        self._evaluator = EvaluationWorkers(
            config, exp.task, exp.actor, processes=min(threads, self.eval_episodes)
        )
        self._video_env = None  # the real env of the GIF's episode, rendering
        self.explosion_guard = None
        if config.explosion_factor:
            self.explosion_guard = ExplosionGuard(
                stats,
                factor=config.explosion_factor,
                fallback=self._fall_back_to_success,
                on_fallback=self._on_explosion,
            )
        stepper = PolicyStepper(
            stats,
            on_step=self._on_policy_step,
            accept=None if self.explosion_guard is None else self.explosion_guard.accept,
        )
        checkpoint = Checkpoint()  # the Trainer registers its components on it
        self.trainer = trainer = Trainer(
            collector=exp.collector,
            total_frames=state.total_episodes * exp.task.horizon,
            frame_skip=1,
            optim_steps_per_batch=config.policy_steps,
            loss_module=exp.loss,
            optimizer=exp.optimizer,
            optimization_stepper=stepper,
            replay_buffer=exp.replay_buffer,
            logger=self.logger,
            clip_grad_norm=True,
            clip_norm=config.clip_norm,
            progress_bar=False,  # ours counts episodes and policy steps, not frames
            seed=config.seed,
            checkpoint=checkpoint,  # no save_trainer_file: the hooks write the checkpoints
            auto_log_optim_steps=False,
        )
        # Trainer(seed=...) re-seeds the env, which resets it, after the collector's own reset:
        # without a fresh reset the first stored observation would not be the state stepped from
        exp.collector.reset()
        self.lr_schedule = make_lr_schedule(
            exp.optimizer, decay=config.lr_decay, steps=config.policy_steps
        )
        self.safe_policy = LastSafePolicy(exp.policy)
        self.refit = ModelRefit(
            state=state,
            model=exp.model,
            replay_buffer=exp.replay_buffer,
            model_env=exp.model_env,
            task=exp.task,
            fixed_samples=config.fixed_samples,
            stats=stats,
            on_start=self._on_update_start,
        )
        self.goal_feedback = None
        if exp.policy.feedback is not None:
            self.goal_feedback = GoalFeedbackLQR(
                state=state,
                model=exp.model,
                feedback=exp.policy.feedback,
                replay_buffer=exp.replay_buffer,
                task=exp.task,
            )
        self.guard = UpdateGuard(
            stats,
            [p for group in exp.optimizer.param_groups for p in group["params"]],
            skip_patience=config.skip_patience,
            min_kept_fraction=config.min_kept_fraction,
            undo_fraction=config.undo_fraction,
            fallback=self._fall_back if config.fallback else None,
        )
        self.selection = None
        if config.select_interval:
            self.selection = BestImaginedPolicy(
                exp.loss,
                exp.policy,
                refit=self.refit,
                stats=stats,
                state=state,
                interval=config.select_interval,
                min_kept_fraction=config.min_kept_fraction,
            )
        self.update = UpdateProgress(state=state, stats=stats, refit=self.refit, guard=self.guard)
        self.reward_width = None
        if config.reward_width_start not in (None, exp.task.reward_width):
            self.reward_width = RewardWidthSchedule(
                exp.model_env.base_env,
                initial=config.reward_width_start,
                steps=round(config.reward_width_steps * config.policy_steps),
                updates=config.reward_width_updates,
            )
        self.checkpoints = RunCheckpoints(
            run=run,
            checkpoint=checkpoint,
            state=state,
            replay_buffer=exp.replay_buffer,
            update=self.update,
            interval=config.checkpoint_interval,
        )
        self.hooks = HookTable()
        self.hooks.register(
            trainer,
            {
                "run": self,
                "episode_check": EpisodeCheck(
                    state=state, replay_buffer=exp.replay_buffer, run_path=run.path
                ),
                "replay_buffer": ReplayBufferTrainer(exp.replay_buffer),
                "run_state": state,
                "model": exp.model,
                "episode_log": EpisodeLog(
                    state=state, task=exp.task, write=self._write_row, trainer=trainer
                ),
                "checkpoints": self.checkpoints,
                "last_safe_policy": self.safe_policy,
                "model_refit": self.refit,
                "goal_feedback_lqr": self.goal_feedback,
                "explosion_guard": self.explosion_guard,
                "update_guard": self.guard,
                "best_imagined_policy": self.selection,
                "update_progress": self.update,
                "lr_scheduler": self.lr_schedule,
                "reward_width": self.reward_width,
                "update_weights": UpdateWeights(exp.collector, update_weights_interval=1),
                "policy_evaluation": PolicyEvaluation(
                    state=state, refit=self.refit, stats=stats, evaluate=self._evaluate
                ),
                "deployment_gate": exp.gate,
                "gate_hook": None if exp.gate is None else GateHook(exp.gate, state),
                "shield_refresh": None if exp.shield is None else ShieldRefresh(exp.shield, state),
            },
            # named after the kind ("gp", "ensemble"): the checkpoint says which model it holds
            names={"model": config.world_model},
        )
        if resume:
            self.checkpoints.load(trainer, run.latest_checkpoint())
            run.truncate_metrics(state.episodes_done)
            # a fresh env stream for the episodes still to come (re-seeding resets the env)
            exp.collector.set_seed(config.seed + 1000 * state.episodes_done)
            exp.collector.reset()

    # -- resuming ------------------------------------------------------------------------
    def _run_pending_update(self) -> None:
        """The update the checkpoint was written before (or inside), then the stages that
        follow it in a Trainer batch (the last writes the checkpoint after the update).

        The policy steps run through ``Trainer.optim_steps`` (every ``process_optim_batch``
        and ``post_optim`` hook of the Trainer runs); a resumed update skips the
        ``pre_optim_steps`` hooks, whose work :meth:`_restore_update` restores. The
        ``post_steps`` and ``post_steps_log`` stages run the hooks of :attr:`hooks`.
        """
        if self.update.resumed is None:
            self.trainer.optim_steps(None)  # the model refit and K policy steps, as in the loop
        else:
            self._restore_update()
            remaining = self.config.policy_steps - self.update.stats.steps
            with self.hooks.resuming_update():
                self.trainer.optim_steps(None, optim_steps_per_batch=remaining)
        self.hooks.run("post_steps")
        self.hooks.run("post_steps_log")

    def _restore_update(self) -> None:
        """Puts the hooks back where a checkpoint inside an update left them; the model
        env draws fresh paths from the restored model."""
        self.update.restore()
        self.exp.model_env.base_env.resample()
        if self.selection is not None:
            self.selection.rescore()
        if self.reward_width is not None:
            self.reward_width.reset(self.exp.state.next_episode)
            for _ in range(self.update.stats.steps):
                self.reward_width()
        self.update.start()
        if self.progress is not None:
            fit_s = self.exp.state.update["model_fit_s"]
            self.progress.start_update(fit_s, steps_done=self.update.stats.steps)

    # -- hook callbacks ------------------------------------------------------------------
    def _write_row(self, row: dict) -> None:
        self.safe_policy.record(row)
        self.run.append_metrics(row)
        log_episode(self.logger, row, step=self.exp.state.episodes_done)
        if self.progress is not None:
            self.progress.episode(row)

    def _fall_back(self) -> bool:
        """:meth:`LastSafePolicy.restore`, keeping this update's goal feedback gain."""
        return self._keep_gain(self.safe_policy.restore())

    def _fall_back_to_success(self) -> bool:
        """:meth:`LastSafePolicy.restore_success`, keeping this update's goal feedback gain."""
        return self._keep_gain(self.safe_policy.restore_success())

    def _keep_gain(self, restored: bool) -> bool:
        """After a restore, the policy's goal feedback gain goes back to this update's."""
        if restored and self.goal_feedback is not None:
            self.goal_feedback.apply()
        return restored

    def _on_explosion(self, largest: float, reference: float) -> None:
        episode = self.safe_policy.succeeded_episode
        kept = "the last safe policy" if episode is None else f"the policy of episode {episode}"
        message = (
            f"update before episode {self.exp.state.next_episode}: gradient norm {largest:.3g} "
            f"is {largest / reference:.3g}x the run's recent median ({reference:.3g}); the update "
            f"ends with {kept} (explosion_fallbacks in metrics.csv)"
        )
        if self.progress is not None:
            self.progress.note(message)
        else:
            print(message, flush=True)

    def _on_update_start(self, fit_s: float) -> None:
        self._evaluator.start()  # the workers build their envs while the update runs
        self.update.start()
        restart_lr_schedule(self.lr_schedule)
        if self.reward_width is not None:
            self.reward_width.reset(self.exp.state.next_episode)
        if self.progress is not None:
            self.progress.start_update(fit_s)

    def _on_policy_step(self, out) -> None:
        if self.progress is not None:
            self.progress.policy_step(out)

    def _evaluate(self, next_episode: int) -> dict[str, float]:
        """After an update: the new policy's evaluation columns (``eval_episodes`` real
        rollouts, from the same seeds after every update), plots, and a GIF of one episode."""
        if self.progress is not None:
            self.progress.close_update()
        columns = evaluation_columns(
            self._evaluator.evaluate(seed=self.config.seed + 20_000, episodes=self.eval_episodes)
        )
        plot = plot_runs([self.run], self.run.plot_path)
        frames = None
        if self.config.video:
            if self._video_env is None:
                self._video_env = make_real_env(self.exp.task, render=True)
            _, frames = evaluate_policy(
                self.exp.task,
                self.exp.actor,
                episodes=1,
                seed=self.config.seed + 10_000 + next_episode,
                video_path=self.run.video_path,
                env=self._video_env,
            )
        log_media(
            self.logger,
            frames=frames,
            plot_path=plot,
            fps=1.0 / self.exp.task.dt,
            step=self.exp.state.episodes_done,
        )
        return columns

    def _finish(self) -> None:
        if self.progress is not None:
            self.progress.close()
        if self.run.read_metrics():
            plot_runs([self.run], self.run.plot_path)
        self._evaluator.close()
        if self._video_env is not None:
            self._video_env.close()

    # -- running -------------------------------------------------------------------------

    # -- running -------------------------------------------------------------------------
    def train(self) -> list[dict]:
        """Runs the remaining episodes (first the rest of an update a checkpoint cut off);
        returns all metrics rows of the run. Releases the folder's lock when it ends."""
        state = self.exp.state
        try:
            if state.episodes_done >= state.total_episodes:
                return self.run.read_metrics()
            self.progress = Progress(
                total_episodes=state.total_episodes,
                policy_steps=self.config.policy_steps,
                initial=state.episodes_done,
                bars=self.config.progress and sys.stdout.isatty(),
            )
            if self.update.pending:
                self._run_pending_update()
            self.trainer.train()
        finally:
            self._evaluator.close()  # also when the run fails: no worker outlives it
            if isinstance(self.logger, WandbLogger):
                self.logger.experiment.finish()
            self.run.unlock()
        return self.run.read_metrics()


__all__ = ["Run", "run_threads"]
