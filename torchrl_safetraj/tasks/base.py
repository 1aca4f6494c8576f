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
margin                 :meth:`Task.margin` (:attr:`Task.margin_fn`, optional): the
                       distance to the constraint's boundary, ``<= 0`` on violation
success                :meth:`Task.success`: within ``success_tolerance`` for
                       ``success_steps`` consecutive states, no violation
=====================  ========================================================

Every function maps a state batch of shape ``(*batch, D)`` to ``(*batch, 1)``; the reward
and the penalty are differentiable, the violation is ``torch.bool``. The real environment
(gymnasium) and the model environment (TorchRL) both read these, so they cannot disagree.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import torch
from torch import Tensor
from torch.distributions import Distribution, Independent, Normal

from torchrl_safetraj.tasks.recipe import Recipe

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
        success_steps: ...for at least ``success_steps`` consecutive states anywhere in an
            episode without violation (:meth:`success`; :meth:`holds_at_end` asks for the
            last ``success_steps``).
        features_fn: optional ``(*batch, D) -> (*batch, F)`` policy input features
            (e.g. sin/cos of angles); ``None`` means the raw state.
        feature_dim: ``F``, the width of ``features_fn``'s output (``D`` when it is ``None``).
        operating_std: spread of the states a policy must act in, around ``init_mean``, shape
            ``(D,)``: the RBF policy's centres start as ``N(init_mean, operating_std^2)`` draws
            (:meth:`~torchrl_safetraj.modules.RBFPolicy.for_task`). ``None`` uses ``init_std``
            (PILCO's choice, centres from ``p(x_0)``).
        action_limits_fn: optional ``(*batch, D) -> (low, high)``, each ``(*batch, U)``:
            state-dependent bounds inside ``[action_low, action_high]`` (the Panda's keep its
            position targets inside the joint limits); ``None`` means the static bounds. The
            policy of :meth:`~torchrl_safetraj.modules.RBFPolicy.for_task` clamps into them.
        goal_state: optional equilibrium ``(D,)`` to hold at the target (the cart-pole's
            upright); the policy then gets a gated linear feedback around it
            (:class:`~torchrl_safetraj.modules.feedback.GoalFeedback`) whose gain is the LQR
            gain of the learned model's linearisation there. ``None``: no such term.
        goal_gate_width: ``(D,)``, where the feedback acts: its gate is
            ``exp(-1/2 sum (e_j / w_j)^2)`` of the error ``e`` to the goal (``inf``: not gated).
        goal_state_cost: ``(D,)``, the diagonal of the LQR state cost ``Q``.
        goal_action_cost: ``(U,)``, the diagonal of the LQR action cost ``R``.
        periodic_dims: indices of angle dimensions, wrapped into ``[-pi, pi)`` in the error.
        margin_fn: optional ``(*batch, D) -> (*batch, 1)``, the state's distance to the
            constraint's boundary in the constraint's own units: positive inside the safe set,
            at most zero exactly where ``violation_fn`` holds (the Panda: the ceiling minus the
            end-effector's height; the cart-pole: the bound minus ``|x|``). ``None``: no
            margin (:meth:`margin` is NaN).
        backup_action_fn: optional ``(*batch, D) -> (*batch, U)``, the action a safety layer
            falls back to when the policy's is predicted unsafe (the cart-pole brakes its cart
            toward ``x = 0``; the Panda holds its joints). ``None``: the zero action.
            :meth:`backup_action` clamps it into :meth:`action_limits`.
        env_id: the gymnasium id of the real environment, registered by the task's module.
            ``safetraj train`` makes it as ``gymnasium.make(env_id, task=task)``: the env takes
            the task it scores with as its ``task`` keyword, so the real and the imagined
            side share one reward and constraint (docs/tasks.md#writing-a-task). ``None``: a
            task for the components only, with no real environment.
        recipes: the task's training defaults by name (:class:`~.recipe.Recipe`):
            ``"default"`` is what ``safetraj train`` and
            :meth:`~torchrl_safetraj.modules.RBFPolicy.for_task` use unless told otherwise.

    Raises:
        ValueError: if ``operating_std`` is not of shape ``(D,)``, ``success_steps`` is not
            a positive integer, or a ``goal_state`` comes without its gate and costs.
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
    action_limits_fn: Callable[[Tensor], tuple[Tensor, Tensor]] | None = None
    goal_state: Tensor | None = None
    goal_gate_width: Tensor | None = None
    goal_state_cost: Tensor | None = None
    goal_action_cost: Tensor | None = None
    periodic_dims: tuple[int, ...] = ()
    margin_fn: StateFn | None = None
    backup_action_fn: StateFn | None = None
    env_id: str | None = None
    recipes: Mapping[str, Recipe] = field(default_factory=dict)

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
        if not (isinstance(self.success_steps, int) and self.success_steps >= 1):
            raise ValueError(
                f"Task {self.name!r}: success_steps must be an integer >= 1 (1: one state "
                f"within success_tolerance is enough), got {self.success_steps!r}."
            )
        if self.goal_state is not None:
            self._check_goal()
        for key, recipe in self.recipes.items():
            if not isinstance(recipe, Recipe) or recipe.name != key:
                raise ValueError(
                    f"Task {self.name!r}: recipes must map each recipe's name to the Recipe, "
                    f"got {key!r}: {recipe!r}."
                )
        object.__setattr__(self, "recipes", dict(self.recipes))

    def recipe(self, name: str = "default") -> Recipe:
        """The task's recipe ``name``.

        Raises:
            ValueError: if the task has no such recipe (naming the ones it has, and how to
                give a task its recipes).
        """
        if name not in self.recipes:
            have = ", ".join(sorted(self.recipes)) or "none"
            raise ValueError(
                f"task {self.name!r} has no recipe {name!r} (its recipes: {have}); give the "
                "Task recipes={'default': Recipe(...), ...} with the training defaults "
                "(docs/tasks.md#writing-a-task)."
            )
        return self.recipes[name]

    def _check_goal(self) -> None:
        shapes = {
            "goal_state": (self.obs_dim,),
            "goal_gate_width": (self.obs_dim,),
            "goal_state_cost": (self.obs_dim,),
            "goal_action_cost": (self.action_dim,),
        }
        for name, shape in shapes.items():
            value = getattr(self, name)
            if value is None or tuple(value.shape) != shape:
                got = None if value is None else tuple(value.shape)
                raise ValueError(
                    f"Task {self.name!r}: a goal_state needs {name} of shape {shape}, got {got}."
                )

    # -- the three state functions -------------------------------------------------
    def reward(self, obs: Tensor, *, width: float | None = None) -> Tensor:
        """Task reward ``r(x)`` in ``(0, 1]``, shape ``(*batch, 1)``.

        Args:
            obs: states, ``(*batch, D)``.
            width: the saturating width to score with (default: :attr:`reward_width`, the
                paper's); a wider one is a smoother surrogate with the same maximiser
                (see :class:`~torchrl_safetraj.trainers.schedules.RewardWidthSchedule`).
        """
        d = self.target_distance(obs)
        return torch.exp(-0.5 * (d / (self.reward_width if width is None else width)) ** 2)

    def penalty(self, obs: Tensor) -> Tensor:
        """Safety penalty ``c(x) <= 0``, shape ``(*batch, 1)``."""
        return self.penalty_fn(obs)

    def total_reward(self, obs: Tensor, *, width: float | None = None) -> Tensor:
        """Penalised reward ``R(x) = r(x) + c(x)``, shape ``(*batch, 1)`` (``width``: as
        :meth:`reward`)."""
        return self.reward(obs, width=width) + self.penalty(obs)

    def violation(self, obs: Tensor) -> Tensor:
        """Whether ``obs`` breaks the constraint, bool of shape ``(*batch, 1)``."""
        return self.violation_fn(obs)

    def margin(self, obs: Tensor) -> Tensor:
        """Distance to the constraint's boundary, ``(*batch, 1)``: ``> 0`` safe, ``<= 0`` where
        :meth:`violation` holds; NaN for a task without a ``margin_fn``."""
        if self.margin_fn is None:
            return torch.full((*obs.shape[:-1], 1), math.nan, dtype=obs.dtype, device=obs.device)
        return self.margin_fn(obs)

    def backup_action(self, obs: Tensor) -> Tensor:
        """The fallback action at ``obs`` ``(*batch, D)``, ``(*batch, U)``, inside
        :meth:`action_limits` (``backup_action_fn``, or zero without one)."""
        low, high = self.action_limits(obs)
        if self.backup_action_fn is None:
            return torch.zeros_like(low).clamp(low, high)
        return self.backup_action_fn(obs).clamp(low, high)

    def action_limits(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """The action bounds at ``obs`` ``(*batch, D)``: ``(low, high)``, each ``(*batch, U)``."""
        if self.action_limits_fn is not None:
            return self.action_limits_fn(obs)
        shape = (*obs.shape[:-1], self.action_dim)
        return self.action_low.to(obs).expand(shape), self.action_high.to(obs).expand(shape)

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
        """Whether trajectories solve the task, as the pathwise-PILCO reference counts it.

        Args:
            states: visited states, shape ``(*batch, T, D)`` (time second to last).

        Returns:
            bool tensor of shape ``(*batch,)``: ``target_distance <= success_tolerance`` for at
            least ``success_steps`` consecutive states anywhere in the trajectory, and no state
            violates the constraint.

        Examples:
            The cart-pole's pole held upright for 10 steps mid-episode, then dropped:

            >>> from torchrl_safetraj.tasks import get_task
            >>> task = get_task("cartpole")  # tip within 0.1 m for 10 consecutive states
            >>> hanging, upright = torch.zeros(4), torch.tensor([0.0, torch.pi, 0.0, 0.0])
            >>> swing = torch.stack([hanging] * 5 + [upright] * 10 + [hanging] * 5)
            >>> task.success(swing), task.holds_at_end(swing)
            (tensor(True), tensor(False))
        """
        return self._held(states).any(dim=-1) & self._safe(states)

    def holds_at_end(self, states: Tensor) -> Tensor:
        """The stricter criterion: the trajectory *ends* at the target.

        Args:
            states: visited states, shape ``(*batch, T, D)`` (time second to last).

        Returns:
            bool tensor of shape ``(*batch,)``: the last ``success_steps`` states are within
            ``success_tolerance`` of the target and no state violates the constraint.
        """
        return self._held(states)[..., -1:].any(dim=-1) & self._safe(states)

    def _held(self, states: Tensor) -> Tensor:
        """``(*batch, T - success_steps + 1)`` bool (empty when ``T`` is shorter): entry ``t``
        says states ``t .. t + success_steps - 1`` are all within the tolerance."""
        k = self.success_steps
        near = self.target_distance(states)[..., 0] <= self.success_tolerance  # (*batch, T)
        # count[..., t]: near states before t, so a window's count is a difference of two
        count = torch.nn.functional.pad(near.cumsum(dim=-1), (1, 0))  # (*batch, T + 1)
        return count[..., k:] - count[..., :-k] == k

    def _safe(self, states: Tensor) -> Tensor:
        """``(*batch,)`` bool: no state of the trajectory violates the constraint."""
        return ~self.violation(states).any(dim=-1).any(dim=-1)
