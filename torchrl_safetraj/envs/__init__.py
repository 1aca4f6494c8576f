"""Environments: the real constrained tasks (gymnasium) and the pathwise model env (TorchRL).

Importing this package registers ``"SafeCartPole-v0"``, ``"SafePandaReach-v0"`` and
``"SafePandaReachLowCeiling-v0"`` (the Panda under the ceiling that binds, 0.52 m) with
gymnasium, so ``gymnasium.make`` and TorchRL's ``GymEnv`` find them.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

_PANDA = "torchrl_safetraj.envs.panda:PandaReachEnv"
#: env id -> (entry point, constructor keywords)
_ENVS = {
    "SafeCartPole-v0": ("torchrl_safetraj.envs.cartpole:CartPoleSwingUpEnv", {}),
    "SafePandaReach-v0": (_PANDA, {}),
    # the ceiling that binds (tasks.panda.BINDING_CEILING; not imported here: it loads the URDF)
    "SafePandaReachLowCeiling-v0": (_PANDA, {"ceiling": 0.52}),
}

for _env_id, (_entry_point, _kwargs) in _ENVS.items():
    if _env_id not in registry:
        register(id=_env_id, entry_point=_entry_point, kwargs=_kwargs)
