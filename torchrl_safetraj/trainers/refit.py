"""The start of every policy update: the refitted model, its paths, start states, goal gain.

:class:`ModelRefit` refits the dynamics model on all real data and redraws the imagined
env's paths (and start states); :class:`GoalFeedbackLQR` then sets the policy's goal feedback
gain from the refitted model. Both run at ``pre_optim_steps``, in the order of :mod:`.stages`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_safetraj.modules.feedback import GoalFeedback, linearise, lqr_gain
from torchrl_safetraj.tasks.base import Task
from torchrl_safetraj.trainers.bookkeeping import RunState
from torchrl_safetraj.trainers.metrics import UpdateStats


class ModelRefit(TrainerHookBase):
    """Before the policy steps: refit the dynamics model on all data, redraw paths and starts.

    Args:
        state: the :class:`~.bookkeeping.RunState`.
        model: the dynamics model (:class:`~torchrl_safetraj.models.base.DynamicsModel`:
            ``fit(tensordict)``), e.g. the GP (warm-started) or the ensemble.
        replay_buffer: all real transitions so far.
        model_env: the imagined env (a ``PathwiseModelEnv``, possibly transformed).
        task: the task (its initial-state distribution).
        fixed_samples: one draw of paths and start states for all K steps.
        stats: the update's :class:`~.metrics.UpdateStats`, reset here.
        on_start: called with the fit time once the model is ready (e.g. to restart the
            learning-rate schedule, :func:`~.schedules.restart_lr_schedule`, and the progress display).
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

    The gain belongs to the model, not to a policy: when :class:`~.search_rules.UpdateGuard` falls back
    to :class:`~.search_rules.LastSafePolicy` (an older policy, with the gain of an older model), :meth:`apply`
    puts this update's gain back. It is checkpointed, so a resumed update keeps it.

    Args:
        state: the :class:`~.bookkeeping.RunState`.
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


__all__ = ["GoalFeedbackLQR", "ModelRefit"]
