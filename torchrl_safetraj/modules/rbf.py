"""The RBF network policy of the paper (Eq. 9), squashed into the action bounds.

=====================  ========================================================
symbol (paper)         here
=====================  ========================================================
:math:`\\phi(x)`        ``features(observation)``, shape ``(*batch, F)``
:math:`c_i`            :attr:`RBFPolicy.centers`, shape ``(U, N_c, F)``
:math:`\\Lambda`        ``diag(lengthscale**2)``, :attr:`RBFPolicy.lengthscale` ``(U, F)``
:math:`\\omega_i`       ``weights / sqrt(N_c)``; :attr:`RBFPolicy.weights` ``(U, N_c)``
:math:`k(x, c_i)`      ``exp(-1/2 (phi - c_i)^T Lambda^-1 (phi - c_i))`` (Eq. 3, unit
                       signal variance: the weights carry the scale)
:math:`g`              ``loc + scale * (9 sin z + sin 3z) / 8`` (PILCO's saturation),
                       then clamped into ``action_limits(x)`` if given
:math:`u_{fb}(x)`      optional ``feedback(observation)``, in action units, added to ``z``
                       as ``u_fb / (1.5 scale)`` (``1.5 = sat'(0)``): near the goal, with a
                       small network sum, the action is ``loc + u_fb`` (:mod:`.feedback`)
=====================  ========================================================

One network per action dimension ``u`` (Sec. V): every parameter carries a leading
``U`` axis and all ``U`` networks are evaluated in one batched expression.

The squashing ``g`` is the trigonometric saturation of the PILCO toolbox (``gSat``,
Deisenroth et al., TPAMI 2015): ``sat(z) = (9 sin z + sin 3z) / 8`` is smooth, odd,
reaches exactly ``+-1`` at ``z = +-pi/2`` with zero slope there, and so maps any real
``z`` into ``[-1, 1]``; ``g(z) = loc + scale * sat(z)`` with ``loc = (low + high) / 2`` and
``scale = (high - low) / 2`` maps it into ``[low, high]``.

**Fan-in scaling.** The sum is taken over ``weights / sqrt(N_c)``, the same function class as
Eq. 9, with two consequences that do not depend on ``N_c``. First, random initial weights of
std ``s`` give a sum of std about ``s`` near the centres; with plain weights the centres near
``x_0`` add up to a near-constant force
(docs/notes/2026-12-cartpole-study.md#why-rejection-sampling-gets-stuck-here). Second,
an Adam step moves every weight by about the learning rate, and with plain weights that moves
the sum by up to ``N_c`` times the learning rate, because all the centres near ``x_0`` respond
together. With the scaling it moves by at most ``sqrt(N_c)`` times the learning rate.
``fan_in_scaling=False`` takes the sum over the plain weights, Eq. 9 as written (the paper
recipe's).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn
from torch.nn.functional import softplus

from torchrl_safetraj.modules.feedback import GoalFeedback
from torchrl_safetraj.tasks.base import Task

#: default initial length-scale, as in the PILCO toolbox's cart-pole settings.
_INIT_LENGTHSCALE = 1.0
#: initial weight std: with the fan-in scaling, about that of the initial sum
#: (docs/notes/2026-12-cartpole-study.md#scaling-the-rbf-sum-the-variants-tried).
_INIT_WEIGHT_STD = 0.3
#: where :meth:`RBFPolicy.for_task` draws the centres: the task's ``operating_std`` or its
#: ``init_std`` (PILCO's ``p(x_0)``).
CENTER_SPREADS = ("operating", "initial")
#: slope of ``saturate`` at 0: ``(9 + 3) / 8``.
_SATURATION_SLOPE = 1.5


def saturate(z: Tensor) -> Tensor:
    """PILCO's smooth saturation ``(9 sin z + sin 3z) / 8``, values in ``[-1, 1]``."""
    return (9.0 * torch.sin(z) + torch.sin(3.0 * z)) / 8.0


def _inverse_softplus(x: float) -> float:
    return x + math.log(-math.expm1(-x))


