"""The Trainer hooks on their own: counters, statistics, schedules and the warm-up switch."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.checkpoint import Checkpoint, CheckpointError

from tests.conftest import LinearGP
from tests.trainers.test_metrics import loss_out
from torchrl_safetraj.envs.model_env import PathwiseModelEnv
from torchrl_safetraj.models.world_model import PathwiseWorldModel
from torchrl_safetraj.modules import RBFPolicy
from torchrl_safetraj.modules.feedback import lqr_gain
from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.trainers.bookkeeping import EpisodeLog, PolicyEvaluation, RunState
from torchrl_safetraj.trainers.evaluate import make_real_env
from torchrl_safetraj.trainers.metrics import METRIC_COLUMNS, UpdateStats
from torchrl_safetraj.trainers.refit import GoalFeedbackLQR, ModelRefit
from torchrl_safetraj.trainers.schedules import (
    RewardWidthSchedule,
    make_lr_schedule,
    restart_lr_schedule,
)
from torchrl_safetraj.trainers.search_rules import ExplosionGuard, LastSafePolicy, UpdateGuard
from torchrl_safetraj.trainers.stepper import PolicyStepper
from torchrl_safetraj.trainers.warmup import WarmupPolicy


def test_run_state_phases_and_round_trip():
    state = RunState(random_episodes=2, episodes=3)
    seen = []
    for _ in range(state.total_episodes):
        seen.append((state.next_episode, state.collecting_random))
        state.episodes_done += 1
        seen[-1] += (state.updating,)
    # random -2, -1; learned 0, 1, 2; updates after the last random one and before the last
    assert seen == [
        (-2, True, False),
        (-1, True, True),
        (0, False, True),
        (1, False, True),
        (2, False, False),
    ]
    state.total_env_steps, state.update = 123, {"model_fit_s": 0.5}
    saved = state.state_dict()
    copy = RunState(random_episodes=2, episodes=3)
    copy.load_state_dict(saved)
    assert (copy.episodes_done, copy.total_env_steps, copy.update) == (5, 123, {"model_fit_s": 0.5})
    assert copy.wall_time() >= saved["wall_time"]  # the clock continues from the saved time


def test_a_run_state_of_another_version_is_refused_not_patched(tmp_path):
    """An update saved under a column this version lacks (``gp_fit_s``, since renamed
    ``model_fit_s``) fails the load, which RunCheckpoints.load reports as another version's."""
    old = RunState(random_episodes=1, episodes=1)
    old.update = {"gp_fit_s": 0.5, "num_data": 13}
    Checkpoint(run_state=old).save(tmp_path / "checkpoint")
    state = RunState(random_episodes=1, episodes=1)
    with pytest.raises(CheckpointError, match=r"run_state.*\['gp_fit_s'\], which are not update"):
        Checkpoint(run_state=state).load(tmp_path / "checkpoint")
    assert (state.episodes_done, state.update) == (0, {})


class _GradTrainer:
    """TEST MOCK: the attributes PolicyStepper.step reads; the loss's gradient is ``grad``."""

    clip_grad_norm, clip_norm = True, 1.0

    def __init__(self, param, grad, *, lr=1.0):
        self.param, self.grad = param, grad
        self.optimizer = torch.optim.SGD([param], lr=lr)

    def compute_loss(self, _batch):
        return TensorDict(
            loss_objective=(self.param * self.grad).sum(),
            expected_return=torch.tensor(1.0),
            frac_rejected=torch.tensor(0.0),
            resample_attempts=torch.tensor(0.0),
            num_kept=torch.tensor(2.0),
        )


@pytest.mark.parametrize("bad", [math.inf, math.nan])
def test_stepper_drops_a_nonfinite_gradient_instead_of_poisoning_the_policy(bad):
    param = torch.nn.Parameter(torch.ones(3))
    stats = UpdateStats()
    stepper = PolicyStepper(stats)
    out = stepper.step(_GradTrainer(param, torch.tensor([1.0, bad, 1.0])), TensorDict())
    assert not math.isfinite(float(out["grad_norm"])) and stats.nonfinite_grads == 1
    assert torch.equal(param.detach(), torch.ones(3))  # the optimizer skipped the step
    out = stepper.step(_GradTrainer(param, torch.tensor([3.0, 4.0, 0.0])), TensorDict())
    assert float(out["grad_norm"]) == pytest.approx(5.0)  # the norm before clipping
    # a finite gradient is clipped to norm 1, then stepped (SGD, lr 1)
    torch.testing.assert_close(param.detach(), torch.tensor([0.4, 0.2, 1.0]))


