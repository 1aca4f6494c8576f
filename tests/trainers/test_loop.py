"""The episodic loop end to end on the real cart-pole with a tiny budget (CSV logger): rows,
checkpoints, crashes, kills, broken episodes, extension and damaged checkpoints."""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings

import imageio.v2 as imageio
import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.checkpoint import Checkpoint
from torchrl.checkpoint._checkpoint import StateDictCheckpointAdapter
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Transform

import torchrl_safetraj.trainers.experiment as experiment
import torchrl_safetraj.trainers.loop as loop
from torchrl_safetraj.modules import RBFPolicy
from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.tasks.cartpole import CartPoleParams, cartpole_step
from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.evaluate import evaluate_policy, evaluation_metrics, make_real_env
from torchrl_safetraj.trainers.experiment import load_policy
from torchrl_safetraj.trainers.loop import Run
from torchrl_safetraj.trainers.metrics import METRIC_COLUMNS
from torchrl_safetraj.trainers.run_dir import RunDir, RunError
from torchrl_safetraj.transforms import GradientDecay

TINY = dict(episodes=2, policy_steps=3, num_paths=4, horizon=15, num_centers=5, gp_max_iter=20)
TINY.update(num_inducing=10)  # the default recipe's sparse GP, at the tiny runs' scale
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
    assert rows[0]["model_fit_s"] != rows[0]["model_fit_s"]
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
    assert exp.model.num_data == rows[-1]["total_env_steps"] - rows[-1]["env_steps"]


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
    assert again.exp.model.num_data == rows[-1]["total_env_steps"] - rows[-1]["env_steps"]
    assert repr(again.train()) == repr(rows)  # repr: NaN == NaN


ACCEPTANCE_SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def default_runs(tmp_path_factory) -> dict[int, list[dict]]:
    """``safetraj train --task cartpole`` (rejection, defaults) on each acceptance seed."""
    tmp_path = tmp_path_factory.mktemp("acceptance")
    runs = {}
    for seed in ACCEPTANCE_SEEDS:
        config = TrainConfig(
            seed=seed, wandb="disabled", progress=False, video=False, output_dir=str(tmp_path)
        ).resolve()
        runs[seed] = Run(config, RunDir.create(config.run_dir, config)).train()
    return runs


def _policy_rows(rows: list[dict]) -> list[dict]:
    policy = [r for r in rows if r["phase"] == "policy"]
    assert len(policy) == 8
    return policy


def _holds(policy: list[dict]) -> bool:
    """A first success within the run and a last policy succeeding from half the starts."""
    return any(r["success"] for r in policy) and policy[-1]["success_rate"] >= 0.5


@pytest.mark.slow
def test_cartpole_defaults_succeed_by_episode_8_and_the_last_policy_holds(default_runs):
    """Issue 14's Done-when on the acceptance seeds: a first success by policy episode 8 and
    a success rate of the last policy of at least 0.5 on all but one seed (the issue asks 4
    of 5), each within 15 minutes of wall time."""
    policies = {seed: _policy_rows(rows) for seed, rows in default_runs.items()}
    holding = [seed for seed, policy in policies.items() if _holds(policy)]
    assert len(holding) >= len(policies) - 1, {s: p[-1] for s, p in policies.items()}
    for seed, policy in policies.items():
        assert policy[-1]["wall_time_s"] <= 900, (seed, policy[-1])


@pytest.mark.slow
def test_cartpole_defaults_last_task_return_is_above_every_non_holding_trajectory(default_runs):
    """Issue 14's Done-when over the seeds: the mean task return of the last policy episode
    is at least 25 (the best trajectory without a hold scored 24.6)."""
    last = [_policy_rows(rows)[-1]["task_return"] for rows in default_runs.values()]
    assert sum(last) / len(last) >= 25, last


#: its initial policy of random weights (std 0.3, the old default) hit the ceiling at step 8
PANDA_TRAP_SEED = 31


