"""The dynamics-model interface the world models share, and helpers for any model.

=====================  ========================================================
symbol (paper)         here
=====================  ========================================================
:math:`f(x, u)`        a model of the state delta ``x_{t+1} - x_t`` (Sec. III)
Eqs. 5-6               ``predict(obs, act) -> (mean, var)`` of the delta
Eq. 7                  ``sample_paths(P)``: ``P`` function samples, each a fixed
                       function evaluated as ``paths(obs, act, path_id)``
=====================  ========================================================

:class:`DynamicsModel` is a :class:`typing.Protocol`: a model satisfies it by having the
methods, not by inheriting. :class:`~torchrl_safetraj.models.gp.GPDynamics` and
:class:`~torchrl_safetraj.models.ensemble.EnsembleDynamics` both do, and
:class:`~torchrl_safetraj.models.world_model.PathwiseWorldModel` wraps any of them for
:class:`~torchrl_safetraj.envs.model_env.PathwiseModelEnv`.
"""

from __future__ import annotations

import itertools
from typing import Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn

NEXT_OBSERVATION = ("next", "observation")


@runtime_checkable
class SamplePaths(Protocol):
    """``P`` function samples of the delta, each a fixed function for the whole rollout.

    Calling it twice at the same inputs and ids gives the same deltas; row ``b`` follows
    path ``path_id[b]`` (never its position).
    """

    @property
    def num_paths(self) -> int:
        """``P``, the number of paths; valid ids are ``0 .. P - 1``."""
        ...

    def __call__(self, observation: Tensor, action: Tensor, path_id: Tensor) -> Tensor:
        """Deltas ``(B, D)`` of rows ``observation`` ``(B, D)``, ``action`` ``(B, U)``,
        ``path_id`` ``(B,)`` int64."""
        ...