def test_stepper_clips_values_without_clip_grad_norm():
    param = torch.nn.Parameter(torch.zeros(2))
    trainer = _GradTrainer(param, torch.tensor([3.0, 0.5]))
    trainer.clip_grad_norm = False  # as TorchRL's default step: the norm, then each value
    out = PolicyStepper(UpdateStats()).step(trainer, TensorDict())
    assert float(out["grad_norm"]) == pytest.approx(math.hypot(3.0, 0.5))
    torch.testing.assert_close(param.detach(), torch.tensor([-1.0, -0.5]))


def test_stepper_refuses_an_empty_loss_selection_and_a_trainer_without_optimizer():
    with pytest.raises(ValueError, match="loss_components must name at least one"):
        PolicyStepper(UpdateStats(), loss_components=())
    trainer = _GradTrainer(torch.nn.Parameter(torch.zeros(1)), torch.ones(1))
    trainer.optimizer = None
    with pytest.raises(RuntimeError, match="the Trainer has no optimizer"):
        PolicyStepper(UpdateStats()).step(trainer, TensorDict())


def test_stepper_keeps_a_large_finite_norm_finite():
    """A float32 norm would overflow; 1e50 must not be counted as non-finite."""
    param = torch.nn.Parameter(torch.ones(2, dtype=torch.float64))
    optimizer = torch.optim.Adam([param], lr=0.1)
    stats = UpdateStats()
    stepper = PolicyStepper(stats)

    class _Trainer:  # TEST MOCK: the attributes PolicyStepper.step reads
        clip_grad_norm, clip_norm = True, 1.0

        def __init__(self):
            self.optimizer = optimizer

        def compute_loss(self, _batch):
            loss = (param * 1e50).sum()
            return TensorDict(
                loss_objective=loss,
                expected_return=torch.tensor(1.0),
                frac_rejected=torch.tensor(0.0),
                resample_attempts=torch.tensor(0.0),
                num_kept=torch.tensor(2.0),
            )

    out = stepper.step(_Trainer(), TensorDict())
    assert out["grad_norm"].dtype == torch.float64 and math.isfinite(float(out["grad_norm"]))
    assert stats.nonfinite_grads == 0
    assert not torch.equal(param.detach(), torch.ones(2, dtype=torch.float64))  # it stepped


class _ThresholdTrainer:
    """TEST MOCK: the attributes PolicyStepper.step reads. Its loss pushes the
    parameter up, and its imagined rollouts keep a trajectory only while the parameter is
    below 1 (as a policy that pushes the cart harder and harder would)."""

    clip_grad_norm, clip_norm = True, 1.0

    def __init__(self, param):
        self.param = param
        self.optimizer = torch.optim.SGD([param], lr=0.4)

    def compute_loss(self, _batch):
        kept = float(self.param.detach()) < 1.0
        loss = -self.param.sum() if kept else self.param.new_zeros((), requires_grad=True)
        return TensorDict(
            loss_objective=loss,
            expected_return=torch.tensor(1.0),
            frac_rejected=torch.tensor(0.0 if kept else 1.0),
            resample_attempts=torch.tensor(0.0 if kept else 10.0),
            num_kept=torch.tensor(2.0 if kept else 0.0),
        )


class _FractionTrainer(_ThresholdTrainer):
    """TEST MOCK: as :class:`_ThresholdTrainer`, but the kept fraction falls gradually:
    ``1 - param`` of 10 imagined trajectories are kept while the parameter is below 1."""

    def compute_loss(self, _batch):
        kept = max(0.0, 1.0 - float(self.param.detach()))
        return TensorDict(
            loss_objective=-self.param.sum(),
            expected_return=torch.tensor(1.0),
            frac_rejected=torch.tensor(1.0 - kept),
            resample_attempts=torch.tensor(0.0),
            num_kept=torch.tensor(round(10 * kept, 6)),
        )