@pytest.mark.slow
def test_a_panda_seed_whose_old_initial_policy_hit_the_ceiling_learns_without_a_violation(
    tmp_path,
):
    """Issue 30: with random initial weights seed 31's initial policy drives the arm through
    the ceiling, and a run whose first update kept nothing fell back to it every update. The
    defaults start from zero residuals (the arm holds still): no policy episode violates, and
    the arm reaches from at least 90 % of the evaluation starts by policy episode 3."""
    task = get_task("panda")
    torch.manual_seed(PANDA_TRAP_SEED)
    old = TensorDictModule(
        RBFPolicy.for_task(task, init_weight_std=0.3), in_keys=["observation"], out_keys=["action"]
    )
    (episode,), _ = evaluate_policy(task, old, episodes=1, seed=PANDA_TRAP_SEED)
    assert episode["violation"]
    config = TrainConfig(
        task="panda",
        seed=PANDA_TRAP_SEED,
        episodes=4,
        wandb="disabled",
        progress=False,
        video=False,
        threads=1,
        output_dir=str(tmp_path),
    ).resolve()
    session = Run(config, RunDir.create(config.run_dir, config))
    assert not session.exp.policy.weights.any()  # the initial policy acts zero
    policy = [r for r in session.train() if r["phase"] == "policy"]
    assert not any(r["violation"] for r in policy), policy
    assert policy[-1]["success_rate"] >= 0.9, policy[-1]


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


def test_a_start_at_the_tasks_width_is_no_reward_width_schedule(tmp_path):
    config = tiny_config(tmp_path, reward_width_start=0.25)  # the cart-pole's width
    session = Run(config, RunDir.create(config.run_dir, config), eval_episodes=1)
    assert session.reward_width is None
    assert session.exp.model_env.base_env.reward_width is None


def test_the_fall_back_to_the_last_safe_policy_keeps_the_updates_goal_feedback_gain(tmp_path):
    config = tiny_config(tmp_path)
    session = Run(config, RunDir.create(config.run_dir, config), eval_episodes=1)
    feedback = session.exp.policy.feedback
    assert feedback is not None and session.goal_feedback is not None  # the cart-pole default
    session.safe_policy.record(
        {"phase": "policy", "violation": False, "success": False}
    )  # gain 0 kept
    gain = torch.tensor([[-4.0, 30.0, -4.5, 5.0]])
    session.goal_feedback.gain, session.goal_feedback.learned = gain, True
    with torch.no_grad():
        feedback.gain.copy_(gain)
        session.exp.policy.weights.fill_(1.0)
    assert session._fall_back()
    assert bool((session.exp.policy.weights == 0).all())  # the safe policy's network...
    torch.testing.assert_close(feedback.gain, gain)  # ...with the current model's gain
    assert feedback.gain.requires_grad


def test_each_update_hands_its_best_scored_policy_to_the_next_episode(tmp_path):
    config = tiny_config(tmp_path, episodes=1, policy_steps=4, select_interval=1)
    session = Run(config, RunDir.create(config.run_dir, config), eval_episodes=1)
    selection, scores = session.selection, []

    # registered after the selection's own hooks: the start's score, then each step's
    def start_score():
        if session.exp.state.updating:  # not after the last episode
            scores.append(selection.best_score)

    session.trainer.register_op("pre_optim_steps", start_score)
    session.trainer.register_op("post_optim", lambda: scores.append(selection.score()[0]))
    rows = session.train()
    assert len(scores) == 5 and all(math.isfinite(s) for s in scores)
    assert rows[1]["selected_step"] == max(range(5), key=scores.__getitem__)
    state = session.exp.policy.state_dict()
    assert all(torch.equal(state[k], v) for k, v in selection.best.items())
    assert selection.best_score == max(scores)


class _SteepPaths(torch.nn.Module):
    """TEST MOCK: drawn paths plus a steep ripple, a model whose paths blew up (each imagined
    step stretches a perturbation about 20 times)."""

    def __init__(self, paths):
        super().__init__()
        self.inner = paths

    @property
    def num_paths(self):
        return self.inner.num_paths

    def forward(self, observation, action, path_id):
        ripple = 0.1 * torch.sin(200.0 * observation)
        return self.inner(observation, action, path_id) + ripple


