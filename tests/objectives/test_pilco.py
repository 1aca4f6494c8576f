"""PILCOLoss on the linear TEST MOCK GP and box task of tests/conftest.py.

The mock's paths drift the cart position by a known offset per step, so which imagined
trajectories violate ``|x| >= 0.5`` (and when) is known in advance.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv

from torchrl_safetraj.envs.model_env import PathwiseModelEnv
from torchrl_safetraj.models.world_model import PathwiseWorldModel
from torchrl_safetraj.modules.rbf import RBFPolicy
from torchrl_safetraj.objectives.pilco import PILCOLoss
from torchrl_safetraj.transforms.safety import SafetyRejection

T = 20
F64 = torch.float64


def drift(*per_path: float) -> torch.Tensor:
    """Offsets moving x by ``per_path[i]`` per step on path ``i``, shape ``(P, 2)``."""
    offsets = torch.zeros(len(per_path), 2, dtype=F64)
    offsets[:, 0] = torch.tensor(per_path, dtype=F64)
    return offsets


def make_actor(seed: int = 0) -> TensorDictModule:
    """A gentle policy (|u| <= 0.1): on the drift-free paths it keeps |x| < 0.5 for T steps."""
    torch.manual_seed(seed)
    policy = RBFPolicy(2, 1, num_centers=4, low=-0.1, high=0.1).double()
    with torch.no_grad():
        policy.centers.mul_(0.2)
        policy.weights.normal_(0.0, 1.0)
    return TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])


def make_env(gp, task, *, flag=True, **kwargs):
    env = PathwiseModelEnv(
        PathwiseWorldModel(gp), task=task, num_paths=gp.offsets[0].shape[0], **kwargs
    )
    return TransformedEnv(env, SafetyRejection(task.violation)) if flag else env


def start(obs: torch.Tensor) -> TensorDict:
    return TensorDict(observation=obs, batch_size=obs.shape[:1])


def spy_rollouts(loss: PILCOLoss, monkeypatch) -> list[TensorDict]:
    """Records every rollout the loss makes."""
    seen, rollout = [], loss._rollout

    def recording(start_td):
        seen.append(rollout(start_td))
        return seen[-1]

    monkeypatch.setattr(loss, "_rollout", recording)
    return seen


X0 = torch.tensor([[0.1, 0.05], [-0.1, 0.0], [0.0, -0.05], [0.05, 0.02]], dtype=F64)


@pytest.mark.parametrize("mode", ["penalty", "rejection"])
def test_gradient_matches_finite_differences(mode, make_linear_gp, box_task):
    # path 3 drifts out of the box after a few steps: rejected in rejection mode
    gp = make_linear_gp([drift(0.0, 0.01, -0.01, 0.15)])
    actor = make_actor()
    loss = PILCOLoss(actor, make_env(gp, box_task), horizon=T, mode=mode)
    out = loss(start(X0))
    assert float(out["num_kept"]) == (3.0 if mode == "rejection" else 4.0)
    out["loss_objective"].backward()
    params = list(actor.parameters())
    analytic = torch.cat([p.grad.flatten() for p in params])
    assert analytic.abs().max() > 1e-3  # the check is not vacuous

    eps, numeric = 1e-6, []
    with torch.no_grad():
        for p in params:
            flat = p.view(-1)
            for i in range(flat.numel()):
                flat[i] += eps
                up = loss(start(X0))["loss_objective"]
                flat[i] -= 2 * eps
                down = loss(start(X0))["loss_objective"]
                flat[i] += eps
                numeric.append((up - down) / (2 * eps))
    torch.testing.assert_close(analytic, torch.stack(numeric), rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("mode", ["penalty", "rejection"])
def test_rows_are_never_reset_or_stitched(mode, make_linear_gp, box_task, monkeypatch):
    # paths 1 and 3 violate early (x = 0.2 t: at t = 3) and keep going out of the box
    gp = make_linear_gp([drift(0.0, 0.2, 0.0, -0.2)], dynamics=False)
    loss = PILCOLoss(make_actor(), make_env(gp, box_task), horizon=T, mode=mode)
    seen = spy_rollouts(loss, monkeypatch)
    loss(start(torch.zeros(4, 2, dtype=F64)))
    (rollout,) = seen
    assert rollout.batch_size == (4, T)
    assert bool((rollout["path_id"] == torch.arange(4)[:, None]).all())
    assert bool((rollout["next", "path_id"] == rollout["path_id"]).all())
    # continuity: the next state at t is the state at t + 1, on every row
    torch.testing.assert_close(
        rollout["next", "observation"][:, :-1], rollout["observation"][:, 1:]
    )
    assert not rollout["next", "done"].any()
    violated = rollout["next", "violated"][..., 0]
    assert violated[[1, 3], 2].all() and not violated[[1, 3], 1].any()  # violated at t = 3
    assert not violated[[0, 2]].any()
    # the violating rows continue on their own line: x_t = 0.2 t exactly, never reset
    t = torch.arange(1, T + 1, dtype=F64)
    torch.testing.assert_close(rollout["next", "observation"][1, :, 0], 0.2 * t)


def test_rejection_masks_exactly_the_violating_trajectories(make_linear_gp, box_task, monkeypatch):
    gp = make_linear_gp([drift(0.0, 0.15, 0.0, -0.15)], dynamics=False)
    loss = PILCOLoss(make_actor(), make_env(gp, box_task), horizon=T, mode="rejection")
    seen = spy_rollouts(loss, monkeypatch)
    out = loss(start(torch.zeros(4, 2, dtype=F64)))
    returns = seen[0]["next", "reward"].sum((-2, -1))
    # independent reference: the kept rows sit at x = 0 for all T steps
    reference = T * box_task.total_reward(torch.zeros(1, 2, dtype=F64)).squeeze()
    torch.testing.assert_close(returns[[0, 2]], reference.expand(2))
    torch.testing.assert_close(out["expected_return"], reference)
    torch.testing.assert_close(out["loss_objective"], -reference)
    assert returns[[1, 3]].max() < reference - 1.0  # the mask matters
    assert float(out["num_kept"]) == 2.0
    assert float(out["frac_rejected"]) == 0.5
    assert float(out["resample_attempts"]) == 0.0


def test_penalty_mode_keeps_all(make_linear_gp, box_task):
    gp = make_linear_gp([drift(0.0, 0.15, 0.0, -0.15)], dynamics=False)
    out = PILCOLoss(make_actor(), make_env(gp, box_task), horizon=T, mode="penalty")(
        start(torch.zeros(4, 2, dtype=F64))
    )
    assert float(out["num_kept"]) == 4.0 and float(out["frac_rejected"]) == 0.0


def test_none_mode_drops_the_penalty_and_leaves_the_env_alone(make_linear_gp, box_task):
    gp = make_linear_gp([drift(0.0, 0.15)], dynamics=False)
    env = make_env(gp, box_task, flag=False)  # no SafetyRejection needed without rejection
    x0 = torch.zeros(2, 2, dtype=F64)
    out = PILCOLoss(make_actor(), env, horizon=T, mode="none")(start(x0))
    states = torch.zeros(2, T, 2, dtype=F64)
    states[1, :, 0] = 0.15 * torch.arange(1, T + 1)
    reference = box_task.reward(states).sum((-2, -1)).mean()
    torch.testing.assert_close(out["expected_return"], reference)
    assert env.include_penalty is True


def test_penalty_mode_adds_the_penalty_whatever_the_envs_own_reward(make_linear_gp, box_task):
    gp = make_linear_gp([drift(0.0, 0.1)], dynamics=False)  # x = 0.1 t: out at t = 5
    env = make_env(gp, box_task, include_penalty=False)
    x0 = torch.zeros(2, 2, dtype=F64)
    out = PILCOLoss(make_actor(), env, horizon=T, mode="penalty")(start(x0))
    states = torch.zeros(2, 5, 2, dtype=F64)
    states[1, :, 0] = 0.1 * torch.arange(1, 6)
    on_path_0 = T * box_task.total_reward(states[0, :1]).sum()
    reference = (on_path_0 + box_task.total_reward(states[1]).sum()) / 2
    torch.testing.assert_close(out["expected_return"], reference)
    assert env.include_penalty is False


def test_penalty_mode_ends_each_trajectory_at_its_first_violation(
    make_linear_gp, box_task, monkeypatch
):
    # x = 0.15 t leaves the box at t = 4, x = -0.2 t at t = 3; path 0 stays at x = 0
    gp = make_linear_gp([drift(0.0, 0.15, -0.2)], dynamics=False)
    loss = PILCOLoss(make_actor(), make_env(gp, box_task), horizon=T, mode="penalty")
    seen = spy_rollouts(loss, monkeypatch)
    out = loss(start(torch.zeros(3, 2, dtype=F64)))
    t = torch.arange(1, T + 1, dtype=F64)
    returns = []
    for rate, first_violation in ((0.0, T), (0.15, 4), (-0.2, 3)):
        states = torch.zeros(T, 2, dtype=F64)
        states[:, 0] = rate * t
        returns.append(box_task.total_reward(states[:first_violation]).sum())  # t <= t_v
    torch.testing.assert_close(out["expected_return"], torch.stack(returns).mean())
    full = seen[0]["next", "reward"].sum((-2, -1))  # what the rollout itself carries on to
    assert (full[1:] - torch.stack(returns[1:])).abs().min() > 1e-3  # the end matters
    assert float(out["num_kept"]) == 3.0


def test_penalty_mode_without_safety_transform_raises(make_linear_gp, box_task):
    gp = make_linear_gp([drift(0.0, 0.0)])
    loss = PILCOLoss(make_actor(), make_env(gp, box_task, flag=False), horizon=3, mode="penalty")
    with pytest.raises(ValueError, match=r"mode='penalty' needs \('next', 'violated'\)"):
        loss()


@pytest.mark.parametrize("resample_on_reset", [True, False])
def test_all_rejected_retries_then_skips_with_no_gradient(
    resample_on_reset, make_linear_gp, box_task
):
    gp = make_linear_gp([drift(0.6, -0.6)])  # out of the box after one step, every draw
    env = make_env(gp, box_task, resample_on_reset=resample_on_reset)
    actor = make_actor()
    loss = PILCOLoss(actor, env, horizon=T, max_resample_attempts=3)
    draws = gp.draws
    with pytest.warns(RuntimeWarning, match="after 3 resample attempts; skipping this update"):
        out = loss()
    assert gp.draws - draws == 4  # the first reset draws (the env draws lazily), then 3 redraws
    assert float(out["resample_attempts"]) == 3.0
    assert float(out["num_kept"]) == 0.0 and float(out["frac_rejected"]) == 1.0
    assert not any(torch.isnan(v).any() for v in out.values())
    assert float(out["loss_objective"].detach()) == 0.0
    out["loss_objective"].backward()
    assert all(p.grad is None for p in actor.parameters())


def test_resampling_finds_safe_paths(make_linear_gp, box_task):
    unsafe, safe = drift(0.6, -0.6), drift(0.0, 0.0)
    gp = make_linear_gp([unsafe, unsafe, safe])  # draw 0 at the first reset
    loss = PILCOLoss(make_actor(), make_env(gp, box_task), horizon=T)
    out = loss()  # draws 0 and 1 are rejected, draw 2 is safe
    assert float(out["resample_attempts"]) == 2.0
    assert float(out["num_kept"]) == 2.0
    out["loss_objective"].backward()


def test_all_rejected_with_a_pool_retries_other_functions_without_redrawing(
    make_linear_gp, box_task
):
    pool = drift(0.6, -0.6, 0.6, 0.0)  # one safe function of four
    gp = make_linear_gp([pool])
    env = TransformedEnv(
        PathwiseModelEnv(
            PathwiseWorldModel(gp), task=box_task, num_paths=1, pool_size=4, resample_on_reset=False
        ),
        SafetyRejection(box_task.violation),
    )
    loss = PILCOLoss(make_actor(), env, horizon=T, max_resample_attempts=50)
    torch.manual_seed(0)
    for _ in range(5):
        out = loss()
        assert float(out["num_kept"]) == 1.0  # only the safe function is ever averaged
        torch.testing.assert_close(out["expected_return"], -out["loss_objective"].detach())
    assert gp.draws == 1


def test_set_keys_renames_the_violated_flag(make_linear_gp, box_task):
    gp = make_linear_gp([drift(0.0, 0.15)], dynamics=False)
    base = PathwiseModelEnv(PathwiseWorldModel(gp), task=box_task, num_paths=2)
    env = TransformedEnv(
        base, SafetyRejection(box_task.violation, out_keys=["violation", "unsafe", "cost"])
    )
    loss = PILCOLoss(make_actor(), env, horizon=T)
    with pytest.raises(ValueError, match=r"needs \('next', 'violated'\) in the rollout"):
        loss()
    loss.set_keys(violated="unsafe")
    assert float(loss()["num_kept"]) == 1.0


def test_rejection_without_safety_transform_raises(make_linear_gp, box_task):
    gp = make_linear_gp([drift(0.0, 0.0)])
    loss = PILCOLoss(make_actor(), make_env(gp, box_task, flag=False), horizon=3)
    with pytest.raises(ValueError, match=r"SafetyRejection\(task.violation\)"):
        loss()


def test_terminating_transform_is_refused(make_linear_gp, box_task):
    gp = make_linear_gp([drift(0.0, 0.0)])
    base = PathwiseModelEnv(PathwiseWorldModel(gp), task=box_task, num_paths=2)
    env = TransformedEnv(base, SafetyRejection(box_task.violation, terminate=True))
    with pytest.raises(ValueError, match="terminate=True"):
        PILCOLoss(make_actor(), env, horizon=3)


def test_bad_arguments_raise(make_linear_gp, box_task):
    env = make_env(make_linear_gp([drift(0.0, 0.0)]), box_task)
    actor = make_actor()
    with pytest.raises(ValueError, match="mode must be one of"):
        PILCOLoss(actor, env, horizon=3, mode="reject")
    with pytest.raises(ValueError, match="horizon must be a positive int, got 0"):
        PILCOLoss(actor, env, horizon=0)
    with pytest.raises(ValueError, match="max_resample_attempts must be a non-negative int"):
        PILCOLoss(actor, env, horizon=3, max_resample_attempts=-1)
    with pytest.raises(ValueError, match="must be a PathwiseModelEnv"):
        PILCOLoss(actor, torch.nn.Identity(), horizon=3)
    with pytest.raises(ValueError, match=r"must have shape \(num_paths, obs_dim\) = \(2, 2\)"):
        PILCOLoss(actor, env, horizon=3)(start(torch.zeros(3, 2, dtype=F64)))


def test_parameters_are_the_actors_only(make_linear_gp, box_task):
    actor = make_actor()
    loss = PILCOLoss(actor, make_env(make_linear_gp([drift(0.0, 0.0)]), box_task), horizon=3)
    assert {id(p) for p in loss.parameters()} == {id(p) for p in actor.parameters()}


def test_keys(make_linear_gp, box_task):
    loss = PILCOLoss(make_actor(), make_env(make_linear_gp([drift(0.0, 0.0)]), box_task), horizon=3)
    assert loss.in_keys == ["observation"]
    assert sorted(loss.out_keys) == sorted(loss().keys())
    loss.set_keys(observation="x0")
    assert loss.in_keys == ["x0"]
    out = loss(TensorDict(x0=torch.zeros(2, 2, dtype=F64), batch_size=[2]))
    assert float(out["num_kept"]) == 2.0
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(action="u")


def test_imagined_returns_score_one_rollout_without_redrawing(make_linear_gp, box_task):
    gp = make_linear_gp([drift(0.0, 0.15, 0.0, -0.15), drift(0.0, 0.0, 0.0, 0.0)], dynamics=False)
    env = make_env(gp, box_task, resample_on_reset=False)
    loss = PILCOLoss(make_actor(), env, horizon=T)
    x0 = start(torch.zeros(4, 2, dtype=F64))
    with torch.no_grad():
        returns, kept = loss.imagined_returns(x0)
        draws = gp.draws
        again, _ = loss.imagined_returns(x0)
    assert kept.tolist() == [True, False, True, False]
    assert gp.draws == draws  # the same paths: common random numbers
    torch.testing.assert_close(again, returns)
    out = loss(x0)  # the estimate averages the kept returns of the same rollout
    torch.testing.assert_close(out["expected_return"], returns[kept].mean())
    gp_all_out = make_linear_gp([drift(0.6, -0.6)], dynamics=False)
    loss = PILCOLoss(make_actor(), make_env(gp_all_out, box_task), horizon=T)
    draws = gp_all_out.draws
    _, kept = loss.imagined_returns()
    assert not kept.any() and gp_all_out.draws - draws == 1  # the reset's draw, no redraw


def test_margin_q05_is_the_5_percent_quantile_of_the_trajectories_closest_approach(
    make_linear_gp, box_task
):
    """Pure drifts: path ``i`` sits at ``x_t = d_i t``, so its smallest margin ``0.5 - |x|``
    over ``t = 1 .. T`` is ``0.5 - |d_i| T``: 0.5, 0.3, 0.4 and 0.1 here, whose 5 % quantile
    (linear interpolation) is ``0.1 + 0.15 * 0.2``. A task without a margin has no entry."""
    gp = make_linear_gp([drift(0.0, 0.01, -0.005, 0.02)], dynamics=False)
    task = dataclasses.replace(box_task, margin_fn=lambda obs: 0.5 - obs[..., :1].abs())
    out = PILCOLoss(make_actor(), make_env(gp, task), horizon=T, mode="rejection")(
        start(torch.zeros(4, 2, dtype=F64))
    )
    assert float(out["num_kept"]) == 4.0
    torch.testing.assert_close(out["margin_q05"], torch.tensor(0.13, dtype=F64))
    out = PILCOLoss(make_actor(), make_env(gp, box_task), horizon=T, mode="rejection")(
        start(torch.zeros(4, 2, dtype=F64))
    )
    assert "margin_q05" not in out.keys()
