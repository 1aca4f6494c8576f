"""The collector's policy: uniform random actions for the first ``J`` episodes, then the
learned one (the random episodes pre-train the model; no policy step runs until they are in).

The random actions are uniform over the action range (the paper's), or over a fraction of it
around its middle: under a constraint close to the start states a random episode ends at its
first violation within a few steps, and slower random motion gives the first fit more data
(docs/panda_model.md#a-ceiling-that-binds).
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

    Keyword Args:
        scale: in ``(0, 1]``: the random actions are uniform over this fraction of the action
            range, around its middle (``1``: the whole range).

    An ``actor`` with an ``idle(tensordict)`` method (a
    :class:`~torchrl_safetraj.safety.SafetyShield`) writes its other outputs for the random
    steps too, so every episode carries the same keys.
    """

    def __init__(
        self, actor: TensorDictModuleBase, action_spec, state: RunState, *, scale: float = 1.0
    ) -> None:
        super().__init__()
        if not 0.0 < scale <= 1.0:
            raise ValueError(f"WarmupPolicy: scale must lie in (0, 1], got {scale!r}.")
        self.actor = actor
        self.action_spec = action_spec
        self.state = state
        self.scale = scale
        self.middle = (action_spec.space.low + action_spec.space.high) / 2
        self.idle = getattr(actor, "idle", None)
        self.in_keys = actor.in_keys
        self.out_keys = actor.out_keys

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.state.collecting_random:  # a Python int comparison, once per real step
            action = self.action_spec.rand()
            if self.scale != 1.0:  # a constant of the run: the whole range draws as it did
                action = self.middle + self.scale * (action - self.middle)
            tensordict.set(self.out_keys[0], action)
            return tensordict if self.idle is None else self.idle(tensordict)
        return self.actor(tensordict)


__all__ = ["WarmupPolicy"]
