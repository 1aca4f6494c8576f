"""``SafePandaReach-v0``: the constrained Panda reach (paper Sec. V-B) on PyBullet.

A Franka Panda (pybullet_data's ``franka_panda/panda.urdf``, fixed base) stands on a table
(``table/table.urdf``, top at ``TABLE_HEIGHT``); a visual-only ceiling plate hangs at the task's
ceiling height above the robot base and a visual-only sphere marks the target. Each 0.24 s
control step holds the position targets ``q + Δq`` of PyBullet's joint position controller over
``substeps`` physics steps (default 60 steps of 4 ms, 50 control steps = 12 s).

The reward, penalty and violation come from :func:`~torchrl_safetraj.tasks.panda.make_panda_task`'s
torch functions evaluated on the simulator's true joint state (never on the noisy
observation), so the real and the imagined side cannot disagree; ``info["ee_position"]`` is
PyBullet's own link state of the same ``panda_grasptarget`` link, in the base frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from torchrl_safetraj._extras import PANDA_NEEDS, MissingExtraError, missing_extra

try:  # the [panda] extra; this module is imported only when the Panda is used
    import pybullet
    import pybullet_data
    from pybullet_utils.bullet_client import BulletClient

    from torchrl_safetraj.tasks.panda import (
        EE_LINK,
        NUM_JOINTS,
        URDF_PATH,
        PandaTask,
        make_panda_task,
    )
except MissingExtraError:
    raise
except ModuleNotFoundError as error:
    raise missing_extra("panda", PANDA_NEEDS, error) from error

TABLE_HEIGHT = 0.625  # top of table/table.urdf's collision box, in the world frame (m)
BASE_POSITION = (0.0, 0.0, TABLE_HEIGHT)  # robot base frame: on the table top, world-aligned
FINGER_OPENING = 0.02  # each prismatic finger, m; the fingers do not move the grasp target
URDF_EFFORT_LIMITS = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)  # N m, from panda.urdf
RENDER_SIZE = (240, 320)  # (height, width) of rgb_array frames
MAX_START_DRAWS = 100  # draws of p(x_0) a reset tries for a start below the ceiling


def _per_joint(value: float | Sequence[float], name: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.ndim == 0:
        array = np.full(NUM_JOINTS, float(array))
    if array.shape != (NUM_JOINTS,) or not np.all(np.isfinite(array)) or np.any(array < 0):
        raise ValueError(
            f"{name} must be a non-negative number or {NUM_JOINTS} of them (one per joint), "
            f"got {value!r}."
        )
    return array


class PandaReachEnv(gym.Env):
    """The Panda reach under a ceiling, as a gymnasium environment on PyBullet DIRECT.

    Observation: ``[q (7), q̇ (7)]`` float64 (unbounded Box; the joint limits are in
    :attr:`joint_lower` / :attr:`joint_upper`), plus Gaussian noise of ``obs_noise_std``.
    Action: joint residuals ``Δq`` float32 in ``[-0.15, 0.15]^7`` rad (the task's bounds);
    out-of-range actions are clipped to them, as a saturating controller would.
    Reward: ``r(x') + c(x')`` of the next true state (``r`` only if ``include_penalty=False``).
    An episode starts from a draw of the task's ``p(x_0)`` inside the safe set: a draw that puts
    the end-effector at or above the ceiling is drawn again (``safe_start``; a robot is never
    switched on through its ceiling, and no policy could undo such a start). The episode
    terminates at the first state with the end-effector at or above the ceiling and truncates
    after ``task.horizon`` steps. ``info`` holds ``"violation"`` (bool),
    ``"cost"`` (1.0 on violation, else 0.0), ``"task_reward"`` (``r`` alone) and
    ``"ee_position"`` ((3,) float64, base frame, from PyBullet).

    Args:
        position_gain: PyBullet position-control gain, one or one per joint.
        velocity_gain: PyBullet velocity-control gain, one or one per joint.
        joint_damping: viscous joint damping set with ``changeDynamics``, one or per joint.
        max_force: motor force limits (N m), one or per joint; default the URDF's efforts.
        substeps: physics steps per 0.24 s control step (the physics step is ``dt / substeps``).
        obs_noise_std: standard deviation of additive Gaussian observation noise.
        include_penalty: add the ceiling penalty to the reward.
        task: the task to score with; default :func:`make_panda_task` ``(ceiling=ceiling)``.
        ceiling: the ceiling's height in m above the robot base, for the default task
            (default: the paper's 0.85); give it or ``task``, not both.
        render_mode: ``None`` or ``"rgb_array"`` (TinyRenderer, ``RENDER_SIZE`` frames).
        safe_start: re-draw a start at or above the ceiling, up to ``MAX_START_DRAWS`` times;
            ``False`` keeps every draw of ``p(x_0)``.

    Raises:
        ValueError: on an invalid option.

    Examples:
        >>> env = PandaReachEnv()
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, obs.dtype, bool(info["violation"])
        ((14,), dtype('float64'), False)
        >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        >>> info["ee_position"].shape, terminated, truncated
        ((3,), False, False)
        >>> env.close()
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50 / 12.0}

    def __init__(
        self,
        *,
        position_gain: float | Sequence[float] = 0.03,
        velocity_gain: float | Sequence[float] = 1.0,
        joint_damping: float | Sequence[float] = 0.0,
        max_force: float | Sequence[float] = URDF_EFFORT_LIMITS,
        substeps: int = 60,
        obs_noise_std: float = 0.0,
        include_penalty: bool = True,
        task: PandaTask | None = None,
        ceiling: float | None = None,
        render_mode: str | None = None,
        safe_start: bool = True,
    ) -> None:
        if task is not None and ceiling is not None:
            raise ValueError(
                f"give a task or a ceiling, not both: the task's ceiling is {task.ceiling}, and "
                f"ceiling={ceiling!r} would contradict it; use make_panda_task(ceiling=...)."
            )
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}."
            )
        if not (isinstance(substeps, int) and substeps >= 1):
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}.")
        if not (np.isfinite(obs_noise_std) and obs_noise_std >= 0):
            raise ValueError(f"obs_noise_std must be a non-negative number, got {obs_noise_std!r}.")
        if task is None:
            task = make_panda_task() if ceiling is None else make_panda_task(ceiling=ceiling)
        self.task = task
        self.render_mode = render_mode
        self.include_penalty = include_penalty
        self.safe_start = bool(safe_start)
        self.obs_noise_std = float(obs_noise_std)
        self.substeps = substeps
        self._position_gain = _per_joint(position_gain, "position_gain")
        self._velocity_gain = _per_joint(velocity_gain, "velocity_gain")
        self._max_force = _per_joint(max_force, "max_force")
        damping = _per_joint(joint_damping, "joint_damping")

        self.action_space = spaces.Box(
            low=self.task.action_low.numpy().astype(np.float32),
            high=self.task.action_high.numpy().astype(np.float32),
            dtype=np.float32,
        )
        self.observation_space = spaces.Box(-np.inf, np.inf, (2 * NUM_JOINTS,), np.float64)
        self._init_mean = self.task.init_mean.double().numpy()
        self._init_std = self.task.init_std.double().numpy()

        self._client = BulletClient(connection_mode=pybullet.DIRECT)
        c = self._client
        c.setAdditionalSearchPath(pybullet_data.getDataPath())
        c.setGravity(0.0, 0.0, -9.81)
        c.setTimeStep(self.task.dt / substeps)
        c.loadURDF("table/table.urdf", useFixedBase=True)
        self._robot = c.loadURDF(
            URDF_PATH,
            basePosition=BASE_POSITION,
            useFixedBase=True,
            flags=c.URDF_USE_INERTIA_FROM_FILE,
        )
        # PyBullet numbers each link like the joint above it; info[12] is the link's name
        links = [
            c.getJointInfo(self._robot, j)[12].decode() for j in range(c.getNumJoints(self._robot))
        ]
        self._ee_link = links.index(EE_LINK)
        self._arm = list(range(NUM_JOINTS))
        self._fingers = [j for j, name in enumerate(links) if "finger" in name]
        info = [c.getJointInfo(self._robot, j) for j in self._arm]
        self.joint_lower = np.array([i[8] for i in info])
        self.joint_upper = np.array([i[9] for i in info])
        for j in self._arm:
            c.changeDynamics(self._robot, j, jointDamping=float(damping[j]))
        plate = c.createVisualShape(
            c.GEOM_BOX, halfExtents=[0.6, 0.6, 0.002], rgbaColor=[0.1, 0.3, 0.9, 0.5]
        )
        c.createMultiBody(
            baseMass=0.0,
            baseVisualShapeIndex=plate,
            basePosition=[0.0, 0.0, TABLE_HEIGHT + self.task.ceiling],
        )
        marker = c.createVisualShape(c.GEOM_SPHERE, radius=0.03, rgbaColor=[0.9, 0.1, 0.1, 1.0])
        c.createMultiBody(
            baseMass=0.0,
            baseVisualShapeIndex=marker,
            basePosition=(np.asarray(BASE_POSITION) + self.task.target.double().numpy()).tolist(),
        )
        self._scene = c.saveState()  # restored at every reset: no solver warm-start carries over
        self._steps = 0
        self._needs_reset = True

    # -- state access -----------------------------------------------------------------
    def _state(self) -> np.ndarray:
        joints = self._client.getJointStates(self._robot, self._arm)
        return np.array([s[0] for s in joints] + [s[1] for s in joints], dtype=np.float64)

    def end_effector_position(self) -> np.ndarray:
        """PyBullet's ``panda_grasptarget`` link frame position in the robot base frame, (3,)."""
        link = self._client.getLinkState(self._robot, self._ee_link, computeForwardKinematics=True)
        return np.asarray(link[4], dtype=np.float64) - np.asarray(BASE_POSITION)

    def _observe(self) -> tuple[np.ndarray, float, dict[str, Any]]:
        """The (noisy) observation, the reward and the info of the simulator's current state."""
        state = self._state()
        with torch.no_grad():
            x = torch.from_numpy(state)
            task_reward = float(self.task.reward(x))
            penalty = float(self.task.penalty(x)) if self.include_penalty else 0.0
            violation = bool(self.task.violation(x))
        info = {
            "violation": violation,
            "cost": float(violation),
            "task_reward": task_reward,
            "ee_position": self.end_effector_position(),
        }
        obs = state
        if self.obs_noise_std > 0:
            obs = state + self.obs_noise_std * self.np_random.standard_normal(state.shape)
        return obs, task_reward + penalty, info

    # -- gymnasium API ----------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts an episode at ``options["state"]`` (14 values, set exactly) or else at a draw
        from the task's ``p(x_0)`` with the env's seeded generator (clipped to the joint limits,
        below the ceiling with ``safe_start``).

        Raises:
            ValueError: if the given state has the wrong shape, is not finite, or puts a joint
                outside its limits; with ``safe_start``, if ``MAX_START_DRAWS`` draws all lie
                at or above the ceiling.
        """
        super().reset(seed=seed)
        if options is not None and "state" in options:
            state = np.asarray(options["state"], dtype=np.float64)
            if state.shape != (2 * NUM_JOINTS,) or not np.all(np.isfinite(state)):
                raise ValueError(
                    f'options["state"] must be {2 * NUM_JOINTS} finite numbers [q (7), q_dot (7)], '
                    f"got shape {state.shape}."
                )
            outside = np.flatnonzero(
                (state[:NUM_JOINTS] < self.joint_lower) | (state[:NUM_JOINTS] > self.joint_upper)
            )
            if outside.size:
                j = int(outside[0])
                raise ValueError(
                    f'options["state"] puts joint {j + 1} at {state[j]:.4f} rad, outside its '
                    f"limits [{self.joint_lower[j]:.4f}, {self.joint_upper[j]:.4f}]."
                )
        else:
            state = self._draw_start()
        c = self._client
        c.restoreState(self._scene)
        for j in self._arm:
            c.resetJointState(self._robot, j, state[j], state[NUM_JOINTS + j])
        for j in self._fingers:
            c.resetJointState(self._robot, j, FINGER_OPENING, 0.0)
        c.setJointMotorControlArray(
            self._robot,
            self._fingers,
            c.POSITION_CONTROL,
            targetPositions=[FINGER_OPENING] * len(self._fingers),
        )
        self._steps = 0
        self._needs_reset = False
        obs, _, info = self._observe()
        return obs, info

    def _draw_start(self) -> np.ndarray:
        """A draw of ``p(x_0)`` inside the joint limits, and below the ceiling if ``safe_start``."""
        for _ in range(MAX_START_DRAWS):
            state = self._init_mean + self._init_std * self.np_random.standard_normal(
                2 * NUM_JOINTS
            )
            state[:NUM_JOINTS] = np.clip(state[:NUM_JOINTS], self.joint_lower, self.joint_upper)
            # the state is set exactly, so the task's kinematics give the start's end-effector
            if not self.safe_start or not bool(self.task.violation(torch.from_numpy(state))):
                return state
        raise ValueError(
            f"PandaReachEnv.reset: {MAX_START_DRAWS} draws of the start distribution all put the "
            f"end-effector at or above the ceiling at {self.task.ceiling} m; raise the ceiling, "
            "narrow the start spread (the task's init_std) or give options={'state': ...}."
        )

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Holds the position targets ``q + clip(action)`` for one 0.24 s control step.

        Raises:
            ValueError: if ``action`` does not hold 7 finite numbers.
            RuntimeError: if the episode has not been reset or has ended.
        """
        if self._needs_reset:
            raise RuntimeError(
                "PandaReachEnv.step called before reset() or after the episode ended."
            )
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (NUM_JOINTS,) or not np.all(np.isfinite(action)):
            raise ValueError(
                f"action must be {NUM_JOINTS} finite joint residuals (rad), got shape {action.shape}."
            )
        action = np.clip(action, self.action_space.low, self.action_space.high)
        c = self._client
        q = np.array([s[0] for s in c.getJointStates(self._robot, self._arm)])
        c.setJointMotorControlArray(
            self._robot,
            self._arm,
            c.POSITION_CONTROL,
            targetPositions=(q + action).tolist(),
            forces=self._max_force.tolist(),
            positionGains=self._position_gain.tolist(),
            velocityGains=self._velocity_gain.tolist(),
        )
        for _ in range(self.substeps):
            c.stepSimulation()
        self._steps += 1
        obs, reward, info = self._observe()
        terminated = info["violation"]
        truncated = self._steps >= self.task.horizon
        self._needs_reset = terminated or truncated
        return obs, reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """An ``(H, W, 3)`` uint8 frame if ``render_mode == "rgb_array"``, else ``None``."""
        if self.render_mode != "rgb_array":
            return None
        height, width = RENDER_SIZE
        c = self._client
        view = c.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=[-0.1, 0.0, TABLE_HEIGHT + 0.45],
            distance=2.0,
            yaw=60.0,
            pitch=-20.0,
            roll=0.0,
            upAxisIndex=2,
        )
        projection = c.computeProjectionMatrixFOV(
            fov=50.0, aspect=width / height, nearVal=0.1, farVal=10.0
        )
        _, _, rgba, _, _ = c.getCameraImage(
            width, height, view, projection, renderer=c.ER_TINY_RENDERER
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3].copy()

    def close(self) -> None:
        """Disconnects this env's PyBullet client (idempotent)."""
        if self._client is not None:
            self._client.disconnect()
            self._client = None
        super().close()
