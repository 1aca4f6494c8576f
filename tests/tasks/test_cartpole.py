"""Cart-pole task: equations (energy), integrator accuracy, reward, penalty, constraint."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.tasks.cartpole import (
    CartPoleParams,
    cartpole_derivatives,
    cartpole_features,
    cartpole_penalty,
    cartpole_step,
    cartpole_violation,
    make_cartpole_task,
)

FRICTIONLESS = CartPoleParams(friction=0.0)


def _random_states(n: int, seed: int = 0, max_theta_dot: float = 10.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    low = [-0.5, -2 * np.pi, -3.0, -max_theta_dot]
    return rng.uniform(low, [-v for v in low], size=(n, 4))


def _flipped_derivatives(state: np.ndarray, force: np.ndarray, params: CartPoleParams):
    """The equations with the sign of both θ̇² terms flipped (a bug seen in public ports)."""
    m, l, big_m = params.pole_mass, params.pole_length, params.cart_mass  # noqa: E741
    theta, theta_dot = state[..., 1], state[..., 3]
    den = 4 * (big_m + m) - 3 * m * np.cos(theta) ** 2
    out = cartpole_derivatives(state, force, params).copy()
    out[..., 2] -= 2 * (2 * m * l * theta_dot**2 * np.sin(theta)) / den
    out[..., 3] -= 2 * (-3 * m * l * theta_dot**2 * np.sin(theta) * np.cos(theta)) / (l * den)
    return out


def _energy_drift(derivatives, state0: np.ndarray, seconds: float = 4.0) -> float:
    """Largest relative change of the frictionless, unforced energy along a tight ODE solve."""
    force = np.zeros(1)
    sol = solve_ivp(
        lambda t, s: derivatives(s, force, FRICTIONLESS),
        (0.0, seconds),
        state0,
        method="DOP853",
        rtol=1e-10,
        atol=1e-10,
        dense_output=True,
    )
    energy = FRICTIONLESS.energy(sol.sol(np.linspace(0.0, seconds, 201)).T)[:, 0]
    return float(np.abs(energy - energy[0]).max() / abs(energy[0]))


# A big swing: E0 = +1.23 J (the pole goes over the top), far from E = 0.
SWING = np.array([0.0, 2.0, 0.5, 6.0])


class TestDynamics:
    def test_power_balance(self):
        """dE/dt = (u − b ẋ) ẋ: the only work is done by the force and friction on the cart.

        An independent check of every term of the equations (inertia, gravity, the θ̇² terms,
        force and friction), by autograd of the energy along the vector field.
        """
        params = CartPoleParams(friction=0.3)
        state = torch.tensor(_random_states(64), requires_grad=True)
        force = torch.empty(64, 1, dtype=torch.float64).uniform_(-10, 10)
        (grad,) = torch.autograd.grad(params.energy(state).sum(), state)
        power = (grad * cartpole_derivatives(state, force, params)).sum(-1)
        x_dot = state[:, 2].detach()
        expected = (force[:, 0] - params.friction * x_dot) * x_dot
        torch.testing.assert_close(power, expected, rtol=1e-10, atol=1e-10)

    def test_energy_conserved_without_friction_and_force(self):
        assert _energy_drift(cartpole_derivatives, SWING) < 1e-8

    def test_flipped_theta_dot_squared_terms_break_energy(self):
        """The conservation test above is sharp enough to catch the sign bug."""
        assert _energy_drift(_flipped_derivatives, SWING) > 0.1

    def test_rk4_step_conserves_energy_over_the_horizon(self):
        state, force = SWING.copy(), np.zeros(1)
        e0 = FRICTIONLESS.energy(state)
        for _ in range(50):
            state = cartpole_step(state, force, FRICTIONLESS)
        assert abs(FRICTIONLESS.energy(state) - e0)[0] / abs(e0[0]) < 1e-8

    @pytest.mark.parametrize("seed", [0, 1])
    def test_step_matches_solve_ivp(self, seed):
        states = _random_states(10, seed)
        forces = np.random.default_rng(seed + 10).uniform(-10, 10, size=(10, 1))
        params = CartPoleParams()
        for s, u in zip(states, forces, strict=True):
            ref = solve_ivp(
                lambda t, y, u=u: cartpole_derivatives(y, u, params),
                (0.0, 0.08),
                s,
                method="DOP853",
                rtol=1e-10,
                atol=1e-10,
            ).y[:, -1]
            np.testing.assert_allclose(cartpole_step(s, u, params), ref, rtol=0, atol=1e-7)

    def test_torch_and_numpy_agree_and_batch(self):
        states, forces = _random_states(8), np.linspace(-10, 10, 8)[:, None]
        params = CartPoleParams()
        out_np = cartpole_step(states, forces, params)
        out_t = cartpole_step(torch.tensor(states), torch.tensor(forces), params)
        np.testing.assert_allclose(out_t.numpy(), out_np, rtol=1e-13, atol=1e-13)
        for dtype in (np.float64, np.float32):  # one state (the env's path): the same numbers
            single = cartpole_step(states[3].astype(dtype), forces[3].astype(dtype), params)
            batch = cartpole_step(states.astype(dtype), forces.astype(dtype), params)
            assert single.dtype == dtype and np.array_equal(single, batch[3])
        mixed = cartpole_step(states[3], forces, params)  # one state, a batch of forces
        np.testing.assert_allclose(mixed[3], out_np[3], rtol=1e-13, atol=1e-13)

    def test_step_gradcheck_and_dtype(self):
        state = torch.tensor(_random_states(3), requires_grad=True)
        force = torch.tensor([[1.0], [-4.0], [9.0]], dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(
            lambda s, u: cartpole_step(s, u, CartPoleParams(), substeps=2), (state, force)
        )
        out32 = cartpole_step(state.detach().float(), force.detach().float(), CartPoleParams())
        assert out32.dtype == torch.float32

    def test_bad_shapes_and_params(self):
        with pytest.raises(ValueError, match=r"Expected state of shape \(\*batch, 4\), got \(3,\)"):
            cartpole_derivatives(torch.zeros(3), torch.zeros(1), CartPoleParams())
        with pytest.raises(
            ValueError, match=r"Expected force of shape \(\*batch, 1\), got \(2, 2\)"
        ):
            cartpole_step(torch.zeros(2, 4), torch.zeros(2, 2), CartPoleParams())
        with pytest.raises(ValueError, match="substeps must be a positive integer, got 0"):
            cartpole_step(torch.zeros(4), torch.zeros(1), CartPoleParams(), substeps=0)
        with pytest.raises(ValueError, match="cart_mass must be a positive number, got -1"):
            CartPoleParams(cart_mass=-1.0)
        with pytest.raises(ValueError, match="friction must be a non-negative number"):
            CartPoleParams(friction=-0.1)


def _state(x=0.0, theta=math.pi, x_dot=0.0, theta_dot=0.0, dtype=torch.float64):
    return torch.tensor([x, theta, x_dot, theta_dot], dtype=dtype)


class TestTask:
    task = make_cartpole_task()

    @pytest.mark.parametrize("theta", [math.pi, -math.pi, 3 * math.pi])
    def test_reward_is_one_at_the_upright_target(self, theta):
        obs = _state(theta=theta, x_dot=1.0, theta_dot=-2.0).requires_grad_()
        reward = self.task.reward(obs)
        torch.testing.assert_close(reward, torch.ones(1, dtype=torch.float64))
        (grad,) = torch.autograd.grad(reward.sum(), obs)
        assert torch.isfinite(grad).all()

    @pytest.mark.parametrize(
        "x, theta, d2",
        [
            (0.0, 0.0, 1.0),  # hanging down: tip 2 l below the target
            (0.3, math.pi, 0.09),  # upright, cart 0.3 m off centre
            (0.0, math.pi / 2, 0.5),  # horizontal: tip at (l, 0)
            (-0.2, 2.5, (-0.2 + 0.5 * math.sin(2.5)) ** 2 + 0.25 * (math.cos(2.5) + 1) ** 2),
        ],
    )
    def test_reward_at_known_states(self, x, theta, d2):
        expected = torch.tensor([math.exp(-d2 / (2 * 0.25**2))], dtype=torch.float64)
        torch.testing.assert_close(self.task.reward(_state(x, theta)), expected)

    def test_pole_length_moves_the_target(self):
        long_pole = make_cartpole_task(pole_length=1.0)
        down = _state(theta=0.0)  # d = 2 l
        assert long_pole.target_distance(down).item() == pytest.approx(2.0)
        assert self.task.target_distance(down).item() == pytest.approx(1.0)

    @pytest.mark.parametrize(
        "x, expected",
        [
            (0.5, -1.0),
            (-0.5, -1.0),
            (0.45, -math.exp(-2.0)),  # 5 cm inside: (0.05)² / (2·0.000625) = 2
            (-0.475, -math.exp(-0.5)),
            (0.0, -2 * math.exp(-200.0)),
        ],
    )
    def test_penalty_at_known_positions(self, x, expected):
        penalty = self.task.penalty(_state(x=x))
        torch.testing.assert_close(penalty, torch.tensor([expected], dtype=torch.float64))
        assert self.task.total_reward(_state(x=x)).item() == pytest.approx(
            self.task.reward(_state(x=x)).item() + expected
        )

    def test_reward_and_penalty_gradcheck(self):
        obs = torch.tensor(_random_states(5), requires_grad=True)
        assert torch.autograd.gradcheck(self.task.reward, (obs,))
        assert torch.autograd.gradcheck(cartpole_penalty, (obs * 0.2 + 0.45,))

    def test_violation_bounds_shape_and_dtype(self):
        x = torch.tensor([-0.6, -0.5, -0.4999, 0.0, 0.4999, 0.5, 0.7])
        obs = torch.zeros(7, 4).index_copy(1, torch.tensor([0]), x[:, None])
        violation = cartpole_violation(obs)
        assert violation.dtype == torch.bool and violation.shape == (7, 1)
        assert violation[:, 0].tolist() == [True, True, False, False, False, True, True]
        assert self.task.violation(torch.zeros(2, 3, 4)).shape == (2, 3, 1)
        # the margin: distance to the nearer bound, at most zero exactly on violation
        margin = self.task.margin(obs)
        torch.testing.assert_close(margin[:, 0], 0.5 - x.abs())
        assert torch.equal(margin <= 0, violation)

    def test_a_task_without_a_margin_reports_nan(self):
        task = dataclasses.replace(self.task, margin_fn=None)
        assert torch.isnan(task.margin(torch.zeros(2, 4))).all()

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtype_and_batch_shapes_preserved(self, dtype):
        obs = torch.zeros(2, 3, 4, dtype=dtype)
        for fn in (self.task.reward, self.task.penalty, self.task.total_reward):
            out = fn(obs)
            assert out.shape == (2, 3, 1) and out.dtype == dtype
        assert self.task.features(obs).shape == (2, 3, 5)

    def test_features(self):
        obs = torch.tensor([[0.1, 0.3, -0.2, 1.5]], dtype=torch.float64)
        expected = torch.tensor(
            [[0.1, math.sin(0.3), math.cos(0.3), -0.2, 1.5]], dtype=torch.float64
        )
        torch.testing.assert_close(cartpole_features(obs), expected)
        assert self.task.feature_dim == 5

    def test_success(self):
        states = _state().expand(50, 4).clone()
        states[:40, 1] = 0.0  # hanging for most of the episode, upright for the last 10
        near_miss = states.clone()
        near_miss[40, 1] = math.pi - 0.21  # tip 0.105 m from the target at one tail step
        unsafe = states.clone()
        unsafe[5, 0] = 0.5  # touched a bound early on
        short = states.clone()
        short[40, 1] = 0.0  # upright for only the last 9 steps
        dropped = states.clone()
        dropped[20:30, 1] = math.pi  # upright for 10 steps mid-episode ...
        dropped[30:, 1] = 0.0  # ... then dropped
        batch = torch.stack([states, near_miss, unsafe, short, dropped])
        assert self.task.success(batch).tolist() == [True, False, False, False, True]
        assert self.task.holds_at_end(batch).tolist() == [True, False, False, False, False]

    def test_task_data(self):
        task = self.task
        assert (task.obs_dim, task.action_dim, task.horizon, task.dt) == (4, 1, 50, 0.08)
        assert task.action_low.tolist() == [-10.0] and task.action_high.tolist() == [10.0]
        dist = task.initial_distribution(dtype=torch.float64)
        torch.testing.assert_close(dist.mean, torch.zeros(4, dtype=torch.float64))
        torch.testing.assert_close(dist.stddev, torch.full((4,), 0.1, dtype=torch.float64))
        assert dist.sample((3,)).shape == (3, 4)

    def test_registry(self):
        task = get_task("cartpole", pole_length=0.6)
        assert task.name == "cartpole"
        assert task.target_distance(_state(theta=0.0)).item() == pytest.approx(1.2)
        with pytest.raises(
            ValueError, match="Unknown task 'nope'; valid tasks are: cartpole, panda"
        ):
            get_task("nope")

    def test_unknown_parameter(self):
        with pytest.raises(
            ValueError, match=r"Unknown cart-pole parameter\(s\) pole_mas; valid ones are"
        ):
            make_cartpole_task(pole_mas=0.4)


def test_the_backup_action_brakes_the_cart_inside_the_bounds_whatever_the_pole_does():
    # from |x| <= 0.3 moving at up to 1 m/s (outward too), any pole angle and speed <= 6 rad/s,
    # 50 steps of the brake on the true dynamics keep the cart inside |x| < 0.5 and stop it
    task = make_cartpole_task()
    rng = np.random.default_rng(0)
    state = torch.from_numpy(
        rng.uniform([-0.3, -np.pi, -1.0, -6.0], [0.3, np.pi, 1.0, 6.0], (500, 4))
    )
    widest = state[:, 0].abs()
    for _ in range(50):
        force = task.backup_action(state)
        assert force.abs().max() <= 10.0
        state = cartpole_step(state, force, CartPoleParams())
        widest = torch.maximum(widest, state[:, 0].abs())
    assert widest.max() < 0.45
    assert state[:, 0].abs().max() < 0.1 and state[:, 2].abs().max() < 0.5
