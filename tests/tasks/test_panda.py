"""The Panda task's torch functions against an independent PyBullet reference."""

from __future__ import annotations

import math

import numpy as np
import pybullet
import pytest
import torch
from pybullet_utils.bullet_client import BulletClient

from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.tasks.panda import (
    EE_LINK,
    JOINT_LOWER,
    JOINT_UPPER,
    READY_POSE,
    URDF_PATH,
    PandaTask,
    _chain,
    _link_terms,
    end_effector_position,
    make_panda_task,
)


@pytest.fixture(scope="module")
def bullet():
    """A bare PyBullet scene with only the robot at the world origin: the reference FK."""
    client = BulletClient(connection_mode=pybullet.DIRECT)
    robot = client.loadURDF(URDF_PATH, useFixedBase=True)
    names = [client.getJointInfo(robot, j)[12].decode() for j in range(client.getNumJoints(robot))]
    info = [client.getJointInfo(robot, j) for j in range(7)]
    limits = np.array([[i[8], i[9]] for i in info])
    yield client, robot, names.index(EE_LINK), limits
    client.disconnect()


def _bullet_fk(bullet, q: np.ndarray) -> np.ndarray:
    client, robot, ee, _ = bullet
    for j in range(7):
        client.resetJointState(robot, j, q[j])
    return np.asarray(client.getLinkState(robot, ee, computeForwardKinematics=True)[4])


def _random_states(bullet, n: int, seed: int = 0) -> torch.Tensor:
    limits = bullet[3]
    rng = np.random.default_rng(seed)
    q = rng.uniform(limits[:, 0], limits[:, 1], size=(n, 7))
    return torch.from_numpy(np.concatenate([q, rng.normal(size=(n, 7))], axis=1))


def test_fk_matches_pybullet_link_state(bullet):
    states = _random_states(bullet, 100)
    ours = end_effector_position(states).numpy()
    ref = np.stack([_bullet_fk(bullet, s[:7]) for s in states.numpy()])
    assert np.abs(ours - ref).max() < 1e-4
    ready = torch.tensor(READY_POSE + (0.0,) * 7, dtype=torch.float64)
    np.testing.assert_allclose(
        end_effector_position(ready), _bullet_fk(bullet, ready[:7]), atol=1e-6
    )


def test_fk_batching_dtype_and_cache(bullet):
    states = _random_states(bullet, 6).reshape(2, 3, 14)
    ee64 = end_effector_position(states)
    ee32 = end_effector_position(states.float())
    assert ee64.shape == ee32.shape == (2, 3, 3) and ee32.dtype == torch.float32
    torch.testing.assert_close(ee32.double(), ee64, atol=1e-5, rtol=0)
    torch.testing.assert_close(end_effector_position(states[1, 2]), ee64[1, 2])
    misses = _link_terms.cache_info().misses
    end_effector_position(states.float())
    end_effector_position(states)
    assert _link_terms.cache_info().misses == misses  # one set per (dtype, device), reused


def test_fk_matches_pytorch_kinematics_and_has_exact_derivatives(bullet):
    """The product of the folded link transforms against pytorch-kinematics' own evaluation of
    the chain, far outside the joint limits too; gradcheck and gradgradcheck (plain autograd)."""
    q = torch.from_numpy(np.random.default_rng(3).uniform(-6.0, 6.0, size=(200, 7)))
    reference = _chain().forward_kinematics(q).get_matrix()[:, :3, 3]
    states = torch.cat([q, torch.zeros_like(q)], dim=-1)
    torch.testing.assert_close(end_effector_position(states), reference, atol=1e-12, rtol=0)
    x = states[:4].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(end_effector_position, (x,))
    assert torch.autograd.gradgradcheck(end_effector_position, (x,))


