"""Geometric decay of the gradient that flows back through an imagined rollout.

=====================  ========================================================
symbol                 here
=====================  ========================================================
:math:`x_{t+1}`        the ``"observation"`` a step writes, ``(*batch, D)``
:math:`\\lambda`        :attr:`GradientDecay.decay`, in ``(0, 1]``
forward                ``x_{t+1}`` unchanged
backward               ``d x_{t+1} / d x_t`` scaled by ``lambda``, so the gradient of a
                       reward at step ``t`` reaches the policy's action at step
                       ``t - k`` through ``k`` transitions scaled by ``lambda^k``
=====================  ========================================================

The pathwise gradient of the return (paper, Eq. 8) is a sum over ``t`` and ``k`` of
products of ``k`` transition Jacobians. Near an unstable equilibrium (the cart-pole's
upright) each Jacobian stretches a perturbation by about 1.5, so a few trajectories that pass
close to the top dominate the sum through terms of size ``1.5^k``, and the direction a
clipped Adam step takes changes with every draw of paths. Scaling each transition's
Jacobian by ``lambda < 1`` bounds those terms by ``(1.5 lambda)^k``: a biased,
lower-variance gradient (truncated back-propagation through time with a soft horizon of
about ``1 / (1 - lambda)`` steps). The rollout itself, its rewards, its violations and so
the rejection of violating trajectories are unchanged.
"""

from __future__ import annotations

import math

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform


class GradientDecay(Transform):
    """Scales the gradient through every step's next state by ``decay``, values unchanged.

    Append it to an imagined env (``TransformedEnv(model_env, Compose(SafetyRejection(...),
    GradientDecay(0.85)))``) to optimise a policy by back-propagation through a rollout with
    a soft horizon: the step writes ``x.detach() + decay * (x - x.detach())``, equal to
    ``x`` in value, whose gradient is ``decay`` times that of ``x``.

    Args:
        decay: the factor ``lambda`` in ``(0, 1]``; ``1`` passes the gradient unchanged.

    Keyword Args:
        in_keys: the state entries to decay. Default ``["observation"]``.

    The transform acts on steps only; a reset's state is returned as the env wrote it.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = GradientDecay(0.5)
        >>> x = torch.ones(2, 3, requires_grad=True)
        >>> out = t._step(TensorDict(), TensorDict(observation=2 * x, batch_size=[2]))
        >>> bool((out["observation"] == 2).all())
        True
        >>> out["observation"].sum().backward()
        >>> x.grad[0].tolist()  # 0.5 * 2
        [1.0, 1.0, 1.0]
    """

    def __init__(self, decay: float, *, in_keys: list[NestedKey] | None = None) -> None:
        if isinstance(decay, bool) or not (
            isinstance(decay, (int, float)) and 0 < decay <= 1 and math.isfinite(decay)
        ):
            raise ValueError(
                f"GradientDecay: decay must be a number in (0, 1], got {decay!r}; 1 passes the "
                "gradient unchanged, smaller values shorten the horizon it flows back over."
            )
        in_keys = ["observation"] if in_keys is None else list(in_keys)
        super().__init__(in_keys=in_keys, out_keys=in_keys)
        self.decay = float(decay)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            value = next_tensordict.get(key)
            frozen = value.detach()
            next_tensordict.set(key, frozen + self.decay * (value - frozen))
        return next_tensordict

    def __repr__(self) -> str:
        return f"{type(self).__name__}(decay={self.decay}, in_keys={self.in_keys})"
