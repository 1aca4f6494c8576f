"""The episodic model-based loop of the paper on :class:`torchrl.trainers.Trainer`.

=======================================  ===========================================================
paper (Sec. IV, V)                       here (TorchRL part)
=======================================  ===========================================================
real system, episode ends at violation   ``GymEnv`` + ``SafetyRejection(terminate=True)``
J random episodes pre-train the model    :class:`~.hooks.WarmupPolicy` in the same ``Collector``
data of all episodes                     ``TensorDictReplayBuffer(LazyTensorStorage)``
GP dynamics (Eqs. 3-6), refit per ep.    :class:`~torchrl_safetraj.models.gp.GPDynamics`, warm-started
                                         (``--world-model ensemble``: :class:`~torchrl_safetraj.models.ensemble.EnsembleDynamics`)
P pathwise samples (Eq. 7), horizon T    ``PathwiseModelEnv`` + ``SafetyRejection`` (flags only)
expected return (Eq. 8), rejection       :class:`~torchrl_safetraj.objectives.pilco.PILCOLoss`
RBF policy (Eq. 9)                       :class:`~torchrl_safetraj.modules.rbf.RBFPolicy`
policy search                            K Adam steps per episode, clipped, lr decayed
=======================================  ===========================================================

The Trainer's batch is one real episode (``Collector(..., frames_per_batch=1,
trajs_per_batch=1)``: one frame per collector iteration, so an episode never starts with
a policy that is about to be replaced). The stage-by-stage hooks are in :mod:`.hooks`.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.checkpoint import Checkpoint, CheckpointError
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer, TensorDictRoundRobinWriter
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.record.loggers import Logger, WandbLogger
from torchrl.trainers import ReplayBufferTrainer, Trainer, TrainerHookBase, UpdateWeights

from torchrl_safetraj.envs.model_env import PathwiseModelEnv
from torchrl_safetraj.models.ensemble import EnsembleDynamics
from torchrl_safetraj.models.gp import GPDynamics
from torchrl_safetraj.models.world_model import PathwiseWorldModel
from torchrl_safetraj.modules.rbf import RBFPolicy
from torchrl_safetraj.objectives.pilco import PILCOLoss
from torchrl_safetraj.tasks.base import Task
from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.evaluate import (
    EVAL_EPISODES,
    evaluate_policy,
    evaluation_metrics,
    make_real_env,
)
from torchrl_safetraj.trainers.hooks import (
    EpisodeLog,
    ExplosionGuard,
    GoalFeedbackLQR,
    LastSafePolicy,
    ModelRefit,
    PolicyEvaluation,
    PolicyStepper,
    RewardWidthSchedule,
    RunState,
    UpdateGuard,
    WarmupPolicy,
    make_lr_schedule,
    restart_lr_schedule,
)
from torchrl_safetraj.trainers.logging import log_episode, log_media, make_logger
from torchrl_safetraj.trainers.metrics import UpdateStats
from torchrl_safetraj.trainers.plots import plot_runs
from torchrl_safetraj.trainers.progress import Progress
from torchrl_safetraj.trainers.run_dir import RunDir, RunError
from torchrl_safetraj.trainers.selection import BestImaginedPolicy
from torchrl_safetraj.transforms.gradient import GradientDecay
from torchrl_safetraj.transforms.safety import SafetyRejection


@dataclass
class Experiment:
    """Everything a run is made of (built by :func:`build`)."""

    config: TrainConfig
    task: Task
    env: EnvBase
    replay_buffer: TensorDictReplayBuffer
    model: GPDynamics | EnsembleDynamics
    world_model: PathwiseWorldModel
    model_env: TransformedEnv
    policy: RBFPolicy
    actor: TensorDictModule
    loss: PILCOLoss
    optimizer: torch.optim.Optimizer
    collector: Collector
    state: RunState


#: transitions the first model fit needs (``transition_pairs``)
_MIN_TRANSITIONS = 2


def build(config: TrainConfig) -> Experiment:
    """Builds the components of a run from a resolved config (no files are touched).

    Examples:
        >>> exp = build(TrainConfig(episodes=1, policy_steps=1, num_paths=4).resolve())
        >>> exp.model_env.batch_size, exp.loss.mode
        (torch.Size([4]), 'rejection')
        >>> exp.collector.shutdown()
    """
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    task = config.make_task()
    state = RunState(random_episodes=config.random_episodes, episodes=config.episodes)
    env = make_real_env(task)
    replay_buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(state.total_episodes * task.horizon)
    )
    model, world_model = make_world_model(config, task)
    model_env = TransformedEnv(
        PathwiseModelEnv(
            world_model,
            task=task,
            num_paths=config.num_paths,
            pool_size=config.path_pool or None,
            # a pool is drawn once per update (ModelRefit), never per step
            resample_on_reset=not (config.fixed_samples or config.path_pool),
        ),
        Compose(
            SafetyRejection(task.violation),  # flags only: the loss masks, never resets
            # lambda = 1 would pass the gradient unchanged: no transform in the hot loop then
            *([GradientDecay(config.gradient_decay)] if config.gradient_decay < 1 else []),
        ),
    )
    policy, actor = make_actor(config, task)
    loss = PILCOLoss(
        actor,
        model_env,
        horizon=config.horizon,
        mode=config.safety,
        max_resample_attempts=config.max_resample_attempts,
        compile_policy=config.compile_policy,
    )
    optimizer = torch.optim.Adam(loss.parameters(), lr=config.lr)
    collector = Collector(
        env,
        WarmupPolicy(actor, env.action_spec, state),
        frames_per_batch=1,
        total_frames=-1,
        trajs_per_batch=1,
        traj_format="cat",
        auto_register_policy_transforms=False,  # the RBF policy is stateless
    )
    return Experiment(
        config=config,
        task=task,
        env=env,
        replay_buffer=replay_buffer,
        model=model,
        world_model=world_model,
        model_env=model_env,
        policy=policy,
        actor=actor,
        loss=loss,
        optimizer=optimizer,
        collector=collector,
        state=state,
    )


def make_world_model(
    config: TrainConfig, task: Task
) -> tuple[GPDynamics | EnsembleDynamics, PathwiseWorldModel]:
    """The dynamics model of ``config.world_model`` (not fitted) and its world model.

    The world model draws its paths in the pipeline dtype, lazily: the model env's first
    reset comes after :class:`~.hooks.ModelRefit`'s first fit.

    Examples:
        >>> from torchrl_safetraj.tasks import get_task
        >>> config = TrainConfig(world_model="ensemble").resolve()
        >>> model, world_model = make_world_model(config, get_task("cartpole"))
        >>> type(model).__name__, world_model.dtype, world_model.num_paths
        ('EnsembleDynamics', torch.float32, None)
    """
    dtype = getattr(torch, config.dtype)
    if config.world_model == "ensemble":
        model = EnsembleDynamics(task.obs_dim, task.action_dim)
        return model, PathwiseWorldModel(model, dtype=dtype)
    gp = GPDynamics(
        task.obs_dim,
        task.action_dim,
        num_inducing=config.num_inducing,
        min_lengthscale=config.gp_min_lengthscale,
        mean=config.gp_mean,
        restart=config.gp_restart,
        max_iter=config.gp_max_iter,
    )
    return gp, PathwiseWorldModel(
        gp, sample_kwargs={"num_features": config.num_features}, dtype=dtype
    )


def make_actor(config: TrainConfig, task: Task) -> tuple[RBFPolicy, TensorDictModule]:
    """The RBF policy (in the pipeline dtype) and its TensorDict actor."""
    policy = RBFPolicy.for_task(
        task,
        recipe=config.recipe,
        num_centers=config.num_centers,
        init_weight_std=config.init_weight_std,
        init_lengthscale=config.policy_lengthscale,
        goal_feedback=config.goal_feedback,
        center_spread=config.center_spread,
        fan_in_scaling=config.fan_in_scaling,
    ).to(getattr(torch, config.dtype))
    return policy, TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])


def load_policy(config: TrainConfig, run: RunDir) -> tuple[Task, TensorDictModule]:
    """The task and the actor of ``run``'s last (whole) checkpoint.

    Raises:
        ValueError: if the checkpoint has no policy that fits the config.
    """
    task = config.make_task()
    _, actor = make_actor(config, task)
    _load_component(run, "policy", actor, what="policy")
    return task, actor


def load_model(
    config: TrainConfig, run: RunDir
) -> tuple[GPDynamics | EnsembleDynamics, PathwiseWorldModel]:
    """The dynamics model of ``run``'s last (whole) checkpoint (the one the last policy
    update used) and a world model of it built as the run's (no paths drawn).

    Raises:
        ValueError: if the checkpoint has no model that fits the config.
    """
    model, world_model = make_world_model(config, config.make_task())
    name = f"trainer_module.{config.world_model}"
    _load_component(run, name, model, what=f"{config.world_model} model")
    return model, world_model


def _load_component(run: RunDir, name: str, value, *, what: str) -> None:
    """Loads the component ``name`` of ``run``'s last checkpoint into ``value``."""
    try:
        Checkpoint(**{name: value}).load(run.latest_checkpoint(), components=[name])
    except Exception as err:  # a foreign or damaged checkpoint
        raise ValueError(f"cannot load the {what} of {run.path}: {err}") from None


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


