"""Environments: the real constrained tasks (gymnasium) and the pathwise model env (TorchRL).

Importing this package registers ``"SafeCartPole-v0"`` and ``"SafePandaReach-v0"`` with
gymnasium, so ``gymnasium.make`` and TorchRL's ``GymEnv`` find them.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

_ENTRY_POINTS = {
    "SafeCartPole-v0": "torchrl_safetraj.envs.cartpole:CartPoleSwingUpEnv",
    "SafePandaReach-v0": "torchrl_safetraj.envs.panda:PandaReachEnv",
}

for _env_id, _entry_point in _ENTRY_POINTS.items():
    if _env_id not in registry:
        register(id=_env_id, entry_point=_entry_point)