def test_an_update_whose_gradients_explode_falls_back_and_is_counted(tmp_path, capsys):
    config = tiny_config(tmp_path, safety="penalty", explosion_factor=10.0)
    session = Run(config, RunDir.create(config.run_dir, config), eval_episodes=1)
    guard = session.explosion_guard
    guard.min_history, guard.patience = 2, 1  # the first update's 3 steps are the history
    world_model, restored, handed_on = session.exp.world_model, [], []

    def blow_up_the_second_update():
        if session.exp.state.updating and session.exp.state.next_episode == 1:
            world_model.paths = _SteepPaths(world_model.paths)
            restored.append(session.safe_policy.saved)  # what the fall-back must restore

    def policy_after_the_second_update(batch):
        if session.exp.state.next_episode == 1:
            handed_on.append({k: v.clone() for k, v in session.exp.policy.state_dict().items()})

    session.trainer.register_op("pre_optim_steps", blow_up_the_second_update)
    session.trainer.register_op("post_steps_log", policy_after_the_second_update)
    rows = session.train()
    assert [r["explosion_fallbacks"] for r in rows[1:]] == [0, 1]
    assert [r["exploded_steps"] for r in rows[1:]] == [0, 1]
    assert rows[2]["grad_norm_max"] > 10.0 * rows[1]["grad_norm"]  # the norm that was dropped
    assert "the update ends with the last safe policy" in capsys.readouterr().out
    assert all(torch.equal(restored[0][k], v) for k, v in handed_on[0].items())


@pytest.mark.parametrize(("decay", "present"), [(1.0, False), (0.85, True)])
def test_gradient_decay_joins_the_imagined_env_only_below_one(tmp_path, decay, present):
    config = tiny_config(tmp_path, gradient_decay=decay)
    transforms = list(experiment.build(config).model_env.transform)
    assert any(isinstance(t, GradientDecay) and t.decay == decay for t in transforms) is present


# -- a run never loses work ----------------------------------------------------------------
def test_a_crash_in_the_first_update_keeps_the_random_episodes(tmp_path):
    config = tiny_config(tmp_path, episodes=1)
    session = Run(config, RunDir.create(config.run_dir, config), eval_episodes=1)

    def crash():  # an exception in the second policy step of the first update
        if session.update.stats.steps == 2:
            raise RuntimeError("crash")

    session.trainer.register_op("post_optim", crash)
    with pytest.raises(RuntimeError, match="crash"):
        session.train()
    run = RunDir.open(config.run_dir)
    random_row = run.read_metrics()
    assert [r["episode"] for r in random_row] == [-1]
    assert run.checkpoint_metadata()["episodes_done"] == 1  # written before the update
    assert run.checkpoint_metadata()["update_steps"] == 0

    resumed = Run(config, run, resume=True, eval_episodes=1)
    assert len(resumed.exp.replay_buffer) == random_row[0]["env_steps"]
    assert resumed.update.pending and resumed.update.resumed is None
    steps = []
    resumed.trainer.register_op("post_optim", lambda: steps.append(resumed.update.stats.steps))
    rows = resumed.train()
    assert [r["episode"] for r in rows] == [-1, 0]
    assert steps == [1, 2, 3]  # the whole update (GP fit and K steps) ran again
    assert rows[1]["num_data"] == random_row[0]["env_steps"]


KILLABLE_RUN = """
import sys
from torchrl_safetraj.trainers.loop import Run
from torchrl_safetraj.trainers.run_dir import RunDir
run = RunDir(sys.argv[1])
Run(run.read_config(), run, eval_episodes=1).train()
"""


def _update_steps(run: RunDir) -> int:
    """The policy steps of the newest checkpoint, read while another process writes it."""
    try:
        metadata = Checkpoint.manifest(run.checkpoint_path)["metadata"]
    except (OSError, RuntimeError, KeyError):  # not written yet, or being rotated
        return 0
    return metadata["update_steps"]


