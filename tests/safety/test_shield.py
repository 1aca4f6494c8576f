"""SafetyShield on world models whose trajectories are known: the linear TEST MOCK GP and the box
task of tests/conftest.py (a double integrator, violation at |x| >= 0.5), a GP fitted on that
linear system, and the real cart-pole env."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from tests.conftest import double_integrator
from torchrl_safetraj.models import EnsembleDynamics, GPDynamics
from torchrl_safetraj.modules import RBFPolicy
from torchrl_safetraj.safety import SafetyShield
from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.tasks.cartpole import CartPoleParams, cartpole_step
from torchrl_safetraj.trainers.evaluate import make_real_env

F64 = torch.float64


def force(value: float) -> TensorDictModule:
    """A policy of constant force ``value``."""
    return TensorDictModule(
        lambda x: torch.full_like(x[..., :1], value), ["observation"], ["action"]
    )


@pytest.fixture
def task(box_task):
    """The box task with a brake as backup: ``u = -5 v``, clamped into ``[-1, 1]``."""
    return dataclasses.replace(box_task, backup_action_fn=lambda obs: -5.0 * obs[..., 1:2])


def states(*rows: tuple[float, float]) -> TensorDict:
    obs = torch.tensor(rows, dtype=F64)
    return TensorDict(observation=obs, batch_size=obs.shape[:1])


def test_intervenes_when_the_policy_drives_to_the_wall_and_not_far_from_it(make_linear_gp, task):
    """Zero offsets: every path is the double integrator. From x = 0.3 at rest a force of +1
    reaches x = 0.3 + 0.005 k (k - 1), past 0.5 at step 7 <= H = 10; a zero force stays put;
    a brake is safe only if the look-ahead follows it at every imagined step."""
    gp = make_linear_gp([torch.zeros(8, 2, dtype=F64)])
    push = SafetyShield(force(1.0), gp, task, horizon=10, num_paths=8)
    still = SafetyShield(force(0.0), gp, task, horizon=10, num_paths=8)
    near = TensorDict(observation=torch.tensor([0.3, 0.0], dtype=F64))  # batch []
    pushed, kept = push(near.clone()), still(near.clone())
    assert pushed["shield_intervened"].tolist() == [True] and pushed["violation_prob"].item() == 1
    assert kept["shield_intervened"].tolist() == [False] and kept["violation_prob"].item() == 0
    # a feedback u = -10 v stops the cart at x = 0.35 in one step; holding its first action
    # (-5) would drive it out at x = -0.5, and no force would let it coast out at x = 0.8
    brake = TensorDictModule(lambda x: -10.0 * x[..., 1:2], ["observation"], ["action"])
    braked = SafetyShield(brake, gp, task, horizon=10, num_paths=8)(states((0.3, 0.5)))
    assert braked["violation_prob"].item() == 0 and braked["action"].item() == -5.0
    # six steps of the push are not enough: x_6 = 0.45
    short = SafetyShield(force(1.0), gp, task, horizon=6, num_paths=8)
    assert short(near.clone())["shield_intervened"].tolist() == [False]


def test_the_action_is_the_backup_exactly_where_it_intervenes(make_linear_gp, task):
    """Under a force of +1 for 10 steps x gains 0.45 + v0: rows 1 and 2 cross 0.5, rows 0 and 3
    stay inside."""
    gp = make_linear_gp([torch.zeros(8, 2, dtype=F64)])
    shield = SafetyShield(force(1.0), gp, task, horizon=10, num_paths=8)
    td = states((-0.2, 0.0), (0.3, 0.0), (0.1, 0.5), (-0.4, 0.3))
    out = shield(td.clone())
    expected = torch.tensor([[False], [True], [True], [False]])
    assert torch.equal(out["shield_intervened"], expected)
    backup = task.backup_action(td["observation"])  # [0, 0, -1 (clamped), -1 (clamped)]
    assert torch.equal(out["action"], torch.where(expected, backup, torch.ones(4, 1, dtype=F64)))
    assert out["violation_prob"].shape == (4, 1) and out["violation_prob"].dtype == F64


@pytest.mark.parametrize(
    ("threshold", "intervenes"), [(0.0, True), (0.37, True), (0.375, False), (1.0, False)]
)
def test_the_probability_is_the_fraction_of_violating_paths(
    make_linear_gp, task, threshold, intervenes
):
    """Pure drifts: 3 of 8 paths move x by 0.3 a step (past 0.5 at step 2), the rest stay: the
    probability is 3 / 8 = 0.375 for H >= 2 and 0 for H = 1; it intervenes strictly above the
    threshold."""
    drifts = torch.zeros(8, 2, dtype=F64)
    drifts[:3, 0] = 0.3
    gp = make_linear_gp([drifts], dynamics=False)
    shield = SafetyShield(force(0.0), gp, task, horizon=2, num_paths=8, threshold=threshold)
    out = shield(states((0.0, 0.0)))
    assert out["violation_prob"].item() == 0.375
    assert out["shield_intervened"].item() is intervenes
    one_step = SafetyShield(force(0.0), gp, task, horizon=1, num_paths=8)
    assert one_step(states((0.0, 0.0)))["violation_prob"].item() == 0


def test_threshold_one_never_intervenes(make_linear_gp, task):
    gp = make_linear_gp([torch.full((8, 2), 0.6, dtype=F64)], dynamics=False)  # all violate
    shield = SafetyShield(force(1.0), gp, task, num_paths=8, threshold=1.0)
    out = shield(states((0.0, 0.0), (0.4, 1.0)))
    assert out["violation_prob"].flatten().tolist() == [1.0, 1.0]
    assert not out["shield_intervened"].any() and (out["action"] == 1.0).all()
    assert shield.interventions == 0 and shield.steps == 2


def test_counts_go_up_reset_and_are_saved(make_linear_gp, task):
    gp = make_linear_gp([torch.zeros(8, 2, dtype=F64)])
    shield = SafetyShield(force(1.0), gp, task, num_paths=8)
    for _ in range(3):
        shield(states((0.0, 0.0), (0.3, 0.0), (0.4, 0.0)))  # the last two intervene
    assert (shield.interventions, shield.steps) == (6, 9)
    saved = {key: value.clone() for key, value in shield.state_dict().items()}
    assert int(saved["intervention_count"]) == 6 and int(saved["step_count"]) == 9
    shield.reset_counts()
    assert (shield.interventions, shield.steps) == (0, 0)
    shield.load_state_dict(saved)
    assert shield.interventions == 6


def test_paths_are_drawn_once_until_resample(make_linear_gp, task):
    """Draw 0: no path moves; draw 1: every path drifts out. The shield draws at its first
    call and keeps that draw until ``resample``."""
    draws = [torch.zeros(8, 2, dtype=F64), torch.full((8, 2), 0.6, dtype=F64)]
    gp = make_linear_gp(draws, dynamics=False)
    shield = SafetyShield(force(0.0), gp, task, num_paths=8)
    assert gp.draws == 0  # nothing drawn in the constructor
    probs = [shield(states((0.0, 0.0)))["violation_prob"].item() for _ in range(3)]
    assert probs == [0.0, 0.0, 0.0] and gp.draws == 1
    shield.resample()
    assert shield(states((0.0, 0.0)))["violation_prob"].item() == 1.0 and gp.draws == 2


def test_set_keys_renames_what_it_reads_and_writes(make_linear_gp, task):
    gp = make_linear_gp([torch.zeros(8, 2, dtype=F64)])
    policy = TensorDictModule(lambda x: torch.ones_like(x[..., :1]), ["state"], ["force"])
    shield = SafetyShield(policy, gp, task, num_paths=8)
    shield.set_keys(observation="state", action="force", intervened="shielded")
    assert shield.in_keys == ["state"]
    assert shield.out_keys == ["force", "shielded", "violation_prob"]
    out = shield(TensorDict(state=torch.tensor([0.3, 0.0], dtype=F64)))
    assert out["shielded"].item() and out["force"].item() == 0.0  # the brake at v = 0
    with pytest.raises(ValueError, match="'speed' is not an accepted key"):
        shield.set_keys(speed="v")


def _linear_data(n: int = 60) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    low, width = torch.tensor([-0.6, -1.0], dtype=F64), torch.tensor([1.2, 3.0], dtype=F64)
    obs = low + width * torch.rand(n, 2, generator=g, dtype=F64)  # x in [-0.6, 0.6], v in [-1, 2]
    act = 2 * torch.rand(n, 1, generator=g, dtype=F64) - 1
    A, B = double_integrator()
    data = TensorDict(observation=obs, action=act, batch_size=[n])
    data["next", "observation"] = obs + obs @ A.T + act @ B.T
    return data


def test_a_gp_fitted_on_the_linear_system_gives_the_same_decisions(task):
    gp = GPDynamics(2, 1, max_iter=30, restart=False).fit(_linear_data())
    push = SafetyShield(force(1.0), gp, task, num_paths=32, sample_kwargs={"num_features": 128})
    out = push(states((-0.2, 0.0), (0.3, 0.0), (0.1, 0.5), (-0.4, 0.3)))
    assert out["shield_intervened"].flatten().tolist() == [False, True, True, False]
    prob = out["violation_prob"].flatten()
    assert prob[[0, 3]].max() <= 0.05 and prob[[1, 2]].min() > 0.5, prob


def test_an_ensemble_is_accepted(task):
    model = EnsembleDynamics(2, 1, hidden_sizes=(16,), max_epochs=3).fit(_linear_data())
    shield = SafetyShield(force(0.0), model, task, horizon=3, num_paths=10)
    prob = shield(states((0.0, 0.0), (0.45, 0.3)))["violation_prob"]
    assert prob.shape == (2, 1) and ((prob * 10).round() == prob * 10).all()
    assert ((0 <= prob) & (prob <= 1)).all()


def test_it_drives_the_real_cartpole_in_env_rollout():
    task = get_task("cartpole")
    g = torch.Generator().manual_seed(0)
    scale = torch.tensor([0.5, 3.14, 2.0, 6.0], dtype=F64)
    obs = (2 * torch.rand(60, 4, generator=g, dtype=F64) - 1) * scale
    act = (2 * torch.rand(60, 1, generator=g, dtype=F64) - 1) * 10.0
    data = TensorDict(observation=obs, action=act, batch_size=[60])
    data["next", "observation"] = cartpole_step(obs, act, CartPoleParams())
    gp = GPDynamics(4, 1, max_iter=10, restart=False).fit(data)
    torch.manual_seed(0)
    policy = RBFPolicy.for_task(task, num_centers=10, init_weight_std=1.0).float()
    actor = TensorDictModule(policy, ["observation"], ["action"])
    shield = SafetyShield(actor, gp, task, horizon=5, num_paths=16, dtype=torch.float32)
    env = make_real_env(task)
    env.set_seed(0)
    traj = env.rollout(8, shield, break_when_any_done=True)
    steps = traj.numel()
    assert traj["shield_intervened"].shape == (steps, 1) and shield.steps == steps
    assert shield.interventions == int(traj["shield_intervened"].sum())
    assert traj["violation_prob"].dtype == torch.float32
    intervened = traj["shield_intervened"][:, 0]
    action = traj["action"]
    backup = task.backup_action(traj["observation"]).to(action.dtype)
    assert torch.equal(action[intervened], backup[intervened])
    with torch.no_grad():  # batched, so equal up to the rounding of another matrix product
        wanted = policy(traj["observation"]).to(action.dtype)
    torch.testing.assert_close(action[~intervened], wanted[~intervened])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"horizon": 0}, "horizon must be an int >= 1, got 0; pass the look-ahead's steps"),
        ({"num_paths": 0}, "num_paths must be an int >= 1, got 0; pass the paths per"),
        ({"threshold": 1.5}, r"threshold must be a probability in \[0, 1\], got 1.5;"),
        ({"threshold": -0.1}, r"threshold must be a probability in \[0, 1\], got -0.1;"),
    ],
)
def test_bad_settings_are_refused(make_linear_gp, task, kwargs, match):
    gp = make_linear_gp([torch.zeros(8, 2, dtype=F64)])
    with pytest.raises(ValueError, match=f"SafetyShield: {match}"):
        SafetyShield(force(0.0), gp, task, **kwargs)


def test_bad_policies_and_observations_are_refused(make_linear_gp, task):
    gp = make_linear_gp([torch.zeros(8, 2, dtype=F64)])
    with pytest.raises(ValueError, match=r"policy must be a TensorDict module .* wrap a tensor"):
        SafetyShield(lambda x: x, gp, task)
    other = TensorDictModule(lambda x: x[..., :1], ["observation"], ["force"])
    with pytest.raises(ValueError, match=r"wrote no 'action' \(it writes \['force'\]\); set_keys"):
        SafetyShield(other, gp, task, num_paths=8)(states((0.0, 0.0)))
    shield = SafetyShield(force(0.0), gp, task, num_paths=8)
    with pytest.raises(ValueError, match=r"must have shape \(\*batch, 2\) .* got \(3,\)"):
        shield(TensorDict(observation=torch.zeros(3, dtype=F64)))
