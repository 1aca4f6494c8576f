"""BestImaginedPolicy on the linear TEST MOCK GP and box task of tests/conftest.py.

The policy is one constant force, so each candidate's imagined trajectories, and which of
them violate ``|x| >= 0.5``, follow from the mock's known drifts.
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv

from torchrl_safetraj.envs.model_env import PathwiseModelEnv
from torchrl_safetraj.models.world_model import PathwiseWorldModel
from torchrl_safetraj.objectives.pilco import PILCOLoss
from torchrl_safetraj.trainers.bookkeeping import RunState
from torchrl_safetraj.trainers.metrics import UpdateStats
from torchrl_safetraj.trainers.refit import ModelRefit
from torchrl_safetraj.trainers.selection import BestImaginedPolicy
from torchrl_safetraj.transforms.safety import SafetyRejection

F64 = torch.float64


class ConstantForce(torch.nn.Module):
    """A policy of one learnable force, whatever the state."""

    def __init__(self) -> None:
        super().__init__()
        self.force = torch.nn.Parameter(torch.zeros(1, dtype=F64))

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.force.expand(*observation.shape[:-1], 1)


def _setup(make_linear_gp, box_task, drifts, *, min_kept_fraction=0.0, interval=10):
    offsets = torch.zeros(len(drifts), 2, dtype=F64)
    offsets[:, 0] = torch.tensor(drifts, dtype=F64)
    gp = make_linear_gp([offsets])
    base = PathwiseModelEnv(
        PathwiseWorldModel(gp), task=box_task, num_paths=len(drifts), resample_on_reset=False
    )
    env = TransformedEnv(base, SafetyRejection(box_task.violation))
    policy = ConstantForce()
    actor = TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])
    loss = PILCOLoss(actor, env, horizon=box_task.horizon)
    state = RunState(random_episodes=1, episodes=2)
    state.episodes_done = 1  # the random episode is in: an update runs
    state.update = {"model_fit_s": 0.0}
    stats = UpdateStats()
    refit = ModelRefit(
        state=state, model=gp, replay_buffer=None, model_env=env, task=box_task,
        fixed_samples=True, stats=stats,
    )  # fmt: skip
    refit.start = TensorDict(observation=torch.zeros(len(drifts), 2, dtype=F64), batch_size=[4])
    selection = BestImaginedPolicy(
        loss, policy, refit=refit, stats=stats, state=state, interval=interval,
        min_kept_fraction=min_kept_fraction,
    )  # fmt: skip
    return selection, policy, loss, state, stats


def _task_score(loss, force: float) -> tuple[float, float]:
    """The independent reference: J over the kept trajectories at the task's width and the
    kept fraction of ``force``."""
    policy = loss.actor_network.module
    with torch.no_grad():
        policy.force.fill_(force)
        returns, kept = loss.imagined_returns(
            TensorDict(observation=torch.zeros(4, 2, dtype=F64), batch_size=[4])
        )
    return float(returns[kept].mean()) if kept.any() else -math.inf, float(kept.double().mean())


def _update(selection, policy, stats, forces: list[float]) -> None:
    """An update whose steps put the force at ``forces[k]`` after step ``k + 1``."""
    selection.start()
    for force in forces:
        with torch.no_grad():
            policy.force.fill_(force)
        stats.steps += 1
        selection.after_step()
    selection.finish()


def test_the_update_ends_with_the_best_scored_policy_at_the_tasks_width(make_linear_gp, box_task):
    selection, policy, loss, state, stats = _setup(make_linear_gp, box_task, [0.0] * 4)
    env = selection.refit.base_env
    # the box target is x = 0.3: a push of 1 overshoots, 0.2 gets there, 0 stays at 0
    scores = {f: _task_score(loss, f)[0] for f in (0.0, 0.2, 1.0)}
    assert scores[0.2] > max(scores[0.0], scores[1.0])
    env.reward_width = 5.0  # a widened reward, as the schedule sets it inside an update
    with torch.no_grad():
        policy.force.fill_(0.0)
    forces = [1.0] * 10 + [0.2] * 10 + [0.0] * 10  # scored after steps 10, 20, 30
    _update(selection, policy, stats, forces)
    assert float(policy.force.detach()) == 0.2
    assert state.update["selected_step"] == 20
    assert selection.best_score == pytest.approx(scores[0.2])
    assert env.reward_width == 5.0  # scoring put the widened reward back


def test_the_start_is_kept_when_no_step_improves_on_it(make_linear_gp, box_task):
    selection, policy, _, state, stats = _setup(make_linear_gp, box_task, [0.0] * 4)
    with torch.no_grad():
        policy.force.fill_(0.2)
    _update(selection, policy, stats, [1.0] * 25)  # scored at 0, 10, 20 and the last step, 25
    assert float(policy.force.detach()) == 0.2 and state.update["selected_step"] == 0


def test_a_rejected_trajectory_counts_as_earning_nothing(make_linear_gp, box_task):
    # two paths drift outwards, so the push that reaches the target breaks the bound on them
    drifts = [0.015, 0.015, 0.0, 0.0]
    selection, policy, loss, state, stats = _setup(make_linear_gp, box_task, drifts)
    (push, push_kept), (still, still_kept) = _task_score(loss, 0.2), _task_score(loss, 0.0)
    # the premise: J over the kept paths prefers the push, J times the kept share does not
    assert push > still and push_kept == 0.5 and still_kept == 1.0 and push * 0.5 < still
    with torch.no_grad():
        policy.force.fill_(0.0)
    _update(selection, policy, stats, [0.2] * 10)
    assert float(policy.force.detach()) == 0.0 and state.update["selected_step"] == 0
    assert selection.best_score == pytest.approx(still)


@pytest.mark.parametrize("min_kept_fraction, winner", [(0.0, 0.2), (0.8, -0.2)])
def test_a_policy_keeping_too_few_trajectories_never_wins(
    make_linear_gp, box_task, min_kept_fraction, winner
):
    # one path drifts outwards: the push keeps 3 of 4 paths and still outscores the pull
    selection, policy, loss, state, stats = _setup(
        make_linear_gp, box_task, [0.015, 0.0, 0.0, 0.0], min_kept_fraction=min_kept_fraction
    )
    (push, push_kept), (pull, pull_kept) = _task_score(loss, 0.2), _task_score(loss, -0.2)
    assert push * push_kept > pull and push_kept == 0.75 and pull_kept == 1.0  # the premise
    with torch.no_grad():
        policy.force.fill_(-0.2)
    _update(selection, policy, stats, [0.2] * 10)
    assert float(policy.force.detach()) == pytest.approx(winner)
    if winner == 0.2:
        assert selection.best_score == pytest.approx(push * push_kept)


def test_nothing_qualifies_leaves_the_last_policy(make_linear_gp, box_task):
    selection, policy, _, state, stats = _setup(make_linear_gp, box_task, [0.6] * 4)
    _update(selection, policy, stats, [0.1] * 10)  # every path leaves the box at once
    assert float(policy.force.detach()) == 0.1 and math.isnan(state.update["selected_step"])


def test_no_update_no_change(make_linear_gp, box_task):
    selection, policy, _, state, stats = _setup(make_linear_gp, box_task, [0.0] * 4)
    state.episodes_done = 3  # the last episode: no update follows
    state.update = {}
    _update(selection, policy, stats, [1.0] * 10)
    assert float(policy.force.detach()) == 1.0 and selection.best is None and state.update == {}


def test_state_dict_round_trip_and_rescore(make_linear_gp, box_task):
    selection, policy, loss, _, stats = _setup(make_linear_gp, box_task, [0.0] * 4)
    selection.start()
    with torch.no_grad():
        policy.force.fill_(0.2)
    stats.steps = 10
    selection.after_step()
    copy, copy_policy, _, _, _ = _setup(make_linear_gp, box_task, [0.0] * 4)
    copy.load_state_dict(selection.state_dict())
    assert (copy.best_step, copy.best_score) == (10, selection.best_score)
    copy.best_score = 123.0  # a score on other paths, before a resume redrew them
    copy.rescore()
    assert copy.best_score == pytest.approx(selection.best_score)
    assert float(copy_policy.force.detach()) == 0.0  # rescoring leaves the policy alone


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"interval": 0}, "interval must be an int >= 1"),
        ({"interval": 2.5}, "interval must be an int >= 1"),
        ({"min_kept_fraction": 1.0}, r"min_kept_fraction must be in \[0, 1\), got 1.0"),
    ],
)
def test_bad_arguments_raise(make_linear_gp, box_task, kwargs, message):
    selection, policy, loss, state, stats = _setup(make_linear_gp, box_task, [0.0] * 4)
    args = {"interval": 10, "min_kept_fraction": 0.0, **kwargs}
    with pytest.raises(ValueError, match=message):
        BestImaginedPolicy(loss, policy, refit=selection.refit, stats=stats, state=state, **args)