class RBFPolicy(nn.Module):
    """RBF network policy ``u = g(sum_i w_i k(phi(x), c_i) / sqrt(N_c))``, one per action dim.

    Args:
        obs_dim: state dimension ``D``.
        action_dim: action dimension ``U``.
        num_centers: number of RBF centres ``N_c`` per action dimension.
        low: lower action bound, a float or a tensor of shape ``(U,)``.
        high: upper action bound, a float or a tensor of shape ``(U,)``; ``high > low``.
        features: optional map ``(*batch, D) -> (*batch, F)`` applied to the state before
            the kernel (e.g. ``task.features``: sin/cos of angles). ``None`` uses the raw state.
        init_weight_std: standard deviation of the initial weights, and so (see the fan-in
            scaling above) about that of the initial sum near the centres. ``0`` starts
            from the policy that outputs the middle of the action range.
        init_lengthscale: initial length-scale of every feature, ``> 0``.
        action_limits: optional ``(*batch, D) -> (low, high)``, state-dependent bounds inside
            ``[low, high]`` that the squashed action is clamped into (``task.action_limits``
            of a task that has them; the clamp passes no gradient where it binds).
        feedback: optional module ``(*batch, D) -> (*batch, U)`` whose output (in action
            units) is added to the network's sum before the squashing, e.g. a
            :class:`~torchrl_safetraj.modules.feedback.GoalFeedback`.
        fan_in_scaling: divide the sum by ``sqrt(N_c)`` (default, see above); ``False``: the
            plain sum of Eq. 9.

    Centres start at standard-normal draws in feature space; use :meth:`for_task` to spread
    them over a task's operating region.

    Inputs: ``observation`` of shape ``(*batch, D)``. Returns the action, ``(*batch, U)``,
    in ``[low, high]``.

    Examples:
        >>> policy = RBFPolicy(4, 1, num_centers=10, low=-10.0, high=10.0)
        >>> policy(torch.zeros(3, 4)).shape
        torch.Size([3, 1])
        >>> bool(policy(100 * torch.randn(5, 4)).abs().max() <= 10.0)
        True
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        num_centers: int,
        low: float | Tensor,
        high: float | Tensor,
        features: Callable[[Tensor], Tensor] | None = None,
        init_weight_std: float = _INIT_WEIGHT_STD,
        init_lengthscale: float = _INIT_LENGTHSCALE,
        action_limits: Callable[[Tensor], tuple[Tensor, Tensor]] | None = None,
        feedback: nn.Module | None = None,
        fan_in_scaling: bool = True,
    ) -> None:
        super().__init__()
        for name, value in (
            ("obs_dim", obs_dim),
            ("action_dim", action_dim),
            ("num_centers", num_centers),
        ):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"RBFPolicy: {name} must be a positive int, got {value!r}.")
        if not (isinstance(init_weight_std, (int, float)) and 0 <= init_weight_std < math.inf):
            raise ValueError(
                f"RBFPolicy: init_weight_std must be a finite number >= 0, got {init_weight_std!r}."
            )
        if not (isinstance(init_lengthscale, (int, float)) and 0 < init_lengthscale < math.inf):
            raise ValueError(
                "RBFPolicy: init_lengthscale must be a finite number > 0, got "
                f"{init_lengthscale!r}."
            )
        low_t = torch.as_tensor(low, dtype=torch.get_default_dtype()).expand(action_dim)
        high_t = torch.as_tensor(high, dtype=torch.get_default_dtype()).expand(action_dim)
        if not bool((high_t > low_t).all()):
            raise ValueError(
                f"RBFPolicy: need high > low in every action dimension, got low={low_t.tolist()}, "
                f"high={high_t.tolist()}."
            )
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.num_centers = num_centers
        self.features = features
        self.action_limits = action_limits
        feature_dim = obs_dim if features is None else features(torch.zeros(1, obs_dim)).shape[-1]
        self.feature_dim = feature_dim
        self.register_buffer("action_loc", (high_t + low_t) / 2)
        self.register_buffer("action_scale", (high_t - low_t) / 2)
        self.centers = nn.Parameter(torch.randn(action_dim, num_centers, feature_dim))
        self.raw_lengthscale = nn.Parameter(
            torch.full((action_dim, feature_dim), _inverse_softplus(init_lengthscale))
        )
        self.weights = nn.Parameter(init_weight_std * torch.randn(action_dim, num_centers))
        # a buffer, so a checkpoint of the unscaled policy fails to load instead of acting
        # sqrt(N_c) times weaker
        self.register_buffer(
            "fan_in_scale", torch.tensor(num_centers**-0.5 if fan_in_scaling else 1.0)
        )
        self.feedback = feedback

    @classmethod
    def for_task(
        cls,
        task: Task,
        *,
        recipe: str = "default",
        num_centers: int | None = None,
        init_weight_std: float | None = None,
        init_lengthscale: float | None = None,
        goal_feedback: bool | None = None,
        center_spread: str | None = None,
        fan_in_scaling: bool | None = None,
    ) -> RBFPolicy:
        """Builds the policy for ``task``: its features, action bounds and operating region,
        with the settings of the task's recipe ``recipe`` unless given.

        The centres of every action network are independent draws from
        ``N(task.init_mean, std^2)`` in state space, mapped through ``task.features``, with
        ``std = task.operating_std`` (``center_spread="operating"``) or ``task.init_std``
        (``"initial"``: PILCO's ``p(x_0)``). For the cart-pole ``p(x_0)`` packs every centre
        within about 0.1 of the hanging state, where a length-scale of 1 leaves the network
        nearly constant over a whole swing; its operating region spreads them over a
        swing-up's states (docs/notes/2026-12-cartpole-study.md).

        Args:
            task: the task (its ``features``, ``action_low`` / ``action_high``, its
                ``action_limits`` if it has an ``action_limits_fn``, ``init_mean``,
                ``operating_std`` / ``init_std`` and its recipe are used).

        Keyword Args:
            recipe: the name of the task's recipe (:meth:`Task.recipe
                <torchrl_safetraj.tasks.base.Task.recipe>`) whose ``num_centers``,
                ``init_weight_std``, ``policy_lengthscale``, ``goal_feedback``,
                ``center_spread`` and ``fan_in_scaling`` fill the arguments left ``None``.
            num_centers: number of RBF centres per action dimension.
            init_weight_std: standard deviation of the initial weights, see the class.
            init_lengthscale: initial length-scale of every feature.
            goal_feedback: add :meth:`GoalFeedback.for_task` (gain zero until set, e.g. by
                the LQR of a model: :class:`~torchrl_safetraj.trainers.refit.GoalFeedbackLQR`).
            center_spread: ``"operating"`` or ``"initial"``, see above.
            fan_in_scaling: see the class.

        The recipe is the one ``safetraj train --recipe`` reads, so a script built from the
        library starts from the same policy as the command.

        Raises:
            ValueError: if the task has no such recipe, or ``center_spread`` is unknown.

        Examples:
            >>> from torchrl_safetraj.tasks import get_task
            >>> policy = RBFPolicy.for_task(get_task("cartpole"))
            >>> policy.centers.shape  # (U, N_c, F): sin/cos features of the angle
            torch.Size([1, 100, 5])
            >>> policy(torch.randn(3, 4)).abs().max().item()  # the cart-pole's still start
            0.0
            >>> RBFPolicy.for_task(get_task("cartpole"), recipe="paper").centers.shape
            torch.Size([1, 30, 5])
            >>> panda = get_task("panda")  # zero residuals at the ready pose: the arm holds still
            >>> RBFPolicy.for_task(panda)(panda.init_mean.expand(3, -1)).abs().max().item()
            0.0
            >>> RBFPolicy.for_task(panda, init_weight_std=0.3).weights.std() > 0
            tensor(True)
        """
        settings = task.recipe(recipe)

        def pick(value, key):
            return settings[key] if value is None else value

        num_centers = pick(num_centers, "num_centers")
        center_spread = pick(center_spread, "center_spread")
        spreads = dict(zip(CENTER_SPREADS, (task.operating_std, task.init_std), strict=True))
        if center_spread not in spreads:
            raise ValueError(
                f"RBFPolicy.for_task: center_spread must be one of {', '.join(spreads)}, got "
                f"{center_spread!r}."
            )
        policy = cls(
            task.obs_dim,
            task.action_dim,
            num_centers=num_centers,
            low=task.action_low,
            high=task.action_high,
            features=task.features,
            init_weight_std=pick(init_weight_std, "init_weight_std"),
            init_lengthscale=pick(init_lengthscale, "policy_lengthscale"),
            action_limits=None if task.action_limits_fn is None else task.action_limits,
            feedback=GoalFeedback.for_task(task) if pick(goal_feedback, "goal_feedback") else None,
            fan_in_scaling=pick(fan_in_scaling, "fan_in_scaling"),
        )
        noise = torch.randn(task.action_dim, num_centers, task.obs_dim)
        with torch.no_grad():
            policy.centers.copy_(task.features(task.init_mean + spreads[center_spread] * noise))
        return policy

    @property
    def lengthscale(self) -> Tensor:
        """Positive per-dimension length-scales, ``softplus(raw_lengthscale)``, ``(U, F)``."""
        return softplus(self.raw_lengthscale)

    def kernels(self, phi: Tensor) -> Tensor:
        """``k(phi, c_i) = exp(-|phi - c_i|^2 / (2 l^2))`` of every centre, ``(*batch, U, N_c)``.

        ``-|phi - c|^2 / (2 l^2) = phi . (c / l^2) - |phi / l|^2 / 2 - |c / l|^2 / 2``: one
        GEMM of ``[phi, phi^2]`` over all ``U`` networks and no ``(*batch, U, N_c, F)`` tensor
        of differences, faster forward and backward
        (docs/benchmarks.md#the-rbf-policys-kernel-sum). Its rounding is about
        ``eps |phi / l|^2`` (a relative 1.5e-5 of a float32 kernel at ``theta_dot = 15``,
        ``l = 0.3``); the exponent is clamped at 0, which rounding can exceed. A float64
        ``phi`` promotes a float32 policy, as broadcasting would.

        Args:
            phi: features, ``(*batch, F)``.

        Examples:
            >>> policy = RBFPolicy(2, 1, num_centers=3, low=-1.0, high=1.0)
            >>> k = policy.kernels(policy.centers[0, :2].detach())  # rows at centres 0 and 1
            >>> k.shape
            torch.Size([2, 1, 3])
            >>> round(k[0, 0, 0].item(), 5), round(k[1, 0, 1].item(), 5)
            (1.0, 1.0)
        """
        dtype = torch.promote_types(phi.dtype, self.centers.dtype)
        return self._kernel_sum(dtype)(phi.to(dtype)).unflatten(-1, self.centers.shape[:2])

    def _kernel_sum(self, dtype: torch.dtype) -> Callable[[Tensor], Tensor]:
        """``phi -> k(phi, c)`` flattened to ``(*batch, U N_c)``, its GEMM operand formed once."""
        centers = self.centers.to(dtype)
        inv_sq = self.lengthscale.to(dtype).pow(-2)  # (U, F)
        scaled = centers * inv_sq.unsqueeze(-2)  # (U, N_c, F)
        N_c = centers.shape[1]
        operand = torch.cat(  # (2F, U N_c): [phi, phi^2] @ operand + bias is the exponent
            (scaled.flatten(0, 1), (-0.5 * inv_sq).repeat_interleave(N_c, dim=0)), dim=-1
        ).T
        bias = -0.5 * (scaled * centers).sum(-1).flatten()  # (U N_c,)

        def kernels(phi: Tensor) -> Tensor:
            rows = torch.cat((phi, phi * phi), dim=-1).reshape(-1, 2 * phi.shape[-1])
            exponent = torch.addmm(bias, rows, operand).clamp_max(0.0)
            return torch.exp(exponent).reshape(*phi.shape[:-1], -1)

        return kernels

    def bind(self, dtype: torch.dtype | None = None) -> Callable[[Tensor], Tensor]:
        """The policy as a function ``observation -> action`` with its parameter-only work
        (length-scales, scaled centres, the weights' block matrix, the feedback's gain) done
        once: what an imagined rollout calls at each of its ``T`` steps.

        Valid while the parameters keep their values; differentiable in them (the gradients
        of all calls add up in the shared operands). ``policy(x)`` is ``policy.bind()(x)``.

        Args:
            dtype: the states' dtype (default: the policy's; float64 states promote).

        Examples:
            >>> policy = RBFPolicy(4, 1, num_centers=10, low=-10.0, high=10.0, init_weight_std=1.0)
            >>> act, x = policy.bind(), torch.randn(3, 4)
            >>> torch.equal(act(x), policy(x))
            True
        """
        dtype = torch.promote_types(self.centers.dtype, dtype or self.centers.dtype)
        kernels = self._kernel_sum(dtype)
        U, N_c = self.weights.shape
        eye = torch.eye(U, dtype=dtype, device=self.weights.device)
        # (U N_c, U): block u holds network u's weights, so one GEMM sums all U networks
        blocks = (self.weights.to(dtype) * self.fan_in_scale).unsqueeze(-1) * eye.unsqueeze(1)
        blocks = blocks.flatten(0, 1)
        scale = self.action_scale.to(dtype)
        feedback = None
        if self.feedback is not None:
            bind = getattr(self.feedback, "bind", None)
            to_sum = 1.0 / (_SATURATION_SLOPE * scale)  # u_fb in action units, into z
            if bind is None:
                feedback = lambda observation: self.feedback(observation) * to_sum  # noqa: E731
            else:
                feedback = bind(dtype, scale=to_sum)
        loc, sin_1, sin_3 = self.action_loc.to(dtype), scale * (9.0 / 8.0), scale / 8.0
        features, limits = self.features, self.action_limits

        def act(observation: Tensor) -> Tensor:
            observation = observation.to(dtype)
            phi = observation if features is None else features(observation)
            z = kernels(phi) @ blocks  # (*batch, U)
            if feedback is not None:
                z = z + feedback(observation)
            # loc + scale * saturate(z), the coefficients folded into two products
            action = torch.addcmul(
                torch.addcmul(loc, torch.sin(z), sin_1), torch.sin(3.0 * z), sin_3
            )
            if limits is None:
                return action
            return torch.clamp(action, *limits(observation))

        return act

    def forward(self, observation: Tensor) -> Tensor:
        if observation.shape[-1] != self.obs_dim:
            raise ValueError(
                f"RBFPolicy: observation must have shape (*batch, {self.obs_dim}), got "
                f"{tuple(observation.shape)}."
            )
        return self.bind(observation.dtype)(observation)


__all__ = ["RBFPolicy", "saturate"]
