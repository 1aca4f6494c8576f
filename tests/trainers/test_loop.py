"""The episodic loop end to end on the real cart-pole with a tiny budget (CSV logger)."""

from __future__ import annotations

import math

import imageio.v2 as imageio
import pytest
import torch
from torchrl.checkpoint import Checkpoint
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_safetraj.tasks.cartpole import CartPoleParams, cartpole_step
from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.evaluate import evaluation_metrics
from torchrl_safetraj.trainers.hooks import METRIC_COLUMNS
from torchrl_safetraj.trainers.loop import Run, load_policy
from torchrl_safetraj.trainers.run_dir import RunDir

TINY = dict(episodes=2, policy_steps=3, num_paths=4, horizon=15, num_centers=5, gp_max_iter=20)
EVAL_EPISODES = 4  # real rollouts per policy evaluation (20 in a real run)


def tiny_config(tmp_path, **overrides) -> TrainConfig:
    values = {**TINY, "wandb": "disabled", "progress": False, "threads": 1}
    values["output_dir"] = str(tmp_path)
    return TrainConfig(**{**values, **overrides}).resolve()


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One tiny penalty-mode run (every step keeps its paths, so the policy must move)."""
    tmp_path = tmp_path_factory.mktemp("runs")
    config = tiny_config(tmp_path, safety="penalty")
    run = RunDir.create(config.run_dir, config)
    session = Run(config, run, eval_episodes=EVAL_EPISODES)
    initial = {k: v.clone() for k, v in session.exp.policy.state_dict().items()}
    rows = session.train()
    return config, run, session, initial, rows


def test_one_row_per_real_episode(finished):
    config, run, session, _, rows = finished
    assert [r["episode"] for r in rows] == [-1, 0, 1]
    assert [r["phase"] for r in rows] == ["random", "policy", "policy"]
    assert all(set(r) == set(METRIC_COLUMNS) for r in rows)
    # the random episode has no preceding update; each learned one has one of K steps
    assert all(r["expected_return"] == r["expected_return"] for r in rows[1:])  # not NaN
    assert rows[0]["gp_fit_s"] != rows[0]["gp_fit_s"]
    assert [r["num_data"] for r in rows[1:]] == [rows[0]["env_steps"], rows[1]["total_env_steps"]]
    assert rows[-1]["total_env_steps"] == sum(r["env_steps"] for r in rows)
    assert [r["wall_time_s"] for r in rows] == sorted(r["wall_time_s"] for r in rows)
    assert all(r["violation"] in (0.0, 1.0) and r["success"] in (0.0, 1.0) for r in rows)
    assert all(r["holds_at_end"] <= r["success"] for r in rows)


def test_each_policy_row_holds_the_evaluation_of_the_policy_it_ran(finished):
    config, _, session, _, rows = finished
    fractions = {k / EVAL_EPISODES for k in range(EVAL_EPISODES + 1)}
    assert all(math.isnan(rows[0][key]) for key in ("success_rate", "eval_task_return"))
    for row in rows[1:]:
        assert row["success_rate"] in fractions and row["violation_rate"] in fractions
        assert row["eval_task_return"] >= 0.0 and row["eval_final_distance"] >= 0.0
    # the last episode ran the final policy: scoring it again from the same seeds gives its row
    again = evaluation_metrics(
        session.exp.task, session.exp.actor, seed=config.seed + 20_000, episodes=EVAL_EPISODES
    )
    assert again == {key: rows[-1][key] for key in again}


def test_replay_buffer_and_gp_hold_every_real_transition(finished):
    _, _, session, _, rows = finished
    exp = session.exp
    assert len(exp.replay_buffer) == rows[-1]["total_env_steps"]
    data = exp.replay_buffer[:]
    # consecutive steps of one episode chain up: next observation == following observation
    first = rows[0]["env_steps"]
    torch.testing.assert_close(
        data["next", "observation"][: first - 1], data["observation"][1:first]
    )
    # the GP was last fitted before the last episode: on all data but that episode
    assert exp.gp.num_data == rows[-1]["total_env_steps"] - rows[-1]["env_steps"]


def test_every_stored_transition_is_one_step_of_the_real_dynamics(finished):
    """The Trainer re-seeds the env after the collector's first reset; the first stored
    observation must still be the state the env stepped from (it was a stale one)."""
    _, _, session, _, _ = finished
    data = session.exp.replay_buffer[:]
    obs, act = data["observation"].double(), data["action"].double()
    stepped = cartpole_step(obs, act, CartPoleParams())
    torch.testing.assert_close(stepped, data["next", "observation"].double(), atol=1e-6, rtol=0)


def test_policy_is_trained_and_runs_in_the_collector(finished):
    _, _, session, initial, _ = finished
    trained = session.exp.policy.state_dict()
    assert any(not torch.equal(initial[k], trained[k]) for k in initial)
    # the collector's policy is the trained one (weights synced by UpdateWeights)
    collector_policy = session.exp.collector.policy
    assert collector_policy.actor.module is session.exp.policy


def test_run_folder_contents(finished):
    config, run, session, _, rows = finished
    names = {p.name for p in run.path.iterdir()}
    assert {"config.yaml", "run.json", "metrics.csv", "checkpoint", "plots.png"} <= names
    assert {"eval_latest.gif", "logs"} <= names
    frames = imageio.mimread(run.video_path)
    # a real episode: the task's horizon (not the imagined one), or less after a violation
    assert 2 <= len(frames) <= session.exp.task.horizon + 1 and frames[0].shape[:2] == (300, 400)
    assert run.read_config() == config


def test_checkpoint_restores_policy_buffer_and_gp(finished):
    config, run, session, _, rows = finished
    task, actor = load_policy(config, run)
    for name, value in session.exp.actor.state_dict().items():
        torch.testing.assert_close(actor.state_dict()[name], value)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(3 * 50))  # (J + E) * task horizon
    Checkpoint(replay_buffer=buffer).load(run.checkpoint_path, components=["replay_buffer"])
    torch.testing.assert_close(buffer[:], session.exp.replay_buffer[:])


def test_resume_of_a_finished_run_is_a_no_op(finished):
    config, run, _, _, rows = finished
    again = Run(config, RunDir.open(run.path), resume=True)
    assert again.exp.state.episodes_done == 3
    assert len(again.exp.replay_buffer) == rows[-1]["total_env_steps"]
    assert again.exp.gp.num_data == rows[-1]["total_env_steps"] - rows[-1]["env_steps"]
    assert repr(again.train()) == repr(rows)  # repr: NaN == NaN


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cartpole_defaults_swing_up_within_8_episodes_and_15_minutes(tmp_path, seed):
    """Issue 14's Done-when for ``safetraj train --task cartpole`` (rejection, defaults)."""
    config = TrainConfig(
        seed=seed, wandb="disabled", progress=False, video=False, output_dir=str(tmp_path)
    ).resolve()
    rows = Run(config, RunDir.create(config.run_dir, config)).train()
    policy = [r for r in rows if r["phase"] == "policy"]
    assert len(policy) == 8
    assert any(r["success"] for r in policy), f"no success in 8 policy episodes: {policy}"
    assert policy[-1]["success_rate"] >= 0.5, policy[-1]
    assert policy[-1]["task_return"] >= 25, policy[-1]
    assert rows[-1]["wall_time_s"] <= 900


def test_reward_width_schedule_runs_every_update_and_ends_at_the_tasks_width(tmp_path):
    config = tiny_config(tmp_path, episodes=1, reward_width_start=1.0, reward_width_steps=0.5)
    session = Run(config, RunDir.create(config.run_dir, config), eval_episodes=1)
    schedule, env = session.reward_width, session.exp.model_env.base_env
    assert (schedule.initial, schedule.steps) == (1.0, 2)  # half of K = 3, rounded
    widths = []
    session.trainer.register_op("post_optim", lambda: widths.append(env.reward_width))
    session.train()
    # hooks run in order: the schedule's own post_optim step first, then the recorder
    assert widths == [pytest.approx(0.625), None, None]


def test_no_reward_width_schedule_by_default(tmp_path):
    config = tiny_config(tmp_path)
    session = Run(config, RunDir.create(config.run_dir, config), eval_episodes=1)
    assert session.reward_width is None
    assert session.exp.model_env.base_env.reward_width is None
