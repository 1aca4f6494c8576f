"""The rules that keep the policy search going where its gradient would stall or explode.

:class:`UpdateGuard` keeps rejection sampling from freezing the policy where every imagined
trajectory is rejected: it undoes a step that leads there, and an update rejected from its
first step restarts from :class:`LastSafePolicy` (the last learned policy that ran a real
episode without violation; before any, the initial policy). :class:`ExplosionGuard` drops a
step whose gradient norm explodes against the run's recent ones, and ends an update with too
many of them on the last policy that succeeded. Their order among the loop's hooks (the
explosion guard before the update guard: an update it ends takes no step) is
:data:`~.stages.RUN_HOOKS`.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_safetraj.trainers.bookkeeping import state_copy
from torchrl_safetraj.trainers.metrics import UpdateStats


class LastSafePolicy(TrainerHookBase):
    """The parameters of the last learned policies that ran a real episode without violation,
    and that succeeded.

    The way out of the state no policy step can leave: when the model rejects the current
    policy from every start (after a real episode broke the constraint, its data make the
    model sure of it), the update starts again from the last policy that the *real* system
    showed to be safe (:class:`UpdateGuard`'s ``fallback``, :meth:`restore`). Until a learned
    policy has run a safe episode, that is the policy as it was built, which must itself be
    safe (both tasks' initial policies act zero: the cart-pole's zero force, the Panda's zero
    joint residuals): otherwise a run whose first learned policy violated skips every later
    update, the model rejecting that policy from every start
    (docs/notes/2026-12-22-gp-restart.md).

    :meth:`restore_success` is :class:`ExplosionGuard`'s fall-back: the last learned policy
    whose real episode succeeded without violation (before any, the last safe one).
    Checkpointed with the Trainer.

    Args:
        policy: the policy module whose ``state_dict`` is kept and restored; its parameters
            now are the first ones kept.
    """

    def __init__(self, policy: torch.nn.Module) -> None:
        self.policy = policy
        self.saved: dict[str, torch.Tensor] = state_copy(policy)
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
        """Loads the last safe parameters into the policy; ``True`` (there always are some:
        the built policy's), as :class:`UpdateGuard`'s ``fallback`` returns."""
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
        """Loads the kept parameters.

        Raises:
            ValueError: without safe parameters (a checkpoint of another version): the
                checkpoint load refuses it (``RunCheckpoints.load``).
        """
        if state_dict["saved"] is None:
            raise ValueError("the saved last safe policy has no parameters")
        self.saved = state_dict["saved"]
        self.succeeded = state_dict["succeeded"]
        self.succeeded_episode = state_dict["succeeded_episode"]

    def register(self, trainer: Trainer, name: str = "last_safe_policy") -> None:
        trainer.register_module(name, self)


class UpdateGuard(TrainerHookBase):
    """Keeps rejection sampling from freezing the policy where no imagined trajectory is kept.

    The rejection estimator averages the kept trajectories only, so nothing in it stops an
    Adam step from moving the policy to parameters whose rollouts (re-draws included) keep
    none; from there no gradient exists, and without these rules the rest of the update and
    every later one are skipped
    (docs/notes/2026-12-cartpole-study.md#the-two-safeguards-and-what-they-did). Three rules:

    - **Undo** (after each step, ``post_optim``): a step whose rollout kept no trajectory, or
      fewer than a fraction ``min_kept_fraction`` of them, is undone: the parameters go back
      a fraction ``undo_fraction`` of the way from the ones that rollout evaluated to the
      last ones of this update whose rollout kept enough, and the next step starts there.
      Going back all the way (``1``) can repeat one failed move for the rest of the update:
      with ``fixed_samples`` the step from the restored parameters is the same one, undone
      again (docs/notes/2026-12-25-backtracking-undo.md); going back halfway is a
      backtracking line search, each failure halving the move until a point keeps enough.
      The estimator is blind to how many trajectories it drops, so a policy the model
      predicts to violate from most starts can still score high on its few lucky draws; on
      the cart-pole such policies broke the bound in the next real episode
      (docs/notes/2026-12-17-reward-width.md). The threshold is a chance constraint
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
        undo_fraction: in ``(0, 1]``; how far an undo goes back (``1``, default: all the way).
        fallback: see above; ``None``: the update just ends.

    Raises:
        ValueError: for a ``min_kept_fraction`` outside ``[0, 1)`` or an ``undo_fraction``
            outside ``(0, 1]``.
    """

    def __init__(
        self,
        stats: UpdateStats,
        params,
        *,
        skip_patience: int,
        min_kept_fraction: float = 0.0,
        undo_fraction: float = 1.0,
        fallback: Callable[[], bool] | None = None,
    ) -> None:
        if not 0.0 <= min_kept_fraction < 1.0:
            raise ValueError(
                f"UpdateGuard: min_kept_fraction must be in [0, 1), got {min_kept_fraction!r}."
            )
        if not 0.0 < undo_fraction <= 1.0:
            raise ValueError(
                f"UpdateGuard: undo_fraction must be in (0, 1] (1: back to the last parameters "
                f"that kept enough), got {undo_fraction!r}."
            )
        self.stats = stats
        self.params = list(params)
        self.skip_patience = skip_patience
        self.min_kept_fraction = min_kept_fraction
        self.undo_fraction = undo_fraction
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
        """Keeps the evaluated parameters as the undo point, or undoes the step: the
        parameters become ``kept + (1 - undo_fraction) * (evaluated - kept)``."""
        stats = self.stats
        if stats.last_num_kept > 0 and stats.last_kept_fraction >= self.min_kept_fraction:
            self.last_kept = self._evaluated
            self.infeasible_in_a_row = self.empty_in_a_row = 0
            return
        self.infeasible_in_a_row += 1
        self.empty_in_a_row = self.empty_in_a_row + 1 if stats.last_num_kept == 0 else 0
        if self.last_kept is not None:
            with torch.no_grad():
                for param, kept, evaluated in zip(
                    self.params, self.last_kept, self._evaluated, strict=True
                ):
                    param.copy_(torch.lerp(evaluated, kept, self.undo_fraction))

    def _fall_back(self) -> bool:
        if self.fallback is None or not self.fallback():
            return False
        self.stats.safe_fallbacks += 1
        self.infeasible_in_a_row = self.empty_in_a_row = 0
        return True

    def register(self, trainer: Trainer, name: str = "update_guard") -> None:
        """Registers :meth:`before_step` and :meth:`after_step`; in a run, at their places
        in :data:`~.stages.RUN_HOOKS` (after the refit's start states; before the other
        ``post_optim`` hooks, which then see the undone parameters)."""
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
        """Registers :meth:`before_step` and the recent norms; in a run, at its place in
        :data:`~.stages.RUN_HOOKS` (before :class:`UpdateGuard`: an update that ends here takes
        no step)."""
        trainer.register_op("process_optim_batch", self.before_step)
        trainer.register_module(name, self)


__all__ = ["ExplosionGuard", "LastSafePolicy", "UpdateGuard"]