def test_a_run_killed_inside_the_first_update_resumes_from_its_checkpoint(tmp_path):
    """SIGKILL a run between checkpoints inside its first update (one after every policy
    step here), then resume: the update goes on from the checkpointed step, on the
    checkpointed GP, and ends after K steps in all."""
    K = 30
    config = tiny_config(
        tmp_path, episodes=1, policy_steps=K, safety="penalty", checkpoint_interval=0.0
    )
    run = RunDir.create(config.run_dir, config)
    run.unlock()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen([sys.executable, "-c", KILLABLE_RUN, str(run.path)], env=env)
    deadline = time.monotonic() + 120
    while _update_steps(run) < 3 and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert process.returncode == -signal.SIGKILL  # killed inside the update, not finished
    with warnings.catch_warnings():  # a kill during a rotation leaves checkpoint.prev
        warnings.simplefilter("ignore", RuntimeWarning)
        path = run.latest_checkpoint()
    killed_at = run.checkpoint_metadata(path)
    assert killed_at["episodes_done"] == 1 and 3 <= killed_at["update_steps"] < K
    saved_update = Checkpoint.read_component(path, "trainer_module.run_state")["update"]
    guard_state = Checkpoint.read_component(path, "trainer_module.update_progress")
    assert tuple(guard_state["in_a_row"]) == (0, 0)  # penalty mode: every step keeps all
    assert [r["episode"] for r in run.read_metrics()] == [-1]

    calm = dataclasses.replace(config, checkpoint_interval=600.0)
    resumed = Run(calm, RunDir.open(run.path), resume=True, eval_episodes=1)
    assert resumed.update.pending and resumed.update.resumed is not None
    steps = []
    resumed.trainer.register_op("post_optim", lambda: steps.append(resumed.update.stats.steps))
    rows = resumed.train()
    assert steps == list(range(killed_at["update_steps"] + 1, K + 1))
    assert [r["episode"] for r in rows] == [-1, 0]
    assert rows[1]["model_fit_s"] == saved_update["model_fit_s"]  # no second GP fit
    assert rows[1]["num_data"] == rows[0]["env_steps"]
    assert not [p for p in run.path.iterdir() if "checkpoint-" in p.name]  # nothing left over


class NaNObservations(Transform):
    """A real TorchRL transform that breaks the env's observations while ``active()``."""

    def __init__(self) -> None:
        super().__init__()
        self.active = lambda: False

    def _step(self, tensordict, next_tensordict):
        if self.active():
            obs = next_tensordict.get("observation")
            next_tensordict.set("observation", torch.full_like(obs, float("nan")))
        return next_tensordict


def test_an_episode_with_nan_observations_stops_the_run_naming_it(tmp_path, monkeypatch):
    broken = NaNObservations()

    def broken_env(task, **kwargs):  # TEST MOCK: the real env, with a sensor that fails
        env = make_real_env(task, **kwargs)
        env.append_transform(broken)
        return env

    monkeypatch.setattr(experiment, "make_real_env", broken_env)
    config = tiny_config(tmp_path, random_episodes=2, episodes=1)
    session = Run(config, RunDir.create(config.run_dir, config), eval_episodes=1)
    broken.active = lambda: session.exp.state.episodes_done == 1  # the second episode, -1
    run = session.run
    with pytest.raises(
        RunError,
        match=r"real episode -1 \(random\) has non-finite observation values at step\(s\) "
        r"1, 2, .*: the env returned NaN or inf\. Nothing of this episode was "
        r"stored; .* keeps its checkpoint after 1 episode\(s\)\. Fix the env, then continue "
        r"with safetraj train --resume",
    ):
        session.train()
    rows = run.read_metrics()
    assert [r["episode"] for r in rows] == [-2]
    assert len(session.exp.replay_buffer) == rows[0]["env_steps"]
    assert run.episodes_done() == 1
    assert not [p for p in run.path.iterdir() if p.name.startswith(".checkpoint")]


class EndAtOnce(Transform):
    """A real TorchRL transform that ends every episode after its first step."""

    def _step(self, tensordict, next_tensordict):
        for key in ("terminated", "done"):
            next_tensordict.set(key, torch.ones_like(next_tensordict.get(key)))
        return next_tensordict


def test_a_warm_up_too_short_for_a_fit_stops_the_run_saying_what_to_change(tmp_path, monkeypatch):
    def one_step_env(task, **kwargs):  # TEST MOCK: the real env, each episode one step long
        env = make_real_env(task, **kwargs)
        env.append_transform(EndAtOnce())
        return env

    monkeypatch.setattr(experiment, "make_real_env", one_step_env)
    config = tiny_config(tmp_path, random_episodes=1, episodes=1)
    session = Run(config, RunDir.create(config.run_dir, config), eval_episodes=1)
    with pytest.raises(
        RunError,
        match=r"the 1 random episode\(s\) gave 1 real transition\(s\) .* fewer than the 2 the "
        r"model's first fit needs; start the run again with more --random-episodes",
    ):
        session.train()
    assert session.run.read_metrics() == []


