"""examples/custom_task.py: a task outside the package trains and evaluates with ``safetraj``."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest
import torch

from torchrl_safetraj.cli import main
from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.trainers.evaluate import make_real_env

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
SPEC = "custom_task:make_pendulum_task"


@pytest.fixture
def on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))  # as `safetraj` run from examples/ sees it


def test_the_real_env_scores_and_ends_by_the_task(on_path):
    task = get_task(SPEC)
    env = make_real_env(task)
    env.set_seed(0)
    rollout = env.rollout(task.horizon)  # uniform random torques
    states = rollout["next", "observation"].double()
    torch.testing.assert_close(
        rollout["next", "reward"].double(), task.total_reward(states), rtol=1e-5, atol=1e-6
    )
    start = rollout["observation"][0].double()
    assert (start - task.init_mean.double()).abs().max() < 0.3  # hanging, with p(x0)'s noise
    # the wrapped Pendulum-v1 integrates as Gymnasium writes it, twice per action
    theta, speed = start
    for _ in range(2):
        torque = rollout["action"][0, 0].double().clamp(-2, 2)
        speed = (speed + (3 * 10.0 / 2 * torch.sin(theta) + 3.0 * torque) * 0.05).clamp(-8, 8)
        theta = theta + speed * 0.05
    torch.testing.assert_close(states[0], torch.stack([theta, speed]), rtol=1e-4, atol=1e-4)


def test_a_state_over_the_speed_limit_violates_and_ends_the_real_episode(on_path):
    task = get_task(SPEC)
    over = torch.tensor([[0.0, 6.0], [0.0, -6.5], [0.0, 5.9]])
    assert task.violation(over).squeeze(-1).tolist() == [True, True, False]
    assert task.margin(over).squeeze(-1).tolist() == pytest.approx([0.0, -0.5, 0.1], abs=1e-6)


def test_safetraj_trains_and_evaluates_the_task(on_path, tmp_path, capsys):
    out = tmp_path / "runs"
    argv = ["--task", SPEC, "--episodes", "2", "--policy-steps", "5", "--seed", "1"]
    assert main(["train", *argv, "--output-dir", str(out), "--no-video", "--no-progress",
                 "--wandb", "disabled"]) == 0  # fmt: skip
    run = out / "custom_task-make_pendulum_task-rejection-seed1"
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [row["phase"] for row in rows] == ["random", "policy", "policy"]
    assert all(math.isfinite(float(row["return"])) for row in rows)
    assert "episodes: 2" in (run / "config.yaml").read_text()  # --episodes beat the recipe
    assert "recipe: default" in (run / "config.yaml").read_text()
    assert main(["evaluate", str(run), "--episodes", "2"]) == 0
    assert "success" in capsys.readouterr().out
