"""Real-env helpers: episode scoring against hand-made trajectories, video frames, summaries,
the evaluation columns."""

from __future__ import annotations

import math

import imageio.v2 as imageio
import pytest
import torch
from tensordict import TensorDict

from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.trainers.evaluate import (
    EVAL_EPISODES,
    caption_frames,
    episode_metrics,
    evaluate_policy,
    evaluation_metrics,
    frame_captions,
    make_real_env,
    summarise,
    write_video,
)

UPRIGHT = [0.0, math.pi, 0.0, 0.0]
HANGING = [0.0, 0.0, 0.0, 0.0]  # the tip 1.0 m below the upright target


def trajectory(states: list[list[float]], rewards: list[float], violated: list[bool]):
    """A hand-made real trajectory: ``states`` are ``x_0 .. x_T``."""
    s = torch.tensor(states, dtype=torch.float64)
    T = len(rewards)
    return TensorDict(
        {
            "observation": s[:-1],
            ("next", "observation"): s[1:],
            ("next", "reward"): torch.tensor(rewards).unsqueeze(-1),
            ("next", "violated"): torch.tensor(violated).unsqueeze(-1),
        },
        batch_size=[T],
    )


def test_episode_metrics_of_a_held_upright_pole():
    task = get_task("cartpole")
    traj = trajectory([UPRIGHT] * 13, [1.0] * 12, [False] * 12)
    m = episode_metrics(task, traj)
    assert m == {
        "return": 12.0,
        "task_return": pytest.approx(12.0),  # r = 1 at the target
        "violation": 0.0,
        "success": 1.0,  # the last 10 states are at the target
        "holds_at_end": 1.0,
        "final_distance": pytest.approx(0.0, abs=1e-12),
        "min_margin": 0.5,  # the cart never left x = 0
        "env_steps": 12,
        "interventions": 0,  # no shield wrote "shield_intervened"
    }
    shielded = traj.clone().set("shield_intervened", torch.tensor([[True], [False]] * 6))
    assert episode_metrics(task, shielded)["interventions"] == 6


def test_episode_metrics_of_a_pole_held_mid_episode_then_dropped():
    task = get_task("cartpole")
    states = [HANGING] * 5 + [UPRIGHT] * 10 + [HANGING] * 6
    m = episode_metrics(task, trajectory(states, [0.0] * 20, [False] * 20))
    assert (m["success"], m["holds_at_end"]) == (1.0, 0.0)
    assert m["final_distance"] == pytest.approx(1.0)
    shorter = [HANGING] * 6 + [UPRIGHT] * 9 + [HANGING] * 6  # held for 9 states only
    m = episode_metrics(task, trajectory(shorter, [0.0] * 20, [False] * 20))
    assert (m["success"], m["holds_at_end"]) == (0.0, 0.0)


def test_episode_metrics_of_a_violating_episode():
    task = get_task("cartpole")
    states = [UPRIGHT] * 12 + [[0.6, math.pi, 0.0, 0.0]]
    m = episode_metrics(task, trajectory(states, [1.0] * 11 + [-0.5], [False] * 11 + [True]))
    assert (m["return"], m["violation"], m["success"], m["holds_at_end"]) == (10.5, 1.0, 0.0, 0.0)
    assert m["min_margin"] == pytest.approx(-0.1)  # 0.1 m past the bound


def test_the_smallest_margin_of_an_evaluation_is_its_closest_episode():
    task = get_task("cartpole")
    near = [UPRIGHT] * 2 + [[-0.45, math.pi, 0.0, 0.0]]
    results = [
        episode_metrics(task, trajectory(states, [1.0] * 2, [False] * 2))
        for states in ([UPRIGHT] * 3, near)
    ]
    assert [r["min_margin"] for r in results] == [0.5, pytest.approx(0.05)]
    assert summarise(results)["min_margin"] == pytest.approx(0.05)


def test_episode_metrics_of_a_hanging_pole():
    task = get_task("cartpole")
    m = episode_metrics(task, trajectory([[0.0] * 4] * 51, [0.0] * 50, [False] * 50))
    assert m["success"] == 0.0 and m["task_return"] == pytest.approx(50 * math.exp(-8.0))


def test_evaluate_policy_records_the_first_episode(tmp_path):
    task = get_task("cartpole")

    def zero_force(td):
        return td.set("action", torch.zeros(1, dtype=torch.float32))

    results, frames = evaluate_policy(
        task, zero_force, episodes=2, seed=0, video_path=tmp_path / "v.gif"
    )
    assert len(results) == 2 and all(r["env_steps"] <= 50 for r in results)
    assert frames.shape[1:] == (300, 400, 3) and frames.dtype.name == "uint8"
    assert frames.shape[0] == results[0]["env_steps"] + 1
    assert len(imageio.mimread(tmp_path / "v.gif")) == frames.shape[0]
    again, _ = evaluate_policy(task, zero_force, episodes=2, seed=0, video_path=tmp_path / "w.gif")
    assert again == results  # seeded: the same initial states


