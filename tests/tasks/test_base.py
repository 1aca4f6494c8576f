"""Task: the operating region of the policy's centres (the rest is tested through the tasks)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from torchrl_safetraj.tasks import get_task


def test_operating_std_defaults_to_init_std(box_task):
    assert box_task.operating_std is box_task.init_std


def test_cartpole_operating_region_spans_a_swing_up():
    task = get_task("cartpole")
    torch.testing.assert_close(task.operating_std, torch.tensor([0.2, torch.pi, 1.0, 3.0]))
    assert (task.operating_std > task.init_std).all()


def test_operating_std_of_the_wrong_shape_is_refused(box_task):
    with pytest.raises(ValueError, match=r"Task 'box': operating_std must have shape \(2,\)"):
        dataclasses.replace(box_task, operating_std=torch.ones(3))
