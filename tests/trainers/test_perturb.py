"""The perturbed Panda of ``safetraj evaluate --perturb``: its draws, its env, its episodes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.trainers.perturb import NOMINAL, PandaPerturbation, evaluate_perturbed


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"relative": 1.0}, r"PandaPerturbation.relative must be in \[0, 1\), got 1.0"),
        ({"max_damping": -0.1}, r"max_damping must be >= 0, got -0.1"),
        ({"sensor_noise": float("nan")}, r"sensor_noise must be >= 0, got nan"),
        ({"start_spread": 0.5}, r"start_spread must be >= 1, got 0.5"),
    ],
)
def test_bad_settings_are_refused_by_name(values, message):
    with pytest.raises(ValueError, match=message):
        PandaPerturbation(**values)


def test_each_draw_is_within_its_range_and_reproducible():
    perturbation = PandaPerturbation(relative=0.2, max_damping=0.5)
    robots = [perturbation.sample(np.random.default_rng(seed)) for seed in range(50)]
    for name, nominal in NOMINAL.items():
        factors = np.stack([r[name] for r in robots]) / np.asarray(nominal)
        assert factors.min() >= 0.8 and factors.max() <= 1.2
        assert factors.min() < 0.85 and factors.max() > 1.15  # the whole range is used
    damping = np.stack([r["joint_damping"] for r in robots])
    assert damping.min() >= 0.0 and damping.max() <= 0.5 and damping.max() > 0.45
    again = perturbation.sample(np.random.default_rng(3))
    assert all(np.array_equal(again[k], robots[3][k]) for k in again)


def test_the_env_is_built_with_the_drawn_robot_and_the_wider_start():
    perturbation = PandaPerturbation(sensor_noise=0.01, start_spread=2.0)
    robot = perturbation.sample(np.random.default_rng(0))
    task = get_task("panda")
    env = perturbation.make_env(task, robot)
    try:
        panda = env.base_env._env.unwrapped  # the gymnasium PandaReachEnv inside GymEnv
        for name in ("position_gain", "velocity_gain", "max_force"):
            np.testing.assert_allclose(getattr(panda, f"_{name}"), robot[name])
        assert panda.obs_noise_std == 0.01
        np.testing.assert_allclose(panda._init_std, 2.0 * task.init_std.double().numpy())
    finally:
        env.close()


def test_perturbed_episodes_are_scored_and_reproducible():
    task = get_task("panda")

    def still(td):
        return td.set("action", torch.zeros(7))

    perturbation = PandaPerturbation()
    results, robots = evaluate_perturbed(
        task, still, perturbation=perturbation, episodes=2, seed=11
    )
    assert len(results) == len(robots) == 2
    assert robots[0]["position_gain"] != robots[1]["position_gain"]
    assert all(r["env_steps"] == task.horizon and r["violation"] == 0.0 for r in results)
    again, _ = evaluate_perturbed(task, still, perturbation=perturbation, episodes=1, seed=11)
    assert again[0] == results[0]


def test_a_task_without_a_perturbation_model_is_refused_before_any_episode():
    with pytest.raises(ValueError, match=r"task 'cartpole' has no perturbation model"):
        evaluate_perturbed(
            get_task("cartpole"), None, perturbation=PandaPerturbation(), episodes=1, seed=0
        )


def test_the_perturbed_task_widens_the_start_and_keeps_the_ceiling_and_the_rest():
    task = get_task("panda-low-ceiling")
    wide = PandaPerturbation().task(task)
    torch.testing.assert_close(wide.init_std, 2.0 * task.init_std)
    assert wide.ceiling == task.ceiling == 0.52 and wide.recipe() == task.recipe()
    x = task.init_mean.double() + torch.tensor([0.0, -0.3] + [0.0] * 12, dtype=torch.float64)
    assert wide.violation(x) == task.violation(x) and wide.margin(x) == task.margin(x)
    assert wide.penalty(x) == task.penalty(x)
