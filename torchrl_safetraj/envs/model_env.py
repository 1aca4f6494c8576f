"""The imagined environment: ``P`` function samples of a world model rolled out as a TorchRL env.

=====================  ========================================================
symbol (paper)         here
=====================  ========================================================
:math:`P`              ``num_paths``, the batch size of the env
:math:`x_{i,0}`        reset: ``p(x_0)`` draws (``task.initial_distribution``) or
                       the caller's ``"observation"``
:math:`x_{i,t+1}`      ``world_model`` on path ``path_id = i`` (Eq. 7): any module of
                       the world-model contract (docs/components.md)
:math:`r, c`           ``("next", "task_reward")`` and ``("next", "penalty")`` of the
                       next state, always both; ``("next", "reward")`` is ``r + c``
                       (``include_penalty``, default) or ``r`` (Sec. IV-B, IV-C). The
                       loss composes ``R`` from the first two by its mode; summed
                       over ``t`` and averaged over ``i`` it is the return of Eq. 8
=====================  ========================================================

The env never terminates: imagined rollouts run a fixed horizon and unsafe rows are flagged
(:class:`~torchrl_safetraj.transforms.safety.SafetyRejection`) and masked by the loss,
never reset, so no row stitches two trajectories together.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import unravel_key
from torch import Tensor, nn
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from torchrl_safetraj.models.base import NEXT_OBSERVATION, module_dtype
from torchrl_safetraj.models.world_model import PathwiseWorldModel
from torchrl_safetraj.tasks.base import Task


class PathwiseModelEnv(ModelBasedEnvBase):
    """A batch of ``P`` imagined trajectories, row ``i`` following function sample ``i``.

    Args:
        world_model: any ``TensorDictModuleBase`` whose ``in_keys`` are among
            ``"observation"`` ``(P, D)``, ``"action"`` ``(P, U)`` and ``"path_id"`` ``(P,)``
            int64 and whose ``out_keys`` include ``("next", "observation")`` ``(P, D)``. If it
            has a ``resample(num_paths)`` method, the env calls it with ``pool_size`` to draw
            fresh functions (:meth:`resample`); nothing else is required. E.g. a
            :class:`~torchrl_safetraj.models.world_model.PathwiseWorldModel` of the GP or of
            the ensemble (docs/components.md, "The world-model contract").

    Keyword Args:
        task: the task; gives the action bounds, ``p(x_0)``, the reward and the penalty.
        num_paths: ``P``, the batch size.
        dtype: the dtype of every spec and of the pipeline; default: the world model's
            ``dtype`` attribute if it has one, else that of its first floating-point parameter
            or buffer.
        include_penalty: the env's ``"reward"`` is ``r + c`` (default) or ``r``, for anyone
            rolling the env out as a TorchRL env. :class:`PILCOLoss` does not read it: it
            composes its objective from ``"task_reward"`` and ``"penalty"``.
        reward_width: the width ``r`` is scored with; ``None`` (default) is the task's
            (the paper's). Set it, or use :meth:`widened`, to optimise a smoother surrogate
            with the same maximiser (:class:`~torchrl_safetraj.trainers.schedules.RewardWidthSchedule`).
        resample_on_reset: draw fresh paths on every full reset (default). A partial reset
            (a ``"_reset"`` mask) never redraws: the other rows keep their function.
        pool_size: ``Q >= P`` functions per draw (default ``P``). With ``Q > P`` every full
            reset rolls out ``P`` distinct functions of the pool chosen at random, so with
            ``resample_on_reset=False`` the policy steps between two :meth:`resample` calls
            see fresh minibatches of one fixed pool (common random numbers) without paying
            for a draw each: a per-path-basis draw costs about as much as the rollout it
            serves (docs/notes/2026-12-18-path-pool.md#step-cost-pool-against-redraw).
        device: the env's device.

    Paths are drawn lazily: at the first full reset (or the first step, if that comes
    first), never in the constructor, so the env can be built around a model that is not
    fitted yet. At the first reset the env also evaluates the world model on one row of the
    task's shapes and raises a ``ValueError`` naming the key and the shapes if it does not
    write ``("next", "observation")`` ``(1, D)`` in the env's dtype.

    Beside TorchRL's ``ImaginedEnv`` (moment matching, reward always 0), this env rolls out
    sampled functions and scores them with the task.

    State and observation keys: ``"observation"`` ``(P, D)`` and ``"path_id"`` ``(P,)``
    int64 in ``[0, Q)`` (both in the state spec too, so ``TransformedEnv.reset(td)`` forwards a caller's
    start states). Observation-only keys: ``"task_reward"`` ``r`` and ``"penalty"`` ``c`` of
    ``"observation"``, each ``(P, 1)``. The reward ``(P, 1)`` is that of the *next* state.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_safetraj.models import GPDynamics, PathwiseWorldModel
        >>> from torchrl_safetraj.tasks import get_task
        >>> _ = torch.manual_seed(0)
        >>> obs = 0.1 * torch.randn(40, 4, dtype=torch.float64)
        >>> act = torch.randn(40, 1, dtype=torch.float64)
        >>> data = TensorDict(observation=obs, action=act, batch_size=[40])
        >>> noise = 0.01 * torch.randn(40, 4, dtype=torch.float64)
        >>> data["next", "observation"] = obs + 0.1 * torch.sin(obs) + 0.01 * act + noise
        >>> gp = GPDynamics(4, 1).fit(data)
        >>> env = PathwiseModelEnv(PathwiseWorldModel(gp), task=get_task("cartpole"), num_paths=8)
        >>> traj = env.rollout(5)  # random forces
        >>> traj.batch_size, traj["next", "reward"].dtype
        (torch.Size([8, 5]), torch.float64)
        >>> bool((traj["path_id"] == torch.arange(8)[:, None]).all())
        True
    """

    def __init__(
        self,
        world_model: TensorDictModuleBase,
        *,
        task: Task,
        num_paths: int,
        dtype: torch.dtype | None = None,
        include_penalty: bool = True,
        reward_width: float | None = None,
        resample_on_reset: bool = True,
        pool_size: int | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        if isinstance(num_paths, bool) or not isinstance(num_paths, int) or num_paths < 1:
            raise ValueError(
                f"PathwiseModelEnv: num_paths must be a positive int, got {num_paths!r}."
            )
        pool_size = num_paths if pool_size is None else pool_size
        if isinstance(pool_size, bool) or not isinstance(pool_size, int) or pool_size < num_paths:
            raise ValueError(
                f"PathwiseModelEnv: pool_size must be an int >= num_paths ({num_paths}), got "
                f"{pool_size!r}; it is the number of functions each draw holds."
            )
        _check_keys(world_model)
        dtype = _pipeline_dtype(world_model, dtype)
        super().__init__(world_model, device=device, batch_size=torch.Size([num_paths]))
        self.task = task
        self.num_paths = num_paths
        self.pool_size = pool_size
        self.include_penalty = include_penalty
        self.reward_width = reward_width
        self.resample_on_reset = resample_on_reset
        self._dtype = dtype
        self._drawn = False  # paths are drawn at the first reset (or step)
        self._checked = False  # the one-row check of the world model's output
        self._plain_world_model = isinstance(world_model, PathwiseWorldModel) and [
            unravel_key(k) for k in (*world_model.in_keys, *world_model.out_keys)
        ] == [*_ENV_KEYS, NEXT_OBSERVATION]
        self._make_specs(dtype)

    def _make_specs(self, dtype: torch.dtype) -> None:
        P, D, U = self.num_paths, self.task.obs_dim, self.task.action_dim
        kw = {"device": self.device}
        state = Composite(
            observation=Unbounded((P, D), dtype=dtype, **kw),
            path_id=Categorical(self.pool_size, shape=(P,), dtype=torch.int64, **kw),
            shape=(P,),
            **kw,
        )
        self.observation_spec = state.clone()
        self.observation_spec["task_reward"] = Unbounded((P, 1), dtype=dtype, **kw)
        self.observation_spec["penalty"] = Unbounded((P, 1), dtype=dtype, **kw)
        self.state_spec = state
        self.action_spec = Bounded(
            low=self.task.action_low.to(dtype).expand(P, U),
            high=self.task.action_high.to(dtype).expand(P, U),
            shape=(P, U),
            dtype=dtype,
            **kw,
        )
        self.reward_spec = Unbounded((P, 1), dtype=dtype, **kw)
        flag = Categorical(2, shape=(P, 1), dtype=torch.bool, **kw)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), shape=(P,), **kw)

    @property
    def reward_width(self) -> float | None:
        """The width the reward is scored with; ``None`` is the task's."""
        return self._reward_width

    @reward_width.setter
    def reward_width(self, width: float | None) -> None:
        if width is not None and not (isinstance(width, (int, float)) and 0 < width < math.inf):
            raise ValueError(
                f"PathwiseModelEnv: reward_width must be a positive number or None (the "
                f"task's, {self.task.reward_width}), got {width!r}."
            )
        self._reward_width = None if width is None else float(width)

    @property
    def dtype(self) -> torch.dtype:
        """The pipeline dtype (``dtype=`` or the world model's)."""
        return self._dtype

    def resample(self) -> None:
        """Draws ``pool_size`` fresh function samples: calls ``world_model.resample(pool_size)``
        if the world model has that method (else the draw is the model's business)."""
        resample = getattr(self.world_model, "resample", None)
        if callable(resample):
            resample(self.pool_size)
        self._drawn = True

    @contextmanager
    def widened(self, width: float | None) -> Iterator[PathwiseModelEnv]:
        """Context manager: sets :attr:`reward_width`, restores the previous value on exit."""
        previous = self.reward_width
        self.reward_width = width
        try:
            yield self
        finally:
            self.reward_width = previous

    def _scores(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """``task_reward`` ``r`` (at the env's width) and ``penalty`` ``c`` of ``obs``."""
        return {
            "task_reward": self.task.reward(obs, width=self.reward_width),
            "penalty": self.task.penalty(obs),
        }

    def dynamics(self, path_id: Tensor) -> Callable[[Tensor, Tensor], Tensor]:
        """The world model as a function ``step(observation, action) -> next observation``
        for rows of fixed ``path_id`` ``(P,)`` (a rollout): without a TensorDict, and with the
        rows' paths bound once when the world model is a
        :class:`~torchrl_safetraj.models.world_model.PathwiseWorldModel` of default keys
        (:class:`~torchrl_safetraj.envs.fused_rollout.FusedRollout`'s steps)."""
        if not self._drawn:
            self.resample()
        wm = self.world_model
        if self._plain_world_model:
            return wm.bind(path_id)

        def step(observation: Tensor, action: Tensor) -> Tensor:
            values = {"observation": observation, "action": action, "path_id": path_id}
            row = TensorDict(
                {key: values[unravel_key(key)] for key in wm.in_keys},
                batch_size=observation.shape[:1],
                device=self.device,
            )
            return wm(row).get(NEXT_OBSERVATION)

        return step

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self._drawn:
            self.resample()
        wm = self.world_model
        next_obs = wm(tensordict.select(*wm.in_keys)).get(NEXT_OBSERVATION)
        done = torch.zeros(*tensordict.batch_size, 1, dtype=torch.bool, device=self.device)
        scores = self._scores(next_obs)
        reward = scores["task_reward"]
        if self.include_penalty:
            reward = reward + scores["penalty"]
        return TensorDict(
            observation=next_obs,
            path_id=tensordict.get("path_id"),
            reward=reward,
            **scores,
            done=done,
            terminated=done.clone(),
            batch_size=tensordict.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        P, D = self.num_paths, self.task.obs_dim
        obs = None if tensordict is None else tensordict.get("observation", None)
        if obs is None:
            p0 = self.task.initial_distribution(dtype=self.dtype, device=self.device)
            obs = p0.sample((P,))
        elif obs.shape != (P, D):
            raise ValueError(
                f"PathwiseModelEnv.reset: 'observation' must have shape (num_paths, obs_dim) = "
                f"({P}, {D}), got {tuple(obs.shape)}; pass one start state per path or none "
                "(then x0 ~ task.initial_distribution())."
            )
        partial = tensordict is not None and "_reset" in tensordict.keys()
        if not partial and (self.resample_on_reset or not self._drawn):
            self.resample()
        if self.pool_size == P:
            path_id = torch.arange(P, device=self.device)
        else:
            path_id = torch.randperm(self.pool_size, device=self.device)[:P]
        obs = obs.to(device=self.device, dtype=self.dtype)
        if not self._checked:
            self._check_one_row(obs[:1], path_id[:1])
        done = torch.zeros(P, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            observation=obs,
            path_id=path_id,
            **self._scores(obs),
            done=done,
            terminated=done.clone(),
            batch_size=[P],
            device=self.device,
        )

    def _check_one_row(self, obs: torch.Tensor, path_id: torch.Tensor) -> None:
        """Evaluates the world model on one row of the task's shapes (no grad) and raises
        a ``ValueError`` naming the key and the shapes if its output does not fit."""
        task, wm = self.task, self.world_model
        low, high = self.action_spec.space.low[:1], self.action_spec.space.high[:1]
        row = TensorDict(observation=obs, action=(low + high) / 2, path_id=path_id, batch_size=[1])
        shapes = (
            f"'observation' {tuple(obs.shape)}, 'action' {tuple(low.shape)}, 'path_id' "
            f"{tuple(path_id.shape)}"
        )
        fix = (
            f"build or fit the world model for task {task.name!r} (obs_dim={task.obs_dim}, "
            f"action_dim={task.action_dim})"
        )
        try:
            with torch.no_grad():
                next_obs = wm(row.select(*wm.in_keys)).get(NEXT_OBSERVATION, None)
        except Exception as err:
            raise ValueError(
                f"PathwiseModelEnv: the world model failed on one row of the task's shapes "
                f"({shapes}): {type(err).__name__}: {err}; {fix}."
            ) from err
        if next_obs is None:
            raise ValueError(
                f"PathwiseModelEnv: the world model did not write {NEXT_OBSERVATION!r} for one "
                f"row ({shapes}); it must, as its out_keys say."
            )
        if next_obs.shape != (1, task.obs_dim) or next_obs.dtype != self.dtype:
            raise ValueError(
                f"PathwiseModelEnv: the world model wrote {NEXT_OBSERVATION!r} of shape "
                f"{tuple(next_obs.shape)} and dtype {next_obs.dtype} for one row ({shapes}); "
                f"expected shape (1, {task.obs_dim}) in the env's dtype {self.dtype}. Either "
                f"{fix}, or pass dtype= / cast the world model (.to(dtype))."
            )
        self._checked = True


_ENV_KEYS = ("observation", "action", "path_id")


def _check_keys(world_model: TensorDictModuleBase) -> None:
    """Raises a ``ValueError`` unless ``world_model`` reads only keys the env provides and
    writes ``("next", "observation")``."""
    in_keys = getattr(world_model, "in_keys", None)
    out_keys = getattr(world_model, "out_keys", None)
    if not isinstance(world_model, nn.Module) or in_keys is None or out_keys is None:
        raise ValueError(
            "PathwiseModelEnv: world_model must be a TensorDictModuleBase (with in_keys and "
            "out_keys) reading 'observation', 'action' and 'path_id' and writing "
            f"('next', 'observation'), got {type(world_model).__name__}."
        )
    unknown = [key for key in in_keys if unravel_key(key) not in _ENV_KEYS]
    if unknown:
        raise ValueError(
            f"PathwiseModelEnv: the world model reads {unknown}, which the env does not "
            f"provide; its in_keys must be among {list(_ENV_KEYS)}, got {list(in_keys)}."
        )
    if NEXT_OBSERVATION not in [unravel_key(key) for key in out_keys]:
        raise ValueError(
            f"PathwiseModelEnv: the world model must write {NEXT_OBSERVATION!r}; its out_keys "
            f"are {list(out_keys)}."
        )


def _pipeline_dtype(world_model: nn.Module, dtype: torch.dtype | None) -> torch.dtype:
    if dtype is None:
        dtype = module_dtype(world_model)
        if dtype is None:
            raise ValueError(
                f"PathwiseModelEnv: cannot tell the dtype of the world model "
                f"({type(world_model).__name__}): it has no dtype attribute and no "
                "floating-point parameters or buffers; pass dtype=, e.g. dtype=torch.float64."
            )
    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise ValueError(
            f"PathwiseModelEnv: dtype must be a floating-point torch.dtype, got {dtype!r}."
        )
    return dtype


__all__ = ["PathwiseModelEnv"]
