"""What changes over the K policy steps of an update: the learning rate and the reward width.

Both restart before every update and step after every policy step (``post_optim``).
"""

from __future__ import annotations

from torch import optim
from torch.optim.lr_scheduler import ExponentialLR
from torchrl.trainers import LRSchedulerHook, Trainer, TrainerHookBase


def make_lr_schedule(optimizer: optim.Optimizer, *, decay: float, steps: int) -> LRSchedulerHook:
    """TorchRL's :class:`~torchrl.trainers.LRSchedulerHook` on an ``ExponentialLR``: the
    learning rate falls by ``decay`` over ``steps`` policy steps (stepped after each,
    ``interval="optim"``). Call :func:`restart_lr_schedule` at the start of every update.

    Examples:
        >>> import torch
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


__all__ = ["RewardWidthSchedule", "make_lr_schedule", "restart_lr_schedule"]