def _guarded_steps(trainer, stats: UpdateStats, guard: UpdateGuard, steps: int) -> list[float]:
    """``steps`` policy steps in the Trainer's order: guard, step, guard; the values after."""
    stepper = PolicyStepper(stats)
    values = []
    for _ in range(steps):
        guard.before_step(TensorDict())
        stepper.step(trainer, TensorDict())
        guard.after_step()
        values.append(float(trainer.param.detach()))
    return values


@pytest.mark.parametrize(
    ("min_kept_fraction", "expected"),
    [(0.0, [0.5, 0.9, 1.3, 0.9]), (0.5, [0.5, 0.9, 0.5, 0.9])],
)
def test_guard_undoes_a_step_below_the_kept_fraction(min_kept_fraction, expected):
    param = torch.nn.Parameter(torch.tensor([0.1]))
    stats = UpdateStats()
    guard = UpdateGuard(stats, [param], skip_patience=5, min_kept_fraction=min_kept_fraction)
    values = _guarded_steps(_FractionTrainer(param), stats, guard, 4)
    # kept 0.9 at 0.1 -> 0.5 (kept 0.5) -> 0.9 (kept 0.1): below 0.5, back to 0.5; with no
    # threshold 0.9 counts, and 1.3 (kept 0) goes back to 0.9
    assert values == pytest.approx(expected, abs=1e-5)


def test_guard_backtracks_a_failed_move_by_halves():
    param = torch.nn.Parameter(torch.tensor([0.1]))
    stats = UpdateStats()
    guard = UpdateGuard(stats, [param], skip_patience=9, min_kept_fraction=0.5, undo_fraction=0.5)
    values = _guarded_steps(_FractionTrainer(param), stats, guard, 6)
    # 0.1 -> 0.5 (kept 0.5, the undo point) -> 0.9; 0.9 keeps 0.1: halfway back to 0.5, 0.7;
    # 0.7 keeps 0.3: to 0.6; then 0.55, 0.525: each failure halves the move, where a full
    # undo (the test above) alternates between 0.5 and 0.9 for ever
    assert values == pytest.approx([0.5, 0.9, 0.7, 0.6, 0.55, 0.525], abs=1e-5)


@pytest.mark.parametrize("undo_fraction", [0.0, 1.5])
def test_guard_rejects_a_bad_undo_fraction(undo_fraction):
    with pytest.raises(
        ValueError, match=rf"undo_fraction must be in \(0, 1\].*got {undo_fraction}"
    ):
        UpdateGuard(UpdateStats(), [], skip_patience=3, undo_fraction=undo_fraction)


def test_guard_rejects_a_bad_min_kept_fraction():
    with pytest.raises(ValueError, match=r"min_kept_fraction must be in \[0, 1\), got 1.0"):
        UpdateGuard(UpdateStats(), [], skip_patience=3, min_kept_fraction=1.0)


def test_guard_undoes_a_step_into_the_all_rejected_region():
    param = torch.nn.Parameter(torch.tensor([0.5]))
    stats = UpdateStats()
    guard = UpdateGuard(stats, [param], skip_patience=5)
    values = _guarded_steps(_ThresholdTrainer(param), stats, guard, 4)
    # 0.5 kept -> 0.9; 0.9 kept -> 1.3; 1.3 keeps nothing -> back to 0.9, the last value
    # that kept some; 0.9 kept -> 1.3 again
    assert values == pytest.approx([0.9, 1.3, 0.9, 1.3], abs=1e-5)
    assert stats.skipped == 1


def test_guard_forgets_the_previous_update_at_the_first_step():
    param = torch.nn.Parameter(torch.tensor([0.5]))
    trainer = _ThresholdTrainer(param)
    stats = UpdateStats()
    guard = UpdateGuard(stats, [param], skip_patience=5)
    _guarded_steps(trainer, stats, guard, 1)  # 0.5 kept -> 0.9
    stats.reset()  # a new update (ModelRefit resets the statistics)
    with torch.no_grad():
        param.fill_(2.0)  # rejected from the start: nothing of this update to go back to
    assert _guarded_steps(trainer, stats, guard, 1) == [2.0] and stats.skipped == 1


