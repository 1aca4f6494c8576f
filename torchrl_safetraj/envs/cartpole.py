"""``SafeCartPole-v0``: the constrained cart-pole swing-up as a gymnasium environment.

The dynamics (:func:`~torchrl_safetraj.tasks.cartpole.cartpole_step`), the reward, the penalty
and the constraint all come from :mod:`torchrl_safetraj.tasks.cartpole`, the same code the
imagined (model) side uses; this module only adds the episode logic, noise and rendering.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from torchrl_safetraj.tasks.base import Task
from torchrl_safetraj.tasks.cartpole import (
    CART_BOUND,
    DT,
    FORCE_LIMIT,
    CartPoleParams,
    cartpole_step,
    make_cartpole_task,
)

_WIDTH, _HEIGHT = 400, 300
_COLORS = {
    "background": (255, 255, 255),
    "track": (90, 90, 90),
    "bound": (220, 40, 40),
    "cart": (40, 90, 200),
    "pole": (200, 140, 60),
    "target": (30, 170, 60),
}


class CartPoleSwingUpEnv(gym.Env):
    """PILCO's cart-pole swing-up with the cart confined to ``x ∈ (−0.5, 0.5)`` m.

    State and observation ``[x, θ, ẋ, θ̇]`` (float64, ``θ`` unwrapped, ``θ = π`` upright);
    action: the force ``u ∈ [−10, 10]`` N (float32, shape ``(1,)``, clipped to the bounds),
    held over ``dt = 0.08`` s. An episode ends with ``terminated=True`` at the first state
    that violates the bound and with ``truncated=True`` after 50 steps (4 s).

    Reward, penalty and violation are evaluated on the true next state (the observation noise
    only corrupts what the agent sees). ``info`` holds ``"task_reward"`` (``r``, float),
    ``"violation"`` (bool) and ``"cost"`` (1.0 on violation, else 0.0), as numpy scalars so
    that TorchRL's ``default_info_dict_reader`` can read them into a ``GymEnv``'s output.

    Args:
        cart_mass: cart mass ``M`` in kg.
        pole_mass: pole mass ``m`` in kg.
        pole_length: full pole length ``l`` in m (also moves the reward's target).
        friction: viscous cart friction ``b`` in N s/m.
        gravity: ``g`` in m/s². The five physical parameters build a
            :class:`~torchrl_safetraj.tasks.cartpole.CartPoleParams`, e.g. for a perturbed
            "real" system in a transfer test.
        obs_noise_std: standard deviation of i.i.d. Gaussian noise added to each observation.
        include_penalty: the reward is ``r + c`` if ``True``, else the task reward ``r`` only.
        task: the task to score with (its reward, penalty, constraint, start distribution and
            horizon); default :func:`make_cartpole_task` with this ``pole_length``.
        render_mode: ``None`` or ``"rgb_array"`` (400x300 RGB frames).

    Raises:
        ValueError: on an invalid physical parameter, a negative noise level or an unsupported
            render mode. An unknown keyword is Python's ``TypeError`` (TorchRL's ``GymEnv``
            relies on that to drop its ``frameskip`` keyword).

    Examples:
        >>> env = CartPoleSwingUpEnv(friction=0.2)
        >>> obs, info = env.reset(seed=0, options={"state": [0.0, 3.14159, 0.0, 0.0]})
        >>> obs, reward, terminated, truncated, info = env.step(np.zeros(1, dtype=np.float32))
        >>> round(reward, 4), terminated, truncated, bool(info["violation"])
        (1.0, False, False, False)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1.0 / DT, 2)}

    def __init__(
        self,
        *,
        cart_mass: float = CartPoleParams.cart_mass,
        pole_mass: float = CartPoleParams.pole_mass,
        pole_length: float = CartPoleParams.pole_length,
        friction: float = CartPoleParams.friction,
        gravity: float = CartPoleParams.gravity,
        obs_noise_std: float = 0.0,
        include_penalty: bool = True,
        task: Task | None = None,
        render_mode: str | None = None,
    ) -> None:
        self.params = CartPoleParams(
            cart_mass=cart_mass,
            pole_mass=pole_mass,
            pole_length=pole_length,
            friction=friction,
            gravity=gravity,
        )
        if not (np.isfinite(obs_noise_std) and obs_noise_std >= 0):
            raise ValueError(f"obs_noise_std must be a non-negative number, got {obs_noise_std!r}.")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"Unsupported render_mode {render_mode!r}; use None or 'rgb_array'.")
        self.task = make_cartpole_task(pole_length=pole_length) if task is None else task
        self.obs_noise_std = float(obs_noise_std)
        self.include_penalty = bool(include_penalty)
        self.render_mode = render_mode
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float64)
        self.action_space = spaces.Box(-FORCE_LIMIT, FORCE_LIMIT, shape=(1,), dtype=np.float32)
        self._state = np.zeros(4)
        self._steps = 0

    @property
    def state(self) -> np.ndarray:
        """A copy of the true (noise-free) state ``[x, θ, ẋ, θ̇]``."""
        return self._state.copy()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts an episode.

        Args:
            seed: seeds the env's ``np_random`` (initial state and observation noise).
            options: ``{"state": s}`` with ``s`` of shape ``(4,)`` sets the initial state;
                otherwise it is drawn from the task's ``N(0, 0.1² I)``.

        Raises:
            ValueError: on an unknown option, or a state that is not 4 finite numbers.
        """
        super().reset(seed=seed)
        options = options or {}
        unknown = sorted(set(options) - {"state"})
        if unknown:
            raise ValueError(f"Unknown reset option(s) {unknown}; the only option is 'state'.")
        if "state" in options:
            state = np.asarray(options["state"], dtype=np.float64)
            if state.shape != (4,) or not np.all(np.isfinite(state)):
                raise ValueError(
                    "options['state'] must be 4 finite numbers [x, theta, x_dot, theta_dot], "
                    f"got shape {state.shape}: {state!r}."
                )
            self._state = state.copy()
        else:
            mean, std = self.task.init_mean.double().numpy(), self.task.init_std.double().numpy()
            self._state = mean + std * self.np_random.standard_normal(4)
        self._steps = 0
        return self._observe(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Applies the force for ``dt`` seconds.

        Raises:
            ValueError: if ``action`` is not one finite number.
        """
        force = np.asarray(action, dtype=np.float64).reshape(-1)
        if force.shape != (1,) or not np.isfinite(force[0]):
            raise ValueError(f"action must be one finite force in N, got {action!r}.")
        force = np.clip(force, -FORCE_LIMIT, FORCE_LIMIT)
        self._state = cartpole_step(self._state, force, self.params)
        self._steps += 1

        state = torch.from_numpy(self._state)
        task_reward = float(self.task.reward(state)[0])
        reward = float(self.task.total_reward(state)[0]) if self.include_penalty else task_reward
        violation = bool(self.task.violation(state)[0])
        truncated = self._steps >= self.task.horizon
        info = {  # numpy scalars: TorchRL's info-dict readers need a ``dtype``
            "task_reward": np.float64(task_reward),
            "violation": np.bool_(violation),
            "cost": np.float64(violation),
        }
        return self._observe(), reward, violation, truncated, info

    def render(self) -> np.ndarray | None:
        """An RGB frame of shape ``(300, 400, 3)``, uint8, or ``None`` without a render mode."""
        if self.render_mode is None:
            return None
        x, theta = self._state[0], self._state[1]
        length = self.params.pole_length
        scale = min(_WIDTH / (2.0 * (CART_BOUND + length + 0.3)), _HEIGHT / (2.0 * length + 0.5))

        def pixel(px: float, py: float) -> tuple[float, float]:
            return _WIDTH / 2 + scale * px, _HEIGHT / 2 - scale * py

        yy, xx = np.mgrid[0:_HEIGHT, 0:_WIDTH].astype(np.float64)
        frame = np.empty((_HEIGHT, _WIDTH, 3), dtype=np.uint8)
        frame[:] = _COLORS["background"]
        frame[_segment(xx, yy, pixel(-3.0, 0.0), pixel(3.0, 0.0), 1.0)] = _COLORS["track"]
        for bound in (-CART_BOUND, CART_BOUND):
            mask = _segment(xx, yy, pixel(bound, -0.15), pixel(bound, 0.15), 2.0)
            frame[mask] = _COLORS["bound"]
        cx, cy = pixel(x, 0.0)
        frame[(np.abs(xx - cx) <= 0.1 * scale) & (np.abs(yy - cy) <= 0.05 * scale)] = _COLORS[
            "cart"
        ]
        tip = pixel(x + length * np.sin(theta), -length * np.cos(theta))
        frame[_segment(xx, yy, (cx, cy), tip, 0.02 * scale)] = _COLORS["pole"]
        tx, ty = pixel(0.0, length)
        frame[(xx - tx) ** 2 + (yy - ty) ** 2 <= (0.03 * scale) ** 2] = _COLORS["target"]
        return frame

    def _observe(self) -> np.ndarray:
        noise = self.obs_noise_std * self.np_random.standard_normal(4) if self.obs_noise_std else 0
        return self._state + noise


def _segment(
    xx: np.ndarray, yy: np.ndarray, p0: tuple[float, float], p1: tuple[float, float], radius: float
) -> np.ndarray:
    """Pixels within ``radius`` of the segment ``p0``–``p1`` (a boolean mask like ``xx``)."""
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    t = np.clip(((xx - p0[0]) * dx + (yy - p0[1]) * dy) / max(dx * dx + dy * dy, 1e-12), 0, 1)
    return (xx - p0[0] - t * dx) ** 2 + (yy - p0[1] - t * dy) ** 2 <= radius**2


__all__ = ["CartPoleSwingUpEnv"]
