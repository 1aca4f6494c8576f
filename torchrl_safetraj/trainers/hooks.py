"""The hooks that turn :class:`torchrl.trainers.Trainer` into the paper's episodic loop.

One Trainer batch is one real episode (a ``Collector`` with ``trajs_per_batch=1``). Per batch:

==========================  ====================================================================
Trainer stage               here
==========================  ====================================================================
``batch_process``           ``ReplayBufferTrainer.extend``: the episode joins the data
``pre_steps_log``           :class:`EpisodeLog`: score the episode, write its metrics row
``pre_optim_steps``         :class:`ModelRefit`: refit the dynamics model on all data, redraw
                            the paths (and start states); its ``on_start`` restarts the
                            learning-rate schedule (:func:`restart_lr_schedule`);
                            :class:`GoalFeedbackLQR`: the policy's goal feedback gain from the
                            refitted model
``process_optim_batch``     :meth:`ModelRefit.start_states`: the PILCO loss's input;
                            :meth:`ExplosionGuard.before_step`: end an exploded update;
                            :meth:`UpdateGuard.before_step`: patience, fall-back
``optimization_stepper``    :class:`PolicyStepper`: one Adam step on ``PILCOLoss``, clipped
                            (a gradient :meth:`ExplosionGuard.accept` refuses is dropped)
``post_optim``              :meth:`UpdateGuard.after_step`: undo a step that kept too little;
                            TorchRL's ``LRSchedulerHook`` (:func:`make_lr_schedule`):
                            exponential decay over the K steps
``post_steps``              ``UpdateWeights``: the collector runs the new policy
``post_steps_log``          :class:`PolicyEvaluation`: time the update, score the new policy
                            on real rollouts, plots, GIF
==========================  ====================================================================

The hooks share one record, the update's :class:`~.metrics.UpdateStats`: the stepper writes
each step's loss outputs into it, the guard reads them, the evaluation summarises them.
:class:`UpdateGuard` keeps rejection sampling from freezing the policy where every imagined
trajectory is rejected: it undoes a step that leads there, and an update rejected from its
first step restarts from :class:`LastSafePolicy` (the last learned policy that ran a real
episode without violation; before any, the initial policy).

The first ``J`` episodes are collected by :class:`WarmupPolicy` with uniform random actions
(they pre-train the GP); no policy step runs until they are in. After the last episode no
update runs: the loop asks the Trainer to stop, which writes the final checkpoint.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import optim
from torch.optim.lr_scheduler import ExponentialLR
from torchrl.trainers import (
    DefaultOptimizationStepper,
    LRSchedulerHook,
    Trainer,
    TrainerHookBase,
)

from torchrl_safetraj.modules.feedback import GoalFeedback, linearise, lqr_gain
from torchrl_safetraj.tasks.base import Task
from torchrl_safetraj.trainers.evaluate import episode_metrics
from torchrl_safetraj.trainers.metrics import UPDATE_COLUMNS, UpdateStats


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
        self.episodes_done = int(state_dict["episodes_done"])
        self.total_env_steps = int(state_dict["total_env_steps"])
        self.wall_time_before = float(state_dict["wall_time"])
        self.started = time.perf_counter()
        update = dict(state_dict["update"])
        if "gp_fit_s" in update:  # a checkpoint of a safetraj before --world-model
            update["model_fit_s"] = update.pop("gp_fit_s")
        self.update = update

    def register(self, trainer: Trainer, name: str = "run_state") -> None:
        trainer.register_module(name, self)


class WarmupPolicy(TensorDictModuleBase):
    """Uniform random actions for the first ``J`` real episodes, then ``actor``.

    Args:
        actor: the learned policy (a TensorDict module writing the action).
        action_spec: the real env's action spec (sampled uniformly while warming up).
        state: the run's :class:`RunState` (which episode is being collected).
    """

    def __init__(self, actor: TensorDictModuleBase, action_spec, state: RunState) -> None:
        super().__init__()
        self.actor = actor
        self.action_spec = action_spec
        self.state = state
        self.in_keys = actor.in_keys
        self.out_keys = actor.out_keys

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.state.collecting_random:  # a Python int comparison, once per real step
            return tensordict.set(self.out_keys[0], self.action_spec.rand())
        return self.actor(tensordict)


class ModelRefit(TrainerHookBase):
    """Before the policy steps: refit the dynamics model on all data, redraw paths and starts.

    Args:
        state: the :class:`RunState`.
        model: the dynamics model (:class:`~torchrl_safetraj.models.base.DynamicsModel`:
            ``fit(tensordict)``), e.g. the GP (warm-started) or the ensemble.
        replay_buffer: all real transitions so far.
        model_env: the imagined env (a ``PathwiseModelEnv``, possibly transformed).
        task: the task (its initial-state distribution).
        fixed_samples: one draw of paths and start states for all K steps.
        stats: the update's :class:`~.metrics.UpdateStats`, reset here.
        on_start: called with the fit time once the model is ready (e.g. to restart the
            learning-rate schedule, :func:`restart_lr_schedule`, and the progress display).
    """

    def __init__(
        self,
        *,
        state: RunState,
        model,
        replay_buffer,
        model_env,
        task: Task,
        fixed_samples: bool,
        stats: UpdateStats,
        on_start: Callable[[float], None] | None = None,
    ) -> None:
        self.state = state
        self.model = model
        self.replay_buffer = replay_buffer
        self.model_env = model_env
        self.base_env = model_env.base_env if hasattr(model_env, "base_env") else model_env
        self.task = task
        self.fixed_samples = fixed_samples
        self.stats = stats
        self.on_start = on_start
        self.start: TensorDict | None = None
        self.started = 0.0

    def __call__(self) -> None:
        if not self.state.updating:
            return
        tic = time.perf_counter()
        self.model.fit(self.replay_buffer[:])
        fit_s = time.perf_counter() - tic
        self.stats.reset()
        self.state.update = {"model_fit_s": fit_s, "num_data": len(self.replay_buffer)}
        # the paths of the previous fit are stale: draw from the new one
        self.base_env.resample()
        num_paths = self.base_env.num_paths
        self.start = TensorDict(batch_size=[num_paths])
        if self.fixed_samples:
            p0 = self.task.initial_distribution(dtype=self.base_env.dtype)
            self.start.set("observation", p0.sample((num_paths,)))
        if self.on_start is not None:
            self.on_start(fit_s)
        self.started = time.perf_counter()

    def start_states(self, batch: TensorDictBase) -> TensorDictBase:
        """The loss input of a policy step.

        Raises:
            StopIteration: when no update follows this episode (the Trainer's signal to end
                the optimisation loop; a ``None`` would pass the episode itself on).
        """
        if not self.state.updating:
            raise StopIteration
        return self.start.clone()

    def register(self, trainer: Trainer, name: str = "model_refit") -> None:
        trainer.register_op("pre_optim_steps", self)
        trainer.register_op("process_optim_batch", self.start_states)


class GoalFeedbackLQR(TrainerHookBase):
    """After every refit: the policy's goal feedback gain is the LQR gain of the new model.

    The model's mean delta is linearised at the task's goal state and the middle of the
    action range (:func:`~torchrl_safetraj.modules.feedback.linearise`), and
    :func:`~torchrl_safetraj.modules.feedback.lqr_gain` over the task's horizon with its
    ``goal_state_cost`` and ``goal_action_cost`` gives the gain the update starts from (Adam
    refines it with the rest of the policy). A linearisation far from every datum is the
    prior's and means nothing (on the cart-pole, gains of 3-72 N/rad against the true 30), so
    until the data hold ``min_states`` states where the feedback's gate is above 1/2 the gain
    is zero and frozen for the update (Adam would otherwise move it at full step size on the
    tiny gradients of trajectories that pass the goal's edge), and the policy is the RBF
    network alone. The count goes into the update's ``goal_states`` column.

    The gain belongs to the model, not to a policy: when :class:`UpdateGuard` falls back to
    :class:`LastSafePolicy` (an older policy, with the gain of an older model), :meth:`apply`
    puts this update's gain back. It is checkpointed, so a resumed update keeps it.

    Args:
        state: the :class:`RunState`.
        model: the dynamics model (``predict(observation, action)``), fitted before this runs.
        feedback: the policy's :class:`~torchrl_safetraj.modules.feedback.GoalFeedback`.
        replay_buffer: all real transitions so far.
        task: the task (its LQR costs, horizon and action bounds).

    Keyword Args:
        min_states: data states inside the gate needed before the model's gain is used.
    """

    def __init__(
        self,
        *,
        state: RunState,
        model,
        feedback: GoalFeedback,
        replay_buffer,
        task: Task,
        min_states: int = 5,
    ) -> None:
        self.state = state
        self.model = model
        self.feedback = feedback
        self.replay_buffer = replay_buffer
        self.task = task
        self.min_states = min_states
        self.gain: torch.Tensor | None = None  # this update's gain; None before the first
        self.learned = False  # whether this update learns it (the model's gain is used)

    def __call__(self) -> None:
        if not self.state.updating:
            return
        obs = self.replay_buffer[:]["observation"].to(self.feedback.goal)
        near = int((self.feedback.gate(obs) > 0.5).sum())
        self.state.update["goal_states"] = near
        self.learned = near >= self.min_states
        gain = torch.zeros_like(self.feedback.gain)
        if self.learned:
            dtype = self.model.dtype
            action = ((self.task.action_low + self.task.action_high) / 2).to(dtype)
            A, B = linearise(self.model, self.feedback.goal.to(dtype), action)
            Q = torch.diag(self.task.goal_state_cost).to(A)
            R = torch.diag(self.task.goal_action_cost).to(A)
            gain = lqr_gain(A, B, Q, R, horizon=self.task.horizon)
        self.gain = gain.to(self.feedback.gain)
        self.apply()

    def apply(self) -> None:
        """Sets the policy's gain to this update's; it is learned only if the model's is used."""
        if self.gain is None:
            return
        with torch.no_grad():
            self.feedback.gain.copy_(self.gain)
        self.feedback.gain.requires_grad_(self.learned)

    def state_dict(self) -> dict[str, Any]:
        return {"gain": self.gain, "learned": self.learned}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.gain, self.learned = state_dict["gain"], state_dict["learned"]
        self.feedback.gain.requires_grad_(self.learned)  # the value is the policy's checkpoint

    def register(self, trainer: Trainer, name: str = "goal_feedback_lqr") -> None:
        trainer.register_op("pre_optim_steps", self)
        trainer.register_module(name, self)


class LastSafePolicy(TrainerHookBase):
    """The parameters of the last learned policies that ran a real episode without violation,
    and that succeeded.

    The way out of the state no policy step can leave: when the model rejects the current
    policy from every start (after a real episode broke the constraint, its data make the
    model sure of it), the update starts again from the last policy that the *real* system
    showed to be safe (:class:`UpdateGuard`'s ``fallback``, :meth:`restore`). Until a learned
    policy has run a safe episode, that is the policy as it was built, which must itself be
    safe (both tasks' initial policies act zero: the cart-pole's zero force, the Panda's zero
    joint residuals): a run whose first learned policy violated otherwise skipped every later
    update, the model rejecting that policy from every start (measured: 8 of 8 episodes
    violating, docs/notes/2026-12-22-gp-restart.md).

    :meth:`restore_success` is :class:`ExplosionGuard`'s fall-back: the last learned policy
    whose real episode succeeded without violation (before any, the last safe one).
    Checkpointed with the Trainer.

    Args:
        policy: the policy module whose ``state_dict`` is kept and restored; its parameters
            now are the first ones kept.
    """

    def __init__(self, policy: torch.nn.Module) -> None:
        self.policy = policy
        self.saved: dict[str, torch.Tensor] | None = state_copy(policy)
        self.succeeded: dict[str, torch.Tensor] | None = None
        self.succeeded_episode: int | None = None  # the episode the succeeded policy ran

    def record(self, row: dict) -> None:
        """Keeps the policy's parameters if ``row`` (a metrics row) is a safe learned episode,
        and separately if that episode also succeeded."""
        if row["phase"] == "policy" and not row["violation"]:
            self.saved = state_copy(self.policy)
            if row["success"]:
                self.succeeded = self.saved
                self.succeeded_episode = int(row["episode"])

    def restore(self) -> bool:
        """Loads the last safe parameters into the policy; ``False`` if there are none (a
        checkpoint of an older safetraj, written before any safe episode)."""
        if self.saved is None:
            return False
        self.policy.load_state_dict(self.saved)
        return True

    def restore_success(self) -> bool:
        """Loads the last succeeded parameters (else the last safe ones) into the policy."""
        if self.succeeded is None:
            return self.restore()
        self.policy.load_state_dict(self.succeeded)
        return True

    def state_dict(self) -> dict[str, Any]:
        return {
            "saved": self.saved,
            "succeeded": self.succeeded,
            "succeeded_episode": self.succeeded_episode,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.saved = state_dict["saved"]
        self.succeeded = state_dict["succeeded"]
        self.succeeded_episode = state_dict["succeeded_episode"]

    def register(self, trainer: Trainer, name: str = "last_safe_policy") -> None:
        trainer.register_module(name, self)


class PolicyStepper(DefaultOptimizationStepper):
    """TorchRL's default step (loss, backward, clip, Adam), recording the loss outputs.

    A step whose gradient norm is not finite (a 50-step pathwise gradient can overflow)
    drops the gradient instead of letting ``clip_grad_norm_`` turn every parameter into NaN:
    Adam then skips the step. Such steps are counted in ``nonfinite_grads``. So does a step
    whose finite norm ``accept`` refuses (:meth:`ExplosionGuard.accept`). What to do about a
    step whose rollout kept no trajectory is :class:`UpdateGuard`'s business.

    Args:
        stats: where each step's outputs go (:class:`~.metrics.UpdateStats`).
        on_step: called with each step's detached outputs (progress display).
        accept: called with each finite gradient norm (before clipping); ``False`` drops
            that step's gradient. ``None``: every finite gradient is used.
    """

    def __init__(
        self,
        stats: UpdateStats,
        on_step: Callable[[TensorDictBase], None] | None = None,
        *,
        accept: Callable[[float], bool] | None = None,
    ) -> None:
        super().__init__(loss_components=["loss_objective"])
        self.stats = stats
        self.on_step = on_step
        self.accept = accept

    def _compute_and_clip_grad_norm(
        self, optimizer: optim.Optimizer, clip_grad_norm: bool, clip_norm: float | None
    ) -> float:
        norm = DefaultOptimizationStepper._compute_and_clip_grad_norm(
            optimizer, clip_grad_norm, clip_norm
        )
        if not math.isfinite(norm) or (self.accept is not None and not self.accept(norm)):
            for group in optimizer.param_groups:
                for param in group["params"]:
                    param.grad = None
        self._norm = norm
        return norm

    def step(self, trainer: Trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        out = super().step(trainer, sub_batch)
        # TorchRL stores the norm with torch.tensor(float): float32, so a finite float64 norm
        # above 3e38 (panda, 50 steps) would read as inf; keep it in float64
        out["grad_norm"] = torch.tensor(self._norm, dtype=torch.float64)
        self.stats.add(out)
        if self.on_step is not None:
            self.on_step(out)
        return out


class UpdateGuard(TrainerHookBase):
    """Keeps rejection sampling from freezing the policy where no imagined trajectory is kept.

    The rejection estimator averages the kept trajectories only, so nothing in it stops an
    Adam step from moving the policy to parameters whose rollouts (re-draws included) keep
    none; from there no gradient exists, and without these rules the rest of the update and
    every later one are skipped (measured on the cart-pole: docs/train.md). Three rules:

    - **Undo** (after each step, ``post_optim``): a step whose rollout kept no trajectory, or
      fewer than a fraction ``min_kept_fraction`` of them, is undone: the parameters go back
      to the last ones of this update whose rollout kept enough, and the next step starts
      there with fresh samples. The estimator is blind to how many trajectories it drops,
      so a policy the model predicts to violate from most starts can still score high on
      its few lucky draws; on the cart-pole such policies broke the bound in the next real
      episode (docs/notes/2026-12-17-reward-width.md). The threshold is a chance constraint
      on the predicted violation rate: it changes which parameters are kept, never which
      trajectories the estimate averages. An update's first step forgets the previous one.
    - **Fall-back** (before each step, ``process_optim_batch``): if the last
      ``skip_patience`` steps kept too few (nothing, or less than ``min_kept_fraction``) and
      no step of the update kept enough, ``fallback`` is called (e.g.
      :meth:`LastSafePolicy.restore`, the last policy the real system showed to be safe),
      until it replaces the policy once per update; the update goes on from there. Steps
      that keep a few lucky trajectories count as too few: on the cart-pole, 9 updates that
      kept 0.2-2.3 % of their trajectories and so never fell back were each followed by a
      violating real episode (docs/notes/2026-12-20-more-paths-fixed-samples.md).
    - **Patience**: after ``skip_patience`` steps in a row that kept nothing the update
      ends, since without a gradient the policy cannot change and only the next real
      episode's data can help.

    Args:
        stats: the update's :class:`~.metrics.UpdateStats` (read; the fall-backs counted).
        params: the policy parameters the undo restores.

    Keyword Args:
        skip_patience: steps in a row without a kept trajectory before the update ends.
        min_kept_fraction: in ``[0, 1)``; ``0`` (default) undoes only steps that keep nothing.
        fallback: see above; ``None``: the update just ends.
    """

    def __init__(
        self,
        stats: UpdateStats,
        params,
        *,
        skip_patience: int,
        min_kept_fraction: float = 0.0,
        fallback: Callable[[], bool] | None = None,
    ) -> None:
        if not 0.0 <= min_kept_fraction < 1.0:
            raise ValueError(
                f"UpdateGuard: min_kept_fraction must be in [0, 1), got {min_kept_fraction!r}."
            )
        self.stats = stats
        self.params = list(params)
        self.skip_patience = skip_patience
        self.min_kept_fraction = min_kept_fraction
        self.fallback = fallback
        self.last_kept: list[torch.Tensor] | None = None  # the undo point
        self._evaluated: list[torch.Tensor] = []
        self.infeasible_in_a_row = 0  # steps in a row that kept too few (see min_kept_fraction)
        self.empty_in_a_row = 0  # steps in a row that kept nothing

    def before_step(self, batch: TensorDictBase) -> TensorDictBase:
        """Ends the update when patience is out (``StopIteration``), else records the
        parameters the coming step evaluates; passes ``batch`` on."""
        stats = self.stats
        if stats.steps == 0:
            self.last_kept = None
            self.infeasible_in_a_row = self.empty_in_a_row = 0
        if (
            self.infeasible_in_a_row >= self.skip_patience
            and self.last_kept is None  # no step of this update kept enough
            and stats.safe_fallbacks == 0
        ):
            self._fall_back()
        if self.empty_in_a_row >= self.skip_patience:
            raise StopIteration
        self._evaluated = [p.detach().clone() for p in self.params]
        return batch

    def after_step(self) -> None:
        """Keeps the evaluated parameters as the undo point, or undoes the step."""
        stats = self.stats
        if stats.last_num_kept > 0 and stats.last_kept_fraction >= self.min_kept_fraction:
            self.last_kept = self._evaluated
            self.infeasible_in_a_row = self.empty_in_a_row = 0
            return
        self.infeasible_in_a_row += 1
        self.empty_in_a_row = self.empty_in_a_row + 1 if stats.last_num_kept == 0 else 0
        if self.last_kept is not None:
            with torch.no_grad():
                for param, kept in zip(self.params, self.last_kept, strict=True):
                    param.copy_(kept)

    def _fall_back(self) -> bool:
        if self.fallback is None or not self.fallback():
            return False
        self.stats.safe_fallbacks += 1
        self.infeasible_in_a_row = self.empty_in_a_row = 0
        return True

    def register(self, trainer: Trainer, name: str = "update_guard") -> None:
        """Register after :class:`ModelRefit` (its start states come first) and before
        other ``post_optim`` hooks (they then see the undone parameters)."""
        trainer.register_op("process_optim_batch", self.before_step)
        trainer.register_op("post_optim", self.after_step)


class ExplosionGuard(TrainerHookBase):
    """Protects a run from updates whose gradients explode, whatever the cause.

    A pathwise gradient through ``T`` imagined steps is a product of ``T`` path Jacobians;
    where a model's paths turn steep (a kink in the data, a drifted fit) it grows by orders
    of magnitude within a step or two, and clipping bounds only its length: the direction is
    then that of the one path that blew up, and the Adam steps that follow walk a policy that
    worked away from the target (docs/panda_model.md#late-collapse). Two rules, judged against
    the run's own recent gradients:

    - **Drop** (the stepper's ``accept``): a step whose gradient norm (before clipping)
      exceeds ``factor`` times the median of the last ``window`` accepted norms has its
      gradient dropped (no Adam step), counted in ``exploded_steps``. Until ``min_history``
      norms are in, every finite gradient is accepted.
    - **Fall back** (before each step, ``process_optim_batch``): once ``patience`` steps of
      an update exploded, the update ends with ``fallback`` (e.g.
      :meth:`LastSafePolicy.restore_success`, the last policy the real system showed to
      succeed), counted in ``explosion_fallbacks`` and reported to ``on_fallback``.

    Checkpointed with the Trainer (the recent norms).

    Args:
        stats: the update's :class:`~.metrics.UpdateStats` (the counts are written there).

    Keyword Args:
        factor: how many times the recent median a norm must exceed to count as exploded.
        window: accepted norms the median is taken over (across updates).
        min_history: accepted norms needed before any norm is judged.
        patience: exploded steps in one update before it falls back and ends.
        fallback: restores a policy; returns whether it did (``None``: the update just ends).
        on_fallback: called with ``(largest norm, recent median)`` when an update falls back.

    Examples:
        >>> stats = UpdateStats()
        >>> guard = ExplosionGuard(stats, factor=100.0, min_history=3, patience=1)
        >>> [guard.accept(norm) for norm in (0.1, 0.2, 0.1, 5.0, 50.0)]
        [True, True, True, True, False]
        >>> stats.exploded_steps
        1
        >>> guard.before_step("batch")
        Traceback (most recent call last):
        ...
        StopIteration
    """

    def __init__(
        self,
        stats: UpdateStats,
        *,
        factor: float = 100.0,
        window: int = 300,
        min_history: int = 60,
        patience: int = 3,
        fallback: Callable[[], bool] | None = None,
        on_fallback: Callable[[float, float], None] | None = None,
    ) -> None:
        if not factor > 1.0 or window < 1 or min_history < 1 or patience < 1:
            raise ValueError(
                f"ExplosionGuard: factor must be > 1 and window, min_history, patience >= 1, "
                f"got {factor!r}, {window!r}, {min_history!r}, {patience!r}."
            )
        self.stats = stats
        self.factor = float(factor)
        self.window = window
        self.min_history = min_history
        self.patience = patience
        self.fallback = fallback
        self.on_fallback = on_fallback
        self.norms: deque[float] = deque(maxlen=window)  # the latest accepted nonzero norms
        self.largest = 0.0  # the largest exploded norm of the update

    @property
    def reference(self) -> float:
        """The median of the recent accepted norms (``nan`` before ``min_history``)."""
        if len(self.norms) < self.min_history:
            return math.nan
        ordered = sorted(self.norms)
        return ordered[(len(ordered) - 1) // 2]

    def accept(self, norm: float) -> bool:
        """Whether a step's finite gradient norm is used; records it if so (a zero norm, a
        step that kept no trajectory, is used but not recorded)."""
        reference = self.reference
        if not norm > self.factor * reference:  # also True while the reference is nan
            if norm > 0:
                self.norms.append(norm)
            return True
        if self.stats.exploded_steps == 0:
            self.largest = 0.0
        self.stats.exploded_steps += 1
        self.largest = max(self.largest, norm)
        return False

    def before_step(self, batch: TensorDictBase) -> TensorDictBase:
        """Ends the update (``StopIteration``) once ``patience`` of its steps exploded,
        after the fall-back; passes ``batch`` on."""
        if self.stats.exploded_steps < self.patience:
            return batch
        if self.fallback is not None and self.fallback():
            self.stats.explosion_fallbacks += 1
            if self.on_fallback is not None:
                self.on_fallback(self.largest, self.reference)
        raise StopIteration

    def state_dict(self) -> dict[str, Any]:
        return {"norms": list(self.norms)}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.norms = deque((float(n) for n in state_dict["norms"]), maxlen=self.window)

    def register(self, trainer: Trainer, name: str = "explosion_guard") -> None:
        """Register before :class:`UpdateGuard` (an update that ends here takes no step)."""
        trainer.register_op("process_optim_batch", self.before_step)
        trainer.register_module(name, self)


def make_lr_schedule(optimizer: optim.Optimizer, *, decay: float, steps: int) -> LRSchedulerHook:
    """TorchRL's :class:`~torchrl.trainers.LRSchedulerHook` on an ``ExponentialLR``: the
    learning rate falls by ``decay`` over ``steps`` policy steps (stepped after each,
    ``interval="optim"``). Call :func:`restart_lr_schedule` at the start of every update.

    Examples:
        >>> param = torch.nn.Parameter(torch.zeros(1))
        >>> optimizer = torch.optim.Adam([param], lr=0.01)
        >>> hook = make_lr_schedule(optimizer, decay=0.1, steps=2)
        >>> for _ in range(2):  # a policy step, then the schedule
        ...     optimizer.step()
        ...     hook()
        >>> round(optimizer.param_groups[0]["lr"], 6)
        0.001
        >>> restart_lr_schedule(hook); optimizer.param_groups[0]["lr"]
        0.01
    """
    gamma = decay ** (1.0 / max(steps, 1))
    return LRSchedulerHook(ExponentialLR(optimizer, gamma), interval="optim")


def restart_lr_schedule(hook: LRSchedulerHook) -> None:
    """Puts ``hook``'s schedule back at its first step: every group at its initial rate."""
    scheduler = hook.scheduler
    scheduler.last_epoch = 0
    for group, lr in zip(scheduler.optimizer.param_groups, scheduler.base_lrs, strict=True):
        group["lr"] = lr


class RewardWidthSchedule(TrainerHookBase):
    """Graduated optimisation: the imagined reward starts wide and narrows to the task's.

    At the paper's cart-pole width (0.25 m) the hanging pole earns ``exp(-8)`` per step and
    its gradient is swamped by the bound penalty's, so Adam from the still policy waited
    300-700 steps even on the true dynamics; from a wide reward (same maximiser, the tip on
    the target) every one of 12 policies left the still start within 100-200 steps
    (docs/notes/2026-12-17-reward-width.md). The width goes linearly from ``initial`` to the
    task's over the first ``steps`` policy steps of every update, then stays at the task's,
    so the last steps, and the ``expected_return`` they report, score the paper's objective.
    Only the reward changes: the penalty and the rejection of violating trajectories do not.

    With ``updates = n`` only the first ``n`` updates start wide: once a policy has left
    the still start, the task's reward has a gradient of its own, and a wide one barely
    tells a hold from a near-miss (at 1 m a swing to ``0.9 pi`` scores 0.99 of a hold).

    :meth:`reset` starts the schedule (called before every update with its index); the hook
    runs after every policy step (``post_optim``).

    Args:
        model_env: the :class:`~torchrl_safetraj.envs.model_env.PathwiseModelEnv` (its
            ``reward_width`` is set).

    Keyword Args:
        initial: the width of the first step, ``> 0``.
        steps: policy steps from ``initial`` to the task's width (``0``: no schedule).
        updates: how many updates, from the first, run the schedule (``None``: all).
    """

    def __init__(
        self, model_env, *, initial: float, steps: int, updates: int | None = None
    ) -> None:
        if updates is not None and (isinstance(updates, bool) or not isinstance(updates, int)):
            raise ValueError(
                f"RewardWidthSchedule: updates must be an int or None, got {updates!r}."
            )
        self.env = model_env
        self.initial = float(initial)
        self.final = float(model_env.task.reward_width)
        self.steps = steps
        self.updates = updates
        self.step = 0
        self.active = True

    def _apply(self) -> None:
        if not self.active or self.step >= self.steps:
            self.env.reward_width = None  # the task's own, exactly
            return
        frac = self.step / self.steps
        self.env.reward_width = self.initial + frac * (self.final - self.initial)

    def reset(self, update: int = 0) -> None:
        """Restarts the schedule for update number ``update`` (0 is the run's first)."""
        self.step = 0
        self.active = self.updates is None or update < self.updates
        self._apply()

    def __call__(self) -> None:
        self.step += 1
        self._apply()

    def register(self, trainer: Trainer, name: str = "reward_width") -> None:
        trainer.register_op("post_optim", self)


class EpisodeLog(TrainerHookBase):
    """Scores each real episode and hands its metrics row to ``write``.

    The row joins the episode's own metrics with the stats of the policy update that
    preceded it (empty for the random episodes). When the last episode is in, the Trainer
    is asked to stop.

    Args:
        state: the :class:`RunState`.
        task: the task.
        write: called with each row (a dict over :data:`~.metrics.METRIC_COLUMNS`).
    """

    def __init__(self, *, state: RunState, task: Task, write: Callable[[dict], None]) -> None:
        self.state = state
        self.task = task
        self.write = write
        self.trainer: Trainer | None = None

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
        refit: the :class:`ModelRefit` hook (start time of the update).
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
    "EpisodeLog",
    "ExplosionGuard",
    "GoalFeedbackLQR",
    "LastSafePolicy",
    "ModelRefit",
    "PolicyEvaluation",
    "PolicyStepper",
    "RewardWidthSchedule",
    "RunState",
    "UpdateGuard",
    "WarmupPolicy",
    "make_lr_schedule",
    "restart_lr_schedule",
    "state_copy",
]
