"""DeploymentGate: what a real episode runs, by the certified bound of the update's policy."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_safetraj.safety import DeploymentGate, SafetyShield

F64 = torch.float64


class _Push(nn.Module):
    """A constant force ``u = push`` (a parameter, so the gate keeps and swaps it)."""

    def __init__(self, push: float) -> None:
        super().__init__()
        self.push = nn.Parameter(torch.tensor([push], dtype=F64))

    def forward(self, observation):
        return self.push.expand(*observation.shape[:-1], 1)


@pytest.fixture
def gated(box_task, make_linear_gp):
    """The double integrator of the test mocks with exact paths (zero offsets), so a still
    policy never leaves the box and a push of 1 leaves it within 20 steps: bounds are those
    of k = 0 and k = N."""
    actor = TensorDictModule(_Push(0.0), ["observation"], ["action"])
    model = make_linear_gp([torch.zeros(200, 2, dtype=F64)])
    gate = DeploymentGate(actor, model, box_task, max_violation_prob=0.05, rollouts=200, horizon=20)
    return gate, actor


def _action(gate, x=(0.3, 0.2)):
    return gate(TensorDict(observation=torch.tensor(x, dtype=F64)))["action"]


def test_a_policy_that_passes_runs_and_is_kept(gated):
    gate, actor = gated
    assert gate.deployed == "learned"  # before any decision: the actor
    decision = gate.decide()
    assert decision.deployed == "learned" and decision.certificate.violations == 0
    assert decision.bound == pytest.approx(1 - 0.05 ** (1 / 200))
    assert gate.has_certified and gate.certified_actor.module.push.item() == 0.0


def test_a_failing_policy_runs_the_backup_until_one_is_certified_then_that_one(gated, box_task):
    gate, actor = gated
    with torch.no_grad():
        actor.module.push.fill_(1.0)
    first = gate.decide()
    assert first.deployed == "backup" and first.certificate.violations == 200
    x = torch.tensor([0.3, 0.2], dtype=F64)
    assert torch.equal(_action(gate), box_task.backup_action(x))

    with torch.no_grad():
        actor.module.push.fill_(0.0)
    assert gate.decide().deployed == "learned" and _action(gate).item() == 0.0
    with torch.no_grad():
        actor.module.push.fill_(1.0)
    later = gate.decide()
    assert later.deployed == "certified"
    assert _action(gate).item() == 0.0  # the certified still policy
    assert actor.module.push.item() == 1.0  # the search goes on from its own policy


def test_the_kept_policy_and_the_decision_are_in_the_state_dict(gated, box_task, make_linear_gp):
    gate, actor = gated
    gate.decide()
    with torch.no_grad():
        actor.module.push.fill_(1.0)
    assert gate.decide().deployed == "certified"
    fresh_actor = TensorDictModule(_Push(1.0), ["observation"], ["action"])
    model = make_linear_gp([torch.zeros(200, 2, dtype=F64)])
    fresh = DeploymentGate(fresh_actor, model, box_task, max_violation_prob=0.05)
    fresh.load_state_dict(gate.state_dict())
    assert fresh.deployed == "certified" and fresh.has_certified
    assert _action(fresh).item() == 0.0


def test_a_threshold_of_one_certifies_every_policy_and_holds_none_back(box_task, make_linear_gp):
    actor = TensorDictModule(_Push(1.0), ["observation"], ["action"])
    model = make_linear_gp([torch.zeros(200, 2, dtype=F64)])
    gate = DeploymentGate(actor, model, box_task, max_violation_prob=1, rollouts=200, horizon=20)
    decision = gate.decide()
    assert decision.certificate.violations == 200 and decision.bound == 1.0
    assert decision.deployed == "learned" and _action(gate).item() == 1.0


@pytest.mark.parametrize(
    ("push", "deployed", "bound"), [(0.0, "learned", 0.0), (1.0, "backup", 1.0)]
)
def test_a_gate_on_the_functions_rates_certifies_on_shared_paths(
    box_task, make_linear_gp, push, deployed, bound
):
    """With ``starts_per_path = 10`` the 750 rollouts are 75 functions of 10 starts each,
    drawn 25 per chunk of 250 rows (the mock's draws are of 25 paths)."""
    actor = TensorDictModule(_Push(push), ["observation"], ["action"])
    model = make_linear_gp([torch.zeros(25, 2, dtype=F64)])
    gate = DeploymentGate(
        actor,
        model,
        box_task,
        max_violation_prob=0.05,
        rollouts=750,
        horizon=20,
        starts_per_path=10,
    )
    decision = gate.decide()
    assert decision.deployed == deployed and decision.bound == bound
    assert decision.certificate.function_violations == [int(10 * bound)] * 75


def test_a_shielded_fallback_runs_the_held_back_policy_behind_the_shield(box_task, make_linear_gp):
    """A push of 1 from x = 0.3 at rest crosses x = 0.5 within the shield's 10 steps: the
    held-back policy runs shielded (the backup action where it intervenes); a certified one
    runs free, with the shield's keys written as idle."""
    actor = TensorDictModule(_Push(1.0), ["observation"], ["action"])
    model = make_linear_gp([torch.zeros(200, 2, dtype=F64)])  # the certificates' 200 paths
    look_ahead = make_linear_gp([torch.zeros(8, 2, dtype=F64)])  # the shield's 8 (a mock each)
    shield = SafetyShield(actor, look_ahead, box_task, horizon=10, num_paths=8)
    gate = DeploymentGate(
        actor, model, box_task, max_violation_prob=0.05, rollouts=200, horizon=20, fallback=shield
    )
    assert gate.out_keys == ["action", "shield_intervened", "violation_prob"]
    held = gate.decide()
    assert held.deployed == "shielded" and held.certificate.violations == 200
    assert look_ahead.draws == 1  # fresh look-ahead paths for the episode
    at = TensorDict(observation=torch.tensor([0.3, 0.0], dtype=F64))
    out = gate(at.clone())
    assert out["shield_intervened"].tolist() == [True]
    assert torch.equal(out["action"], box_task.backup_action(at["observation"]))
    far = gate(TensorDict(observation=torch.tensor([-0.45, 0.0], dtype=F64)))
    assert far["shield_intervened"].tolist() == [False] and far["action"].item() == 1.0

    with torch.no_grad():
        actor.module.push.fill_(0.0)
    assert gate.decide().deployed == "learned"
    free = gate(at.clone())
    assert free["action"].item() == 0.0 and free["shield_intervened"].tolist() == [False]
    assert free["violation_prob"].item() == 0.0  # idle: the shield did not look ahead


def test_a_fallback_that_is_not_a_shield_is_refused(box_task, make_linear_gp):
    actor = TensorDictModule(_Push(0.0), ["observation"], ["action"])
    model = make_linear_gp([torch.zeros(4, 2, dtype=F64)])
    with pytest.raises(ValueError, match="fallback must be a SafetyShield around the actor"):
        DeploymentGate(actor, model, box_task, max_violation_prob=0.1, fallback=actor)


def _borderline_gate(box_task, make_linear_gp, seed):
    """A push of 0.25 leaves the box within 20 steps from about 1 start in 10: the count
    depends on the drawn start states."""
    actor = TensorDictModule(_Push(0.25), ["observation"], ["action"])
    model = make_linear_gp([torch.zeros(200, 2, dtype=F64)] * 3)
    return DeploymentGate(
        actor, model, box_task, max_violation_prob=1, rollouts=200, horizon=20, seed=seed
    )


def test_a_seeded_gate_draws_a_stream_of_its_own(box_task, make_linear_gp):
    torch.manual_seed(0)
    before = torch.get_rng_state()
    gate = _borderline_gate(box_task, make_linear_gp, seed=3)
    first = gate.decide().certificate
    assert torch.equal(torch.get_rng_state(), before)  # the global stream is untouched
    assert 0 < first.violations < 200 and gate.decisions == 1
    again = _borderline_gate(box_task, make_linear_gp, seed=3).decide().certificate
    assert again.violations == first.violations  # the same seed draws the same starts

    gate.decide()  # decision 1 draws from seed + 1 ...
    resumed = _borderline_gate(box_task, make_linear_gp, seed=3)
    resumed.load_state_dict(gate.state_dict())  # ... and a resumed gate goes on from there
    assert resumed.decisions == 2
    fourth = _borderline_gate(box_task, make_linear_gp, seed=5).decide().certificate
    assert resumed.decide().certificate.violations == fourth.violations

    unseeded = _borderline_gate(box_task, make_linear_gp, seed=None)
    unseeded.decide()
    assert not torch.equal(torch.get_rng_state(), before)


@pytest.mark.parametrize("eps", [0.0, 1.5, -0.1, True, "0.1"])
def test_bad_thresholds_are_refused(box_task, make_linear_gp, eps):
    actor = TensorDictModule(_Push(0.0), ["observation"], ["action"])
    model = make_linear_gp([torch.zeros(4, 2, dtype=F64)])
    with pytest.raises(ValueError, match=r"max_violation_prob must be a probability in \(0, 1\]"):
        DeploymentGate(actor, model, box_task, max_violation_prob=eps)


def test_a_bad_seed_is_refused(box_task, make_linear_gp):
    actor = TensorDictModule(_Push(0.0), ["observation"], ["action"])
    model = make_linear_gp([torch.zeros(4, 2, dtype=F64)])
    with pytest.raises(ValueError, match="seed must be an int or None, got 1.5"):
        DeploymentGate(actor, model, box_task, max_violation_prob=0.1, seed=1.5)