class _RunTrainer(Trainer):
    """TorchRL's ``Trainer`` whose checkpoints are written by ``save`` (the run folder's
    verified, rotated checkpoints) instead of to ``save_trainer_file`` directly."""

    def __init__(self, *, save: Callable[[], None], **kwargs) -> None:
        super().__init__(**kwargs)
        self._save_to_run = save

    def _save_trainer(self) -> None:
        self._save_to_run()


class UpdateProgress(TrainerHookBase):
    """Where the policy update after the latest real episode stands (checkpointed).

    A checkpoint is written after every episode, before its update, every
    ``checkpoint_interval`` seconds inside the update and after it. This records which of
    these it is, and what continuing an update needs: the steps done, their
    :class:`~.metrics.UpdateStats`, the seconds spent, the start states of the loss and the
    parameters :class:`~.hooks.UpdateGuard` would undo a step to.

    Args:
        state: the run's :class:`~.hooks.RunState`.
        stats: the update's statistics.
        refit: the :class:`~.hooks.ModelRefit` hook (start states, start time).
        guard: the :class:`~.hooks.UpdateGuard` (its undo point).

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

    def finish(self) -> None:
        if self.running:
            self.running, self.finished_after = False, self.state.episodes_done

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


class Run:
    """A training run in its folder: builds the Trainer, its hooks and its logger.

    The run takes the folder's writer lock (:meth:`RunDir.lock`) until :meth:`train` ends.
    A checkpoint is written after every real episode and before the update that follows it
    (the random episodes are never lost to a crash in the first update), every
    ``config.checkpoint_interval`` seconds inside an update, and after it. A resumed run
    continues from the newest whole checkpoint, inside an update if it was cut off there.

    Args:
        config: the resolved config.
        run: the run folder (created, or opened for resume).
        resume: load the folder's checkpoint before training.
        logger: a TorchRL logger (default: :func:`~.logging.make_logger`).
        eval_episodes: real rollouts that score each new policy (the ``success_rate``,
            ``violation_rate``, ``eval_*`` columns of ``metrics.csv``).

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
        eval_episodes: int = EVAL_EPISODES,
    ) -> None:
        run.lock()
        torch.set_num_threads(run_threads(config.threads))
        self.config = config
        self.run = run
        self.eval_episodes = eval_episodes
        self.exp = exp = build(config)
        self.logger = make_logger(config, run) if logger is None else logger
        state = exp.state
        stats = UpdateStats()
        self.progress = None
        self._eval_env = None  # the real env of the evaluation rollouts, reused
        self._video_env = None  # the same, rendering
        self._saved_at = time.monotonic()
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
        self.trainer = trainer = _RunTrainer(
            save=self._save_checkpoint,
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
            save_trainer_interval=0,  # a checkpoint after every episode
            save_trainer_file=run.checkpoint_path,
            checkpoint=Checkpoint(),
            auto_log_optim_steps=False,
        )
        # Trainer(seed=...) re-seeds the env, which resets it, after the collector's own reset:
        # without a fresh reset the first stored observation would not be the state stepped from
        exp.collector.reset()
        trainer.register_op("batch_process", self._check_episode)  # before it is stored
        trainer.register_op("batch_process", ReplayBufferTrainer(exp.replay_buffer).extend)
        state.register(trainer)
        # named after the kind ("gp", "ensemble"): a GP run's checkpoint keeps its old name
        trainer.register_module(config.world_model, exp.model)
        EpisodeLog(state=state, task=exp.task, write=self._write_row).register(trainer)
        trainer.register_op("pre_steps_log", self._checkpoint_before_update)
        self.lr_schedule = make_lr_schedule(
            exp.optimizer, decay=config.lr_decay, steps=config.policy_steps
        )
        self.safe_policy = LastSafePolicy(exp.policy)
        self.safe_policy.register(trainer)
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
        self.refit.register(trainer)
        self.goal_feedback = None
        if exp.policy.feedback is not None:
            self.goal_feedback = GoalFeedbackLQR(
                state=state,
                model=exp.model,
                feedback=exp.policy.feedback,
                replay_buffer=exp.replay_buffer,
                task=exp.task,
            )
            self.goal_feedback.register(trainer)
        self.guard = UpdateGuard(
            stats,
            [p for group in exp.optimizer.param_groups for p in group["params"]],
            skip_patience=config.skip_patience,
            min_kept_fraction=config.min_kept_fraction,
            fallback=self._fall_back if config.fallback else None,
        )
        if self.explosion_guard is not None:  # an update it ends takes no step: before the guard
            self.explosion_guard.register(trainer)
        self.guard.register(trainer)  # after the refit's start states, before post_optim hooks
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
            self.selection.register(trainer)
        self.update = UpdateProgress(state=state, stats=stats, refit=self.refit, guard=self.guard)
        self.update.register(trainer)
        self.lr_schedule.register(trainer)
        self.reward_width = None
        if config.reward_width_start not in (None, exp.task.reward_width):
            self.reward_width = RewardWidthSchedule(
                exp.model_env.base_env,
                initial=config.reward_width_start,
                steps=round(config.reward_width_steps * config.policy_steps),
                updates=config.reward_width_updates,
            )
            self.reward_width.register(trainer)
        trainer.register_op("post_optim", self._checkpoint_in_update)  # after the lr decay
        UpdateWeights(exp.collector, update_weights_interval=1).register(trainer)
        PolicyEvaluation(
            state=state, refit=self.refit, stats=stats, evaluate=self._evaluate
        ).register(trainer)
        trainer.register_op("post_steps_log", lambda batch: self.update.finish())
        trainer.register_op("shutdown", self._finish)
        if resume:
            self._load(run.latest_checkpoint())
            run.truncate_metrics(state.episodes_done)
            # a fresh env stream for the episodes still to come (re-seeding resets the env)
            exp.collector.set_seed(config.seed + 1000 * state.episodes_done)
            exp.collector.reset()

    # -- checkpoints ----------------------------------------------------------------------
    def _save_checkpoint(self) -> None:
        metadata = {
            "episodes_done": self.exp.state.episodes_done,
            "update_steps": self.update.stats.steps if self.update.running else 0,
            "replay_capacity": self.exp.replay_buffer.storage.max_size,
        }
        self.run.save_checkpoint(self.trainer._sync_checkpoint_components(), metadata=metadata)
        self._saved_at = time.monotonic()

    def _checkpoint_before_update(self, batch) -> None:
        if self.exp.state.updating:  # else the Trainer's own checkpoint follows at once
            self._save_checkpoint()

    def _checkpoint_in_update(self) -> None:
        if time.monotonic() - self._saved_at >= self.config.checkpoint_interval:
            self._save_checkpoint()

    def _load(self, path) -> None:
        """Loads the checkpoint at ``path``; a run extended with more episodes loads its
        replay buffer at the saved size, then moves it into the larger one.

        Raises:
            RunError: if the checkpoint lacks a component of this run (another version).
        """
        buffer = self.exp.replay_buffer
        size = buffer.storage.max_size
        saved = self.run.checkpoint_metadata(path).get("replay_capacity", size)
        if saved != size:
            _replace_storage(buffer, saved)
        try:
            self.trainer.load_from_file(path)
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

    def _run_pending_update(self) -> None:
        """The update the checkpoint was written before (or inside), then its checkpoint."""
        trainer, resumed = self.trainer, self.update.resumed
        if resumed is None:
            trainer.optim_steps(None)  # the GP refit and K policy steps, as in the loop
        else:
            self._restore_update(resumed)
            for _ in range(self.config.policy_steps - self.update.stats.steps):
                trainer._optim_count += 1
                try:
                    sub_batch = trainer._process_optim_batch_hook(None)
                except StopIteration:
                    break
                trainer.optimization_stepper.step(trainer, sub_batch)
                trainer._post_optim_hook()
        trainer._post_steps_hook()
        trainer._post_steps_log_hook(None)
        self._save_checkpoint()

    def _restore_update(self, resumed: dict[str, Any]) -> None:
        """Puts the hooks back where a checkpoint inside an update left them; the model
        env draws fresh paths from the restored model."""
        exp = self.exp
        vars(self.update.stats).update(resumed["stats"])
        guard = self.guard
        guard.last_kept = resumed["last_kept"]
        guard.infeasible_in_a_row, guard.empty_in_a_row = resumed.get("in_a_row", (0, 0))
        self.refit.start = TensorDict(resumed["start"], batch_size=[exp.model_env.batch_size[0]])
        self.refit.started = time.perf_counter() - float(resumed["elapsed_s"])
        exp.model_env.base_env.resample()
        if self.selection is not None:
            self.selection.rescore()
        if self.reward_width is not None:
            self.reward_width.reset(self.exp.state.next_episode)
            for _ in range(self.update.stats.steps):
                self.reward_width()
        self.update.start()
        if self.progress is not None:
            fit_s = exp.state.update["model_fit_s"]
            self.progress.start_update(fit_s, steps_done=self.update.stats.steps)

    # -- hook callbacks ------------------------------------------------------------------
    def _check_episode(self, batch: TensorDictBase) -> None:
        """Refuses a real episode with non-finite observations or rewards (nothing of it
        is stored, logged or checkpointed), and a warm-up that leaves the model fewer than
        the 2 transitions a fit needs (random episodes end at their first violation)."""
        state = self.exp.state
        data = len(self.exp.replay_buffer) + batch.shape[0]
        if state.episodes_done + 1 == state.random_episodes and data < _MIN_TRANSITIONS:
            raise RunError(
                f"the {state.random_episodes} random episode(s) gave {data} real "
                f"transition(s) (an episode ends at its first violation), fewer than the "
                f"{_MIN_TRANSITIONS} the model's first fit needs; start the run again with more "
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
                    f"{self.run.path} keeps its checkpoint after {state.episodes_done} "
                    f"episode(s). Fix the env, then continue with safetraj train --resume "
                    f"{self.run.path}"
                )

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
        if self._eval_env is None:
            self._eval_env = make_real_env(self.exp.task)
        columns = evaluation_metrics(
            self.exp.task,
            self.exp.actor,
            seed=self.config.seed + 20_000,
            env=self._eval_env,
            episodes=self.eval_episodes,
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
        for env in (self._eval_env, self._video_env):
            if env is not None:
                env.close()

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
            if isinstance(self.logger, WandbLogger):
                self.logger.experiment.finish()
            self.run.unlock()
        return self.run.read_metrics()


def _replace_storage(buffer: TensorDictReplayBuffer, size: int) -> None:
    """Gives ``buffer`` an empty storage of ``size`` transitions and a fresh writer."""
    buffer.set_storage(LazyTensorStorage(size))
    buffer.set_writer(TensorDictRoundRobinWriter())


__all__ = [
    "Experiment",
    "Run",
    "UpdateProgress",
    "run_threads",
    "build",
    "load_model",
    "load_policy",
    "make_actor",
    "make_world_model",
]
