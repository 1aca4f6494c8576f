"""EnsembleDynamics (PETS's probabilistic ensemble) and its TS-infinity paths, on real fits."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from tests.models.conftest import toy_transitions
from torchrl_safetraj.envs.model_env import PathwiseModelEnv
from torchrl_safetraj.models import DynamicsModel, EnsembleDynamics, PathwiseWorldModel
from torchrl_safetraj.modules.rbf import RBFPolicy
from torchrl_safetraj.objectives.pilco import PILCOLoss
from torchrl_safetraj.transforms.safety import SafetyRejection

SMALL = {"hidden_sizes": (32, 32), "batch_size": 100, "lr": 3e-3, "max_epochs": 150}


def deltas(data: TensorDict) -> torch.Tensor:
    return data["next", "observation"] - data["observation"]


@pytest.fixture(scope="module")
def toy_model() -> EnsembleDynamics:
    """Fitted on 400 noisy transitions of the smooth 2-D system of tests/models/conftest.py."""
    torch.manual_seed(0)
    return EnsembleDynamics(2, 1, **SMALL).fit(toy_transitions(400, noise_std=0.01, seed=0))


@pytest.fixture(scope="module")
def box_model() -> EnsembleDynamics:
    """Fitted on the box task's double integrator (x' = x + 0.1 v, v' = v + 0.1 u)."""
    g = torch.Generator().manual_seed(0)
    obs = torch.rand(400, 2, generator=g, dtype=torch.float64) * torch.tensor(
        [2.0, 4.0]
    ) - torch.tensor([1.0, 2.0])
    act = 2 * torch.rand(400, 1, generator=g, dtype=torch.float64) - 1
    nxt = obs + torch.cat([0.1 * obs[:, 1:], 0.1 * act], -1)
    data = TensorDict(observation=obs, action=act, batch_size=[400])
    data["next", "observation"] = nxt + 0.001 * torch.randn(
        400, 2, generator=g, dtype=torch.float64
    )
    torch.manual_seed(0)
    return EnsembleDynamics(2, 1, dtype=torch.float64, **SMALL).fit(data)


def test_learns_a_known_system_a_linear_model_would_not(toy_model):
    test = toy_transitions(300, noise_std=0.0, seed=1)  # fresh inputs, noise-free deltas
    target = deltas(test).float()
    mean, _ = toy_model.predict(test["observation"].float(), test["action"].float())
    rmse = ((mean - target) ** 2).mean(0).sqrt()
    bound = 0.03  # the delta stds are 0.26 and 0.13
    assert bool((rmse < bound).all()), rmse
    # the bound discriminates: least squares on the same data (a wrong, linear model) fails it
    train = toy_transitions(400, noise_std=0.01, seed=0)
    ones = torch.ones(400, 1, dtype=torch.float64)
    inputs = torch.cat([train["observation"], train["action"], ones], -1)
    weights = torch.linalg.lstsq(inputs, deltas(train)).solution
    test_inputs = torch.cat([test["observation"], test["action"], ones[:300]], -1)
    linear_rmse = ((test_inputs @ weights - deltas(test)) ** 2).mean(0).sqrt()
    assert bool((linear_rmse > bound).any()), linear_rmse


def test_the_nll_decreases_on_training_and_held_out_data(toy_model):
    history = toy_model.history
    assert len(history["train_nll"]) == len(history["holdout_nll"]) >= 10
    assert history["train_nll"][-1] < history["train_nll"][0] - 3.0  # from ~1 to ~-4.7
    assert min(history["holdout_nll"]) < history["holdout_nll"][0] - 3.0
    assert min(history["holdout_mse"]) < 0.1 * history["holdout_mse"][0]


def test_members_run_as_one_batched_computation_equal_to_a_loop(toy_model):
    obs, act = torch.randn(7, 2), torch.randn(7, 1)
    mean, var = toy_model.member_moments(obs, act)
    x = (torch.cat([obs, act], -1) - toy_model.input_mean) / toy_model.input_std
    for m in range(toy_model.num_members):  # reference: member m as plain linear layers
        h = x
        for i, (w, b) in enumerate(zip(toy_model.weights, toy_model.biases, strict=True)):
            h = F.linear(h, w[m].T, b[m])
            h = F.silu(h) if i < len(toy_model.weights) - 1 else h
        mu, lv = h.chunk(2, -1)
        lv = toy_model.max_log_var - F.softplus(toy_model.max_log_var - lv)
        lv = toy_model.min_log_var + F.softplus(lv - toy_model.min_log_var)
        s = toy_model.target_std
        torch.testing.assert_close(mean[m], toy_model.target_mean + s * mu)
        torch.testing.assert_close(var[m], s**2 * lv.exp())