def test_lr_schedule_reaches_the_factor_after_k_steps_and_restarts():
    param = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.Adam([param], lr=0.01)
    hook = make_lr_schedule(optimizer, decay=0.1, steps=20)
    for _ in range(20):
        optimizer.step()  # no gradient: only the order the scheduler expects
        hook()
    assert optimizer.param_groups[0]["lr"] == pytest.approx(0.001, rel=1e-9)
    restart_lr_schedule(hook)
    assert optimizer.param_groups[0]["lr"] == 0.01
    optimizer.step()
    hook()
    assert optimizer.param_groups[0]["lr"] == pytest.approx(0.01 * 0.1 ** (1 / 20), rel=1e-9)


def _model_env(make_linear_gp, box_task) -> PathwiseModelEnv:
    gp = make_linear_gp([torch.zeros(2, 2, dtype=torch.float64)])
    return PathwiseModelEnv(PathwiseWorldModel(gp), task=box_task, num_paths=2)


def test_reward_width_narrows_linearly_to_the_tasks_and_resets(make_linear_gp, box_task):
    env = _model_env(make_linear_gp, box_task)
    schedule = RewardWidthSchedule(env, initial=1.25, steps=4)
    schedule.reset()
    seen = [env.reward_width]
    for _ in range(6):
        schedule()
        seen.append(env.reward_width)
    # box_task's width is 0.25: 1.25 -> 0.25 in 4 steps, then the task's own (None)
    assert seen[:4] == pytest.approx([1.25, 1.0, 0.75, 0.5])
    assert seen[4:] == [None, None, None]
    schedule.reset()
    assert env.reward_width == 1.25


def test_reward_width_schedule_of_zero_steps_is_the_tasks_width(make_linear_gp, box_task):
    env = _model_env(make_linear_gp, box_task)
    schedule = RewardWidthSchedule(env, initial=1.0, steps=0)
    schedule.reset()
    assert env.reward_width is None


def test_reward_width_schedule_runs_only_in_its_first_updates(make_linear_gp, box_task):
    env = _model_env(make_linear_gp, box_task)
    schedule = RewardWidthSchedule(env, initial=1.25, steps=4, updates=2)
    for update, first_width in ((0, 1.25), (1, 1.25), (2, None), (5, None)):
        schedule.reset(update)
        assert env.reward_width == first_width
        schedule()
        assert env.reward_width == (None if first_width is None else pytest.approx(1.0))


def test_reward_width_schedule_rejects_bad_updates(make_linear_gp, box_task):
    with pytest.raises(ValueError, match="updates must be an int or None, got 1.5"):
        RewardWidthSchedule(_model_env(make_linear_gp, box_task), initial=1.0, steps=2, updates=1.5)


def test_warmup_policy_is_random_then_the_actor():
    task = get_task("cartpole")
    env = make_real_env(task)
    actor = TensorDictModule(lambda obs: torch.full((1,), 3.0), ["observation"], ["action"])
    state = RunState(random_episodes=1, episodes=1)
    policy = WarmupPolicy(actor, env.action_spec, state)
    td = env.reset()
    random_actions = torch.stack([policy(td.clone())["action"] for _ in range(20)])
    assert random_actions.unique().numel() > 10
    assert bool((random_actions.abs() <= 10).all())
    state.episodes_done = 1
    assert policy(td.clone())["action"].item() == 3.0


def test_a_scaled_warmup_draws_the_same_uniforms_over_a_part_of_the_range():
    task = get_task("cartpole")
    env = make_real_env(task)
    actor = TensorDictModule(lambda obs: torch.zeros(1), ["observation"], ["action"])
    state = RunState(random_episodes=1, episodes=1)
    full = WarmupPolicy(actor, env.action_spec, state)
    fifth = WarmupPolicy(actor, env.action_spec, state, scale=0.2)
    td = env.reset()
    torch.manual_seed(0)
    wide = torch.stack([full(td.clone())["action"] for _ in range(200)])
    torch.manual_seed(0)
    narrow = torch.stack([fifth(td.clone())["action"] for _ in range(200)])
    torch.testing.assert_close(narrow, 0.2 * wide)  # the cart-pole's range is centred at 0
    assert narrow.abs().max() <= 2.0 and narrow.abs().max() > 1.8
    with pytest.raises(ValueError, match=r"scale must lie in \(0, 1\], got 0.0"):
        WarmupPolicy(actor, env.action_spec, state, scale=0.0)


