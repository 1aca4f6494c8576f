"""The update's record: what each step's loss outputs add, and the row columns it fills."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_safetraj.trainers.metrics import METRIC_COLUMNS, UPDATE_COLUMNS, UpdateStats


def loss_out(
    expected: float,
    kept: float,
    rejected: float,
    attempts: float,
    norm: float,
    margin: float | None = None,
):
    """The loss outputs of one policy step, as PolicyStepper records them."""
    out = TensorDict(
        expected_return=torch.tensor(expected),
        num_kept=torch.tensor(kept),
        frac_rejected=torch.tensor(rejected),
        resample_attempts=torch.tensor(attempts),
        grad_norm=torch.tensor(norm),
    )
    if margin is not None:
        out["margin_q05"] = torch.tensor(margin)
    return out


def test_update_stats_summary():
    stats = UpdateStats()
    stats.add(loss_out(1.0, kept=3, rejected=0.25, attempts=0, norm=2.0))
    stats.add(loss_out(0.0, kept=0, rejected=1.0, attempts=10, norm=0.0))
    assert (stats.last_num_kept, stats.last_kept_fraction) == (0.0, 0.0)
    stats.add(loss_out(2.0, kept=4, rejected=0.0, attempts=1, norm=4.0, margin=0.25))
    assert (stats.last_num_kept, stats.last_kept_fraction) == (4.0, 1.0)
    summary = stats.summary()
    assert summary == {
        "expected_return": 2.0,  # the last step that kept a trajectory
        "frac_rejected": pytest.approx(1.25 / 3),
        "imagined_margin_q05": 0.25,  # the last step's rollout
        "resample_attempts": 11.0,
        "skipped_updates": 1,
        "safe_fallbacks": 0,
        "grad_norm": pytest.approx(2.0),
        "grad_norm_max": 4.0,
        "nonfinite_grads": 0,
        "exploded_steps": 0,
        "explosion_fallbacks": 0,
    }
    stats.add(loss_out(2.0, kept=4, rejected=0.0, attempts=0, norm=math.inf))
    assert stats.summary()["nonfinite_grads"] == 1
    assert stats.summary()["grad_norm"] == pytest.approx(2.0)  # over the finite ones
    assert stats.summary()["grad_norm_max"] == 4.0
    stats.reset()
    assert math.isnan(stats.summary()["expected_return"]) and stats.steps == 0
    assert set(summary) <= set(UPDATE_COLUMNS)


def test_last_step_fields_follow_the_latest_rollout():
    stats = UpdateStats()
    stats.add(loss_out(1.0, kept=3, rejected=0.25, attempts=0, norm=2.0))
    assert (stats.last_num_kept, stats.last_kept_fraction) == (3.0, 0.75)
    stats.add(loss_out(0.0, kept=0, rejected=1.0, attempts=10, norm=0.0))
    assert (stats.last_num_kept, stats.last_kept_fraction) == (0.0, 0.0)


def test_update_columns_are_the_tail_of_the_metric_columns():
    assert UPDATE_COLUMNS[0] == "expected_return"
    assert METRIC_COLUMNS[-len(UPDATE_COLUMNS) :] == UPDATE_COLUMNS