def test_resume_with_more_episodes_extends_a_finished_run(finished, tmp_path):
    config, run, session, _, rows = finished
    copy = RunDir(shutil.copytree(run.path, tmp_path / "copy"))
    longer = dataclasses.replace(config, episodes=3)
    extended = Run(longer, copy, resume=True, eval_episodes=EVAL_EPISODES)
    buffer = extended.exp.replay_buffer
    assert buffer.storage.max_size == 4 * 50  # (J + E) * the task's horizon, E = 3 now
    torch.testing.assert_close(buffer[:], session.exp.replay_buffer[:])
    assert extended.update.pending  # no update ran after the last episode of the short run
    more = extended.train()
    assert [r["episode"] for r in more] == [-1, 0, 1, 2]
    assert repr(more[:3]) == repr(rows)
    assert more[3]["num_data"] == rows[-1]["total_env_steps"]  # the new update saw all data
    assert len(buffer) == more[-1]["total_env_steps"]


def test_a_truncated_checkpoint_resumes_from_the_previous_one(finished, tmp_path):
    config, run, _, _, rows = finished
    copy = RunDir(shutil.copytree(run.path, tmp_path / "copy"))
    files = [p for p in copy.checkpoint_path.rglob("*") if p.suffix not in (".json", "")]
    payload = max(files, key=lambda p: p.stat().st_size)  # the replay buffer's data
    payload.write_bytes(payload.read_bytes()[:100])
    with pytest.warns(RuntimeWarning, match=r"is damaged: .*resuming from the previous one"):
        session = Run(config, copy, resume=True, eval_episodes=EVAL_EPISODES)
    # the previous checkpoint was written after the update that preceded the last episode
    assert session.exp.state.episodes_done == 2 and not session.update.pending
    assert len(copy.read_metrics()) == 2  # the last episode's row went with its checkpoint
    again = session.train()
    assert [r["episode"] for r in again] == [-1, 0, 1]
    assert repr(again[:2]) == repr(rows[:2])


def test_a_full_disk_during_a_checkpoint_stops_the_run_with_the_previous_one_intact(
    tmp_path, monkeypatch
):
    config = tiny_config(tmp_path, episodes=1)
    session = Run(config, RunDir.create(config.run_dir, config), eval_episodes=1)
    run, write, kept = session.run, StateDictCheckpointAdapter.save, {}

    def disk_full_after_the_first_checkpoint(self, *args, **kwargs):
        """TEST MOCK: the disk is full from the second checkpoint on (after the update)."""
        if not run.has_checkpoint():
            return write(self, *args, **kwargs)
        if not kept:  # what the folder held when the disk filled up
            kept.update({p: p.read_bytes() for p in run.path.rglob("*") if p.is_file()})
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(StateDictCheckpointAdapter, "save", disk_full_after_the_first_checkpoint)
    with pytest.raises(
        RunError,
        match=r"cannot write the checkpoint of .* \(No space left on device\); the last "
        r"checkpoint, .*checkpoint, is intact\. Free some space and continue with: safetraj "
        r"train --resume",
    ):
        session.train()
    assert any(run.checkpoint_path in p.parents for p in kept)
    # every file is as it was (the plots are redrawn when the Trainer shuts down)
    assert all(p.read_bytes() == data for p, data in kept.items() if p.name != "plots.png")
    assert not [p for p in run.path.iterdir() if p.name.startswith(".checkpoint")]
    monkeypatch.undo()  # space again: the run goes on from the checkpoint before the update
    resumed = Run(config, RunDir.open(run.path), resume=True, eval_episodes=1)
    assert resumed.exp.state.episodes_done == 1 and resumed.update.pending
    assert [r["episode"] for r in resumed.train()] == [-1, 0]


