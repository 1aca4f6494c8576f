"""Constraint flags for real and imagined rollouts (paper, Sec. IV-B and IV-D).

=====================  ========================================================
paper                  here
=====================  ========================================================
violation of ``x_t``   ``"violation"``: ``constraint(x_t)``, bool ``(*batch, 1)``
rejected trajectory    ``"violated"``: any violation since reset (sticky)
(safe-RL convention)   ``"cost"``: ``1.0`` on a violation, else ``0.0``
episode termination    ``terminate=True``: ``"terminated"``/``"done"`` at the first
                       violation ("each learning episode is terminated as soon as a
                       constraint is violated")
=====================  ========================================================

On the real environment use ``terminate=True``; on the imagined one keep the default
``terminate=False``: rows are only flagged, and the loss masks the ones that violated
(resetting them mid-rollout would stitch two trajectories into one row).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform


class SafetyRejection(Transform):
    """Writes ``"violation"``, a sticky ``"violated"`` and ``"cost"`` at reset and every step.

    Args:
        constraint: batched ``(*batch, D) -> (*batch, 1)`` bool function of the state, True
            where the constraint is broken, e.g. ``task.violation``.

    Keyword Args:
        terminate: if ``True``, a violation also sets ``"terminated"`` and ``"done"`` so the
            episode ends at the first violation (use it on the real env).
        in_key: the state entry the constraint reads. Default ``"observation"``.
        out_keys: names for ``[violation, violated, cost]``.
            Default ``["violation", "violated", "cost"]``.

    ``"violated"`` is also declared in the state spec: the step reads its previous value.
    ``"cost"`` has the dtype of the observation.

    Examples:
        >>> import torch
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(
        ...     GymEnv("Pendulum-v1"),  # violation: the pendulum's angular speed above 1
        ...     SafetyRejection(lambda obs: obs[..., 2:3].abs() > 1.0, terminate=True),
        ... )
        >>> _ = env.set_seed(0), torch.manual_seed(0)
        >>> traj = env.rollout(200, break_when_any_done=True)  # random torques
        >>> bool(traj["next", "done"][-1]) == bool(traj["next", "violation"][-1])
        True
        >>> bool(traj["next", "violation"][:-1].any())  # the episode ends at the first one
        False
    """

    def __init__(
        self,
        constraint: Callable[[Tensor], Tensor],
        *,
        terminate: bool = False,
        in_key: NestedKey = "observation",
        out_keys: list[NestedKey] | None = None,
    ) -> None:
        if not callable(constraint):
            raise ValueError(
                f"SafetyRejection: constraint must be callable (obs -> bool (*batch, 1)), got "
                f"{type(constraint).__name__}."
            )
        out_keys = ["violation", "violated", "cost"] if out_keys is None else list(out_keys)
        if len(out_keys) != 3:
            raise ValueError(
                f"SafetyRejection: out_keys must name [violation, violated, cost], got {out_keys}."
            )
        super().__init__(in_keys=[in_key], out_keys=out_keys)
        self.constraint = constraint
        self.terminate = terminate

    def _violation(self, obs: Tensor) -> Tensor:
        violation = self.constraint(obs)
        if violation.dtype != torch.bool or violation.shape != (*obs.shape[:-1], 1):
            raise ValueError(
                "SafetyRejection: constraint must return a bool tensor of shape "
                f"{(*obs.shape[:-1], 1)} for a state of shape {tuple(obs.shape)}, got "
                f"{violation.dtype} of shape {tuple(violation.shape)}."
            )
        return violation

    def _write(
        self, out: TensorDictBase, obs: Tensor, violation: Tensor, violated: Tensor
    ) -> TensorDictBase:
        violation_key, violated_key, cost_key = self.out_keys
        out.set(violation_key, violation)
        out.set(violated_key, violated)
        out.set(cost_key, violation.to(obs.dtype))
        return out

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        obs = tensordict_reset.get(self.in_keys[0])
        violation = self._violation(obs)
        return self._write(tensordict_reset, obs, violation, violation.clone())

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        obs = next_tensordict.get(self.in_keys[0])
        violation = self._violation(obs)
        previous = tensordict.get(self.out_keys[1], None)
        violated = violation if previous is None else previous | violation
        if self.terminate:
            for key in ("terminated", "done"):
                next_tensordict.set(key, next_tensordict.get(key) | violation)
        return self._write(next_tensordict, obs, violation, violated)

    def _flag_specs(self) -> dict[NestedKey, object]:
        obs_spec = self.parent.full_observation_spec[self.in_keys[0]]
        shape = (*obs_spec.shape[:-1], 1)
        flag = Categorical(2, shape=shape, dtype=torch.bool, device=obs_spec.device)
        cost = Unbounded(shape, dtype=obs_spec.dtype, device=obs_spec.device)
        violation_key, violated_key, cost_key = self.out_keys
        return {violation_key: flag, violated_key: flag.clone(), cost_key: cost}

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec.update(self._flag_specs())
        return observation_spec

    def transform_state_spec(self, state_spec: Composite) -> Composite:
        violated_key = self.out_keys[1]
        state_spec[violated_key] = self._flag_specs()[violated_key]
        return state_spec


__all__ = ["SafetyRejection"]
