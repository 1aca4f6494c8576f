"""The world model of an imagined rollout: one function sample of a dynamics model per row.

=====================  ========================================================
symbol (paper)         here
=====================  ========================================================
:math:`f_i`            path ``i`` of :attr:`PathwiseWorldModel.paths` (Eq. 7, pathwise)
:math:`x_{t+1}`        ``observation + f_{path_id}(observation, action)``
                       (the models predict state deltas, Sec. V)
=====================  ========================================================

Each row of a batch carries a ``"path_id"`` and follows that function sample for the whole
horizon, so a rollout keeps the time correlations of Eq. 7 and rows can be sub-batched or
reordered freely (the sample is bound to the id, never to the row position).

:class:`PathwiseWorldModel` wraps any :class:`~torchrl_safetraj.models.base.DynamicsModel`
(the GP, the ensemble, a user's model); a model's sampler options (the GP's ``num_features``
and ``shared_basis``) are its ``sample_kwargs``. It is not TorchRL's moment-matching
``torchrl.modules.models.GPWorldModel`` (which propagates Gaussian beliefs): this one
propagates function samples.

Reward is *not* part of this module: :class:`~torchrl_safetraj.envs.model_env.PathwiseModelEnv`
computes it from the task on the next state, so the same world model serves the penalised
and the plain objective without being rebuilt.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from torchrl_safetraj.models.base import module_dtype

_MODES = ("sample", "mean")


class PathwiseWorldModel(TensorDictModuleBase):
    """Next state ``x + f(x, u)`` from a dynamics model, per row's function sample.

    Args:
        model: a :class:`~torchrl_safetraj.models.base.DynamicsModel`: ``predict(obs, act)
            -> (mean, var)`` of the delta and ``sample_paths(P, *, dtype=...)`` returning paths
            called as ``paths(obs, act, path_id)`` (``fit`` is the trainer's business, not
            this module's), e.g. :class:`~torchrl_safetraj.models.gp.GPDynamics` or
            :class:`~torchrl_safetraj.models.ensemble.EnsembleDynamics`.

    Keyword Args:
        num_paths: if given, draws that many paths at construction (else call
            :meth:`resample`, which :class:`~torchrl_safetraj.envs.model_env.PathwiseModelEnv`
            does on reset).
        mode: ``"sample"`` (default) evaluates path ``path_id`` of the current draw;
            ``"mean"`` uses the model's predictive mean of the delta (deterministic, for
            debugging and evaluation; ``path_id`` is read but ignored).
        dtype: the pipeline dtype (default: the model's). Paths are drawn in it, and in
            ``"mean"`` mode the model's mean is cast to it.
        sample_kwargs: extra keyword arguments for ``model.sample_paths``, e.g.
            ``{"num_features": 512, "shared_basis": True}`` for
            :meth:`GPDynamics.sample_paths <torchrl_safetraj.models.gp.GPDynamics.sample_paths>`.
        in_keys: observation, action and path-id keys, default
            ``["observation", "action", "path_id"]``.
        out_keys: the next-observation key, default ``[("next", "observation")]``.

    Reads ``observation`` ``(*batch, D)``, ``action`` ``(*batch, U)`` and ``path_id``
    ``(*batch,)`` int64; writes the next observation ``(*batch, D)``. Differentiable in the
    observation and the action.

    The current draw is a submodule (``paths``), so it moves with ``.to()`` and is saved by
    ``state_dict()``; to load a saved draw, first :meth:`resample` the same number of paths.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_safetraj.models import EnsembleDynamics
        >>> _ = torch.manual_seed(0)
        >>> obs, act = torch.randn(64, 2), torch.randn(64, 1)
        >>> data = TensorDict(observation=obs, action=act, batch_size=[64])
        >>> data["next", "observation"] = obs + 0.1 * torch.sin(obs) + 0.1 * act
        >>> model = EnsembleDynamics(2, 1, hidden_sizes=(16,), max_epochs=5).fit(data)
        >>> wm = PathwiseWorldModel(model, num_paths=4)
        >>> td = TensorDict(observation=obs[:4], action=act[:4], path_id=torch.arange(4),
        ...                 batch_size=[4])
        >>> wm(td)["next", "observation"].shape
        torch.Size([4, 2])
        >>> again = wm(td.clone())["next", "observation"]  # a path is a fixed function
        >>> bool((again == td["next", "observation"]).all())
        True
        >>> from torchrl_safetraj.models import GPDynamics
        >>> gp = GPDynamics(2, 1).fit(data.double())
        >>> gp_wm = PathwiseWorldModel(gp, num_paths=4, sample_kwargs={"num_features": 64})
        >>> step = gp_wm.next_observation(obs[:4].double(), act[:4].double(), torch.arange(4))
        >>> step.dtype, gp_wm.paths.num_features  # 32 frequencies, a cosine each
        (torch.float64, 32)
    """

    def __init__(
        self,
        model: nn.Module,
        *,
        num_paths: int | None = None,
        mode: Literal["sample", "mean"] = "sample",
        dtype: torch.dtype | None = None,
        sample_kwargs: dict[str, Any] | None = None,
        in_keys: list[NestedKey] | None = None,
        out_keys: list[NestedKey] | None = None,
    ) -> None:
        super().__init__()
        name = type(self).__name__
        if mode not in _MODES:
            raise ValueError(f"{name}: mode must be one of {_MODES}, got {mode!r}.")
        missing = [m for m in ("predict", "sample_paths") if not callable(getattr(model, m, None))]
        if missing:
            raise ValueError(
                f"{name}: the model must have predict(obs, act) and sample_paths(num_paths, "
                f"dtype=...) (the DynamicsModel protocol); {type(model).__name__} has no "
                f"{', '.join(missing)}."
            )
        in_keys = ["observation", "action", "path_id"] if in_keys is None else list(in_keys)
        out_keys = [("next", "observation")] if out_keys is None else list(out_keys)
        if len(in_keys) != 3 or len(out_keys) != 1:
            raise ValueError(
                f"{name}: in_keys must be [observation, action, path_id] and out_keys "
                f"[next_observation], got in_keys={in_keys}, out_keys={out_keys}."
            )
        self.in_keys = in_keys
        self.out_keys = out_keys
        self.model = model
        self.mode = mode
        self.sample_kwargs = dict(sample_kwargs or {})
        self._dtype = dtype
        self.paths: nn.Module | None = None
        if num_paths is not None:
            self.resample(num_paths)

    @property
    def dtype(self) -> torch.dtype:
        """The one dtype of the imagined pipeline (the model's unless given)."""
        return module_dtype(self.model) if self._dtype is None else self._dtype

    @property
    def num_paths(self) -> int | None:
        """Number of paths in the current draw, ``None`` before the first :meth:`resample`."""
        return None if self.paths is None else self.paths.num_paths

    def resample(self, num_paths: int) -> nn.Module:
        """Draws ``num_paths`` fresh function samples and returns them."""
        if isinstance(num_paths, bool) or not isinstance(num_paths, int) or num_paths < 1:
            raise ValueError(
                f"{type(self).__name__}.resample: num_paths must be a positive int, got "
                f"{num_paths!r}."
            )
        self.paths = self.model.sample_paths(num_paths, dtype=self.dtype, **self.sample_kwargs)
        return self.paths

    def next_observation(self, observation: Tensor, action: Tensor, path_id: Tensor) -> Tensor:
        """``observation + f(observation, action)`` on each row's path, as tensors.

        Args:
            observation: ``(*batch, D)``.
            action: ``(*batch, U)``.
            path_id: ``(*batch,)`` int64 (ignored in mode ``"mean"``).

        Returns:
            ``(*batch, D)``, what :meth:`forward` writes.
        """
        if self.mode == "mean":
            return observation + self.model.predict(observation, action)[0].to(observation.dtype)
        if self.paths is None:
            raise RuntimeError(
                f"{type(self).__name__}: no function samples drawn yet; call "
                "resample(num_paths) (PathwiseModelEnv does so on reset)."
            )
        batch = observation.shape[:-1]
        delta = self.paths(
            observation.reshape(-1, observation.shape[-1]),
            action.reshape(-1, action.shape[-1]),
            path_id.reshape(-1),
        )
        return observation + delta.reshape(*batch, -1)

    def bind(self, path_id: Tensor) -> Callable[[Tensor, Tensor], Tensor]:
        """:meth:`next_observation` for rows whose ``path_id`` ``(B,)`` is fixed (a rollout):
        ``step(observation, action) -> next observation``, each ``(B, .)``. Paths that have a
        ``bind(path_id)`` method (:meth:`GPSamplePaths.bind
        <torchrl_safetraj.models.pathwise.GPSamplePaths.bind>`) do their per-row work once here.
        """
        bind = getattr(self.paths, "bind", None)
        if self.mode == "mean" or not callable(bind):
            return lambda observation, action: self.next_observation(observation, action, path_id)
        bound = bind(path_id)
        return lambda observation, action: observation + bound(observation, action)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs_key, action_key, path_key = self.in_keys
        path_id = tensordict.get(path_key) if self.mode == "sample" else None
        following = self.next_observation(
            tensordict.get(obs_key), tensordict.get(action_key), path_id
        )
        tensordict.set(self.out_keys[0], following)
        return tensordict


__all__ = ["PathwiseWorldModel"]