def _refit(state: RunState) -> tuple[ModelRefit, UpdateStats]:
    """A ModelRefit for its ``start_states`` alone (no model, buffer or env needed)."""
    stats = UpdateStats()
    refit = ModelRefit(
        state=state, model=None, replay_buffer=None, model_env=None, task=get_task("cartpole"),
        fixed_samples=False, stats=stats,
    )  # fmt: skip
    refit.start = TensorDict(batch_size=[4])
    return refit, stats


def test_start_states_stop_the_optimisation_loop_when_no_update_is_due():
    state = RunState(random_episodes=1, episodes=1)
    refit, _ = _refit(state)
    with pytest.raises(StopIteration):  # still collecting the random episode
        refit.start_states(TensorDict())
    state.episodes_done = 1
    assert refit.start_states(TensorDict()).batch_size == (4,)


def _guard(fallback=None, min_kept_fraction=0.0) -> tuple[UpdateGuard, UpdateStats]:
    """An UpdateGuard for its patience and fall-back alone (no parameters), patience 2."""
    stats = UpdateStats()
    guard = UpdateGuard(
        stats, [], skip_patience=2, min_kept_fraction=min_kept_fraction, fallback=fallback
    )
    return guard, stats


def _record(guard, stats, kept, rejected):
    """One step's outputs as the Trainer hands them on: the loss's, then the guard's check."""
    stats.add(loss_out(float(kept > 0), kept=kept, rejected=rejected, attempts=0, norm=1.0))
    guard.after_step()


def test_guard_ends_the_update_after_patience_skipped_steps_in_a_row():
    guard, stats = _guard()
    batch = TensorDict(batch_size=[4])
    assert guard.before_step(batch) is batch
    _record(guard, stats, kept=0, rejected=1.0)
    _record(guard, stats, kept=3, rejected=0.5)  # the run resets
    _record(guard, stats, kept=0, rejected=1.0)
    guard.before_step(batch)
    _record(guard, stats, kept=0, rejected=1.0)
    with pytest.raises(StopIteration):  # two skipped steps in a row
        guard.before_step(batch)


def _row(phase="policy", violation=0.0, success=0.0, episode=0):
    return {"phase": phase, "violation": violation, "success": success, "episode": episode}


def _fill(policy, value):
    with torch.no_grad():
        policy.weight.fill_(value)


def test_last_safe_policy_keeps_safe_learned_episodes_only_and_round_trips():
    policy = torch.nn.Linear(2, 1)
    _fill(policy, -2.0)
    memory = LastSafePolicy(policy)
    _fill(policy, 1.0)
    memory.record(_row("random", success=1.0))  # random actions: not this policy
    memory.record(_row(violation=1.0, success=0.0))  # broke the constraint
    _fill(policy, 3.0)
    # nothing learned was safe yet: the policy as it was built, for both fall-backs
    assert memory.restore() and torch.equal(policy.weight, torch.full((1, 2), -2.0))
    _fill(policy, 3.0)
    assert memory.restore_success() and torch.equal(policy.weight, torch.full((1, 2), -2.0))
    _fill(policy, 1.0)
    memory.record(_row(success=1.0, episode=4))  # safe and successful
    _fill(policy, 2.0)
    memory.record(_row(success=0.0, episode=5))  # safe, missed the target
    _fill(policy, 5.0)
    assert memory.restore() and torch.equal(policy.weight, torch.full((1, 2), 2.0))
    assert memory.restore_success() and torch.equal(policy.weight, torch.ones(1, 2))
    assert memory.succeeded_episode == 4
    copy = LastSafePolicy(torch.nn.Linear(2, 1))
    copy.load_state_dict(memory.state_dict())
    assert copy.restore_success() and torch.equal(copy.policy.weight, torch.ones(1, 2))
    assert copy.restore() and torch.equal(copy.policy.weight, torch.full((1, 2), 2.0))
    assert copy.succeeded_episode == 4
    # a state without safe parameters (another version's) is refused, not loaded
    with pytest.raises(ValueError, match="no parameters"):
        copy.load_state_dict({"saved": None, "succeeded": None, "succeeded_episode": None})
    assert copy.restore() and torch.equal(copy.policy.weight, torch.full((1, 2), 2.0))


