"""TrainConfig: recipe defaults, validation messages, (de)serialisation, field docs."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from torchrl_safetraj.modules import RBFPolicy
from torchrl_safetraj.tasks import BASE, Recipe, get_task
from torchrl_safetraj.trainers.config import RECIPE_FIELDS, TrainConfig, field_docs


@pytest.mark.parametrize("task", ["cartpole", "panda"])
@pytest.mark.parametrize("recipe", ["default", "paper"])
def test_resolve_fills_the_recipe_and_the_horizon(task, recipe):
    cfg = TrainConfig(task=task, recipe=recipe).resolve()
    assert set(get_task(task).recipe(recipe)) == set(RECIPE_FIELDS) == set(BASE)
    for name, value in get_task(task).recipe(recipe).items():
        assert getattr(cfg, name) == value, name
    assert cfg.horizon == get_task(task).horizon == 50


@pytest.mark.parametrize("task", ["cartpole", "panda"])
@pytest.mark.parametrize("recipe", ["default", "paper"])
def test_a_policy_built_from_the_library_starts_as_the_commands_does(task, recipe):
    """RBFPolicy.for_task's recipe is the resolved config's, weights and all."""
    cfg = TrainConfig(task=task, recipe=recipe).resolve()
    policy = RBFPolicy.for_task(get_task(task), recipe=recipe)
    assert policy.num_centers == cfg.num_centers
    torch.testing.assert_close(
        policy.lengthscale, torch.full_like(policy.lengthscale, cfg.policy_lengthscale)
    )
    assert (policy.weights.std().item() == 0.0) == (cfg.init_weight_std == 0.0)
    assert (policy.feedback is not None) == cfg.goal_feedback
    assert policy.fan_in_scale.item() == pytest.approx(
        cfg.num_centers**-0.5 if cfg.fan_in_scaling else 1.0
    )


def test_the_paper_recipe_draws_the_centres_from_p_x0_and_the_default_wider():
    task = get_task("cartpole")
    torch.manual_seed(0)
    paper = RBFPolicy.for_task(task, recipe="paper").centers[..., 0]  # the cart position x
    default = RBFPolicy.for_task(task).centers[..., 0]
    assert paper.std().item() == pytest.approx(0.1, rel=0.35)  # init_std 0.1 over 30 draws
    assert default.std().item() == pytest.approx(0.2, rel=0.25)  # operating_std 0.2 of 100


def test_a_task_without_the_recipe_or_with_an_incomplete_one_is_refused(box_task):
    gym_box = dataclasses.replace(box_task, env_id="SafeCartPole-v0")
    with pytest.raises(
        ValueError, match=r"task 'box' has no recipe 'default' \(its recipes: none\)"
    ):
        _resolve_box(gym_box)
    partial = dataclasses.replace(gym_box, recipes={"default": Recipe("default", {"lr": 0.1})})
    with pytest.raises(ValueError, match=r"recipe 'default' of task .* leaves episodes, "):
        _resolve_box(partial)
    bad = dataclasses.replace(
        gym_box, recipes={"default": BASE.derive("default", description="", learning=1)}
    )
    with pytest.raises(ValueError, match=r"sets learning, which a recipe cannot set"):
        _resolve_box(bad)
    with pytest.raises(ValueError, match=r"task 'cartpole' has no recipe 'fast' \(its recipes: "):
        TrainConfig(recipe="fast").resolve()


def _resolve_box(task):
    from unittest import mock  # TEST MOCK: the box task stands in for a registered one

    with mock.patch("torchrl_safetraj.trainers.config.get_task", return_value=task):
        return TrainConfig(task="box").resolve()


def test_explicit_values_beat_task_defaults():
    cfg = TrainConfig(task="cartpole", num_paths=7, episodes=3, horizon=20).resolve()
    assert (cfg.num_paths, cfg.episodes, cfg.horizon) == (7, 3, 20)


def test_paper_defaults():
    cfg = TrainConfig().resolve()
    assert (cfg.task, cfg.safety, cfg.random_episodes, cfg.max_resample_attempts) == (
        "cartpole",
        "rejection",
        1,
        10,
    )
    assert (cfg.clip_norm, cfg.wandb) == (1.0, "offline")


def test_the_cartpole_search_defaults_and_the_pandas():
    cart = TrainConfig(task="cartpole").resolve()
    assert (cart.num_paths, cart.fixed_samples, cart.policy_steps, cart.lr) == (
        256,
        True,
        400,
        0.03,
    )
    assert (cart.reward_width_start, cart.min_kept_fraction, cart.num_centers) == (1.0, 0.4, 100)
    assert cart.goal_feedback and cart.gp_restart
    panda = TrainConfig(task="panda").resolve()
    assert (panda.fixed_samples, panda.lr, panda.min_kept_fraction) == (False, 0.01, 0.0)
    assert panda.reward_width_start is None and not panda.goal_feedback and panda.gp_restart
    # both start from zero action; only the Panda's updates are guarded against explosions
    assert cart.init_weight_std == panda.init_weight_std == 0.0
    assert (cart.explosion_factor, panda.explosion_factor) == (0.0, 1000.0)
    # explicit values win; the task's width turns the wide start off
    assert TrainConfig(task="cartpole", lr=0.01).resolve().lr == 0.01


def test_the_panda_draws_a_pool_per_update_and_zero_turns_it_off():
    assert TrainConfig(task="panda").resolve().path_pool == 100
    assert TrainConfig(task="cartpole").resolve().path_pool == 0
    assert TrainConfig(task="panda", path_pool=0).resolve().path_pool == 0


def test_names_and_paths():
    cfg = TrainConfig(task="panda", safety="penalty", seed=4, output_dir="out").resolve()
    assert cfg.experiment == "panda-penalty"
    assert cfg.run_name == "panda-penalty-seed4"
    assert cfg.run_dir.endswith("out/panda-penalty-seed4")
    assert TrainConfig(name="abl").resolve().run_name == "abl-seed0"


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            {"task": "hopper"},
            r"Unknown task 'hopper'; valid tasks are: cartpole, panda, panda-low-ceiling, or ",
        ),
        ({"task": "no_such_module:make"}, r"cannot import the module 'no_such_module' of task"),
        ({"center_spread": "wide"}, r"unknown center_spread 'wide'; choose one of: operating"),
        ({"fallback": 1}, r"fallback must be true or false, got 1"),
        ({"gp_min_lengthscale": -1.0}, r"gp_min_lengthscale must be a number >= 0 \(0: no floor"),
        ({"safety": "shield"}, r"unknown safety 'shield'; choose one of: rejection, penalty"),
        ({"episodes": -1}, r"episodes must be an integer >= 1, got -1"),
        ({"episodes": 2.5}, r"episodes must be an integer >= 1, got 2.5"),
        ({"random_episodes": 0}, r"random_episodes must be an integer >= 1, got 0"),
        ({"num_paths": True}, r"num_paths must be an integer >= 1, got True"),
        ({"lr": 0.0}, r"lr must be a positive number, got 0.0"),
        ({"lr_decay": 1.5}, r"lr_decay must be a number in \(0, 1\], got 1.5"),
        ({"undo_fraction": 0}, r"undo_fraction must be a number in \(0, 1\], got 0"),
        ({"gradient_decay": 0.0}, r"gradient_decay must be a number in \(0, 1\], got 0.0"),
        ({"init_weight_std": -0.1}, r"init_weight_std must be a number >= 0, got -0.1"),
        ({"explosion_factor": 0.5}, r"explosion_factor must be 0 \(no guard\) or a number > 1"),
        ({"ceiling": 0.6}, r"ceiling is an option of a task with a ceiling .* task 'cartpole'"),
        ({"task": "panda", "ceiling": -0.1}, r"ceiling must be a positive number of metres"),
        ({"policy_lengthscale": 0.0}, r"policy_lengthscale must be a positive number, got 0.0"),
        ({"dtype": "float16"}, r"unknown dtype 'float16'; choose one of: float32, float64"),
        ({"world_model": "mlp"}, r"unknown world_model 'mlp'; choose one of: gp, ensemble"),
        ({"wandb": "yes"}, r"unknown wandb 'yes'; choose one of: offline, online, disabled"),
        ({"video": "yes"}, r"video must be true or false, got 'yes'"),
        ({"gp_restart": "no"}, r"gp_restart must be true or false, got .no."),
        ({"name": "a/b"}, r"name must not contain '/', got 'a/b'"),
        ({"num_inducing": -1}, r"num_inducing must be an integer >= 0, got -1"),
        ({"gp_inducing": "kmeans"}, r"unknown gp_inducing 'kmeans'; choose one of: learned, g"),
        ({"gp_refine_iter": -1}, r"gp_refine_iter must be an integer >= 0, got -1"),
        (
            {"gp_refine_iter": 0, "gp_restart": False},
            r"gp_refine_iter 0 keeps a refit's warm start as it is and needs gp_restart",
        ),
        ({"reward_width_start": 0.0}, r"reward_width_start must be a positive number or none"),
        ({"min_kept_fraction": 1.0}, r"min_kept_fraction must be a number in \[0, 1\), got 1.0"),
        ({"reward_width_steps": 1.5}, r"reward_width_steps must be a number in \[0, 1\], got 1.5"),
        (
            {"path_pool": 10},
            r"path_pool must be 0 \(no pool\) or an integer >= num_paths \(256\), got 10",
        ),
        ({"path_pool": True}, r"path_pool must be 0 \(no pool\) or an integer >= num_paths"),
        ({"max_violation_prob": 1.5}, r"max_violation_prob must be a probability in \(0, 1\]"),
        ({"max_violation_prob": 0.0}, r"max_violation_prob must be a probability in \(0, 1\]"),
        ({"eval_episodes": 0}, r"eval_episodes must be an integer >= 1, got 0"),
        ({"gate_fallback": "brake"}, r"unknown gate_fallback 'brake'; choose one of: certified"),
        ({"gate_fallback": "shielded"}, r"gate_fallback 'shielded' is what the deployment gate"),
        ({"shield_threshold": 1.5}, r"shield_threshold must be a probability in \[0, 1\]"),
        ({"shield_horizon": 0}, r"shield_horizon must be an integer >= 1, got 0"),
        ({"certify_starts": 10}, r"certify_starts 10 sets the deployment gate's certificate; set"),
        (
            {"certify_starts": 3, "max_violation_prob": 0.05},
            r"certify_starts must split the gate's 1000 rollouts .* one of 1, 2, 4, 5, 8, 10, got 3",
        ),
    ],
)
def test_validation_names_field_and_value(overrides, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**overrides).resolve()


def test_round_trip_and_unknown_keys():
    cfg = TrainConfig(seed=3, lr=0.02).resolve()
    assert TrainConfig.from_dict(cfg.to_dict()).resolve() == cfg
    with pytest.raises(ValueError, match=r"cfg.yaml has unknown option\(s\) lr_rate; valid"):
        TrainConfig.from_dict({"lr_rate": 1.0}, source="cfg.yaml")
    with pytest.raises(ValueError, match="must be a mapping of option: value, got list"):
        TrainConfig.from_dict([1, 2])


def test_every_field_has_one_line_of_doc():
    docs = field_docs()
    assert set(docs) == {f.name for f in dataclasses.fields(TrainConfig)}
    assert all(docs.values())


def test_a_ceiling_reaches_the_task_the_run_trains_on():
    cfg = TrainConfig(task="panda", ceiling=0.6).resolve()
    assert cfg.task_options() == {"ceiling": 0.6}
    task = cfg.make_task()
    assert task.ceiling == 0.6
    ready = task.init_mean.double()  # the end-effector at 0.485 m: 0.115 m below the ceiling
    assert task.margin(ready).item() == pytest.approx(0.6 - 0.4853, abs=1e-4)
    assert TrainConfig(task="panda").resolve().make_task().ceiling == 0.85


def test_every_resolved_value_of_each_recipe_is_the_documented_one():
    """docs/recipes.md's table, cell by cell, against the resolved configs."""
    doc = (Path(__file__).resolve().parents[2] / "docs" / "recipes.md").read_text()
    lines = [line for line in doc.splitlines() if line.startswith("| `")]
    columns = [
        ("cartpole", "default"),
        ("cartpole", "paper"),
        ("panda", "default"),
        ("panda", "paper"),
    ]
    configs = [TrainConfig(task=t, recipe=r).resolve() for t, r in columns]
    rows = {}
    for line in lines:
        name, *cells = (cell.strip() for cell in line.strip("|").split("|"))
        rows[name.strip("`")] = cells
    assert set(rows) == set(RECIPE_FIELDS)

    def shown(value):
        return (
            "none"
            if value is None
            else str(value).lower()
            if isinstance(value, bool)
            else str(value)
        )

    for name, cells in rows.items():  # BASE's value, then the resolved ones
        assert cells == [shown(BASE[name])] + [shown(getattr(cfg, name)) for cfg in configs], name


def test_the_low_ceiling_panda_is_the_panda_at_0_52_m_with_a_slower_warm_up_and_exact_gp():
    low = TrainConfig(task="panda-low-ceiling").resolve()
    exact = dict(num_inducing=0, gp_max_iter=100, gp_refine_iter=10)  # as its grid measured
    spelled = TrainConfig(task="panda", ceiling=0.52, random_action_scale=0.2, **exact).resolve()
    assert dataclasses.replace(low, task="panda") == dataclasses.replace(spelled, ceiling=None)
    assert low.make_task().ceiling == spelled.make_task().ceiling == 0.52
    assert TrainConfig(task="panda-low-ceiling", recipe="paper").resolve().random_action_scale == 1