def test_predict_is_the_moment_matched_mixture(toy_model):
    obs, act = torch.randn(3, 4, 2), torch.randn(3, 4, 1)  # any batch shape
    means, variances = toy_model.member_moments(obs, act)
    mean, var = toy_model.predict(obs, act)
    assert means.shape == (5, 3, 4, 2) and mean.shape == var.shape == (3, 4, 2)
    torch.testing.assert_close(mean, means.mean(0))
    # E[var] + E[mean^2] - E[mean]^2, the second moment of the mixture minus the mean squared
    torch.testing.assert_close(var, (variances + means**2).mean(0) - mean**2, atol=1e-6, rtol=1e-4)
    far_mean, far_var = toy_model.predict(torch.full((1, 2), 5.0), torch.full((1, 1), 5.0))
    near_mean, near_var = toy_model.predict(torch.zeros(1, 2), torch.zeros(1, 1))
    assert bool((far_var > 10 * near_var).all())  # the members disagree off the data


def test_log_variance_stays_between_its_soft_bounds(toy_model):
    model = EnsembleDynamics(2, 1, **SMALL)
    model.load_state_dict(toy_model.state_dict())
    with torch.no_grad():
        model.weights[-1].mul_(1e4)  # raw log-variances far beyond both bounds
    obs = torch.tensor([[50.0, -50.0], [-50.0, 50.0], [0.0, 0.0]])
    _, var = model.member_moments(obs, torch.tensor([[30.0], [-30.0], [0.0]]))
    log_var = (var / model.target_std**2).log()  # back in standardised units
    assert bool(torch.isfinite(log_var).all())
    lo, hi = model.min_log_var.detach(), model.max_log_var.detach()
    upper = lo + F.softplus(hi - lo)  # the soft maximum: max + log(1 + exp(min - max))
    assert bool((upper - hi < 1e-2).all())  # the learned bounds are far apart
    assert bool((log_var <= upper + 1e-5).all()) and bool((log_var >= lo - 1e-5).all())
    assert bool(((log_var - upper).abs() < 1e-3).any())  # both bounds are reached here
    assert bool(((log_var - lo).abs() < 1e-3).any())


def test_ts_infinity_paths_are_fixed_functions(toy_model):
    paths = toy_model.sample_paths(10, generator=torch.Generator().manual_seed(0))
    assert torch.bincount(paths.member, minlength=5).tolist() == [2] * 5  # dealt out evenly
    obs, act = torch.randn(10, 2), torch.randn(10, 1)
    ids = torch.arange(10)
    first = paths(obs, act, ids)
    torch.testing.assert_close(paths(obs, act, ids), first, rtol=0, atol=0)  # same in, same out
    perm = torch.randperm(10)
    torch.testing.assert_close(paths(obs[perm], act[perm], ids[perm]), first[perm])  # bound to ids
    # path i is member b(i)'s mean plus its std times the path's fixed noise
    means, variances = toy_model.member_moments(obs, act)
    rows = torch.arange(10)
    expected = means[paths.member, rows] + variances[paths.member, rows].sqrt() * paths.noise
    torch.testing.assert_close(first, expected, rtol=1e-5, atol=1e-6)
    # the same input on every path: the paths differ (members and noise)
    spread = paths(obs[:1].expand(10, 2), act[:1].expand(10, 1), ids)
    assert float(spread.std(0).min()) > 1e-4


def test_noise_free_paths_are_the_members_means_and_survive_a_refit(toy_model):
    paths = toy_model.sample_paths(5, noise_scale=0.0, dtype=torch.float64)
    obs, act = torch.randn(5, 2, dtype=torch.float64), torch.randn(5, 1, dtype=torch.float64)
    out = paths(obs, act, torch.arange(5))
    assert out.dtype == torch.float64
    means, _ = toy_model.member_moments(obs, act)
    torch.testing.assert_close(out.float(), means[paths.member, torch.arange(5)])
    model = EnsembleDynamics(2, 1, **{**SMALL, "max_epochs": 2})
    model.load_state_dict(toy_model.state_dict())
    paths = model.sample_paths(5, noise_scale=0.0)
    before = paths(obs.float(), act.float(), torch.arange(5))
    model.fit(toy_transitions(50, seed=3))  # the paths hold a copy of the weights
    torch.testing.assert_close(paths(obs.float(), act.float(), torch.arange(5)), before)


def test_state_dict_round_trip(toy_model):
    model = EnsembleDynamics(2, 1, **SMALL)
    assert not model.fitted
    model.load_state_dict(toy_model.state_dict())
    assert model.fitted
    obs, act = torch.randn(4, 2), torch.randn(4, 1)
    for a, b in zip(model.predict(obs, act), toy_model.predict(obs, act), strict=True):
        torch.testing.assert_close(a, b)


def test_is_a_dynamics_model_and_runs_in_the_env(box_model, box_task):
    assert isinstance(box_model, DynamicsModel)
    env = TransformedEnv(
        PathwiseModelEnv(PathwiseWorldModel(box_model), task=box_task, num_paths=6),
        SafetyRejection(box_task.violation),
    )
    check_env_specs(env)
    traj = env.rollout(8)
    assert traj["next", "observation"].dtype == torch.float64
    # re-evaluating each recorded step on its path reproduces the next state exactly
    paths = env.base_env.world_model.paths
    obs, act, pid = (
        traj[k].reshape(-1, *traj[k].shape[2:]) for k in ("observation", "action", "path_id")
    )
    torch.testing.assert_close(
        (obs + paths(obs, act, pid)).reshape(6, 8, 2), traj["next", "observation"]
    )


