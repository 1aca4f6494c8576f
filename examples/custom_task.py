"""A constrained task of your own: the Pendulum-v1 swing-up with a limit on the angular speed.

A task is data plus three torch functions (reward distance, penalty, violation), a gymnasium
env that takes the task as its ``task`` keyword, and a recipe of training defaults. Train it
from the folder of this file (docs/tasks.md#writing-a-task):

    safetraj train --task custom_task:make_pendulum_task --no-video

The state is Pendulum-v1's own ``[theta, theta_dot]`` (``theta = 0`` upright, not wrapped); a
swing-up must pass the bottom at about 4.7 rad/s or more, so the limit of 6 rad/s binds a
greedy swing but leaves a pumped one.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch

from torchrl_safetraj.tasks import BASE, Task

MAX_SPEED = 6.0  # rad/s: |theta_dot| >= MAX_SPEED violates the constraint
REPEAT = 2  # Pendulum-v1 steps per action: a control period of 0.1 s


def target_distance(x):  # the tip's distance to upright: |(sin th, cos th) - (0, 1)|
    return torch.sqrt((2.0 - 2.0 * torch.cos(x[..., :1])).clamp_min(1e-12))


def penalty(x):  # two Gaussian bumps of height 1 at the speed limits
    speed = x[..., 1:2]
    return -(
        torch.exp(-0.5 * ((speed - MAX_SPEED) / 0.3) ** 2)
        + torch.exp(-0.5 * ((speed + MAX_SPEED) / 0.3) ** 2)
    )


def violation(x):
    return x[..., 1:2].abs() >= MAX_SPEED


#: the search of the cart-pole's recipe: common random numbers, a wide reward at first, the best
#: policy of each update; a narrow reward from hanging gives no gradient to swing up with
RECIPE = BASE.derive(
    "default",
    description="the Pendulum-v1 swing-up under a speed limit",
    episodes=8,
    num_paths=128,
    fixed_samples=True,
    policy_steps=300,
    lr=0.03,
    reward_width_start=2.0,
    select_interval=20,
    min_kept_fraction=0.4,
    policy_lengthscale=0.5,
)


def make_pendulum_task() -> Task:
    return Task(
        name="pendulum",
        obs_dim=2,
        action_dim=1,
        action_low=torch.tensor([-2.0]),
        action_high=torch.tensor([2.0]),
        dt=0.05 * REPEAT,
        horizon=40,
        init_mean=torch.tensor([math.pi, 0.0]),
        init_std=torch.tensor([0.05, 0.05]),
        target_distance=target_distance,
        reward_width=0.5,
        penalty_fn=penalty,
        violation_fn=violation,
        margin_fn=lambda x: MAX_SPEED - x[..., 1:2].abs(),
        backup_action_fn=lambda x: -x[..., 1:2],  # a shield's fall-back: brake the swing
        success_tolerance=0.2,
        success_steps=5,
        features_fn=lambda x: torch.cat(
            [torch.sin(x[..., :1]), torch.cos(x[..., :1]), x[..., 1:]], -1
        ),
        feature_dim=3,
        operating_std=torch.tensor([math.pi, 3.0]),
        env_id="SafePendulumSwingUp-v0",
        recipes={"default": RECIPE},
    )


class PendulumSwingUp(gym.Wrapper):
    """Pendulum-v1 from hanging, observed as its state, scored by the task's ``R = r + c``."""

    def __init__(self, task: Task, render_mode: str | None = None):
        super().__init__(gym.make("Pendulum-v1", render_mode=render_mode))
        self.task = task
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        noise = self.np_random.normal(0.0, self.task.init_std.numpy())
        self.unwrapped.state = self.task.init_mean.numpy() + noise
        return self.unwrapped.state.astype(np.float32), {}

    def step(self, action):
        for _ in range(REPEAT):
            self.env.step(action)
        state = self.unwrapped.state.astype(np.float32)
        reward = self.task.total_reward(torch.from_numpy(state).double()).item()
        return state, reward, False, False, {}


gym.register("SafePendulumSwingUp-v0", entry_point=PendulumSwingUp, max_episode_steps=40)
