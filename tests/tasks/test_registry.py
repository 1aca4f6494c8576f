"""get_task: names and options are checked before any task is built."""

import pytest

from torchrl_safetraj.tasks import TASKS, get_task


@pytest.mark.parametrize("name", sorted(TASKS))
def test_every_registered_task_builds(name):
    task = get_task(name)
    assert task.name == name and task.horizon == 50


def test_unknown_name_lists_the_valid_ones():
    with pytest.raises(ValueError, match="Unknown task 'nope'; valid tasks are: cartpole, panda"):
        get_task("nope")


@pytest.mark.parametrize(
    "name, match",
    [
        ("panda", r"Unknown panda task option\(s\) wobble; valid ones are: target, ceiling"),
        ("cartpole", "wobble"),
    ],
)
def test_unknown_option_is_a_value_error(name, match):
    with pytest.raises(ValueError, match=match):
        get_task(name, wobble=1.0)
