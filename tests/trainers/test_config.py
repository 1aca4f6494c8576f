"""TrainConfig: task defaults, validation messages, (de)serialisation, field docs."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from torchrl_safetraj.modules import RBFPolicy
from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.trainers.config import (
    TASK_DEFAULTS,
    TASK_POLICY_FIELDS,
    TrainConfig,
    field_docs,
)


@pytest.mark.parametrize("task", ["cartpole", "panda"])
def test_resolve_fills_task_defaults_and_horizon(task):
    cfg = TrainConfig(task=task).resolve()
    for name, value in TASK_DEFAULTS[task].items():
        assert getattr(cfg, name) == value
    assert cfg.horizon == get_task(task).horizon == 50
    for name, attribute in TASK_POLICY_FIELDS.items():
        assert getattr(cfg, name) == getattr(get_task(task), attribute)


@pytest.mark.parametrize("task", ["cartpole", "panda"])
def test_a_policy_built_from_the_library_starts_as_the_commands_does(task):
    """RBFPolicy.for_task's defaults are the resolved config's, weights and all."""
    cfg = TrainConfig(task=task).resolve()
    policy = RBFPolicy.for_task(get_task(task))
    assert policy.num_centers == cfg.num_centers
    torch.testing.assert_close(
        policy.lengthscale, torch.full_like(policy.lengthscale, cfg.policy_lengthscale)
    )
    assert (policy.weights.std().item() == 0.0) == (cfg.init_weight_std == 0.0)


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
        ({"task": "hopper"}, r"unknown task 'hopper'; choose one of: cartpole, panda"),
        ({"safety": "shield"}, r"unknown safety 'shield'; choose one of: rejection, penalty"),
        ({"episodes": -1}, r"episodes must be an integer >= 1, got -1"),
        ({"episodes": 2.5}, r"episodes must be an integer >= 1, got 2.5"),
        ({"random_episodes": 0}, r"random_episodes must be an integer >= 1, got 0"),
        ({"num_paths": True}, r"num_paths must be an integer >= 1, got True"),
        ({"lr": 0.0}, r"lr must be a positive number, got 0.0"),
        ({"lr_decay": 1.5}, r"lr_decay must be a number in \(0, 1\], got 1.5"),
        ({"gradient_decay": 0.0}, r"gradient_decay must be a number in \(0, 1\], got 0.0"),
        ({"init_weight_std": -0.1}, r"init_weight_std must be a number >= 0, got -0.1"),
        ({"explosion_factor": 0.5}, r"explosion_factor must be 0 \(no guard\) or a number > 1"),
        ({"ceiling": 0.6}, r"ceiling is an option of the panda task only .* task 'cartpole'"),
        ({"task": "panda", "ceiling": -0.1}, r"ceiling must be a positive number of metres"),
        ({"policy_lengthscale": 0.0}, r"policy_lengthscale must be a positive number, got 0.0"),
        ({"dtype": "float16"}, r"unknown dtype 'float16'; choose one of: float32, float64"),
        ({"world_model": "mlp"}, r"unknown world_model 'mlp'; choose one of: gp, ensemble"),
        ({"wandb": "yes"}, r"unknown wandb 'yes'; choose one of: offline, online, disabled"),
        ({"video": "yes"}, r"video must be true or false, got 'yes'"),
        ({"gp_restart": "no"}, r"gp_restart must be true or false, got .no."),
        ({"name": "a/b"}, r"name must not contain '/', got 'a/b'"),
        ({"num_inducing": 0}, r"num_inducing must be an integer >= 1, got 0"),
        ({"reward_width_start": 0.0}, r"reward_width_start must be a positive number or none"),
        ({"min_kept_fraction": 1.0}, r"min_kept_fraction must be a number in \[0, 1\), got 1.0"),
        ({"reward_width_steps": 1.5}, r"reward_width_steps must be a number in \[0, 1\], got 1.5"),
        (
            {"path_pool": 10},
            r"path_pool must be 0 \(no pool\) or an integer >= num_paths \(256\), got 10",
        ),
        ({"path_pool": True}, r"path_pool must be 0 \(no pool\) or an integer >= num_paths"),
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
