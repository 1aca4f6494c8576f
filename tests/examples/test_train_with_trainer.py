"""Runs examples/train_with_trainer.py with its smoke budget: the episodic loop on the Trainer."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "train_with_trainer.py"


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("train_with_trainer", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


@pytest.fixture
def recorded(example, monkeypatch):
    """The script's policy, with a copy of its initial parameters, and the sizes of the
    data every model fit saw (the script's own classes, subclassed to record)."""
    record = {"policies": [], "fits": []}

    class RecordingPolicy(example.RBFPolicy):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.initial = {k: v.detach().clone() for k, v in self.state_dict().items()}
            record["policies"].append(self)

    def recording(base):
        class Recording(base):
            def fit(self, data, *args, **kwargs):
                record["fits"].append(data.numel())
                return super().fit(data, *args, **kwargs)

        return Recording

    monkeypatch.setattr(example, "RBFPolicy", RecordingPolicy)
    monkeypatch.setattr(example, "GPDynamics", recording(example.GPDynamics))
    monkeypatch.setattr(example, "EnsembleDynamics", recording(example.EnsembleDynamics))
    return record


@pytest.mark.parametrize("world_model", ["gp", "ensemble"])
def test_smoke_run_trains_the_policy_on_all_real_data(example, recorded, capsys, world_model):
    cfg = example.parse_args(["--smoke", "--world-model", world_model])
    assert (cfg.random_episodes, cfg.episodes, cfg.policy_steps, cfg.num_paths) == (1, 2, 3, 4)
    rows = example.main(cfg)

    assert [row["episode"] for row in rows] == [-1, 0, 1]
    assert [row["phase"] for row in rows] == ["random", "policy", "policy"]
    steps = [row["env_steps"] for row in rows]
    assert all(1 <= n <= 50 for n in steps)
    # one fit before each policy episode, on every real transition collected before it
    assert recorded["fits"] == [steps[0], steps[0] + steps[1]]
    assert [row["num_data"] for row in rows[1:]] == recorded["fits"]
    out = capsys.readouterr().out
    assert f"{sum(steps)} real transitions in the replay buffer" in out  # the last one too
    for row in rows:
        line = (
            f"episode {row['episode']:3d} ({row['phase']})  task return {row['task_return']:7.3f}"
        )
        assert line in out
        assert row["violation"] in (0.0, 1.0)
        assert math.isfinite(row["task_return"]) and row["task_return"] >= 0
    assert math.isnan(rows[0]["expected_return"])  # no update before the random episode
    for row in rows[1:]:
        assert math.isfinite(row["expected_return"])
        assert 0.0 <= row["frac_rejected"] <= 1.0
        assert math.isfinite(row["grad_norm"]) and row["grad_norm"] > 0
        assert row["model_fit_s"] > 0 and row["policy_opt_s"] > 0

    (policy,) = recorded["policies"]
    weights = policy.state_dict()["weights"]
    assert torch.isfinite(weights).all()
    assert not torch.equal(weights, policy.initial["weights"].to(weights.dtype))


def test_cli_overrides(example):
    cfg = example.parse_args(["--smoke", "--policy-steps", "7", "--lr", "0.1", "--safety", "none"])
    assert (cfg.policy_steps, cfg.lr, cfg.safety) == (7, 0.1, "none")
    assert (cfg.num_paths, cfg.horizon, cfg.gp_max_iter) == (4, 15, 20)  # the smoke budget
    assert example.parse_args([]).num_centers is None  # the task's own default
    assert example.parse_args(["--num-centers", "12"]).num_centers == 12


def test_unknown_world_model_is_refused(example):
    with pytest.raises(ValueError, match="world_model must be 'gp' or 'ensemble', got 'mlp'"):
        example.main(example.parse_args(["--smoke", "--world-model", "mlp"]))