def test_guard_falls_back_once_when_the_update_kept_nothing():
    calls = []
    guard, stats = _guard(lambda: calls.append(1) or True)
    guard.before_step(TensorDict())
    for _ in range(2):
        _record(guard, stats, kept=0, rejected=1.0)
    guard.before_step(TensorDict())  # fell back, goes on
    assert calls == [1] and stats.summary()["safe_fallbacks"] == 1
    for _ in range(2):
        _record(guard, stats, kept=0, rejected=1.0)
    with pytest.raises(StopIteration):  # the restored policy is rejected too: once only
        guard.before_step(TensorDict())
    assert calls == [1]


@pytest.mark.parametrize("restored", [True, False])
def test_guard_does_not_fall_back_after_a_kept_step_or_without_a_safe_policy(restored):
    calls = []
    guard, stats = _guard(lambda: calls.append(1) or False)
    guard.before_step(TensorDict())
    if restored:  # a kept step: the undo applies, not the fallback
        guard.fallback = lambda: calls.append(1) or True
        _record(guard, stats, kept=3, rejected=0.5)
    for _ in range(2):
        _record(guard, stats, kept=0, rejected=1.0)
    with pytest.raises(StopIteration):
        guard.before_step(TensorDict())
    assert calls == ([] if restored else [1]) and stats.safe_fallbacks == 0


@pytest.mark.parametrize(("min_kept_fraction", "falls_back"), [(0.5, True), (0.0, False)])
def test_guard_counts_steps_below_the_kept_fraction_as_keeping_nothing(
    min_kept_fraction, falls_back
):
    """An update whose steps keep 1 of 10 trajectories never met a threshold of 0.5: with it,
    patience runs out and the guard falls back; without it, those steps count as kept."""
    calls = []
    guard, stats = _guard(lambda: calls.append(1) or True, min_kept_fraction=min_kept_fraction)
    guard.before_step(TensorDict())
    for _ in range(2):
        _record(guard, stats, kept=1, rejected=0.9)
    guard.before_step(TensorDict())  # goes on either way: after a fall-back, or a kept step
    assert calls == ([1] if falls_back else []) and stats.skipped == 0
    assert stats.safe_fallbacks == int(falls_back)


def test_guard_goes_on_below_the_kept_fraction_without_a_safe_policy():
    """Steps that keep a few trajectories still have a gradient: with nothing to fall back to,
    the update goes on (ending it left a cart-pole run at a violating policy for 8 episodes)."""
    calls = []
    guard, stats = _guard(lambda: calls.append(1) or False, min_kept_fraction=0.5)
    guard.before_step(TensorDict())
    for _ in range(4):
        _record(guard, stats, kept=1, rejected=0.9)
        guard.before_step(TensorDict())  # no StopIteration
    assert calls == [1, 1, 1] and stats.safe_fallbacks == 0


def test_episode_log_joins_the_episode_and_the_preceding_update():
    task = get_task("cartpole")
    env = make_real_env(task)
    env.set_seed(0)
    rows = []
    state = RunState(random_episodes=1, episodes=1)
    log = EpisodeLog(state=state, task=task, write=rows.append)
    random_episode = env.rollout(50, break_when_any_done=True)
    log(random_episode)
    state.update = {"expected_return": 5.0, "model_fit_s": 0.1}
    second = env.rollout(50, break_when_any_done=True)
    log(second)
    assert [set(r) for r in rows] == [set(METRIC_COLUMNS)] * 2
    first, last = rows
    assert (first["episode"], first["phase"], last["episode"], last["phase"]) == (
        -1,
        "random",
        0,
        "policy",
    )
    assert math.isnan(first["expected_return"]) and last["expected_return"] == 5.0
    assert math.isnan(first["success_rate"]) and math.isnan(last["success_rate"])  # not given
    assert last["total_env_steps"] == random_episode.numel() + second.numel()
    assert last["return"] == pytest.approx(float(second["next", "reward"].sum()))
    assert state.update == {} and state.episodes_done == 2


def test_metric_columns_put_holds_at_end_after_success_and_the_rates_with_the_update():
    columns = list(METRIC_COLUMNS)
    assert columns[columns.index("success") + 1] == "holds_at_end"
    update = columns[columns.index("expected_return") :]
    assert {"success_rate", "violation_rate", "eval_task_return", "eval_final_distance"} <= set(
        update
    )


