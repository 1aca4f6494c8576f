"""Runs examples/compose_with_torchrl.py with its smoke budget: 20 steps, the loss goes down."""

from __future__ import annotations

import importlib.util
import math
import sys
import warnings
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "compose_with_torchrl.py"


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("compose_with_torchrl", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


def test_runs_twenty_steps_and_the_loss_goes_down(example, capsys):
    cfg = example.parse_args(["--smoke"])
    assert cfg.steps == 20
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no skipped update
        losses = example.main(cfg)
    assert len(losses) == 20 and all(math.isfinite(x) for x in losses)
    assert losses[-1] < 0.8 * losses[0]
    assert sum(losses[10:]) < sum(losses[:10])  # a trend, not one lucky step
    out = capsys.readouterr().out
    assert "step 19" in out and f"-> {losses[-1]:.4f}" in out


def test_cli_overrides(example):
    cfg = example.parse_args(
        ["--smoke", "--mode", "rejection", "--no-fixed-samples", "--lr", "0.1"]
    )
    assert (cfg.mode, cfg.fixed_samples, cfg.lr, cfg.num_paths) == ("rejection", False, 0.1, 12)