@runtime_checkable
class DynamicsModel(Protocol):
    """A learned model of the state delta ``x_{t+1} - x_t`` with function samples.

    Examples:
        >>> from torchrl_safetraj.models import EnsembleDynamics, GPDynamics
        >>> isinstance(GPDynamics(2, 1), DynamicsModel)
        True
        >>> isinstance(EnsembleDynamics(2, 1, hidden_sizes=(8,)), DynamicsModel)
        True
    """

    def fit(self, data: TensorDictBase) -> DynamicsModel:
        """Fits on transitions ``"observation"``, ``"action"``, ``("next", "observation")``
        (any batch shape, e.g. a replay buffer's ``buffer[:]``); returns ``self``."""
        ...

    def predict(self, observation: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and variance of the delta, each ``(*batch, D)``, differentiable in the inputs."""
        ...

    def sample_paths(self, num_paths: int, *, dtype: torch.dtype | None = None) -> SamplePaths:
        """Draws ``num_paths`` function samples, evaluated in ``dtype`` (default: the model's)."""
        ...


def module_dtype(module: nn.Module) -> torch.dtype | None:
    """The dtype a module computes in: its ``dtype`` attribute if it is a ``torch.dtype``,
    else that of its first floating-point parameter or buffer, else ``None``.

    Examples:
        >>> module_dtype(nn.Linear(2, 2).double())
        torch.float64
        >>> module_dtype(nn.Identity()) is None
        True
    """
    declared = getattr(module, "dtype", None)
    if isinstance(declared, torch.dtype):
        return declared
    for tensor in itertools.chain(module.parameters(), module.buffers()):
        if tensor.is_floating_point():
            return tensor.dtype
    return None


def transition_pairs(
    data: TensorDictBase, *, obs_dim: int, action_dim: int, dtype: torch.dtype, owner: str
) -> tuple[Tensor, Tensor]:
    """Validated fit data: ``inputs`` ``(N, D + U)`` (observation, action) and ``targets``
    ``(N, D)`` (the deltas), flattened over the batch and cast to ``dtype``.

    Raises:
        ValueError: naming the key on a missing key, a wrong shape or non-finite values, and
            on fewer than two transitions (``owner`` starts the message).

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict(observation=torch.zeros(3, 2), action=torch.ones(3, 1), batch_size=[3])
        >>> td["next", "observation"] = torch.ones(3, 2)
        >>> [t.shape for t in transition_pairs(td, obs_dim=2, action_dim=1,
        ...                                   dtype=torch.float32, owner="demo")]
        [torch.Size([3, 3]), torch.Size([3, 2])]
    """
    if not isinstance(data, TensorDictBase):
        raise ValueError(
            f"{owner}.fit expects a TensorDict of transitions, got {type(data).__name__}."
        )
    dims = {"observation": obs_dim, "action": action_dim, NEXT_OBSERVATION: obs_dim}
    values = {}
    for key, dim in dims.items():
        if key not in data.keys(include_nested=True):
            raise ValueError(
                f"{owner}.fit: the data is missing the key {key!r}; it needs 'observation', "
                "'action' and ('next', 'observation') as a TorchRL replay buffer stores them."
            )
        value = data.get(key)
        if value.shape != (*data.batch_size, dim):
            raise ValueError(
                f"{owner}.fit: key {key!r} must have shape (*batch, {dim}) with batch "
                f"{tuple(data.batch_size)}, got {tuple(value.shape)}."
            )
        value = value.reshape(-1, dim).to(dtype)
        if not torch.isfinite(value).all():
            raise ValueError(
                f"{owner}.fit: key {key!r} contains NaN or inf; drop those transitions first."
            )
        values[key] = value
    if values["observation"].shape[0] < 2:
        raise ValueError(
            f"{owner}.fit needs at least 2 transitions, got {values['observation'].shape[0]}."
        )
    inputs = torch.cat([values["observation"], values["action"]], dim=-1)
    return inputs, values[NEXT_OBSERVATION] - values["observation"]


def model_inputs(
    observation: Tensor,
    action: Tensor,
    *,
    obs_dim: int,
    action_dim: int,
    dtype: torch.dtype,
    owner: str,
) -> Tensor:
    """A model's input ``z = (x, u)``: observation and action checked and concatenated.

    Args:
        observation: ``(*batch, D)`` with ``D = obs_dim``.
        action: ``(*batch, U)`` with ``U = action_dim``, the same batch shape.
        obs_dim: ``D``.
        action_dim: ``U``.
        dtype: dtype of the result.
        owner: the model's name, which starts every error message.

    Returns:
        ``(*batch, D + U)`` in ``dtype``; differentiable in both inputs.

    Raises:
        ValueError: on a wrong last dimension, or batch shapes that differ.

    Examples:
        >>> model_inputs(torch.zeros(4, 2), torch.ones(4, 1), obs_dim=2, action_dim=1,
        ...              dtype=torch.float64, owner="demo").shape
        torch.Size([4, 3])
        >>> model_inputs(torch.zeros(4, 2), torch.ones(5, 1), obs_dim=2, action_dim=1,
        ...              dtype=torch.float64, owner="demo")
        Traceback (most recent call last):
        ...
        ValueError: demo: observation and action batch shapes differ: (4,) vs (5,).
    """
    if observation.shape[-1:] != (obs_dim,) or action.shape[-1:] != (action_dim,):
        raise ValueError(
            f"{owner}: observation must be (*batch, {obs_dim}) and action (*batch, "
            f"{action_dim}), got {tuple(observation.shape)} and {tuple(action.shape)}."
        )
    if observation.shape[:-1] != action.shape[:-1]:
        raise ValueError(
            f"{owner}: observation and action batch shapes differ: "
            f"{tuple(observation.shape[:-1])} vs {tuple(action.shape[:-1])}."
        )
    return torch.cat([observation, action], dim=-1).to(dtype)


MIN_SCALE = 1e-8  # a column scale at or below it is treated as constant


def column_statistics(values: Tensor, *, center: bool = True) -> tuple[Tensor, Tensor]:
    """Per-column shift and scale that standardise ``values``: ``(values - shift) / scale``.

    A column whose scale is at most ``MIN_SCALE`` (``1e-8``, BoTorch's ``Standardize`` rule: a
    constant column, e.g. an unused action) gets scale ``1``: it is centred, not scaled.

    Args:
        values: ``(N, C)``, ``N >= 2`` when centring.
        center: ``True``: the column means and unbiased standard deviations; ``False``:
            a zero shift and the columns' root mean squares.

    Returns:
        ``(shift, scale)``, each ``(C,)`` in the dtype of ``values``.

    Examples:
        >>> values = torch.tensor([[1.0, 5.0], [3.0, 5.0]])
        >>> column_statistics(values)
        (tensor([2., 5.]), tensor([1.4142, 1.0000]))
        >>> column_statistics(values, center=False)
        (tensor([0., 0.]), tensor([2.2361, 5.0000]))
    """
    if center:
        shift, scale = values.mean(0), values.std(0)
    else:
        shift, scale = torch.zeros_like(values[0]), values.pow(2).mean(0).sqrt()
    return shift, torch.where(scale > MIN_SCALE, scale, torch.ones_like(scale))


__all__ = [
    "MIN_SCALE",
    "DynamicsModel",
    "SamplePaths",
    "column_statistics",
    "model_inputs",
    "module_dtype",
    "transition_pairs",
]