def test_a_checkpoint_of_another_version_is_refused(finished, tmp_path):
    """A checkpoint that lacks a component of this run (written by another version)."""
    config, run, _, _, _ = finished
    copy = RunDir(shutil.copytree(run.path, tmp_path / "copy"))
    for path in (copy.checkpoint_path, copy.previous_checkpoint_path):
        manifest = json.loads((path / "manifest.json").read_text())
        manifest["components"].pop("trainer_module.update_progress")
        (path / "manifest.json").write_text(json.dumps(manifest))
        files = json.loads((path / "files.json").read_text())
        files["manifest.json"] = [
            (path / "manifest.json").stat().st_size,
            hashlib.sha256((path / "manifest.json").read_bytes()).hexdigest(),
        ]
        (path / "files.json").write_text(json.dumps(files))
    with pytest.raises(RunError, match=r"cannot resume from .*update_progress.*another version"):
        Run(dataclasses.replace(config, episodes=3), copy, resume=True)


def test_the_ensemble_world_model_trains_checkpoints_and_resumes(tmp_path):
    config = tiny_config(tmp_path, world_model="ensemble", episodes=1, safety="penalty")
    run = RunDir.create(config.run_dir, config)
    session = Run(config, run, eval_episodes=EVAL_EPISODES)
    initial = {k: v.clone() for k, v in session.exp.policy.state_dict().items()}
    rows = session.train()
    assert type(session.exp.model).__name__ == "EnsembleDynamics"
    assert rows[1]["model_fit_s"] > 0 and rows[1]["expected_return"] == rows[1]["expected_return"]
    assert not torch.equal(initial["weights"], session.exp.policy.state_dict()["weights"])
    components = Checkpoint.manifest(run.checkpoint_path)["components"]
    assert "trainer_module.ensemble" in components and "trainer_module.gp" not in components
    again = Run(config, RunDir.open(run.path), resume=True)
    for name, value in session.exp.model.state_dict().items():
        torch.testing.assert_close(again.exp.model.state_dict()[name], value)
    assert repr(again.train()) == repr(rows)


def test_threads_set_torchs_thread_count(tmp_path, monkeypatch):
    before = torch.get_num_threads()
    cores = len(os.sched_getaffinity(0))
    try:
        for threads, omp, expected in ((None, None, cores), (None, "1", 1), (2, "1", 2)):
            if omp is None:
                monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
            else:
                monkeypatch.setenv("OMP_NUM_THREADS", omp)
            config = tiny_config(tmp_path / f"{threads}-{omp}", threads=threads)
            Run(config, RunDir.create(config.run_dir, config)).run.unlock()
            assert torch.get_num_threads() == expected == loop.run_threads(threads)
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize(("task", "restart"), [("cartpole", True), ("panda", True)])
def test_the_gp_of_a_run_restarts_its_refits_as_the_task_default_says(task, restart):
    model, _ = experiment.make_world_model(TrainConfig(task=task).resolve(), get_task(task))
    assert model.restart is restart
    # (the Panda's subset-only refits need the restart: off, they refine on all data)
    flipped = TrainConfig(task=task, gp_restart=not restart, gp_refine_iter=10).resolve()
    assert experiment.make_world_model(flipped, get_task(task))[0].restart is not restart


@pytest.mark.parametrize(
    ("task", "recipe_m", "inducing", "refine_iter"),
    [("cartpole", 100, "learned", 10), ("panda", 400, "greedy", 0)],
)
def test_the_gp_of_a_run_is_sparse_as_the_recipe_says_and_exact_at_zero(
    task, recipe_m, inducing, refine_iter
):
    model, _ = experiment.make_world_model(TrainConfig(task=task).resolve(), get_task(task))
    assert (model.num_inducing, model.inducing, model.refine_iter) == (
        recipe_m,
        inducing,
        refine_iter,
    )
    exact = TrainConfig(task=task, num_inducing=0).resolve()
    assert experiment.make_world_model(exact, get_task(task))[0].num_inducing is None
    paper = TrainConfig(task=task, recipe="paper").resolve()
    assert experiment.make_world_model(paper, get_task(task))[0].num_inducing is None


