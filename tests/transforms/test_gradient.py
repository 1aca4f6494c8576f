"""GradientDecay on PathwiseModelEnv over the linear TEST MOCK GP of tests/conftest.py."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from tests.conftest import double_integrator
from torchrl_safetraj.envs.model_env import PathwiseModelEnv
from torchrl_safetraj.models.world_model import PathwiseWorldModel
from torchrl_safetraj.transforms import GradientDecay, SafetyRejection

P, T = 2, 6
OFFSETS = [torch.tensor([[0.01, 0.0], [-0.02, 0.0]], dtype=torch.float64)]


def open_loop_rollout(make_linear_gp, box_task, decay: float | None):
    """The last step's ``(observation, task_reward)`` of a ``T``-step rollout of the leaf
    actions ``(T, P, 1)``, and those actions."""
    base = PathwiseModelEnv(PathwiseWorldModel(make_linear_gp(OFFSETS)), task=box_task, num_paths=P)
    transforms = [SafetyRejection(box_task.violation)]
    if decay is not None:
        transforms.append(GradientDecay(decay))
    env = TransformedEnv(base, Compose(*transforms))
    actions = torch.zeros(T, P, 1, dtype=torch.float64, requires_grad=True)
    x0 = torch.tensor([[0.1, 0.2], [-0.1, 0.0]], dtype=torch.float64)
    td = env.reset(TensorDict(observation=x0, batch_size=[P]))
    for t in range(T):
        td["action"] = actions[t]
        td = env.step(td)["next"].exclude("violation", "cost")
    return td["observation"], td["task_reward"], actions


@pytest.mark.parametrize("decay", [1.0, 0.5])
def test_gradient_through_k_steps_is_scaled_by_decay_to_the_k(make_linear_gp, box_task, decay):
    final, reward, actions = open_loop_rollout(make_linear_gp, box_task, decay)
    plain, plain_reward, plain_actions = open_loop_rollout(make_linear_gp, box_task, None)
    torch.testing.assert_close(final, plain, rtol=0, atol=0)  # values unchanged
    torch.testing.assert_close(reward, plain_reward, rtol=0, atol=0)
    (grad,) = torch.autograd.grad(final[0, 0], actions, retain_graph=True)
    (plain_grad,) = torch.autograd.grad(plain[0, 0], plain_actions, retain_graph=True)
    (reward_grad,) = torch.autograd.grad(reward[0, 0], actions)
    (plain_reward_grad,) = torch.autograd.grad(plain_reward[0, 0], plain_actions)
    A, B = double_integrator()
    M = torch.eye(2, dtype=torch.float64) + A
    steps = torch.arange(T - 1, -1, -1, dtype=torch.float64)  # transitions after action t
    for t in range(T):  # the undecayed gradient is the linear system's: x_T = M^k B u_t + ...
        exact = (torch.linalg.matrix_power(M, int(steps[t])) @ B)[0, 0]
        torch.testing.assert_close(plain_grad[t, 0, 0], exact, rtol=1e-12, atol=1e-15)
    # the returned state passed T - t decayed steps since action t, the reward (scored on the
    # world model's state, before the transform) T - 1 - t
    torch.testing.assert_close(grad[:, 0, 0], decay ** (steps + 1) * plain_grad[:, 0, 0])
    torch.testing.assert_close(
        reward_grad[:, 0, 0], decay**steps * plain_reward_grad[:, 0, 0], rtol=1e-12, atol=1e-15
    )
    # not 0 == 0 (the last force reaches the position one step later)
    assert plain_reward_grad[:-1, 0, 0].abs().min() > 0
    assert grad[:, 1].abs().max() == 0  # rows stay independent


def test_specs_are_those_of_the_env(make_linear_gp, box_task):
    base = PathwiseModelEnv(PathwiseWorldModel(make_linear_gp(OFFSETS)), task=box_task, num_paths=P)
    check_env_specs(TransformedEnv(base, GradientDecay(0.8)))


@pytest.mark.parametrize("bad", [0, 1.5, -0.1, float("nan"), True, "0.9"])
def test_decay_outside_the_unit_interval_is_refused(bad):
    with pytest.raises(ValueError, match=r"GradientDecay: decay must be a number in \(0, 1\]"):
        GradientDecay(bad)
