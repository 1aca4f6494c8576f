"""PandaReachEnv: gymnasium / TorchRL contracts, agreement with the task, ceiling termination."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import torchrl_safetraj.envs  # noqa: F401  (registers SafePandaReach-v0)
from torchrl_safetraj.envs.panda import PandaReachEnv
from torchrl_safetraj.tasks.panda import JOINT_UPPER, READY_POSE, make_panda_task

READY = np.array(READY_POSE + (0.0,) * 7)
# joint 2 and 4 straighten the arm upwards: the end-effector rises through the ceiling
UP_POSE = np.array([0.0, 0.0, 0.0, -0.1, 0.0, 1.6, np.pi / 4])


@pytest.fixture(scope="module")
def env():
    env = PandaReachEnv()
    yield env
    env.close()


def _to_torch(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(x, dtype=torch.float64)


def test_gymnasium_check_env():
    env = gym.make("SafePandaReach-v0", render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    # the only complaint allowed: the observation Box is unbounded, by design (noise)
    messages = {str(w.message) for w in caught}
    assert all("observation space m" in m and "infinity" in m for m in messages), messages
    env.close()


def test_torchrl_check_env_specs():
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    env = GymEnv("SafePandaReach-v0")
    check_env_specs(env, seed=0)
    assert env.observation_spec["observation"].dtype == torch.float64
    assert env.action_spec.shape == (7,)
    env.close()


def test_reset_state_round_trip_and_fk_agrees_with_pybullet(env):
    rng = np.random.default_rng(0)
    task = env.task
    for _ in range(5):
        state = np.concatenate([rng.uniform(env.joint_lower, env.joint_upper), rng.normal(size=7)])
        obs, info = env.reset(options={"state": state})
        np.testing.assert_array_equal(obs, state)
        ee = task.end_effector_position(_to_torch(state)).numpy()
        assert np.abs(info["ee_position"] - ee).max() < 1e-4
        assert info["violation"] == bool(task.violation(_to_torch(state)))


def test_env_and_task_agree_on_reward_and_violation(env):
    task = env.task
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(15):
        obs, reward, terminated, _, info = env.step(rng.uniform(-0.15, 0.15, 7))
        x = _to_torch(obs)
        assert reward == pytest.approx(task.total_reward(x).item(), abs=1e-12)
        assert info["task_reward"] == pytest.approx(task.reward(x).item(), abs=1e-12)
        assert info["violation"] == terminated == bool(task.violation(x))
        assert info["cost"] == float(info["violation"])
        assert np.abs(info["ee_position"] - task.end_effector_position(x).numpy()).max() < 1e-4
        if terminated:
            break
    bare = PandaReachEnv(include_penalty=False)
    bare.reset(options={"state": obs})
    _, reward, _, _, info = bare.step(np.zeros(7, np.float32))
    assert reward == info["task_reward"]
    bare.close()


def test_scripted_upward_motion_terminates_at_the_ceiling(env):
    obs, info = env.reset(options={"state": READY})
    heights = [info["ee_position"][2]]
    for _ in range(50):
        obs, reward, terminated, truncated, info = env.step(np.clip(UP_POSE - obs[:7], -0.15, 0.15))
        heights.append(info["ee_position"][2])
        if terminated or truncated:
            break
    assert terminated and not truncated and len(heights) < 51
    assert info["violation"] and info["cost"] == 1.0
    assert heights[-1] >= 0.85 > max(heights[:-1])  # the first violating state ends it
    assert env.task.violation(_to_torch(obs)).item()
    assert reward < info["task_reward"] - 0.99  # the penalty is ~ -1 at the ceiling
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(np.zeros(7, np.float32))


def test_fifty_steps_truncate(env):
    # how fast a step is lives in benchmarks/, not in a timed test that fails on a busy machine
    env.reset(seed=0)
    for k in range(50):
        action = np.zeros(7, np.float32)
        action[0] = 0.15 * np.sin(k / 3)  # swing the base joint: stays clear of the ceiling
        _, _, terminated, truncated, _ = env.step(action)
        assert not terminated and bool(truncated) == (k == 49)


def test_position_control_tracks_residuals_and_gains_matter():
    action = np.full(7, 0.1, np.float32)
    moved = {}
    for name, kwargs in {
        "default": {},
        "stiff": {"position_gain": 0.1},
        "damped": {"joint_damping": 5.0},
    }.items():
        env = PandaReachEnv(**kwargs)
        env.reset(options={"state": READY})
        obs, *_ = env.step(action)
        moved[name] = (obs[:7] - READY[:7]) / 0.1
        env.reset(options={"state": READY})
        still, *_ = env.step(np.zeros(7, np.float32))
        assert np.abs(still[:7] - READY[:7]).max() < 1e-3  # zero residual holds the pose
        env.close()
    assert np.all((moved["default"] > 0.7) & (moved["default"] < 0.95))  # 0.24 s lag
    assert np.all(moved["stiff"] > 0.98)
    assert np.abs(moved["damped"] - moved["default"]).max() > 1e-4


def test_observation_noise_only_in_the_observation():
    env = PandaReachEnv(obs_noise_std=0.01)
    noise = []
    for seed in range(20):
        obs, info = env.reset(seed=seed, options={"state": READY})
        noise.append(obs - READY)
        assert info["ee_position"] == pytest.approx(
            env.task.end_effector_position(_to_torch(READY)).numpy(), abs=1e-4
        )
    assert 0.008 < np.std(noise) < 0.012
    again, _ = env.reset(seed=0, options={"state": READY})
    np.testing.assert_array_equal(again - READY, noise[0])
    env.close()


def test_rgb_array_frames():
    env = PandaReachEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8 and frame.std() > 10
    env.close()
    env.close()  # idempotent
    quiet = PandaReachEnv()
    quiet.reset(seed=0)
    assert quiet.render() is None
    quiet.close()


def test_bad_inputs_raise_clear_errors(env):
    fresh = PandaReachEnv()
    with pytest.raises(RuntimeError, match="before reset"):
        fresh.step(np.zeros(7, np.float32))
    fresh.close()
    with pytest.raises(ValueError, match=r"14 finite numbers.*got shape \(13,\)"):
        env.reset(options={"state": np.zeros(13)})
    with pytest.raises(ValueError, match="joint 4 at 0.5000 rad, outside its limits"):
        env.reset(options={"state": np.r_[READY[:3], 0.5, READY[4:]]})
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"7 finite joint residuals.*got shape \(6,\)"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="render_mode must be None or one of"):
        PandaReachEnv(render_mode="human")
    with pytest.raises(ValueError, match="position_gain must be a non-negative number or 7"):
        PandaReachEnv(position_gain=[0.1, 0.2])
    with pytest.raises(ValueError, match="substeps must be a positive integer"):
        PandaReachEnv(substeps=0)
    with pytest.raises(ValueError, match="obs_noise_std must be a non-negative"):
        PandaReachEnv(obs_noise_std=-1.0)


@pytest.mark.parametrize("how", ["task", "ceiling"])
def test_custom_task_moves_the_ceiling(how):
    given = {"task": make_panda_task(ceiling=0.5)} if how == "task" else {"ceiling": 0.5}
    low_ceiling = PandaReachEnv(**given)
    assert low_ceiling.task.ceiling == 0.5
    _, info = low_ceiling.reset(options={"state": READY})
    assert not info["violation"]  # the ready pose's end-effector is at z = 0.485
    _, _, terminated, _, info = low_ceiling.step(np.clip(UP_POSE - READY[:7], -0.15, 0.15))
    assert terminated and info["ee_position"][2] >= 0.5
    low_ceiling.close()


def test_a_task_and_a_ceiling_together_are_refused():
    with pytest.raises(ValueError, match="give a task or a ceiling, not both"):
        PandaReachEnv(task=make_panda_task(ceiling=0.5), ceiling=0.6)


def test_the_real_env_scores_with_the_runs_task():
    """make_real_env hands the gymnasium env the task itself: a moved ceiling ends the real
    episodes where the imagined ones count a violation."""
    from torchrl_safetraj.tasks import get_task
    from torchrl_safetraj.trainers.evaluate import make_real_env

    task = get_task("panda", ceiling=0.55)
    env = make_real_env(task)
    assert env.base_env._env.unwrapped.task is task
    env.close()


def test_the_task_action_limits_keep_the_wrist_off_its_stop(env):
    # the wrist (q_7) does not move the grasp target, so a reach policy may push it anywhere:
    # pushed for 20 steps it sits on the URDF's hard stop, unless the action is clamped into
    # task.action_limits, which keep the position target within Franka's documented limit
    task = make_panda_task()
    start = READY.copy()
    start[6] = 2.5
    push = np.zeros(7, np.float32)
    push[6] = 0.15
    final = {}
    for name, clamp in (("raw", False), ("limited", True)):
        obs, _ = env.reset(options={"state": start})
        for _ in range(20):
            action = push
            if clamp:
                low, high = task.action_limits(_to_torch(obs))
                action = np.clip(push, low.numpy(), high.numpy()).astype(np.float32)
            obs, *_ = env.step(action)
        final[name] = obs[6]
    assert final["raw"] == pytest.approx(env.joint_upper[6], abs=1e-3)  # on the stop
    assert final["limited"] == pytest.approx(JOINT_UPPER[6], abs=0.01)  # short of it
    assert final["limited"] < env.joint_upper[6] - 0.05


def test_the_low_ceiling_variant_binds_at_its_documented_height():
    from torchrl_safetraj.tasks.panda import BINDING_CEILING, PENALTY_OFFSET

    env = gym.make("SafePandaReachLowCeiling-v0")
    task = env.unwrapped.task
    assert task.ceiling == BINDING_CEILING == 0.52
    obs, _ = env.reset(seed=0)
    x = torch.as_tensor(obs, dtype=torch.float64)
    z = task.end_effector_position(x)[2].item()
    assert 0.45 < z < BINDING_CEILING  # the start keeps the constraint...
    # ...inside the penalty's rise, centred 0.1 m under the ceiling
    assert task.penalty(x).item() < -0.5 and BINDING_CEILING - PENALTY_OFFSET < z
    env.close()


def test_starts_are_drawn_below_the_ceiling():
    # at 0.50 m a tenth of the start distribution's draws put the end-effector above the
    # ceiling (docs/panda_model.md): the env draws those again, unless told not to
    heights = {}
    for safe_start in (True, False):
        env = PandaReachEnv(ceiling=0.5, safe_start=safe_start)
        violated = 0
        for seed in range(40):
            _, info = env.reset(seed=seed)
            violated += info["violation"]
        heights[safe_start] = violated
        env.close()
    assert heights[False] >= 1  # the draws this test relies on do reach the ceiling
    assert heights[True] == 0


def test_a_start_distribution_above_the_ceiling_is_refused():
    env = PandaReachEnv(ceiling=0.3)  # the ready pose's end-effector is at 0.487 m
    with pytest.raises(ValueError, match="draws of the start distribution all put the end-eff"):
        env.reset(seed=0)
    obs, info = env.reset(options={"state": READY})  # a given state is set as given
    assert info["violation"]
    env.close()
