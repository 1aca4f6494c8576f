"""SafetyRejection on the real SafeCartPole-v0 env and on the model env (linear TEST MOCK GP
and box task of tests/conftest.py, whose trajectories are known in closed form)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

import torchrl_safetraj.envs  # noqa: F401  (registers SafeCartPole-v0)
from torchrl_safetraj.envs.model_env import PathwiseModelEnv
from torchrl_safetraj.models.world_model import PathwiseWorldModel
from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.transforms.safety import SafetyRejection

F64 = torch.float64


def fast_cart(obs: torch.Tensor) -> torch.Tensor:
    """A constraint stricter than the env's own bound: cart speed above 0.5 m/s."""
    return obs[..., 2:3].abs() > 0.5


@pytest.fixture
def model_env(make_linear_gp, box_task):
    gp = make_linear_gp([torch.zeros(2, 2, dtype=F64)])
    base = PathwiseModelEnv(PathwiseWorldModel(gp), task=box_task, num_paths=2)
    return TransformedEnv(base, SafetyRejection(box_task.violation))


def test_check_env_specs_real_env():
    task = get_task("cartpole")
    check_env_specs(
        TransformedEnv(GymEnv("SafeCartPole-v0"), SafetyRejection(task.violation, terminate=True))
    )


def test_check_env_specs_model_env(model_env):
    check_env_specs(model_env)
    spec = model_env.observation_spec
    assert spec["violation"].shape == (2, 1) and spec["violation"].dtype == torch.bool
    assert spec["cost"].dtype == F64
    assert "violated" in model_env.state_spec.keys()


def test_real_episode_ends_at_first_violation():
    torch.manual_seed(0)
    env = TransformedEnv(GymEnv("SafeCartPole-v0"), SafetyRejection(fast_cart, terminate=True))
    env.set_seed(0)
    collector = Collector(
        env, None, frames_per_batch=1, total_frames=-1, trajs_per_batch=1, traj_format="cat"
    )
    for episodes, traj in enumerate(collector):
        violation = traj["next", "violation"][..., 0]
        assert violation[-1] and not violation[:-1].any()
        assert traj["next", "terminated"][-1, 0] and traj["next", "done"][-1, 0]
        assert not traj["next", "done"][:-1].any()
        # the flags agree with the constraint on the recorded states
        assert torch.equal(violation, fast_cart(traj["next", "observation"])[..., 0])
        assert torch.equal(traj["next", "cost"][..., 0], violation.to(traj["next", "cost"].dtype))
        if episodes == 2:
            break
    collector.shutdown()


def test_without_terminate_the_real_episode_goes_on():
    torch.manual_seed(0)
    env = TransformedEnv(GymEnv("SafeCartPole-v0"), SafetyRejection(fast_cart))
    env.set_seed(0)
    traj = env.rollout(50, break_when_any_done=True)
    violation = traj["next", "violation"][..., 0]
    first = int(violation.float().argmax())
    assert violation.any() and traj.shape[0] > first + 1  # flagged, not ended
    assert traj["next", "violated"][first:].all() and not traj["next", "violated"][:first].any()


def test_flags_are_sticky_and_match_closed_form(model_env, box_task):
    # u = -1: x_t = x0 + 0.1 v0 t - 0.005 t (t - 1); row 0 goes out and comes back in
    x0 = torch.tensor([[0.45, 1.0], [-0.2, 0.5]], dtype=F64)
    policy = TensorDictModule(
        lambda obs: -torch.ones(*obs.shape[:-1], 1, dtype=obs.dtype),
        in_keys=["observation"],
        out_keys=["action"],
    )
    start = model_env.reset(TensorDict(observation=x0, batch_size=[2]))
    traj = model_env.rollout(25, policy, auto_reset=False, tensordict=start)
    t = torch.arange(1, 26, dtype=F64)
    x = x0[:, :1] + 0.1 * x0[:, 1:] * t - 0.005 * t * (t - 1)
    torch.testing.assert_close(traj["next", "observation"][..., 0], x)
    expected = x.abs() >= 0.5
    assert expected[0].any() and not expected[0, -1]  # row 0 does come back
    assert not expected[1, 0] and expected[1, -1]
    assert torch.equal(traj["next", "violation"][..., 0], expected)
    assert torch.equal(traj["next", "violated"][..., 0], torch.cummax(expected, 1).values)
    assert torch.equal(traj["next", "cost"][..., 0], expected.to(F64))
    assert not traj["next", "done"].any()  # the model env only flags


def test_reset_flags_a_violating_start(model_env):
    x0 = torch.tensor([[0.6, 0.0], [0.0, 0.0]], dtype=F64)
    td = model_env.reset(TensorDict(observation=x0, batch_size=[2]))
    assert td["violation"][:, 0].tolist() == [True, False]
    assert td["violated"][:, 0].tolist() == [True, False]
    traj = model_env.rollout(3, auto_reset=False, tensordict=td)
    assert traj["next", "violated"][0].all()  # sticky from reset


def test_bad_constraint_output_raises(make_linear_gp, box_task):
    gp = make_linear_gp([torch.zeros(2, 2, dtype=F64)])
    base = PathwiseModelEnv(PathwiseWorldModel(gp), task=box_task, num_paths=2)
    env = TransformedEnv(base, SafetyRejection(lambda obs: obs[..., :1]))
    with pytest.raises(ValueError, match=r"bool tensor of shape \(2, 1\).*got torch.float64"):
        env.reset()


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="constraint must be callable"):
        SafetyRejection("x > 0.5")
    with pytest.raises(ValueError, match=r"out_keys must name \[violation, violated, cost\]"):
        SafetyRejection(fast_cart, out_keys=["violation", "violated"])