def _policy_evaluation(evaluate) -> tuple[PolicyEvaluation, RunState]:
    state = RunState(random_episodes=1, episodes=2)
    state.episodes_done = 1  # after the random episode: the update ran
    refit, stats = _refit(state)
    state.update = {"model_fit_s": 0.5, "num_data": 50}
    return PolicyEvaluation(state=state, refit=refit, stats=stats, evaluate=evaluate), state


def test_policy_evaluation_puts_the_scores_in_the_row_of_the_next_episode():
    calls = []

    def evaluate(next_episode: int) -> dict[str, float]:
        calls.append(next_episode)
        return {"success_rate": 0.25, "violation_rate": 0.1, "eval_task_return": 3.0}

    hook, state = _policy_evaluation(evaluate)
    hook(TensorDict())
    assert calls == [0]  # the first learned episode runs the new policy
    assert (state.update["success_rate"], state.update["violation_rate"]) == (0.25, 0.1)
    assert state.update["model_fit_s"] == 0.5 and "policy_opt_s" in state.update
    rows = []
    EpisodeLog(state=state, task=get_task("cartpole"), write=rows.append)(_short_episode())
    assert (rows[0]["episode"], rows[0]["success_rate"], rows[0]["eval_task_return"]) == (
        0,
        0.25,
        3.0,
    )
    assert math.isnan(rows[0]["eval_final_distance"])  # not returned: NaN


def test_policy_evaluation_refuses_a_column_the_row_does_not_have():
    hook, _ = _policy_evaluation(lambda _: {"success_rte": 0.5})
    with pytest.raises(ValueError, match=r"evaluate returned \['success_rte'\], which are not"):
        hook(TensorDict())


def _short_episode() -> TensorDict:
    """Three hand-made real steps of the hanging cart-pole, nothing violated."""
    obs = torch.zeros(3, 4, dtype=torch.float64)
    return TensorDict(
        {
            "observation": obs,
            ("next", "observation"): obs,
            ("next", "reward"): torch.zeros(3, 1),
            ("next", "violated"): torch.zeros(3, 1, dtype=torch.bool),
        },
        batch_size=[3],
    )


@pytest.mark.parametrize("near", [4, 5])
def test_goal_feedback_gain_is_the_models_lqr_once_the_data_reach_the_goal(near):
    """The TEST MOCK linear model (mean delta ``A x + B u``) makes the expected gain exact."""
    task = get_task("cartpole")
    gen = torch.Generator().manual_seed(0)
    A = 0.1 * torch.randn(4, 4, generator=gen, dtype=torch.float64)
    B = torch.tensor([[0.0], [0.01], [0.1], [0.3]], dtype=torch.float64)
    state = RunState(random_episodes=1, episodes=1)
    state.episodes_done, state.update = 1, {}
    policy = RBFPolicy.for_task(task)
    goal = task.goal_state
    # `near` states inside the gate (0.1 rad, 0.5 rad/s off the upright), 20 hanging ones
    obs = torch.cat([goal + torch.tensor([0.3, 0.1, 0.5, 0.5]) * torch.ones(near, 4),
                     0.1 * torch.randn(20, 4, generator=gen)])  # fmt: skip
    hook = GoalFeedbackLQR(
        state=state, model=LinearGP(A, B, []), feedback=policy.feedback,
        replay_buffer=TensorDict(observation=obs, batch_size=[len(obs)]), task=task,
    )  # fmt: skip
    hook()
    assert state.update["goal_states"] == near
    assert policy.feedback.gain.requires_grad == (near >= 5)  # frozen without data there
    if near < 5:
        assert bool((policy.feedback.gain == 0).all())
        return
    Q, R = torch.diag(task.goal_state_cost).double(), torch.diag(task.goal_action_cost).double()
    expected = lqr_gain(torch.eye(4, dtype=torch.float64) + A, B, Q, R, horizon=task.horizon)
    torch.testing.assert_close(policy.feedback.gain, expected.float())
    assert policy.feedback.gain.abs().max() > 1.0
    # a fall-back loads an older policy (an older gain); apply() puts this update's back
    with torch.no_grad():
        policy.feedback.gain.zero_()
    hook.apply()
    torch.testing.assert_close(policy.feedback.gain, expected.float())
    resumed = GoalFeedbackLQR(state=state, model=None, feedback=RBFPolicy.for_task(task).feedback,
                              replay_buffer=None, task=task)  # fmt: skip
    resumed.load_state_dict(hook.state_dict())
    resumed.apply()
    torch.testing.assert_close(resumed.feedback.gain, expected.float())


