"""The policy an update hands to the real system: the best one it visited, not the last.

A policy update is a local search on a non-convex objective, and its last step need not be
its best: on the cart-pole an update once went from a swinging policy scoring 15 to a still one
scoring 2.5, and the run stood still from there (docs/notes/2026-12-20-best-imagined-policy.md).
:class:`BestImaginedPolicy` scores the parameters before the first step and every few steps on
the update's own imagined sample, and loads the best at the end.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_safetraj.objectives.pilco import PILCOLoss
from torchrl_safetraj.trainers.bookkeeping import RunState, state_copy
from torchrl_safetraj.trainers.metrics import UpdateStats
from torchrl_safetraj.trainers.refit import ModelRefit


class BestImaginedPolicy(TrainerHookBase):
    """Ends every policy update with the best-scoring parameters it visited.

    Before the first policy step and after every ``interval``-th one (after
    :class:`~.search_rules.UpdateGuard` has undone a step that kept too few trajectories), the
    current parameters are scored by one imagined rollout without a graph
    (:meth:`~torchrl_safetraj.objectives.PILCOLoss.imagined_returns`) from the update's start
    states, at the task's own reward width (not the widened one of
    :class:`~.schedules.RewardWidthSchedule`). The score is the kept trajectories' return summed
    and divided by all ``P`` of them: the paper's Eq. 8 estimate ``J`` times the kept
    fraction, as if a rejected trajectory earned nothing, so a violating trajectory never
    adds to a score and of two policies with the same ``J`` the one the model predicts safe
    from more starts wins. Parameters compete only if they keep at least
    ``min_kept_fraction`` of the trajectories (the guard's chance constraint). Outside mode
    ``"rejection"`` every trajectory is kept and the score is ``J``. After the last step the
    winner is loaded into the policy and the step it was scored at goes into the update's
    ``selected_step`` column (0: the update's start, which is the previous policy with this
    update's goal feedback gain). If no parameters qualified, the policy stays where the
    steps left it.

    With ``fixed_samples`` (:class:`~.refit.ModelRefit`) every score of an update meets the
    same functions and start states, so scores differ by the policy only. The candidates'
    best is checkpointed; a resumed update draws fresh paths and re-scores it on them.

    Args:
        loss: the update's :class:`~torchrl_safetraj.objectives.PILCOLoss`.
        policy: the module whose ``state_dict`` is kept and loaded (the loss's actor's).
        refit: the :class:`~.refit.ModelRefit` hook (the update's start states).
        stats: the update's :class:`~.metrics.UpdateStats` (its step count).
        state: the :class:`~.bookkeeping.RunState`.

    Keyword Args:
        interval: policy steps between scores, ``>= 1``.
        min_kept_fraction: in ``[0, 1)``; the least kept fraction of a candidate.

    Raises:
        ValueError: for an ``interval`` below 1 or a ``min_kept_fraction`` outside ``[0, 1)``.
    """

    def __init__(
        self,
        loss: PILCOLoss,
        policy: torch.nn.Module,
        *,
        refit: ModelRefit,
        stats: UpdateStats,
        state: RunState,
        interval: int,
        min_kept_fraction: float = 0.0,
    ) -> None:
        if isinstance(interval, bool) or not isinstance(interval, int) or interval < 1:
            raise ValueError(
                f"BestImaginedPolicy: interval must be an int >= 1 (policy steps between "
                f"scores), got {interval!r}."
            )
        if not 0.0 <= min_kept_fraction < 1.0:
            raise ValueError(
                f"BestImaginedPolicy: min_kept_fraction must be in [0, 1), got "
                f"{min_kept_fraction!r}."
            )
        self.loss = loss
        self.policy = policy
        self.refit = refit
        self.stats = stats
        self.state = state
        self.interval = interval
        self.min_kept_fraction = min_kept_fraction
        self.best: dict[str, torch.Tensor] | None = None
        self.best_score = -math.inf
        self.best_step = -1
        self._scored_at = -1  # the step count of the latest score

    def score(self) -> tuple[float, float]:
        """The current parameters' score at the task's reward width (``-inf`` if nothing
        is kept) and their kept fraction, on the update's start states."""
        base_env = self.refit.base_env
        with torch.no_grad(), base_env.widened(None):
            returns, kept = self.loss.imagined_returns(self.refit.start.clone())
        num_kept = int(kept.sum())
        value = float(returns[kept].sum() / kept.numel()) if num_kept else -math.inf
        return value, num_kept / kept.numel()

    def consider(self) -> None:
        """Scores the current parameters and keeps them if they are the best so far."""
        step = self.stats.steps
        self._scored_at = step
        value, kept_fraction = self.score()
        qualifies = kept_fraction > 0 and kept_fraction >= self.min_kept_fraction
        if qualifies and value > self.best_score:
            self.best_score, self.best_step = value, step
            self.best = state_copy(self.policy)

    def start(self) -> None:
        """``pre_optim_steps`` (after the refit and the goal feedback): forgets the last
        update's candidates and scores the start."""
        if not self.state.updating:
            return
        self.best, self.best_score, self.best_step = None, -math.inf, -1
        self.consider()

    def after_step(self) -> None:
        if self.stats.steps % self.interval == 0:
            self.consider()

    def finish(self) -> None:
        """``post_steps``: scores the last parameters, then loads the best."""
        if not self.state.updating or not self.state.update:
            return
        if self.stats.explosion_fallbacks:  # the ExplosionGuard restored a real success
            self.state.update["selected_step"] = math.nan
            return
        if self._scored_at != self.stats.steps:
            self.consider()
        if self.best is not None:
            self.policy.load_state_dict(self.best)
        self.state.update["selected_step"] = self.best_step if self.best is not None else math.nan

    def rescore(self) -> None:
        """Scores the kept best again (after a resume drew fresh paths), leaving the policy
        as it is."""
        if self.best is None:
            return
        current = state_copy(self.policy)
        self.policy.load_state_dict(self.best)
        value, _ = self.score()
        self.policy.load_state_dict(current)
        self.best_score = value

    def state_dict(self) -> dict[str, Any]:
        return {
            "best": self.best,
            "best_score": self.best_score,
            "best_step": self.best_step,
            "scored_at": self._scored_at,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.best = state_dict["best"]
        self.best_score = float(state_dict["best_score"])
        self.best_step = int(state_dict["best_step"])
        self._scored_at = int(state_dict["scored_at"])

    def register(self, trainer: Trainer, name: str = "best_imagined_policy") -> None:
        """Registers :meth:`start`, :meth:`after_step` and :meth:`finish`; in a run, at their
        places in :data:`~.stages.RUN_HOOKS` (after :class:`~.refit.GoalFeedbackLQR`: the start
        is scored with this update's gain; after :class:`~.search_rules.UpdateGuard`: undone
        steps are scored undone; before ``UpdateWeights``: the collector gets the winner)."""
        trainer.register_op("pre_optim_steps", self.start)
        trainer.register_op("post_optim", self.after_step)
        trainer.register_op("post_steps", self.finish)
        trainer.register_module(name, self)


__all__ = ["BestImaginedPolicy"]
