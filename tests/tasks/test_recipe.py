"""Recipe: a read-only mapping of options; Task.recipe and the module:factory tasks."""

from __future__ import annotations

import copy
import dataclasses
import pickle
import sys

import pytest

from torchrl_safetraj.tasks import BASE, PAPER, Recipe, get_task


def test_derive_keeps_the_base_and_its_notes_for_the_settings_it_keeps():
    base = Recipe("default", {"lr": 0.1, "episodes": 3}, notes={"lr": "why", "episodes": "so"})
    new = base.derive("fast", description="quick", lr=0.2, notes={"lr": "faster"})
    assert dict(new) == {"lr": 0.2, "episodes": 3} and dict(base) == {"lr": 0.1, "episodes": 3}
    assert new.notes == {"lr": "faster", "episodes": "so"} and new.name == "fast"
    assert base.derive("x", description="", lr=0.3).notes == {"episodes": "so"}


def test_a_recipe_is_read_only_and_survives_copies_and_pickles():
    recipe = get_task("cartpole").recipe("paper")
    with pytest.raises(TypeError):
        recipe["lr"] = 1.0  # a Mapping has no __setitem__
    with pytest.raises(dataclasses.FrozenInstanceError):
        recipe.name = "other"
    assert dict(copy.deepcopy(recipe)) == dict(pickle.loads(pickle.dumps(recipe))) == dict(recipe)


def test_the_built_in_paper_recipes_are_base_with_the_paper_options():
    for name in ("cartpole", "panda"):
        paper = get_task(name).recipe("paper")
        assert set(paper) == set(BASE)
        assert all(paper[key] == value for key, value in PAPER.items())
    assert get_task("cartpole").recipe("paper")["episodes"] == 8
    assert get_task("panda").recipe("paper")["episodes"] == 25


def test_recipes_are_keyed_by_their_names(box_task):
    with pytest.raises(ValueError, match=r"recipes must map each recipe's name to the Recipe"):
        dataclasses.replace(box_task, recipes={"default": BASE})
    with pytest.raises(ValueError, match=r"a recipe needs a non-empty name"):
        Recipe("", {})


def test_a_module_factory_task_is_imported_and_checked(tmp_path, monkeypatch):
    (tmp_path / "my_tasks.py").write_text(
        "from torchrl_safetraj.tasks import get_task\n"
        "def make(pole_length=0.5):\n    return get_task('cartpole', pole_length=pole_length)\n"
        "def not_a_task():\n    return 3\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    assert get_task("my_tasks:make", pole_length=0.6).name == "cartpole"
    with pytest.raises(ValueError, match=r"Unknown my_tasks:make task option\(s\) mass"):
        get_task("my_tasks:make", mass=1.0)
    with pytest.raises(ValueError, match=r"the task factory 'my_tasks:not_a_task' returned a int"):
        get_task("my_tasks:not_a_task")
    with pytest.raises(ValueError, match=r"module 'my_tasks' has no task factory 'nothing'"):
        get_task("my_tasks:nothing")
    sys.modules.pop("my_tasks", None)
