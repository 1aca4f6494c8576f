"""A robot that is not the one the policy trained on: the stand-in for the paper's real Panda.

The paper runs the simulation-trained policy on the physical robot (Sec. V-B, Fig. 3a). Here
``safetraj evaluate RUN_DIR --perturb`` runs it on a PyBullet Panda whose controller and
joints differ from the training one in every episode, with noisy joint sensors and a wider
spread of start poses (:class:`PandaPerturbation`).

Each episode ``i`` draws its robot from a generator seeded with ``seed + i``, so a report is
reproducible and two policies meet the same robots.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_safetraj.envs.panda import URDF_EFFORT_LIMITS
from torchrl_safetraj.tasks.base import Task
from torchrl_safetraj.tasks.panda import NUM_JOINTS, PandaTask
from torchrl_safetraj.trainers.evaluate import episode_metrics, make_real_env

#: the training robot's controller (``PandaReachEnv``'s defaults).
NOMINAL = {"position_gain": 0.03, "velocity_gain": 1.0, "max_force": URDF_EFFORT_LIMITS}


@dataclass(frozen=True)
class PandaPerturbation:
    """How the evaluation Panda differs from the training one.

    Per episode and joint, the position gain, the velocity gain and the motor force limit
    are the training robot's times a factor drawn from ``U(1 - relative, 1 + relative)``.
    The training robot has no joint damping (PyBullet's default), so a relative change would
    change nothing; the evaluation robot gets a damping drawn from ``U(0, max_damping)``
    instead. Joint positions and velocities are observed with Gaussian noise of
    ``sensor_noise``, and the start pose spreads ``start_spread`` times as wide as in training.

    Args:
        relative: the relative change of gains and force limits, in ``[0, 1)``.
        max_damping: the largest joint damping (N m s / rad), ``>= 0``.
        sensor_noise: the std of the observation noise (rad, rad/s), ``>= 0``.
        start_spread: the factor on the start distribution's std, ``>= 1``.

    Raises:
        ValueError: naming the first invalid value.

    Examples:
        >>> perturbation = PandaPerturbation()
        >>> robot = perturbation.sample(np.random.default_rng(0))
        >>> sorted(robot), robot["position_gain"].shape
        (['joint_damping', 'max_force', 'position_gain', 'velocity_gain'], (7,))
        >>> bool(np.all(np.abs(robot["position_gain"] / 0.03 - 1) <= 0.2))
        True
    """

    relative: float = 0.2
    max_damping: float = 0.5
    sensor_noise: float = 0.01
    start_spread: float = 2.0

    def __post_init__(self) -> None:
        checks = {
            "relative": 0 <= self.relative < 1,
            "max_damping": self.max_damping >= 0,
            "sensor_noise": self.sensor_noise >= 0,
            "start_spread": self.start_spread >= 1,
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if not (np.isfinite(value) and ok):
                bounds = {"relative": "in [0, 1)", "start_spread": ">= 1"}.get(name, ">= 0")
                raise ValueError(f"PandaPerturbation.{name} must be {bounds}, got {value!r}.")

    def sample(self, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """One robot: per-joint ``position_gain``, ``velocity_gain``, ``max_force`` and
        ``joint_damping``, each ``(7,)`` float64 (``PandaReachEnv``'s keyword arguments)."""
        robot = {}
        for name, nominal in NOMINAL.items():
            factor = rng.uniform(1 - self.relative, 1 + self.relative, NUM_JOINTS)
            robot[name] = (
                np.broadcast_to(np.asarray(nominal, dtype=np.float64), factor.shape) * factor
            )
        robot["joint_damping"] = rng.uniform(0.0, self.max_damping, NUM_JOINTS)
        return robot

    def task(self, task: Task) -> Task:
        """``task`` with the wider start distribution (everything else unchanged: its ceiling,
        target, penalty and recipes)."""
        if not isinstance(task, PandaTask):
            raise ValueError(
                f"--perturb models the Panda robot (the paper's sim-to-real run); task "
                f"{task.name!r} has no perturbation model."
            )
        std = (task.init_std.double() * self.start_spread).tolist()
        return dataclasses.replace(task, init_std=torch.tensor(std, dtype=task.init_std.dtype))

    def make_env(self, task: Task, robot: dict[str, np.ndarray]) -> EnvBase:
        """The real env of one perturbed robot, ended at the first violation."""
        env_kwargs = {name: values.tolist() for name, values in robot.items()}
        env_kwargs.update(obs_noise_std=self.sensor_noise, task=self.task(task))
        return make_real_env(task, env_kwargs=env_kwargs)

    def to_dict(self) -> dict[str, Any]:
        """The settings, for the printed header and the saved report."""
        return dataclasses.asdict(self)


def evaluate_perturbed(
    task: Task,
    policy: Callable[[TensorDictBase], TensorDictBase],
    *,
    perturbation: PandaPerturbation,
    episodes: int,
    seed: int,
) -> tuple[list[dict[str, float]], list[dict[str, list[float]]]]:
    """Runs ``policy`` for ``episodes`` episodes, each on its own perturbed robot.

    Episode ``i`` draws its robot with ``numpy.random.default_rng(seed + i)`` and starts from
    the env seeded with ``seed + i``.

    Returns:
        one :func:`~.evaluate.episode_metrics` dict per episode, and each episode's robot
        (:meth:`PandaPerturbation.sample`, as lists).
    """
    perturbation.task(task)  # the error for a task without a perturbation model, up front
    results, robots = [], []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for index in range(episodes):
            robot = perturbation.sample(np.random.default_rng(seed + index))
            env = perturbation.make_env(task, robot)
            try:
                env.set_seed(seed + index)
                traj = env.rollout(task.horizon, policy, break_when_any_done=True)
            finally:
                env.close()
            results.append(episode_metrics(task, traj))
            robots.append({name: values.tolist() for name, values in robot.items()})
    return results, robots


__all__ = ["NOMINAL", "PandaPerturbation", "evaluate_perturbed"]
