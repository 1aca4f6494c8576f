"""The collector's policy: uniform random actions for the first ``J`` episodes, then the
learned one (the random episodes pre-train the model; no policy step runs until they are in).
"""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_safetraj.trainers.bookkeeping import RunState


class WarmupPolicy(TensorDictModuleBase):
    """Uniform random actions for the first ``J`` real episodes, then ``actor``.

    Args:
        actor: the learned policy (a TensorDict module writing the action).
        action_spec: the real env's action spec (sampled uniformly while warming up).
        state: the run's :class:`~.bookkeeping.RunState` (which episode is being collected).
    """

    def __init__(self, actor: TensorDictModuleBase, action_spec, state: RunState) -> None:
        super().__init__()
        self.actor = actor
        self.action_spec = action_spec
        self.state = state
        self.in_keys = actor.in_keys
        self.out_keys = actor.out_keys

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.state.collecting_random:  # a Python int comparison, once per real step
            return tensordict.set(self.out_keys[0], self.action_spec.rand())
        return self.actor(tensordict)


__all__ = ["WarmupPolicy"]
