"""Linear feedback at a task's goal, gated to act near it, and its gain from a model (LQR).

=====================  ========================================================
symbol                 here
=====================  ========================================================
:math:`x^*`            :attr:`GoalFeedback.goal`, ``(D,)`` (``task.goal_state``)
:math:`e(x)`           ``x - x^*``, the periodic dimensions (angles) wrapped into
                       ``[-pi, pi)``, ``(*batch, D)``
:math:`\\gamma(x)`      ``exp(-1/2 sum_j (e_j / w_j)^2)``, ``w`` =
                       ``task.goal_gate_width`` (``inf``: that dimension is not gated)
:math:`K`              :attr:`GoalFeedback.gain`, ``(U, D)``, in action units per unit of ``e``
:math:`u_{fb}(x)`      ``-gamma(x) K e(x)``, ``(*batch, U)``
:math:`A, B`           ``I + d mu / dx`` and ``d mu / du`` of a model's mean delta ``mu``
                       (Eq. 5) at ``(x^*, u^*)``: :func:`linearise`
LQR                    :func:`lqr_gain`: the first gain of the ``T``-step Riccati recursion
                       with costs ``e^T Q e + u^T R u``
=====================  ========================================================

Why: the upright of the cart-pole is unstable (a perturbation grows about 1.5 times per
step), so holding it needs a feedback gain of about 30 N per radian within a few tenths of a
radian of the top. An RBF network (Eq. 9) can represent that only through large weights on
centres close together, which Adam's bounded steps take thousands of steps to reach; a
policy search from the still start finds the swing-up long before it finds the hold
(docs/notes/2026-12-20-hold-feedback-and-gradient-decay.md). The gated term gives the policy
that feedback as parameters of their own, and :func:`lqr_gain` on the learned model's
linearisation gives them a value to start from: the model decides the gain, the task only
says where the goal is and what the gain trades off. Away from the goal the gate is
``exp(-large)``, so the swing-up is the RBF network's.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn

from torchrl_safetraj.tasks.base import Task


class GoalFeedback(nn.Module):
    """``u_fb(x) = -gamma(x) K e(x)``: linear state feedback around a goal, gated to act near it.

    Args:
        goal: the goal state ``x^*``, shape ``(D,)``.
        gate_width: per-dimension widths ``w`` of the gate, shape ``(D,)``, each ``> 0``;
            ``inf`` leaves that dimension out of the gate.
        action_dim: ``U``.

    Keyword Args:
        periodic: indices of angle dimensions, whose error is wrapped into ``[-pi, pi)``.

    The gain starts at zero (no feedback); set it with :func:`lqr_gain` or learn it.

    Inputs: ``observation`` ``(*batch, D)``. Returns ``(*batch, U)``, in action units.

    Examples:
        >>> fb = GoalFeedback(torch.tensor([0.0, math.pi]), torch.tensor([math.inf, 0.5]), 1,
        ...                   periodic=(1,))
        >>> with torch.no_grad():
        ...     _ = fb.gain.copy_(torch.tensor([[0.0, 10.0]]))
        >>> x = torch.tensor([[0.3, math.pi + 0.1], [0.3, -math.pi + 0.1], [0.0, 0.0]])
        >>> fb(x).squeeze(-1).detach().round(decimals=4)  # error 0.1 twice (wrapped), then far
        tensor([-0.9802, -0.9802, 0.0000])
    """

    def __init__(
        self, goal: Tensor, gate_width: Tensor, action_dim: int, *, periodic: tuple[int, ...] = ()
    ) -> None:
        super().__init__()
        goal = torch.as_tensor(goal)
        if not goal.is_floating_point():
            goal = goal.to(torch.get_default_dtype())
        gate_width = torch.as_tensor(gate_width, dtype=goal.dtype)
        if goal.dim() != 1 or gate_width.shape != goal.shape:
            raise ValueError(
                f"GoalFeedback: goal and gate_width must both have shape (D,), got "
                f"{tuple(goal.shape)} and {tuple(gate_width.shape)}."
            )
        if not bool((gate_width > 0).all()):
            raise ValueError(
                f"GoalFeedback: every gate width must be > 0 (inf: not gated), got "
                f"{gate_width.tolist()}."
            )
        D = goal.shape[0]
        if any(not 0 <= i < D for i in periodic):
            raise ValueError(
                f"GoalFeedback: periodic indices must be in [0, {D}), got {list(periodic)}."
            )
        mask = torch.zeros(D, dtype=torch.bool)
        mask[list(periodic)] = True
        self.register_buffer("goal", goal)
        self.register_buffer("inv_gate_width", 1.0 / gate_width)  # 0 where not gated
        self.register_buffer("periodic", mask)
        self.gain = nn.Parameter(torch.zeros(action_dim, D, dtype=goal.dtype))

    @classmethod
    def for_task(cls, task: Task) -> GoalFeedback:
        """The feedback around ``task.goal_state`` with the task's gate and angles.

        Raises:
            ValueError: if the task has no ``goal_state``.
        """
        if task.goal_state is None:
            raise ValueError(
                f"GoalFeedback: task {task.name!r} has no goal_state to hold; use the plain "
                "RBF policy (goal_feedback=False) for it."
            )
        return cls(
            task.goal_state, task.goal_gate_width, task.action_dim, periodic=task.periodic_dims
        )

    def error(self, observation: Tensor) -> Tensor:
        """``e(x)``, shape ``(*batch, D)``: ``x - x^*`` with angles wrapped into ``[-pi, pi)``."""
        e = observation - self.goal
        return torch.where(self.periodic, torch.remainder(e + math.pi, 2 * math.pi) - math.pi, e)

    def gate(self, observation: Tensor) -> Tensor:
        """``gamma(x)`` in ``(0, 1]``, shape ``(*batch, 1)``."""
        e = self.error(observation)
        return torch.exp((e * e) @ self._gate_weights(e.dtype))

    def _gate_weights(self, dtype: torch.dtype) -> Tensor:
        """``-1 / (2 w^2)``, ``(D, 1)``: ``gamma = exp((e * e) @ weights)``."""
        return (-0.5 * self.inv_gate_width.pow(2)).to(dtype).unsqueeze(-1)

    def bind(
        self, dtype: torch.dtype | None = None, *, scale: Tensor | float = 1.0
    ) -> Callable[[Tensor], Tensor]:
        """``x -> scale * u_fb(x)`` with the gain's and the gate's products formed once.

        Valid while the parameters keep their values (one imagined rollout); differentiable
        in them. ``dtype``: that of the states (default: the gain's; a float64 state and a
        float32 gain promote). ``scale``: ``(U,)`` or a number, folded into the gain.
        """
        dtype = torch.promote_types(self.gain.dtype, dtype or self.gain.dtype)
        gain_t = -(self.gain.to(dtype) * torch.as_tensor(scale, dtype=dtype).reshape(-1, 1)).T
        gate_weights = self._gate_weights(dtype)

        def feedback(observation: Tensor) -> Tensor:
            e = self.error(observation.to(dtype))
            return torch.exp((e * e) @ gate_weights) * (e @ gain_t)  # (*batch, U)

        return feedback

    def forward(self, observation: Tensor) -> Tensor:
        return self.bind(observation.dtype)(observation)


def linearise(model, state: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
    """``A = I + d mu/dx`` ``(D, D)`` and ``B = d mu/du`` ``(D, U)`` of a model's mean delta.

    Args:
        model: anything with ``predict(observation, action) -> (mean, var)`` of the delta
            ``x_{t+1} - x_t``, differentiable in its inputs (a
            :class:`~torchrl_safetraj.models.base.DynamicsModel`).
        state: ``(D,)``; action: ``(U,)``.
    """

    def next_state(x: Tensor, u: Tensor) -> Tensor:
        return x + model.predict(x[None], u[None])[0][0]

    A, B = torch.autograd.functional.jacobian(next_state, (state, action))
    return A, B


def lqr_gain(A: Tensor, B: Tensor, Q: Tensor, R: Tensor, *, horizon: int) -> Tensor:
    """The first gain ``K`` ``(U, D)`` of the finite-horizon discrete LQR, ``u_0 = -K e_0``.

    Minimises ``sum_t e_t^T Q e_t + u_t^T R u_t`` over ``horizon`` steps of
    ``e_{t+1} = A e_t + B u_t`` by the backward Riccati recursion
    ``K = (R + B^T P B)^-1 B^T P A``, ``P <- Q + A^T P (A - B K)`` from ``P = Q``. A finite
    horizon keeps the gain finite where the pair ``(A, B)`` is not stabilisable (a model that
    has seen no data near the goal: ``B ~ 0`` gives ``K ~ 0``).

    Args:
        A: ``(D, D)``; B: ``(D, U)``; Q: ``(D, D)``, positive semi-definite; R: ``(U, U)``,
            positive definite.
        horizon: number of steps, ``>= 1``.

    Raises:
        ValueError: if ``horizon`` is not an int ``>= 1``.

    Examples:
        A double integrator (position, velocity; ``dt = 0.1``) is steered back to the origin:

        >>> A = torch.tensor([[1.0, 0.1], [0.0, 1.0]]); B = torch.tensor([[0.0], [0.1]])
        >>> K = lqr_gain(A, B, torch.eye(2), torch.eye(1), horizon=500)
        >>> bool(torch.linalg.eigvals(A - B @ K).abs().max() < 1)
        True
    """
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"lqr_gain: horizon must be an int >= 1, got {horizon!r}.")
    P = Q
    for _ in range(horizon):
        K = torch.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
        P = (P + P.T) / 2
    return K


__all__ = ["GoalFeedback", "linearise", "lqr_gain"]
