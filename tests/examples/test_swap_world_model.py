"""Runs examples/swap_world_model.py with its smoke budget: both world models train a policy."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import check_env_specs

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "swap_world_model.py"


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("swap_world_model", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


def test_both_world_models_train_a_policy(example, capsys):
    cfg = example.parse_args(["--smoke"])
    assert (cfg.steps, cfg.hidden, cfg.max_epochs) == (10, 32, 30)
    losses = example.main(cfg)
    assert set(losses) == {"ensemble", "user_model"}
    for name, curve in losses.items():
        assert len(curve) == 10 and all(math.isfinite(x) for x in curve), name
        assert curve[-1] < curve[0] - 0.01, name  # one fixed draw: a deterministic objective
    out = capsys.readouterr().out
    assert f"ensemble: loss {losses['ensemble'][0]:.4f} -> {losses['ensemble'][-1]:.4f}" in out
    assert "user model: loss" in out


def test_the_user_model_follows_the_contract_and_its_paths_are_fixed(example):
    from torchrl_safetraj import PathwiseModelEnv
    from torchrl_safetraj.tasks import get_task

    cfg = example.Config.smoke()
    task = get_task("cartpole")
    model = example.LinearPathsModel(example.collect(task, cfg))
    env = PathwiseModelEnv(model, task=task, num_paths=5)
    check_env_specs(env)
    assert env.dtype == torch.float64 and model.weights.shape[0] == 5  # resample(5) was called
    td = env.reset()
    td["action"] = torch.zeros(5, 1, dtype=torch.float64)
    first = model(td.clone())["next", "observation"]
    torch.testing.assert_close(model(td.clone())["next", "observation"], first, rtol=0, atol=0)


def test_cli_overrides(example):
    cfg = example.parse_args(["--smoke", "--num-members", "3", "--lr", "0.1"])
    assert (cfg.num_members, cfg.lr, cfg.num_paths) == (3, 0.1, 12)
