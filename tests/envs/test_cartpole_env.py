"""SafeCartPole-v0: physics against an independent integration, episode logic, API contracts."""

from __future__ import annotations

import math
import time
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from scipy.integrate import solve_ivp
from torchrl.data import Categorical, Unbounded
from torchrl.envs import GymEnv
from torchrl.envs.libs.gym import default_info_dict_reader
from torchrl.envs.utils import check_env_specs

import torchrl_safetraj.envs  # noqa: F401  (registers SafeCartPole-v0)
from torchrl_safetraj.envs.cartpole import CartPoleSwingUpEnv


def _lagrangian_rhs(state, u, *, cart_mass=0.5, pole_mass=0.5, pole_length=0.5, friction=0.1):
    """Reference ODE from the Lagrangian of a cart with a uniform rod (COM at l/2, I = ml²/12).

    Written independently of PILCO's closed form: solve M(q) q̈ = f with the mass matrix.
    """
    _, theta, x_dot, theta_dot = state
    big_m, m, h, g = cart_mass, pole_mass, pole_length / 2, 9.82
    mass = np.array([[big_m + m, m * h * np.cos(theta)], [m * h * np.cos(theta), 4 * m * h**2 / 3]])
    rhs = np.array(
        [u - friction * x_dot + m * h * theta_dot**2 * np.sin(theta), -m * g * h * np.sin(theta)]
    )
    return np.concatenate([[x_dot, theta_dot], np.linalg.solve(mass, rhs)])


def _reference_step(state, u, **params):
    sol = solve_ivp(
        lambda t, s: _lagrangian_rhs(s, u, **params),
        (0.0, 0.08),
        state,
        method="DOP853",
        rtol=1e-10,
        atol=1e-10,
    )
    return sol.y[:, -1]


def _env_at(state, **kwargs) -> CartPoleSwingUpEnv:
    env = CartPoleSwingUpEnv(**kwargs)
    env.reset(seed=0, options={"state": state})
    return env


def _force(u: float) -> np.ndarray:
    return np.array([u], dtype=np.float32)


@pytest.mark.parametrize(
    "state, u, params",
    [
        ([0.0, 0.0, 0.0, 0.0], 10.0, {}),
        ([0.1, 2.5, -1.0, 6.0], -7.0, {}),
        ([-0.3, -4.0, 2.0, -9.0], 3.0, {}),
        ([0.2, 1.0, 0.5, 3.0], -10.0, {"cart_mass": 0.7, "pole_mass": 0.4, "friction": 0.3}),
    ],
)
def test_one_step_matches_independent_integration(state, u, params):
    env = _env_at(state, **params)
    obs, *_ = env.step(_force(u))
    np.testing.assert_allclose(obs, _reference_step(np.array(state), u, **params), atol=1e-7)


def test_violation_terminates_at_the_first_bound_crossing():
    env = _env_at([0.3, 0.0, 0.0, 0.0])
    xs, infos = [], []
    for _ in range(50):
        obs, reward, terminated, truncated, info = env.step(_force(10.0))
        xs.append(obs[0])
        infos.append(info)
        if terminated:
            break
    assert terminated and not truncated
    assert xs[-1] >= 0.5 and all(x < 0.5 for x in xs[:-1])
    assert infos[-1]["violation"] and infos[-1]["cost"] == 1.0
    assert not any(i["violation"] for i in infos[:-1]) and all(i["cost"] == 0.0 for i in infos[:-1])
    assert reward == pytest.approx(info["task_reward"] + env.task.penalty(torch.tensor(obs)).item())


def test_truncates_after_50_steps():
    env = _env_at([0.0, 0.0, 0.0, 0.0])  # hanging at rest stays at rest
    for step in range(1, 51):
        obs, reward, terminated, truncated, info = env.step(_force(0.0))
        assert not terminated and truncated == (step == 50)
    assert reward == pytest.approx(math.exp(-8.0))  # d = 2 l = 1 m


@pytest.mark.parametrize("include_penalty", [True, False])
def test_env_agrees_with_task_functions(include_penalty):
    rng = np.random.default_rng(3)
    env = CartPoleSwingUpEnv(include_penalty=include_penalty)
    for _ in range(20):
        start = rng.uniform([-0.5, -np.pi, -2.0, -8.0], [0.5, np.pi, 2.0, 8.0])
        env.reset(options={"state": start})
        _, reward, terminated, _, info = env.step(_force(rng.uniform(-10, 10)))
        state = torch.from_numpy(env.state)
        task_fn = env.task.total_reward if include_penalty else env.task.reward
        assert reward == pytest.approx(task_fn(state).item(), rel=1e-12, abs=1e-12)
        assert info["task_reward"] == pytest.approx(env.task.reward(state).item(), rel=1e-12)
        assert terminated == info["violation"] == env.task.violation(state).item()


def test_upright_reward_and_unwrapped_angle():
    env = _env_at([0.0, 3 * math.pi, 0.0, 0.0])  # upright, one full turn on
    obs, reward, *_ = env.step(_force(0.0))
    assert obs[1] == pytest.approx(3 * math.pi)  # not wrapped into [-π, π)
    assert reward == pytest.approx(1.0, abs=1e-12)