def test_goal_feedback_gain_is_left_alone_when_no_update_follows():
    task = get_task("cartpole")
    policy = RBFPolicy.for_task(task)
    with torch.no_grad():
        policy.feedback.gain.fill_(3.0)
    state = RunState(random_episodes=1, episodes=1)  # the random episode: no update
    hook = GoalFeedbackLQR(state=state, model=None, feedback=policy.feedback,
                           replay_buffer=None, task=task)  # fmt: skip
    hook()
    assert bool((policy.feedback.gain == 3.0).all())


def test_explosion_guard_drops_norms_far_above_the_recent_median_only_once_it_has_a_history():
    stats = UpdateStats()
    guard = ExplosionGuard(stats, factor=100.0, window=4, min_history=3, patience=2)
    # no judgement before three nonzero norms are in; a zero norm (nothing kept) is no history
    assert all(guard.accept(n) for n in (1e6, 0.0, 0.1))
    assert math.isnan(guard.reference) and list(guard.norms) == [1e6, 0.1]
    assert guard.accept(0.2) and guard.reference == pytest.approx(0.2)
    assert guard.accept(0.3) and guard.reference == pytest.approx(0.2)
    # the window forgets the early 1e6: the median of [0.1, 0.2, 0.3, 0.4] is 0.2
    assert guard.accept(0.4) and list(guard.norms) == [0.1, 0.2, 0.3, 0.4]
    assert not guard.accept(21.0) and stats.exploded_steps == 1
    assert list(guard.norms) == [0.1, 0.2, 0.3, 0.4]  # a dropped norm never joins the history
    assert guard.accept(19.0) and stats.exploded_steps == 1
    copy = ExplosionGuard(UpdateStats(), window=4)
    copy.load_state_dict(guard.state_dict())
    assert list(copy.norms) == list(guard.norms)


def test_explosion_guard_falls_back_once_after_patience_and_ends_the_update():
    stats, calls, events = UpdateStats(), [], []
    guard = ExplosionGuard(
        stats,
        factor=10.0,
        min_history=2,
        patience=2,
        fallback=lambda: calls.append(1) or True,
        on_fallback=lambda largest, reference: events.append((largest, reference)),
    )
    for norm in (1.0, 1.0):
        assert guard.accept(norm)
    assert not guard.accept(50.0)
    guard.before_step(TensorDict())  # one explosion: patience 2 goes on
    assert not guard.accept(1e9)
    with pytest.raises(StopIteration):
        guard.before_step(TensorDict())
    assert calls == [1] and stats.explosion_fallbacks == 1 and events == [(1e9, 1.0)]
    stats.reset()  # the next update starts with a clean count
    assert guard.before_step(TensorDict()) is not None and guard.accept(5.0)


@pytest.mark.parametrize("bad", [{"factor": 1.0}, {"patience": 0}, {"window": 0}])
def test_explosion_guard_refuses_settings_that_judge_nothing(bad):
    with pytest.raises(ValueError, match="ExplosionGuard: factor must be > 1"):
        ExplosionGuard(UpdateStats(), **bad)


def test_stepper_drops_a_gradient_the_guard_refuses():
    param = torch.nn.Parameter(torch.zeros(2))
    seen = []
    stats = UpdateStats()
    stepper = PolicyStepper(stats, accept=lambda norm: seen.append(norm) or norm < 4.0)
    out = stepper.step(_GradTrainer(param, torch.tensor([3.0, 4.0])), TensorDict())
    assert float(out["grad_norm"]) == pytest.approx(5.0) and seen == [pytest.approx(5.0)]
    assert torch.equal(param.detach(), torch.zeros(2))  # refused: no step
    stepper.step(_GradTrainer(param, torch.tensor([0.0, 3.0])), TensorDict())  # accepted
    torch.testing.assert_close(param.detach(), torch.tensor([0.0, -1.0]))  # clipped to norm 1