def test_rejection_drops_exactly_the_violating_trajectories(box_model, box_task):
    P, T = 12, 10
    base = PathwiseModelEnv(PathwiseWorldModel(box_model), task=box_task, num_paths=P)
    env = TransformedEnv(base, SafetyRejection(box_task.violation))
    torch.manual_seed(0)
    policy = RBFPolicy(2, 1, num_centers=4, low=-0.1, high=0.1).double()
    actor = TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])
    loss = PILCOLoss(actor, env, horizon=T, mode="rejection")
    seen, rollout = [], loss._rollout
    loss._rollout = lambda start: seen.append(rollout(start)) or seen[-1]
    # x0 = 0.3 with speeds -1.5 .. 1.5: x_T is about 0.3 + v, so some rows leave the box
    x0 = torch.stack([torch.full((P,), 0.3), torch.linspace(-1.5, 1.5, P)], -1).double()
    out = loss(TensorDict(observation=x0, batch_size=[P]))
    (traj,) = seen
    # independent of the transform: replay each row on its path and test the states
    paths = base.world_model.paths
    state, states = x0, []
    for t in range(T):
        state = state + paths(state, traj["action"][:, t], traj["path_id"][:, t])
        states.append(state)
    states = torch.stack(states, 1)
    torch.testing.assert_close(states, traj["next", "observation"])
    violating = box_task.violation(states).any(1).squeeze(-1)
    assert 2 <= int(violating.sum()) <= P - 2  # a mix: the check is not vacuous
    returns = box_task.total_reward(states).sum((-2, -1))
    torch.testing.assert_close(out["expected_return"], returns[~violating].mean())
    assert float(out["num_kept"]) == float((~violating).sum())
    torch.testing.assert_close(out["frac_rejected"], violating.double().mean())
    out["loss_objective"].backward()
    assert policy.weights.grad.abs().max() > 0


def test_bad_input_raises_and_leaves_the_model_unchanged(toy_model):
    model = EnsembleDynamics(2, 1, **SMALL)
    model.load_state_dict(toy_model.state_dict())
    before = {k: v.clone() for k, v in model.state_dict().items()}
    data = toy_transitions(20)
    with pytest.raises(ValueError, match=r"missing the key \('next', 'observation'\)"):
        model.fit(data.exclude(("next", "observation")))
    bad = data.clone()
    bad["action"] = torch.zeros(20, 2, dtype=torch.float64)
    with pytest.raises(
        ValueError, match=r"key 'action' must have shape \(\*batch, 1\) .* got \(20, 2\)"
    ):
        model.fit(bad)
    bad = data.clone()
    bad["observation"][3, 0] = float("nan")
    with pytest.raises(ValueError, match=r"key 'observation' contains NaN or inf"):
        model.fit(bad)
    with pytest.raises(ValueError, match=r"at least 2 training transitions besides the 1 held out"):
        model.fit(data[:2])
    with pytest.raises(RuntimeError, match=r"loss became non-finite; the model was left unchanged"):
        EnsembleDynamics(2, 1, **{**SMALL, "lr": 1e30}).fit(data)
    for key, value in model.state_dict().items():
        torch.testing.assert_close(value, before[key], rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"observation must be \(\*batch, 2\) .* got \(4, 3\)"):
        model.predict(torch.zeros(4, 3), torch.zeros(4, 1))
    with pytest.raises(ValueError, match=r"batch shapes differ: \(4,\) vs \(5,\)"):
        model.predict(torch.zeros(4, 2), torch.zeros(5, 1))
    with pytest.raises(ValueError, match="num_paths must be a positive int, got 0"):
        model.sample_paths(0)
    with pytest.raises(ValueError, match="noise_scale must be >= 0, got -1"):
        model.sample_paths(3, noise_scale=-1.0)
    with pytest.raises(RuntimeError, match=r"not fitted yet: call fit\(data\) first"):
        EnsembleDynamics(2, 1).sample_paths(3)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"num_members": 0}, "num_members must be a positive int, got 0"),
        (
            {"hidden_sizes": ()},
            r"hidden_sizes must be a non-empty sequence of positive ints, got \(\)",
        ),
        ({"holdout_fraction": 1.0}, r"holdout_fraction must be in \[0, 1\), got 1.0"),
        ({"lr": 0.0}, "lr must be > 0"),
        ({"batch_size": 2.5}, "batch_size must be a positive int, got 2.5"),
    ],
)
def test_bad_arguments_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        EnsembleDynamics(2, 1, **kwargs)


def test_a_generator_makes_draws_reproducible(toy_model):
    a, b = (toy_model.sample_paths(7, generator=torch.Generator().manual_seed(3)) for _ in range(2))
    assert torch.equal(a.member, b.member) and torch.equal(a.noise, b.noise)
    c = toy_model.sample_paths(7, generator=torch.Generator().manual_seed(4))
    assert not torch.equal(a.noise, c.noise)