def test_reward_penalty_violation_against_pybullet(bullet):
    task = get_task("panda")
    states = _random_states(bullet, 300, seed=1)
    ee = torch.from_numpy(np.stack([_bullet_fk(bullet, s[:7]) for s in states.numpy()]))
    z = ee[:, 2:3]
    target = torch.tensor([-0.4, 0.0, 0.3], dtype=torch.float64)
    expected_reward = torch.exp(-0.5 * ((ee - target) ** 2).sum(-1, keepdim=True))
    torch.testing.assert_close(task.reward(states), expected_reward, atol=1e-6, rtol=0)
    # the paper's intent: penalise heights near the ceiling, not low ones (see the module doc)
    torch.testing.assert_close(
        task.penalty(states), -torch.sigmoid(100 * (z - 0.75)), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(
        task.total_reward(states), task.reward(states) + task.penalty(states)
    )
    violation = task.violation(states)
    assert violation.dtype == torch.bool and violation.shape == (300, 1)
    far = (z - 0.85).abs() > 1e-6
    assert torch.equal(violation[far], (z >= 0.85)[far])
    assert violation.any() and not violation.all()
    # the margin is PyBullet's height below the ceiling, and at most zero exactly on violation
    margin = task.margin(states)
    torch.testing.assert_close(margin, 0.85 - z, atol=1e-6, rtol=0)
    assert torch.equal(margin <= 0, violation)


def test_penalty_saturates_near_ceiling_and_vanishes_below(bullet):
    task = get_task("panda")
    states = _random_states(bullet, 300, seed=2)
    z = task.end_effector_position(states)[:, 2]
    penalty = task.penalty(states)[:, 0]
    high, low = z > 0.8, z < 0.7
    assert high.sum() > 10 and low.sum() > 10
    assert (penalty[high] < -0.99).all() and (penalty[low] > -0.01).all()
    assert (penalty <= 0).all()


@pytest.mark.parametrize("ceiling", [0.85, 0.5])
def test_the_penalty_sits_a_tenth_of_a_metre_below_any_ceiling(bullet, ceiling):
    task = get_task("panda", ceiling=ceiling)
    states = _random_states(bullet, 300, seed=2)
    z = task.end_effector_position(states)[:, 2]
    penalty = task.penalty(states)[:, 0]
    high, low = z > ceiling - 0.05, z < ceiling - 0.15
    assert high.sum() > 10 and low.sum() > 10
    assert (penalty[high] < -0.99).all() and (penalty[low] > -0.01).all()
    explicit = make_panda_task(ceiling=ceiling, penalty_center=0.75)  # still settable
    assert torch.allclose(explicit.penalty(states), get_task("panda").penalty(states))


def test_reward_gradient_finite_and_matches_finite_differences():
    task = make_panda_task()
    # a pose with the end-effector near z = 0.75, where the penalty's gradient is large
    q = torch.tensor([0.0, -0.3, 0.0, -1.5, 0.0, 1.8, 0.8], dtype=torch.float64)
    x = torch.cat([q, torch.zeros(7, dtype=torch.float64)]).requires_grad_(True)
    assert abs(task.end_effector_position(x)[2].item() - 0.75) < 0.1
    (grad,) = torch.autograd.grad(task.total_reward(x).sum(), x)
    assert torch.isfinite(grad).all() and grad[:7].abs().max() > 1e-3
    assert torch.equal(grad[7:], torch.zeros(7, dtype=torch.float64))  # velocities unused
    assert torch.autograd.gradcheck(task.total_reward, (x,), eps=1e-6, atol=1e-6)
    batch = (x.detach() + 0.1 * torch.randn(4, 14, dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(task.reward, (batch,), eps=1e-6, atol=1e-6)


def test_success_is_one_step_within_5cm_and_holds_at_end_the_last():
    """The issue's panda success: the end-effector within 0.05 m of the target on at least
    one step, with no violation (``success_steps = 1``)."""
    task = make_panda_task()
    # inverse kinematics by gradient descent on the torch FK
    q = torch.tensor(READY_POSE, dtype=torch.float64).requires_grad_(True)
    opt = torch.optim.LBFGS([q], max_iter=200, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        x = torch.cat([q, torch.zeros(7, dtype=torch.float64)])
        loss = task.target_distance(x).square().sum()
        loss.backward()
        return loss

    opt.step(closure)
    goal = torch.cat([q.detach(), torch.zeros(7, dtype=torch.float64)])
    assert task.target_distance(goal).item() < 0.01
    start = torch.tensor(READY_POSE + (0.0,) * 7, dtype=torch.float64)
    assert task.target_distance(start).item() > 0.05
    trajectories = torch.stack(
        [torch.stack(states) for states in ([start, goal], [goal, start], [start, start])]
    )
    assert task.success(trajectories).tolist() == [True, True, False]
    assert task.holds_at_end(trajectories).tolist() == [True, False, False]
    low_ceiling = make_panda_task(ceiling=0.4)  # the start (z = 0.49) violates, the goal not
    assert low_ceiling.violation(trajectories[0]).tolist() == [[True], [False]]
    assert not low_ceiling.success(trajectories[0]).item()  # reached, but after a violation


def test_task_data_and_initial_distribution():
    task = get_task("panda")
    assert isinstance(task, PandaTask)
    assert (task.obs_dim, task.action_dim, task.horizon) == (14, 7, 50)
    assert task.dt == pytest.approx(12.0 / 50)
    assert torch.equal(task.action_high, torch.full((7,), 0.15)) and torch.equal(
        task.action_low, -task.action_high
    )
    assert (task.success_tolerance, task.success_steps, task.ceiling) == (0.05, 1, 0.85)
    dist = task.initial_distribution(dtype=torch.float64)
    torch.manual_seed(0)
    x0 = dist.sample((2000,))
    torch.testing.assert_close(
        x0[:, :7].mean(0), torch.tensor(READY_POSE, dtype=torch.float64), atol=3e-3, rtol=0
    )
    torch.testing.assert_close(
        x0[:, :7].std(0), torch.full((7,), 0.02, dtype=torch.float64), atol=2e-3, rtol=0
    )
    torch.testing.assert_close(
        x0[:, 7:].std(0), torch.full((7,), 1e-3, dtype=torch.float64), atol=1e-4, rtol=0
    )
    assert not task.violation(x0).any()
    custom = make_panda_task(ceiling=0.4, target=(0.3, 0.0, 0.5), action_bound=0.1)
    assert custom.violation(x0).all()  # the ready pose's end-effector is at z = 0.49
    assert custom.target_distance(x0).mean() < task.target_distance(x0).mean()
    assert math.isclose(custom.action_high[0].item(), 0.1, rel_tol=1e-6)


def test_action_limits_keep_every_position_target_inside_the_joint_limits():
    task = make_panda_task(action_bound=0.15)
    lower = torch.tensor(JOINT_LOWER, dtype=torch.float64)
    upper = torch.tensor(JOINT_UPPER, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    # joint positions from 0.3 rad below the lower limits to 0.3 rad above the upper ones
    q = lower - 0.3 + (upper - lower + 0.6) * torch.rand(4000, 7, generator=g, dtype=torch.float64)
    obs = torch.cat([q, torch.zeros_like(q)], -1)
    low, high = task.action_limits(obs)
    assert low.shape == high.shape == (4000, 7)
    assert bool((low <= high).all()) and bool((low >= -0.15).all() and (high <= 0.15).all())
    u = -0.15 + 0.3 * torch.rand(4000, 7, generator=g, dtype=torch.float64)
    target = q + torch.clamp(u, low, high)
    inside = (q >= lower) & (q <= upper)
    assert bool(((target >= lower - 1e-12) & (target <= upper + 1e-12))[inside].all())
    # beyond a limit only moves back remain, and at least as far as the limit allows
    assert bool((high[q > upper] < 0).all()) and bool((low[q < lower] > 0).all())
    # far from the limits the bounds are the static ones
    mid = torch.tensor(READY_POSE + (0.0,) * 7, dtype=torch.float64)
    low, high = task.action_limits(mid)
    assert torch.equal(low, torch.full((7,), -0.15, dtype=torch.float64))
    assert torch.equal(high, torch.full((7,), 0.15, dtype=torch.float64))


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match=r"shape \(\*batch, 14\).*got \(13,\)"):
        end_effector_position(torch.zeros(13))
    with pytest.raises(ValueError, match="floating-point tensor.*torch.int64"):
        end_effector_position(torch.zeros(14, dtype=torch.long))
    with pytest.raises(ValueError, match="floating-point tensor.*ndarray"):
        end_effector_position(np.zeros(14))
    with pytest.raises(ValueError, match=r"shape \(\*batch, 14\).*got \(2, 7\)"):
        make_panda_task().action_limits(torch.zeros(2, 7))
    with pytest.raises(ValueError, match=r"target must have 3 entries.*\(2,\)"):
        make_panda_task(target=(1.0, 2.0))
    with pytest.raises(ValueError, match="action_bound must be a positive number"):
        make_panda_task(action_bound=0.0)
    with pytest.raises(ValueError, match="valid tasks are: cartpole, panda"):
        get_task("pandas")