def test_write_video_as_mp4(tmp_path):
    env = make_real_env(get_task("cartpole"), render=True)
    traj = env.rollout(3)
    frames = write_video(tmp_path / "v.mp4", traj, fps=12.5)
    assert frames.shape == (4, 300, 400, 3) and (tmp_path / "v.mp4").stat().st_size > 0


def test_summarise():
    results = [
        {"return": 1.0, "task_return": 2.0, "final_distance": 0.5, "success": 1.0},
        {"return": 3.0, "task_return": 4.0, "final_distance": 1.5, "success": 0.0},
        {"return": 2.0, "task_return": 3.0, "final_distance": 1.0, "success": 1.0},
    ]
    for result, holds, violation, margin in zip(
        results, (1.0, 0.0, 0.0), (0.0, 1.0, 1.0), (0.2, -0.1, 0.05), strict=True
    ):
        result.update(holds_at_end=holds, violation=violation, min_margin=margin, interventions=2)
    assert summarise(results) == {
        "episodes": 3,
        "mean_return": 2.0,
        "mean_task_return": 3.0,
        "mean_final_distance": 1.0,
        "success_rate": pytest.approx(2 / 3),
        "holds_at_end_rate": pytest.approx(1 / 3),
        "violation_rate": pytest.approx(2 / 3),
        "violations": 2,
        "min_margin": -0.1,
        "interventions": 6,
    }


def push(force: float):
    """A constant-force policy (as a TensorDict callable)."""
    return lambda td: td.set("action", torch.full((1,), force))


def recording(force: float, seen: list):
    """A constant-force policy that appends every observation it acts on to ``seen``."""

    def policy(td):
        seen.append(td["observation"].clone())
        return td.set("action", torch.full((1,), force))

    return policy


def test_evaluation_episode_i_starts_from_seed_plus_i_whatever_the_policy():
    task = get_task("cartpole")
    env = make_real_env(task)  # one env reused, as the training loop does
    expected = []
    for index in range(3):
        env.set_seed(100 + index)
        expected.append(env.reset()["observation"])
    for force in (0.0, 10.0):  # no force keeps the cart in bounds, full force violates
        seen = []
        results, _ = evaluate_policy(task, recording(force, seen), episodes=3, seed=100, env=env)
        first_steps = [sum(r["env_steps"] for r in results[:i]) for i in range(3)]
        starts = [seen[i] for i in first_steps]
        torch.testing.assert_close(torch.stack(starts), torch.stack(expected), rtol=0, atol=0)
    assert len({float(x[0]) for x in expected}) == 3  # each episode its own start


def test_evaluation_metrics_are_the_rates_and_means_of_the_rollouts():
    task = get_task("cartpole")
    env = make_real_env(task)
    m = evaluation_metrics(task, push(10.0), seed=7, env=env, episodes=3)
    results, _ = evaluate_policy(task, push(10.0), episodes=3, seed=7, env=env)
    assert m["violation_rate"] == 1.0 and m["success_rate"] == 0.0  # pushed out of bounds
    assert m["eval_task_return"] == pytest.approx(sum(r["task_return"] for r in results) / 3)
    final = sum(r["final_distance"] for r in results) / 3
    assert m["eval_final_distance"] == pytest.approx(final)
    still = evaluation_metrics(task, push(0.0), seed=7, env=env, episodes=3)
    results, _ = evaluate_policy(task, push(0.0), episodes=3, seed=7, env=env)
    assert still["violation_rate"] == sum(r["violation"] for r in results) / 3 < 1.0
    assert still["eval_final_distance"] > 0.5  # the pole never rose
    assert EVAL_EPISODES == 20


def test_video_frames_are_captioned_with_step_return_and_violation(tmp_path):
    env = make_real_env(get_task("cartpole"), render=True)
    env.set_seed(0)
    traj = env.rollout(3, lambda td: td.set("action", torch.zeros(1)))
    raw = torch.cat([traj["pixels"][:1], traj["next", "pixels"]]).numpy()
    frames = write_video(tmp_path / "v.gif", traj, fps=12.5)
    returns = [0.0, *torch.cumsum(traj["next", "reward"].reshape(-1).double(), 0).tolist()]
    assert frame_captions(traj) == [
        f"step {t}  return {r:.2f}  violation no" for t, r in enumerate(returns)
    ]
    changed = (frames != raw).any(-1)  # (T + 1, H, W)
    assert changed.any(axis=(1, 2)).all()  # every frame has its caption
    assert not changed[:, 20:, :].any() and not changed[:, :, 250:].any()  # a box at top left
    assert (frames[0, :20] != frames[1, :20]).any()  # "step 0" and "step 1" differ
    assert len(imageio.mimread(tmp_path / "v.gif")) == 4


def test_caption_frames_needs_one_caption_per_frame():
    frames = torch.zeros(2, 30, 40, 3, dtype=torch.uint8).numpy()
    with pytest.raises(ValueError, match=r"2 frames but 1 captions"):
        caption_frames(frames, ["step 0"])