def test_reset_state_round_trip_and_initial_distribution():
    env = CartPoleSwingUpEnv()
    state = np.array([0.1, -2.0, 0.3, 4.0])
    obs, _ = env.reset(options={"state": state})
    np.testing.assert_array_equal(obs, state)
    np.testing.assert_array_equal(env.state, state)
    assert obs.dtype == np.float64

    first, _ = env.reset(seed=5)
    again, _ = env.reset(seed=5)
    np.testing.assert_array_equal(first, again)
    draws = np.stack([env.reset()[0] for _ in range(2000)])
    np.testing.assert_allclose(draws.mean(0), 0.0, atol=0.01)  # 4.5 standard errors
    np.testing.assert_allclose(draws.std(0), 0.1, atol=0.008)


def test_observation_noise_leaves_reward_on_the_true_state():
    env = CartPoleSwingUpEnv(obs_noise_std=0.05)
    env.reset(seed=1, options={"state": [0.0, math.pi, 0.0, 0.0]})
    noise = []
    for _ in range(50):
        obs, reward, *_ = env.step(_force(0.0))
        noise.append(obs - env.state)
    assert np.std(noise) == pytest.approx(0.05, rel=0.15)
    assert reward == pytest.approx(env.task.total_reward(torch.from_numpy(env.state)).item())


def test_physical_parameters_and_action_clipping():
    state = [0.0, 1.0, 0.0, 0.0]
    default = _env_at(state).step(_force(10.0))[0]
    heavier = _env_at(state, pole_mass=0.8).step(_force(10.0))[0]
    clipped = _env_at(state).step(np.array([25.0], dtype=np.float32))[0]
    assert np.abs(heavier - default).max() > 1e-3
    np.testing.assert_array_equal(clipped, default)


def test_bad_input_errors():
    env = CartPoleSwingUpEnv()
    with pytest.raises(ValueError, match=r"options\['state'\] must be 4 finite numbers.*\(3,\)"):
        env.reset(options={"state": [0.0, 1.0, 2.0]})
    with pytest.raises(ValueError, match=r"options\['state'\] must be 4 finite numbers"):
        env.reset(options={"state": [0.0, np.nan, 0.0, 0.0]})
    with pytest.raises(ValueError, match=r"Unknown reset option\(s\) \['x0'\]"):
        env.reset(options={"x0": [0.0] * 4})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be one finite force"):
        env.step(np.zeros(2, dtype=np.float32))
    with pytest.raises(TypeError, match="unexpected keyword argument 'pole_mas'"):
        CartPoleSwingUpEnv(pole_mas=0.3)
    with pytest.raises(ValueError, match="friction must be a non-negative number"):
        CartPoleSwingUpEnv(friction=-1.0)
    with pytest.raises(ValueError, match="obs_noise_std must be a non-negative number"):
        CartPoleSwingUpEnv(obs_noise_std=-0.1)
    with pytest.raises(ValueError, match="Unsupported render_mode 'human'"):
        CartPoleSwingUpEnv(render_mode="human")


def test_rgb_array_frames():
    assert _env_at([0.0] * 4).render() is None
    left = _env_at([-0.3, 0.0, 0.0, 0.0], render_mode="rgb_array").render()
    right = _env_at([0.3, 2.0, 0.0, 0.0], render_mode="rgb_array").render()
    assert left.shape == (300, 400, 3) and left.dtype == np.uint8
    cart = np.array([40, 90, 200], dtype=np.uint8)
    cart_columns = [np.flatnonzero((f == cart).all(-1).any(0)) for f in (left, right)]
    # 400 px span 2 (0.5 + l + 0.3) = 2.6 m: the cart moves 0.6 m = 92.3 px between frames
    assert cart_columns[1].mean() - cart_columns[0].mean() == pytest.approx(92.3, abs=1)


def test_gymnasium_check_env():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # advisory warnings about the unbounded Box and [-10, 10]
        check_env(gym.make("SafeCartPole-v0", render_mode="rgb_array").unwrapped)


def test_torchrl_check_env_specs_and_info_keys():
    env = GymEnv("SafeCartPole-v0")
    check_env_specs(env)
    reader = default_info_dict_reader(
        ["violation", "cost"],
        spec={
            "violation": Categorical(2, shape=(), dtype=torch.bool),
            "cost": Unbounded((), dtype=torch.float64),
        },
    )
    env = GymEnv("SafeCartPole-v0").set_info_dict_reader(reader)
    check_env_specs(env)
    env.set_seed(0)
    # the random forces come from torch's global generator: 3 of 300 of its seeds keep the cart
    # inside the bounds for all 50 steps; seed 0 hits one at step 15
    torch.manual_seed(0)
    rollout = env.rollout(60)
    assert rollout["next", "terminated"][-1].item()
    assert rollout["next", "violation"][-1].item() and rollout["next", "cost"][-1].item() == 1.0
    assert not rollout["next", "violation"][:-1].any()


def test_episode_is_fast():
    env = _env_at([0.0, 0.0, 0.0, 0.0])
    start = time.perf_counter()
    for _ in range(50):
        env.step(_force(0.0))
    assert time.perf_counter() - start < 1.0
