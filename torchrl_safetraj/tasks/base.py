"""The task description shared by the real environments and the imagined one.

A task is data plus three batched torch functions of the state (paper, Sec. IV-B):

=====================  ========================================================
symbol (paper)         here
=====================  ========================================================
:math:`r(x_t)`         :meth:`Task.reward` = ``exp(-d(x)^2 / (2 reward_width^2))``
                       with ``d`` = :attr:`Task.target_distance`
:math:`c(x_t)`         :meth:`Task.penalty` (:attr:`Task.penalty_fn`, <= 0)
:math:`R = r + c`      :meth:`Task.total_reward`
violation              :meth:`Task.violation` (:attr:`Task.violation_fn`)
=====================  ========================================================

Every function maps a state batch of shape ``(*batch, D)`` to ``(*batch, 1)``; the reward
and the penalty are differentiable, the violation is ``torch.bool``. The real environment
(gymnasium) and the model environment (TorchRL) both read these, so they cannot disagree.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.distributions import Distribution, Independent, Normal

StateFn = Callable[[Tensor], Tensor]


@dataclass(frozen=True, eq=False)
class Task:
    """A constrained episodic control task.

    Args:
        name: registry name, e.g. ``"cartpole"``.
        obs_dim: state dimension ``D``.
        action_dim: action dimension ``U``.
        action_low: lower action bound, shape ``(U,)``.
        action_high: upper action bound, shape ``(U,)``.
        dt: control period in seconds.
        horizon: episode length in steps.
        init_mean: mean of the Gaussian initial state distribution, shape ``(D,)``.
        init_std: standard deviation of the initial state distribution, shape ``(D,)``.
        target_distance: ``(*batch, D) -> (*batch, 1)``, distance to the target.
        reward_width: length scale of the saturating reward, in units of the distance.
        penalty_fn: ``(*batch, D) -> (*batch, 1)``, the smooth non-positive penalty ``c``.
        violation_fn: ``(*batch, D) -> (*batch, 1)`` bool, the hard constraint.
        success_tolerance: the task is solved when ``target_distance <= success_tolerance``...
        success_steps: ...for the last ``success_steps`` states, with no violation.
        features_fn: optional ``(*batch, D) -> (*batch, F)`` policy input features
            (e.g. sin/cos of angles); ``None`` means the raw state.
        feature_dim: ``F``, the width of ``features_fn``'s output (``D`` when it is ``None``).
        operating_std: spread of the states a policy must act in, around ``init_mean``, shape
            ``(D,)``: the RBF policy's centres start as ``N(init_mean, operating_std^2)`` draws
            (:meth:`~torchrl_safetraj.modules.RBFPolicy.for_task`). ``None`` uses ``init_std``
            (PILCO's choice, centres from ``p(x_0)``).

    Raises:
        ValueError: if ``operating_std`` is not of shape ``(D,)``.
    """

    name: str
    obs_dim: int
    action_dim: int
    action_low: Tensor
    action_high: Tensor
    dt: float
    horizon: int
    init_mean: Tensor
    init_std: Tensor
    target_distance: StateFn
    reward_width: float
    penalty_fn: StateFn
    violation_fn: StateFn
    success_tolerance: float
    success_steps: int = 1
    features_fn: StateFn | None = None
    feature_dim: int | None = None
    operating_std: Tensor | None = None

    def __post_init__(self) -> None:
        if self.feature_dim is None:
            object.__setattr__(self, "feature_dim", self.obs_dim)
        if self.operating_std is None:
            object.__setattr__(self, "operating_std", self.init_std)
        if tuple(self.operating_std.shape) != (self.obs_dim,):
            raise ValueError(
                f"Task {self.name!r}: operating_std must have shape ({self.obs_dim},) like the "
                f"state, got {tuple(self.operating_std.shape)}."
            )

    # -- the three state functions -------------------------------------------------
    def reward(self, obs: Tensor) -> Tensor:
        """Task reward ``r(x)`` in ``(0, 1]``, shape ``(*batch, 1)``."""
        d = self.target_distance(obs)
        return torch.exp(-0.5 * (d / self.reward_width) ** 2)

    def penalty(self, obs: Tensor) -> Tensor:
        """Safety penalty ``c(x) <= 0``, shape ``(*batch, 1)``."""
        return self.penalty_fn(obs)

    def total_reward(self, obs: Tensor) -> Tensor:
        """Penalised reward ``R(x) = r(x) + c(x)``, shape ``(*batch, 1)``."""
        return self.reward(obs) + self.penalty(obs)

    def violation(self, obs: Tensor) -> Tensor:
        """Whether ``obs`` breaks the constraint, bool of shape ``(*batch, 1)``."""
        return self.violation_fn(obs)

    def features(self, obs: Tensor) -> Tensor:
        """Policy input features, shape ``(*batch, feature_dim)``."""
        return obs if self.features_fn is None else self.features_fn(obs)

    # -- distributions and criteria ------------------------------------------------
    def initial_distribution(
        self, *, dtype: torch.dtype | None = None, device: torch.device | str | None = None
    ) -> Distribution:
        """The initial state distribution ``p(x_0)``, event shape ``(D,)``."""
        mean = self.init_mean.to(dtype=dtype, device=device)
        std = self.init_std.to(dtype=dtype, device=device)
        return Independent(Normal(mean, std), 1)

    def success(self, states: Tensor) -> Tensor:
        """Whether trajectories solve the task.

        Args:
            states: visited states, shape ``(*batch, T, D)`` (time second to last).

        Returns:
            bool tensor of shape ``(*batch,)``: the last ``success_steps`` states are within
            ``success_tolerance`` of the target and no state violates the constraint.
        """
        if states.shape[-2] < self.success_steps:
            return torch.zeros(states.shape[:-2], dtype=torch.bool, device=states.device)
        tail = self.target_distance(states[..., -self.success_steps :, :])
        near = (tail <= self.success_tolerance).all(dim=-1).all(dim=-1)
        safe = ~self.violation(states).any(dim=-1).any(dim=-1)
        return near & safe