@pytest.mark.parametrize(("eps", "deployed"), [(1e-6, "backup"), (0.999, "learned")])
def test_a_gated_run_runs_what_the_gate_deployed_and_records_it(tmp_path, eps, deployed):
    """A bound can never reach 1e-6 (at N = 1000 it is at least 0.003): every policy episode
    runs the cart-pole's brake; at 0.999 every policy passes unless all 1000 rollouts fail."""
    config = tiny_config(tmp_path, max_violation_prob=eps)
    session = Run(config, RunDir.create(config.run_dir, config), eval_episodes=1)
    rows = session.train()
    policy_rows = [r for r in rows if r["phase"] == "policy"]
    assert [r["deployed"] for r in policy_rows] == [deployed] * len(policy_rows)
    assert all(0.0 < r["violation_bound"] <= 1.0 for r in policy_rows)
    assert math.isnan(rows[0]["violation_bound"])  # the random episode: no certificate
    data = session.exp.replay_buffer[:]
    first = rows[0]["env_steps"]  # the policy episodes' transitions follow the random ones
    obs, act = data["observation"][first:], data["action"][first:]
    brake = session.exp.task.backup_action(obs.double())
    assert torch.allclose(act.double(), brake, atol=1e-5) == (deployed == "backup")
    saved = RunDir.open(config.run_dir).read_metrics()
    assert [r["deployed"] for r in saved if r["phase"] == "policy"] == [deployed] * len(policy_rows)


def test_a_certify_only_run_trains_as_the_ungated_run_and_scores_on_its_eval_episodes(tmp_path):
    """max_violation_prob=1 records every policy's bound and holds none back; the gate's
    certificates draw from a stream of their own, so the run is the ungated one."""
    plain = tiny_config(tmp_path / "plain", eval_episodes=3)
    rows = Run(plain, RunDir.create(plain.run_dir, plain)).train()
    config = tiny_config(tmp_path / "gated", max_violation_prob=1, eval_episodes=3)
    gated = Run(config, RunDir.create(config.run_dir, config)).train()
    policy_rows = [r for r in gated if r["phase"] == "policy"]
    assert [r["deployed"] for r in policy_rows] == ["learned"] * len(policy_rows)
    assert all(0.0 < r["violation_bound"] <= 1.0 for r in policy_rows)
    for key in ("task_return", "expected_return", "violation_rate", "success_rate"):
        assert [r[key] for r in gated] == pytest.approx([r[key] for r in rows], nan_ok=True), key
    assert {r["violation_rate"] for r in policy_rows} <= {0.0, 1 / 3, 2 / 3, 1.0}


def test_a_gate_with_a_shielded_fallback_runs_each_held_back_policy_shielded(tmp_path):
    """No bound meets 1e-6: every policy episode runs the update's policy behind the shield,
    which brakes exactly at the steps it counts."""
    config = tiny_config(tmp_path, max_violation_prob=1e-6, gate_fallback="shielded", safety="none")
    session = Run(config, RunDir.create(config.run_dir, config), eval_episodes=1)
    rows = session.train()
    policy_rows = [r for r in rows if r["phase"] == "policy"]
    assert [r["deployed"] for r in policy_rows] == ["shielded"] * len(policy_rows)
    data = session.exp.replay_buffer[:]
    intervened = data["shield_intervened"][:, 0]
    counts = [int(part.sum()) for part in torch.split(intervened, [r["env_steps"] for r in rows])]
    assert [r["interventions"] for r in rows] == counts and counts[0] == 0
    assert sum(counts) == session.exp.gate.fallback.interventions > 0  # it acted on this seed
    obs, act = data["observation"], data["action"]
    brake = session.exp.task.backup_action(obs.double())
    assert bool(torch.isclose(act.double(), brake, atol=1e-5)[intervened].all())


def test_a_shielded_run_brakes_exactly_where_the_shield_intervened(tmp_path):
    config = tiny_config(tmp_path, shield=True, safety="none")
    session = Run(config, RunDir.create(config.run_dir, config), eval_episodes=1)
    rows = session.train()
    data = session.exp.replay_buffer[:]
    first = rows[0]["env_steps"]
    intervened = data["shield_intervened"][:, 0]
    assert rows[0]["interventions"] == 0 and not intervened[:first].any()  # the warm-up
    steps = [r["env_steps"] for r in rows]
    counts = [int(part.sum()) for part in torch.split(intervened, steps)]
    assert [r["interventions"] for r in rows] == counts
    assert session.exp.shield.interventions == sum(counts) > 0  # it acted on this seed
    obs, act = data["observation"], data["action"]
    brake = session.exp.task.backup_action(obs.double())
    assert bool(torch.isclose(act.double(), brake, atol=1e-5)[intervened].all())
