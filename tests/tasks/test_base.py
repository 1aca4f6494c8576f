"""Task: the success criteria and the operating region of the policy's centres (the state
functions are tested through the tasks)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from torchrl_safetraj.tasks import get_task


def test_action_limits_default_to_the_static_bounds_in_the_states_batch(box_task):
    obs = torch.zeros(3, 2, box_task.obs_dim, dtype=torch.float64)
    low, high = box_task.action_limits(obs)
    assert low.shape == high.shape == (3, 2, box_task.action_dim) and low.dtype == torch.float64
    torch.testing.assert_close(low[1, 0], box_task.action_low.double())
    torch.testing.assert_close(high[2, 1], box_task.action_high.double())


def test_operating_std_defaults_to_init_std(box_task):
    assert box_task.operating_std is box_task.init_std


def test_cartpole_operating_region_spans_a_swing_up():
    task = get_task("cartpole")
    torch.testing.assert_close(task.operating_std, torch.tensor([0.2, torch.pi, 1.0, 3.0]))
    assert (task.operating_std > task.init_std).all()


def test_operating_std_of_the_wrong_shape_is_refused(box_task):
    with pytest.raises(ValueError, match=r"Task 'box': operating_std must have shape \(2,\)"):
        dataclasses.replace(box_task, operating_std=torch.ones(3))


FAR, AT, OUT = 0.0, 0.3, 0.5  # positions: 0.3 m from the target, at it, on the constraint


@pytest.fixture
def hold_task(box_task):
    """The box task with ``|x - 0.3|`` as the distance and the cart-pole's 10-state hold."""
    return dataclasses.replace(
        box_task, target_distance=lambda obs: (obs[..., :1] - 0.3).abs(), success_steps=10
    )


def trajectories(*positions: list[float]) -> torch.Tensor:
    """``(len(positions), T, 2)`` states ``[x, 0]`` from lists of positions of one length."""
    x = torch.tensor(positions).unsqueeze(-1)
    return torch.cat([x, torch.zeros_like(x)], dim=-1)


def test_success_is_a_hold_anywhere_and_holds_at_end_the_last_states(hold_task):
    states = trajectories(
        [FAR] * 5 + [AT] * 10 + [FAR] * 5,  # held 10 steps mid-episode, then fell
        [FAR] * 5 + [AT] * 9 + [FAR] * 6,  # 9 steps only
        [FAR] * 2 + [AT] * 9 + [FAR] + [AT] * 8,  # 17 near states, never 10 in a row
        [FAR] * 10 + [AT] * 10,  # held to the end
        [OUT] + [FAR] * 4 + [AT] * 15,  # held to the end, after a violation
    )
    assert hold_task.success(states).tolist() == [True, False, False, True, False]
    assert hold_task.holds_at_end(states).tolist() == [False, False, False, True, False]


def test_success_keeps_the_batch_shape_and_refuses_short_trajectories(hold_task):
    held = trajectories([AT] * 12)[0]
    batch = held.expand(2, 3, 12, 2)
    assert hold_task.success(batch).shape == (2, 3) and hold_task.success(batch).all()
    assert hold_task.holds_at_end(batch).shape == (2, 3)
    short = trajectories([AT] * 9)  # fewer states than success_steps
    assert hold_task.success(short).tolist() == [False]
    assert hold_task.holds_at_end(short).tolist() == [False]


def test_one_success_step_is_one_state_near_the_target(hold_task):
    task = dataclasses.replace(hold_task, success_steps=1)
    states = trajectories([FAR, AT, FAR], [FAR, FAR, AT], [FAR, FAR, FAR], [AT, OUT, FAR])
    assert task.success(states).tolist() == [True, True, False, False]
    assert task.holds_at_end(states).tolist() == [False, True, False, False]


def test_success_steps_below_one_are_refused(box_task):
    with pytest.raises(ValueError, match=r"Task 'box': success_steps must be an integer >= 1"):
        dataclasses.replace(box_task, success_steps=0)


def test_a_goal_state_needs_its_gate_and_costs(box_task):
    goal = {"goal_state": torch.zeros(2), "goal_gate_width": torch.ones(2)}
    with pytest.raises(
        ValueError, match=r"a goal_state needs goal_state_cost of shape \(2,\), got None"
    ):
        dataclasses.replace(box_task, **goal)
    costs = {"goal_state_cost": torch.ones(2), "goal_action_cost": torch.ones(2)}
    with pytest.raises(ValueError, match=r"goal_action_cost of shape \(1,\), got \(2,\)"):
        dataclasses.replace(box_task, **goal, **costs)


def test_backup_action_is_zero_without_a_function_and_clamped_with_one(box_task):
    obs = torch.zeros(4, box_task.obs_dim, dtype=torch.float64)
    assert torch.equal(box_task.backup_action(obs), torch.zeros(4, box_task.action_dim).double())
    pushy = dataclasses.replace(box_task, backup_action_fn=lambda o: 5.0 + o[..., :1])
    torch.testing.assert_close(pushy.backup_action(obs), box_task.action_high.double().expand(4, 1))
