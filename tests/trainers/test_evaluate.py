"""Real-env helpers: episode scoring against hand-made trajectories, video frames, summaries."""

from __future__ import annotations

import math

import imageio.v2 as imageio
import pytest
import torch
from tensordict import TensorDict

from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.trainers.evaluate import (
    episode_metrics,
    evaluate_policy,
    make_real_env,
    summarise,
    write_video,
)

UPRIGHT = [0.0, math.pi, 0.0, 0.0]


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
        "env_steps": 12,
    }


def test_episode_metrics_of_a_violating_episode():
    task = get_task("cartpole")
    states = [UPRIGHT] * 12 + [[0.6, math.pi, 0.0, 0.0]]
    m = episode_metrics(task, trajectory(states, [1.0] * 11 + [-0.5], [False] * 11 + [True]))
    assert (m["return"], m["violation"], m["success"]) == (10.5, 1.0, 0.0)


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
        {"return": 1.0, "success": 1.0, "violation": 0.0},
        {"return": 3.0, "success": 0.0, "violation": 1.0},
    ]
    assert summarise(results) == {
        "episodes": 2,
        "mean_return": 2.0,
        "success_rate": 0.5,
        "violations": 1,
    }
