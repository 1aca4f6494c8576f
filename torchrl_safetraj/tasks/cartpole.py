"""Constrained cart-pole swing-up (paper Sec. V-A; PILCO's cart-pole, the paper's ref. [13]).

=========================  ==================================================================
symbol (paper / PILCO)     here
=========================  ==================================================================
state :math:`x_t`          ``[x, θ, ẋ, θ̇]``; ``θ = 0`` hangs down, ``θ = π`` is upright
force :math:`u`            ``(*batch, 1)`` in ``[-10, 10]`` N, held constant over ``dt``
:math:`M, m, l, b, g`      :class:`CartPoleParams` (``l`` is the full pole length, a uniform rod)
:math:`\\ddot x`           ``(2 m l θ̇² sinθ + 3 m g sinθ cosθ + 4u − 4bẋ) / (4(M+m) − 3m cos²θ)``
:math:`\\ddot θ`           ``(−3 m l θ̇² sinθ cosθ − 6(M+m) g sinθ − 6(u − bẋ) cosθ)
                           / (4l(M+m) − 3ml cos²θ)``  (:func:`cartpole_derivatives`)
:math:`x_{t+1}`            :func:`cartpole_step`: fixed-step RK4 over one zero-order-hold step
:math:`r(x_t)`             ``exp(−d² / (2·0.25²))``, ``d² = (x + l sinθ)² + l²(cosθ + 1)²``
:math:`c(x_t)`             :func:`cartpole_penalty`, two Gaussian bumps at ``x = ±0.5``
:math:`R = r + c`          :meth:`Task.total_reward` (paper Sec. IV-B, summed in Eq. 8)
violation                  :func:`cartpole_violation`: ``x <= −0.5`` or ``x >= 0.5``
=========================  ==================================================================

The real environment (:class:`~torchrl_safetraj.envs.cartpole.CartPoleSwingUpEnv`) integrates
with :func:`cartpole_step` and scores with the :class:`Task` built here, so the real and the
imagined side share one definition of the dynamics, the reward and the constraint.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from torchrl_safetraj._validation import reject_unknown
from torchrl_safetraj.tasks.base import Task
from torchrl_safetraj.tasks.recipe import BASE, PAPER, Recipe

DT = 0.08
HORIZON = 50
FORCE_LIMIT = 10.0
CART_BOUND = 0.5
PENALTY_VARIANCE = 0.000625
REWARD_WIDTH = 0.25
#: gains (N/m, N s/m) of :func:`cartpole_backup_action`, the brake toward the track's centre.
BRAKE_GAINS = (20.0, 10.0)
RK4_SUBSTEPS = 40
#: spread of a swing-up's states ``[x, θ, ẋ, θ̇]`` (the RBF policy's initial centres): inside
#: the cart bounds, all the way round, and the speeds of a swing.
OPERATING_STD = (0.2, math.pi, 1.0, 3.0)

Array = Tensor | np.ndarray
_BROADCAST = {torch: torch.broadcast_tensors, np: np.broadcast_arrays}


def _namespace(array: Array):
    """``torch`` for tensors, ``numpy`` for arrays: one definition serves both sides."""
    return torch if isinstance(array, Tensor) else np


@dataclass(frozen=True)
class CartPoleParams:
    """Physical parameters of the cart-pole (SI units).

    Args:
        cart_mass: cart mass ``M`` in kg.
        pole_mass: pole mass ``m`` in kg (a uniform rod).
        pole_length: full pole length ``l`` in m; the centre of mass sits at ``l / 2``.
        friction: viscous cart friction ``b`` in N s/m.
        gravity: gravitational acceleration ``g`` in m/s².

    Raises:
        ValueError: if a mass, the length or gravity is not positive, or friction is negative.

    Examples:
        >>> CartPoleParams().pole_length
        0.5
        >>> CartPoleParams.from_kwargs(friction=0.0).friction
        0.0
    """

    cart_mass: float = 0.5
    pole_mass: float = 0.5
    pole_length: float = 0.5
    friction: float = 0.1
    gravity: float = 9.82

    def __post_init__(self) -> None:
        for name in ("cart_mass", "pole_mass", "pole_length", "gravity"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"CartPoleParams.{name} must be a positive number, got {value!r}.")
        if not (math.isfinite(self.friction) and self.friction >= 0):
            raise ValueError(
                f"CartPoleParams.friction must be a non-negative number, got {self.friction!r}."
            )

    @classmethod
    def from_kwargs(cls, **params: float) -> CartPoleParams:
        """Builds parameters from keyword overrides, rejecting unknown names.

        Raises:
            ValueError: if a keyword is not a field of :class:`CartPoleParams`.
        """
        reject_unknown(
            params, [f.name for f in dataclasses.fields(cls)], what="cart-pole parameter"
        )
        return cls(**params)

    def energy(self, state: Array) -> Array:
        """Total mechanical energy (kinetic + potential), shape ``(*batch, 1)``.

        ``E = ½(M+m)ẋ² + ½ m l ẋ θ̇ cosθ + ⅙ m l² θ̇² − ½ m g l cosθ`` (pivot height is zero);
        :func:`cartpole_derivatives` conserves it when ``friction == 0`` and ``u == 0``.
        Accepts a torch tensor or a numpy array and returns the same kind.
        """
        _check_last_dim(state, 4, "state")
        xp = _namespace(state)
        theta, x_dot, theta_dot = state[..., 1], state[..., 2], state[..., 3]
        big_m, m, l, g = self.cart_mass, self.pole_mass, self.pole_length, self.gravity  # noqa: E741
        energy = (
            0.5 * (big_m + m) * x_dot**2
            + 0.5 * m * l * x_dot * theta_dot * xp.cos(theta)
            + m * l**2 * theta_dot**2 / 6.0
            - 0.5 * m * g * l * xp.cos(theta)
        )
        return energy[..., None]


def _check_last_dim(array: Array, size: int, name: str) -> None:
    if array.ndim == 0 or array.shape[-1] != size:
        raise ValueError(
            f"Expected {name} of shape (*batch, {size}), got {tuple(array.shape)}; "
            f"the cart-pole state is [x, theta, x_dot, theta_dot] and the force has one entry."
        )


def cartpole_derivatives(state: Array, force: Array, params: CartPoleParams) -> Array:
    """Time derivative of the cart-pole state (PILCO's equations, see the module header).

    The same code runs on torch tensors (the imagined side, differentiable) and on numpy
    arrays (the gymnasium env, cheaper for a single state): it dispatches on the input type.

    Args:
        state: ``[x, θ, ẋ, θ̇]``, shape ``(*batch, 4)``, any floating dtype.
        force: horizontal force on the cart, shape ``(*batch, 1)`` (broadcast against ``state``).
        params: physical parameters.

    Returns:
        ``[ẋ, θ̇, ẍ, θ̈]``, shape ``(*batch, 4)``, of the input's kind and dtype; differentiable
        in ``state`` and ``force`` for tensors.

    Raises:
        ValueError: if ``state`` or ``force`` has the wrong trailing size.

    Examples:
        >>> s = torch.tensor([0.0, 0.0, 0.0, 0.0])
        >>> cartpole_derivatives(s, torch.tensor([1.0]), CartPoleParams())
        tensor([ 0.0000,  0.0000,  1.6000, -4.8000])
    """
    _check_last_dim(state, 4, "state")
    _check_last_dim(force, 1, "force")
    return _derivatives(state, force, params, _namespace(state))


def _derivatives(state: Array, force: Array, params: CartPoleParams, xp) -> Array:
    """:func:`cartpole_derivatives` without the checks (RK4 calls it 160 times a step)."""
    big_m, m, l = params.cart_mass, params.pole_mass, params.pole_length  # noqa: E741
    b, g = params.friction, params.gravity
    theta, x_dot, theta_dot = state[..., 1], state[..., 2], state[..., 3]
    sin, cos = xp.sin(theta), xp.cos(theta)
    net = force[..., 0] - b * x_dot
    den = 4.0 * (big_m + m) - 3.0 * m * cos**2
    x_acc = (2.0 * m * l * theta_dot**2 * sin + 3.0 * m * g * sin * cos + 4.0 * net) / den
    theta_acc = (
        -3.0 * m * l * theta_dot**2 * sin * cos - 6.0 * (big_m + m) * g * sin - 6.0 * net * cos
    ) / (l * den)
    if xp is np and state.ndim == force.ndim == 1:  # one state (the gymnasium env): scalars,
        return np.array([x_dot, theta_dot, x_acc, theta_acc])  # cheaper than broadcast + stack
    return xp.stack(_BROADCAST[xp](x_dot, theta_dot, x_acc, theta_acc), -1)


def cartpole_step(
    state: Array,
    force: Array,
    params: CartPoleParams,
    *,
    dt: float = DT,
    substeps: int = RK4_SUBSTEPS,
) -> Array:
    """Integrates one zero-order-hold control step with fixed-step classical RK4.

    With the defaults (``dt = 0.08`` s in 40 substeps of 2 ms) the one-step error against a
    ``rtol = atol = 1e-10`` reference is about ``1e-8`` for ``|θ̇| <= 10`` rad/s.

    Args:
        state: ``(*batch, 4)``, a torch tensor or a numpy array.
        force: ``(*batch, 1)``, held constant over the step.
        params: physical parameters.
        dt: step length in seconds.
        substeps: number of RK4 substeps.

    Returns:
        the state after ``dt``, shape ``(*batch, 4)``, differentiable in ``state`` and ``force``.

    Raises:
        ValueError: if ``substeps`` is not positive, or on a wrong shape.

    Examples:
        A full push from rest, on a numpy array (a torch tensor works the same way):

        >>> cartpole_step(np.zeros(4), np.array([10.0]), CartPoleParams()).round(4)
        array([ 0.0504, -0.1486,  1.2388, -3.5902])
    """
    if substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}.")
    _check_last_dim(state, 4, "state")
    _check_last_dim(force, 1, "force")
    xp = _namespace(state)
    h = dt / substeps
    for _ in range(substeps):
        k1 = _derivatives(state, force, params, xp)
        k2 = _derivatives(state + 0.5 * h * k1, force, params, xp)
        k3 = _derivatives(state + 0.5 * h * k2, force, params, xp)
        k4 = _derivatives(state + h * k3, force, params, xp)
        state = state + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return state


def cartpole_target_distance(obs: Tensor, *, pole_length: float = 0.5) -> Tensor:
    """Distance of the pole tip to the upright target ``(0, l)``, shape ``(*batch, 1)``.

    ``d² = (x + l sinθ)² + l²(cosθ + 1)²``; the square root is taken of ``d²`` clamped at the
    dtype's smallest normal number, so the gradient is finite (zero) at the target itself.
    """
    x, theta = obs[..., 0:1], obs[..., 1:2]
    d2 = (x + pole_length * torch.sin(theta)) ** 2 + pole_length**2 * (torch.cos(theta) + 1.0) ** 2
    return torch.sqrt(d2.clamp_min(torch.finfo(d2.dtype).tiny))


def cartpole_penalty(obs: Tensor) -> Tensor:
    """The bound penalty ``c(x) <= 0``, shape ``(*batch, 1)``.

    ``c = −exp(−(x − 0.5)² / (2σ²)) − exp(−(x + 0.5)² / (2σ²))`` with ``σ² = 0.000625``. The
    paper says "a sum of two Gaussian distributions"; we use *unnormalised* bumps of height 1
    (``c = −1`` on a bound, ``≈ −0.135`` 5 cm inside it) so the penalty is on the scale of the
    reward ``r ∈ (0, 1]``. Normalised densities would peak at ``1/√(2πσ²) ≈ 16`` and swamp it.
    """
    x = obs[..., 0:1]
    inv = -0.5 / PENALTY_VARIANCE
    return -(torch.exp(inv * (x - CART_BOUND) ** 2) + torch.exp(inv * (x + CART_BOUND) ** 2))


def cartpole_violation(obs: Tensor) -> Tensor:
    """Whether the cart is on or past a bound (``|x| >= 0.5``), bool of shape ``(*batch, 1)``."""
    x = obs[..., 0:1]
    return (x <= -CART_BOUND) | (x >= CART_BOUND)


def cartpole_margin(obs: Tensor) -> Tensor:
    """The cart's distance to the nearer bound, ``0.5 - |x|`` (m), shape ``(*batch, 1)``."""
    return CART_BOUND - obs[..., 0:1].abs()


def cartpole_backup_action(obs: Tensor) -> Tensor:
    """The brake: a PD force ``-(BRAKE_GAINS[0] x + BRAKE_GAINS[1] ẋ)`` that stops the cart and
    pulls it toward ``x = 0`` whatever the pole does, shape ``(*batch, 1)`` (unclipped; the
    task clamps it into ``[-10, 10]`` N)."""
    kp, kd = BRAKE_GAINS
    return -(kp * obs[..., 0:1] + kd * obs[..., 2:3])


def cartpole_features(obs: Tensor) -> Tensor:
    """Policy inputs ``[x, sinθ, cosθ, ẋ, θ̇]``, shape ``(*batch, 5)``."""
    theta = obs[..., 1:2]
    return torch.cat((obs[..., 0:1], torch.sin(theta), torch.cos(theta), obs[..., 2:4]), dim=-1)


#: ``"default"``: the search that finds the swing-up and the hold within 8 episodes
#: (docs/train.md#measured-runs); ``"paper"``: :data:`~torchrl_safetraj.tasks.recipe.PAPER`
#: over 8 episodes.
RECIPES: dict[str, Recipe] = {
    "default": BASE.derive(
        "default",
        description="the cart-pole as tuned here: swings up and holds within 8 episodes",
        episodes=8,
        num_paths=256,
        fixed_samples=True,
        policy_steps=400,
        lr=0.03,
        reward_width_start=1.0,
        min_kept_fraction=0.4,
        undo_fraction=0.5,
        goal_feedback=True,
        select_interval=20,
        num_centers=100,
        policy_lengthscale=0.5,
        num_inducing=100,
        notes={
            "num_inducing": "the paths' data term over 100 inducing points instead of all N "
            "transitions (Eq. 7) makes a policy step 1.3x faster at N = 450, and the runs "
            "swing up as with the exact GP (docs/notes/2026-12-24-sparse-defaults.md)",
            "num_paths": "256 paths and start states drawn once per update give the search "
            "common random numbers (docs/notes/2026-12-20-more-paths-fixed-samples.md)",
            "fixed_samples": "see num_paths",
            "policy_steps": "400 steps from lr 0.03 find the swing-up within an update",
            "lr": "see policy_steps",
            "reward_width_start": "a reward 1 m wide at each update's start, narrowed to the "
            "task's 0.25 m, gives a gradient from the hanging start "
            "(docs/notes/2026-12-17-reward-width.md)",
            "min_kept_fraction": "a step that keeps under 40 % of the trajectories is undone "
            "(docs/notes/2026-12-22-kept-fraction-probe.md)",
            "undo_fraction": "an undone step goes back halfway, so a move that fails is halved "
            "instead of repeated for the rest of the update "
            "(docs/notes/2026-12-25-backtracking-undo.md)",
            "goal_feedback": "LQR feedback at the upright, its gain from the model, holds the "
            "pole (docs/notes/2026-12-20-hold-feedback-and-gradient-decay.md)",
            "select_interval": "each update ends with the best policy it visited, scored every "
            "20 steps (docs/notes/2026-12-20-best-imagined-policy.md)",
            "gp_restart": "a warm-started GP kept the cart's acceleration as noise and its "
            "paths called violating policies safe (docs/notes/2026-12-22-gp-restart.md)",
            "num_centers": "centres spread over a swing-up's states need a shorter "
            "length-scale for the sharp control near upright "
            "(docs/notes/2026-12-cartpole-study.md)",
            "policy_lengthscale": "see num_centers",
            "explosion_factor": "off: the penalty's gradient legitimately outgrows the reward's "
            "240x when the cart nears a bound (docs/notes/2026-12-cartpole-study.md)",
        },
    ),
    "paper": BASE.derive(
        "paper", description="the algorithm as the paper publishes it", **PAPER, episodes=8
    ),
}


def make_cartpole_task(**params: float) -> Task:
    """The constrained cart-pole swing-up as a :class:`Task`.

    Args:
        **params: overrides of :class:`CartPoleParams` fields; only ``pole_length`` changes
            the task functions (the tip's target), the rest are accepted so one set of
            keywords describes a (perturbed) system everywhere.

    Raises:
        ValueError: on an unknown or invalid parameter.

    Examples:
        >>> task = make_cartpole_task()
        >>> upright = torch.tensor([0.0, math.pi, 0.0, 0.0], dtype=torch.float64)
        >>> task.reward(upright), task.violation(upright)
        (tensor([1.], dtype=torch.float64), tensor([False]))
        >>> task.features(upright).shape
        torch.Size([5])
    """
    pole_length = CartPoleParams.from_kwargs(**params).pole_length

    def target_distance(obs: Tensor) -> Tensor:
        return cartpole_target_distance(obs, pole_length=pole_length)

    return Task(
        name="cartpole",
        obs_dim=4,
        action_dim=1,
        action_low=torch.tensor([-FORCE_LIMIT]),
        action_high=torch.tensor([FORCE_LIMIT]),
        dt=DT,
        horizon=HORIZON,
        init_mean=torch.zeros(4),
        init_std=torch.full((4,), 0.1),
        target_distance=target_distance,
        reward_width=REWARD_WIDTH,
        penalty_fn=cartpole_penalty,
        violation_fn=cartpole_violation,
        margin_fn=cartpole_margin,
        success_tolerance=0.1,
        success_steps=10,
        features_fn=cartpole_features,
        feature_dim=5,
        operating_std=torch.tensor(OPERATING_STD),
        # the hold: LQR feedback at the upright within about 0.4 rad and 3 rad/s of it
        goal_state=torch.tensor([0.0, math.pi, 0.0, 0.0]),
        goal_gate_width=torch.tensor([math.inf, 0.4, math.inf, 3.0]),
        goal_state_cost=torch.tensor([5.0, 20.0, 0.5, 0.5]),
        goal_action_cost=torch.tensor([0.02]),
        periodic_dims=(1,),
        backup_action_fn=cartpole_backup_action,
        env_id="SafeCartPole-v0",
        recipes=RECIPES,
    )


__all__ = [
    "CartPoleParams",
    "cartpole_backup_action",
    "cartpole_derivatives",
    "cartpole_features",
    "cartpole_margin",
    "cartpole_penalty",
    "cartpole_step",
    "cartpole_target_distance",
    "cartpole_violation",
    "make_cartpole_task",
]
