"""The order of the loop's hooks: one table, registered as it reads, and what it encodes."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from tests.trainers.test_loop import tiny_config
from torchrl_safetraj.envs.model_env import PathwiseModelEnv
from torchrl_safetraj.models.world_model import PathwiseWorldModel
from torchrl_safetraj.trainers.bookkeeping import (
    EpisodeCheck,
    EpisodeLog,
    PolicyEvaluation,
    RunState,
)
from torchrl_safetraj.trainers.loop import Run
from torchrl_safetraj.trainers.metrics import UpdateStats
from torchrl_safetraj.trainers.refit import GoalFeedbackLQR, ModelRefit
from torchrl_safetraj.trainers.run_dir import RunDir
from torchrl_safetraj.trainers.schedules import RewardWidthSchedule
from torchrl_safetraj.trainers.search_rules import ExplosionGuard, LastSafePolicy, UpdateGuard
from torchrl_safetraj.trainers.selection import BestImaginedPolicy
from torchrl_safetraj.trainers.stages import CHECKPOINTED, RUN_HOOKS, Hook, HookTable


def _by_stage(hooks) -> dict[str, list[str]]:
    order: dict[str, list[str]] = {}
    for hook in hooks:
        order.setdefault(hook.stage, []).append(f"{hook.component}.{hook.method}")
    return order


def test_the_table_holds_the_order_the_search_needs():
    """Each pair below is a dependency: the first must run before the second."""
    assert _by_stage(RUN_HOOKS) == {
        "batch_process": ["episode_check.__call__", "replay_buffer.extend"],
        "pre_steps_log": ["episode_log.__call__", "checkpoints.before_update"],
        "pre_optim_steps": [
            "model_refit.__call__",  # the model every later hook uses
            "goal_feedback_lqr.__call__",  # the gain of the refitted model
            "best_imagined_policy.start",  # the start scored with that gain
        ],
        "process_optim_batch": [
            "model_refit.start_states",  # the loss input the guards pass on
            "explosion_guard.before_step",  # an update it ends takes no step
            "update_guard.before_step",
        ],
        "post_optim": [
            "update_guard.after_step",  # an undone step is undone before anyone sees it
            "best_imagined_policy.after_step",
            "lr_scheduler.None",
            "reward_width.__call__",
            "checkpoints.in_update",  # after the decay: the checkpoint holds the next rate
        ],
        "post_steps": ["best_imagined_policy.finish", "update_weights.None"],
        "post_steps_log": [
            "policy_evaluation.__call__",
            "gate_hook.__call__",  # after the evaluation: the gate decides on the new policy
            "shield_refresh.__call__",
            "update_progress.finish",
            "checkpoints.after_batch",  # last: the checkpoint holds the whole batch
        ],
        "shutdown": ["run._finish"],
    }
    assert all(hook.reason for hook in RUN_HOOKS)
    assert len(set(CHECKPOINTED)) == len(CHECKPOINTED)


class _Recorder:
    """TEST MOCK: stands in for the Trainer; records what is registered, in order."""

    def __init__(self):
        self.ops: list[tuple[str, object]] = []
        self.modules: list[str] = []

    def register_op(self, stage, op):
        self.ops.append((stage, op))

    def register_module(self, name, module):
        self.modules.append(name)


def _components(make_linear_gp, box_task):
    """Every component of the table that has its own ``register`` (the TorchRL hooks aside)."""
    gp = make_linear_gp([torch.zeros(2, 2, dtype=torch.float64)])
    env = PathwiseModelEnv(PathwiseWorldModel(gp), task=box_task, num_paths=2)
    state, stats = RunState(random_episodes=1, episodes=1), UpdateStats()
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(4))
    policy = torch.nn.Linear(2, 1).double()
    refit = ModelRefit(
        state=state,
        model=gp,
        replay_buffer=buffer,
        model_env=env,
        task=box_task,
        fixed_samples=False,
        stats=stats,
    )
    return {
        "episode_check": EpisodeCheck(state=state, replay_buffer=buffer, run_path="run"),
        "episode_log": EpisodeLog(state=state, task=box_task, write=print),
        "model_refit": refit,
        "goal_feedback_lqr": GoalFeedbackLQR(
            state=state, model=gp, feedback=None, replay_buffer=buffer, task=box_task
        ),
        "best_imagined_policy": BestImaginedPolicy(
            None, policy, refit=refit, stats=stats, state=state, interval=1
        ),
        "explosion_guard": ExplosionGuard(stats),
        "update_guard": UpdateGuard(stats, policy.parameters(), skip_patience=1),
        "reward_width": RewardWidthSchedule(env, initial=1.0, steps=2),
        "policy_evaluation": PolicyEvaluation(state=state, refit=refit, stats=stats),
        "last_safe_policy": LastSafePolicy(policy),
        "run_state": state,
    }


def test_each_component_is_registered_as_its_own_register_would(make_linear_gp, box_task):
    """The table registers a component's hooks at the stages its own ``register`` names
    (and checkpoints the same ones), so library users and the run agree."""
    components = _components(make_linear_gp, box_task)
    for name, component in components.items():
        own, table = _Recorder(), _Recorder()
        component.register(own)
        hooks = tuple(hook for hook in RUN_HOOKS if hook.component == name)
        checkpointed = tuple(key for key in CHECKPOINTED if key == name)
        HookTable(hooks, checkpointed).register(table, {name: component})
        assert [stage for stage, _ in table.ops] == [stage for stage, _ in own.ops], name
        for (_, mine), (_, theirs) in zip(table.ops, own.ops, strict=True):
            # a pre_optim_steps hook is wrapped (skipped while resuming)
            assert getattr(mine, "__wrapped__", mine) == theirs, name
        assert table.modules == own.modules, name


def test_a_table_naming_a_component_the_run_lacks_fails_at_once():
    with pytest.raises(KeyError, match="guard"):
        HookTable((Hook("post_optim", "guard"),), checkpointed=()).register(_Recorder(), {})


def test_run_registers_the_table_in_order_and_leaves_out_what_its_config_turns_off(tmp_path):
    config = tiny_config(tmp_path, explosion_factor=0.0, select_interval=0)
    session = Run(config, RunDir.create(config.run_dir, config), eval_episodes=1)
    off = {"explosion_guard", "best_imagined_policy", "gate_hook", "shield_refresh"}
    if session.reward_width is None:
        off.add("reward_width")
    expected = [(h.stage, h.component, h.method) for h in RUN_HOOKS if h.component not in off]
    assert session.hooks.registered_names() == expected
    session.run.unlock()
    session.exp.collector.shutdown()


def test_stage_runs_pass_the_batch_on_and_resuming_skips_the_update_start():
    calls = []

    class Rule:
        def __call__(self):
            calls.append("start")

        def sub_batch(self, batch):
            calls.append(("sub_batch", batch["x"].item()))
            return batch.set("x", batch["x"] + 1)

    table = HookTable(
        (
            Hook("pre_optim_steps", "rule"),
            Hook("process_optim_batch", "rule", "sub_batch"),
            Hook("process_optim_batch", "rule", "sub_batch"),
        ),
        checkpointed=(),
    )
    table.register(_Recorder(), {"rule": Rule()})
    out = table.run("process_optim_batch", TensorDict(x=torch.tensor(0)))
    assert out["x"].item() == 2 and calls == [("sub_batch", 0), ("sub_batch", 1)]
    with table.resuming_update():
        table.run("pre_optim_steps")
    assert "start" not in calls and not table.resuming
    table.run("pre_optim_steps")
    assert calls[-1] == "start"
