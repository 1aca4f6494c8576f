"""prepare_train: a run that records videos needs a real env that renders (trainers/setup.py)."""

from __future__ import annotations

import dataclasses

import gymnasium
import pytest

from torchrl_safetraj.envs.cartpole import CartPoleSwingUpEnv
from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.evaluate import check_renders
from torchrl_safetraj.trainers.setup import prepare_train

_NO_RENDER_ID = "TestCartPoleWithoutRenderer-v0"


class _NoRenderer(CartPoleSwingUpEnv):
    """The cart-pole as an env whose renderer is not installed (a stand-in for pygame)."""

    def render(self):
        raise gymnasium.error.DependencyNotInstalled(
            'pygame is not installed, run `pip install "gymnasium[classic_control]"`'
        )


@pytest.fixture
def unrendered_task(monkeypatch):
    if _NO_RENDER_ID not in gymnasium.registry:
        gymnasium.register(id=_NO_RENDER_ID, entry_point=_NoRenderer)
    task = dataclasses.replace(get_task("cartpole"), env_id=_NO_RENDER_ID)
    monkeypatch.setattr(TrainConfig, "make_task", lambda self: task)
    return task


def test_check_renders_names_the_env_the_error_and_the_ways_out(unrendered_task):
    with pytest.raises(ValueError, match=r"--video: the real env 'TestCartPoleWithoutRende") as err:
        check_renders(unrendered_task)
    assert "DependencyNotInstalled: pygame is not installed" in str(err.value)
    assert "or pass --no-video" in str(err.value)
    check_renders(get_task("cartpole"))  # the package's own env renders


def test_a_run_that_cannot_record_its_video_stops_before_its_folder(unrendered_task, tmp_path):
    options = {"task": "cartpole", "output_dir": str(tmp_path), "wandb": "disabled"}
    with pytest.raises(ValueError, match="cannot render frames"):
        prepare_train({**options, "video": True})
    assert list(tmp_path.iterdir()) == []  # nothing created
    config, run, resumed = prepare_train({**options, "video": False})
    assert not resumed and run.path.is_dir()
    run.unlock()
