"""PILCO's policy objective on pathwise GP samples, with penalty and rejection (Sec. IV).

=====================  ========================================================
symbol (paper)         here
=====================  ========================================================
:math:`J(\\theta)`      ``expected_return``; ``loss_objective = -J``
Eq. 8                  ``J = 1/|K| sum_{i in K} sum_{t=1}^{T} R(x_{i,t})`` over the
                       kept trajectories ``K`` of ``P`` imagined ones (``R(x_0)`` does
                       not depend on the policy and is left out)
:math:`R = r + c`      ``("next", "task_reward")`` plus ``("next", "penalty")`` (modes
                       ``"penalty"``, ``"rejection"``); ``r`` alone in mode ``"none"``
termination (IV-B)     mode ``"penalty"``: a trajectory's return stops at its first
                       violating state (that state's ``R`` counts), as the real episode
                       ends there
rejection (IV-D)       ``K`` = trajectories that never violated (``"violated"`` at
                       ``T``); all rejected: redraw paths (or take other functions
                       of the env's pool) and start states, at most
                       ``max_resample_attempts`` times, then skip the update
=====================  ========================================================
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule

from torchrl_safetraj.envs.fused_rollout import FusedRollout, unwrap
from torchrl_safetraj.envs.model_env import PathwiseModelEnv
from torchrl_safetraj.transforms.safety import SafetyRejection

_MODES = ("rejection", "penalty", "none")
_ROLLOUTS = ("auto", "fused", "env")


def _unwrap(env: EnvBase) -> tuple[PathwiseModelEnv, list]:
    """The PathwiseModelEnv under ``env`` and every transform stacked on it."""
    base, transforms = unwrap(env)
    if not isinstance(base, PathwiseModelEnv):
        raise ValueError(
            f"PILCOLoss: model_env must be a PathwiseModelEnv, possibly inside a TransformedEnv, "
            f"got {type(base).__name__}."
        )
    return base, transforms


class PILCOLoss(LossModule):
    """Negative Monte-Carlo return of ``actor`` over a differentiable imagined rollout.

    Args:
        actor: the policy, a TensorDict module writing ``"action"`` from the model env's
            observation (e.g. ``TensorDictModule(RBFPolicy(...), ["observation"], ["action"])``).
        model_env: a :class:`~torchrl_safetraj.envs.model_env.PathwiseModelEnv`, usually in a
            ``TransformedEnv`` with :class:`~torchrl_safetraj.transforms.SafetyRejection`
            (required in modes ``"rejection"`` and ``"penalty"``, which read its ``"violated"``
            flag).

    Keyword Args:
        horizon: rollout length ``T``.
        mode: ``"rejection"`` (penalty + rejection, default), ``"penalty"`` (penalty, all
            trajectories, each ended at its first violation) or ``"none"`` (plain reward, all
            trajectories in full: the baseline that ignores the constraint).
        max_resample_attempts: redraws after a rollout in which every trajectory was
            rejected (the paper uses 10).
        rollout: how the imagined rollout runs: ``"fused"``, one loop over the dynamics with
            the scores and flags computed once (:class:`~torchrl_safetraj.envs.fused_rollout.FusedRollout`,
            the same TensorDict as TorchRL's); ``"env"``, TorchRL's ``env.rollout`` (the
            reference); ``"auto"`` (default), fused where the env stack and the actor allow.
        compile_policy: a fused rollout runs the actor's module through ``torch.compile``
            (:class:`~torchrl_safetraj.envs.fused_rollout.FusedRollout`); default ``False``.

    **How the mode sets the penalty.** The model env writes the task reward ``r`` and the
    penalty ``c`` of every state as separate entries (keys ``task_reward`` and ``penalty``);
    the loss adds them, or takes ``r`` alone in mode ``"none"``. It never changes the env:
    the env's own ``"reward"`` (and ``include_penalty``) is for whoever else rolls it out.

    **Why penalty mode ends trajectories.** Past a bound the penalty bump is behind the
    trajectory, so a rollout that runs on would keep collecting reward outside the constraint
    and the gradient there points outwards: on the true cart-pole dynamics a search on the
    full-length penalty objective drives the cart out of bounds from every start, one on the
    ended objective from almost none
    (docs/notes/2026-12-cartpole-study.md#policy-search-without-a-model-the-optimiser-is-the-bottleneck).
    The real episode ends at the first violation (Sec. IV-B), so the ended return is also
    the one the real system pays.

    The env is not registered as a submodule, so ``loss.parameters()`` are the actor's
    only (the GP's hyper-parameters are not trained on the return).

    ``forward(tensordict)``: an optional tensordict of batch size ``[P]`` holding start
    states ``observation`` ``(P, D)``; ``None`` (or no such entry) draws ``x0 ~ p(x0)``.
    Redraws always draw fresh start states. The rollout is never run under ``no_grad``.

    Returns a TensorDict (batch size ``[]``), float entries in the env's dtype:
    ``loss_objective`` (``-expected_return``), ``expected_return`` (detached),
    ``frac_rejected`` (of the last rollout), ``resample_attempts`` (redraws made),
    ``num_kept`` and, for a task with a ``margin_fn``, ``margin_q05``: the 5 % quantile over
    the last rollout's ``P`` trajectories, kept or not, of each trajectory's smallest
    :meth:`Task.margin` (how close the model expects the policy to go to the constraint).
    When every attempt is rejected the update is skipped: ``num_kept`` is 0,
    ``loss_objective`` is a zero leaf (so ``backward`` works and leaves every actor
    gradient at ``None``) and a ``RuntimeWarning`` is issued. The loss is never NaN.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_safetraj import PathwiseModelEnv, PathwiseWorldModel, RBFPolicy
        >>> from torchrl_safetraj import SafetyRejection
        >>> from torchrl_safetraj.models import GPDynamics
        >>> from torchrl_safetraj.tasks import get_task
        >>> task = get_task("cartpole")
        >>> _ = torch.manual_seed(0)
        >>> obs = 0.1 * torch.randn(40, 4, dtype=torch.float64)
        >>> act = torch.randn(40, 1, dtype=torch.float64)
        >>> data = TensorDict(observation=obs, action=act, batch_size=[40])
        >>> noise = 0.01 * torch.randn(40, 4, dtype=torch.float64)
        >>> data["next", "observation"] = obs + 0.1 * torch.sin(obs) + 0.01 * act + noise
        >>> env = TransformedEnv(
        ...     PathwiseModelEnv(
        ...         PathwiseWorldModel(GPDynamics(4, 1).fit(data)), task=task, num_paths=8
        ...     ),
        ...     SafetyRejection(task.violation),
        ... )
        >>> policy = RBFPolicy.for_task(task, num_centers=10).double()
        >>> actor = TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])
        >>> loss = PILCOLoss(actor, env, horizon=10, mode="penalty")
        >>> out = loss()
        >>> out["loss_objective"].backward()
        >>> sorted(out.keys())
        ['expected_return', 'frac_rejected', 'loss_objective', 'margin_q05', 'num_kept', 'resample_attempts']
        >>> policy.weights.grad.shape
        torch.Size([1, 10])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (set with ``set_keys``).

        Attributes:
            observation: start states in the input tensordict. Defaults to ``"observation"``.
            task_reward: the task reward ``r`` of each next state, read at
                ``("next", task_reward)``. Defaults to ``"task_reward"``.
            penalty: the penalty ``c`` of each next state, read at ``("next", penalty)``
                (not in mode ``"none"``). Defaults to ``"penalty"``.
            violated: the sticky flag of :class:`SafetyRejection`, read at
                ``("next", violated)``. Defaults to ``"violated"``.
        """

        observation: NestedKey = "observation"
        task_reward: NestedKey = "task_reward"
        penalty: NestedKey = "penalty"
        violated: NestedKey = "violated"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        actor: TensorDictModuleBase,
        model_env: EnvBase,
        *,
        horizon: int,
        mode: Literal["rejection", "penalty", "none"] = "rejection",
        max_resample_attempts: int = 10,
        rollout: Literal["auto", "fused", "env"] = "auto",
        compile_policy: bool = False,
    ) -> None:
        super().__init__()
        if mode not in _MODES:
            raise ValueError(f"PILCOLoss: mode must be one of {_MODES}, got {mode!r}.")
        if rollout not in _ROLLOUTS:
            raise ValueError(f"PILCOLoss: rollout must be one of {_ROLLOUTS}, got {rollout!r}.")
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"PILCOLoss: horizon must be a positive int, got {horizon!r}.")
        if not isinstance(max_resample_attempts, int) or max_resample_attempts < 0:
            raise ValueError(
                "PILCOLoss: max_resample_attempts must be a non-negative int, got "
                f"{max_resample_attempts!r}."
            )
        base_env, transforms = _unwrap(model_env)
        if any(isinstance(t, SafetyRejection) and t.terminate for t in transforms):
            raise ValueError(
                "PILCOLoss: the model env's SafetyRejection has terminate=True; in an imagined "
                "rollout that resets violating rows mid-rollout and stitches trajectories. Use "
                "SafetyRejection(constraint) (terminate=False): the loss masks instead."
            )
        self.actor_network = actor
        self.__dict__["model_env"] = model_env
        self.__dict__["_base_env"] = base_env
        self.horizon = horizon
        self.mode = mode
        self.max_resample_attempts = max_resample_attempts
        problem = FusedRollout.unsupported(model_env, actor)
        if rollout == "fused" and problem is not None:
            raise ValueError(
                f"PILCOLoss: rollout='fused' cannot run this stack: {problem}; use rollout='env' "
                "or 'auto'."
            )
        fused = rollout != "env" and problem is None
        self.__dict__["_fused"] = (
            FusedRollout(model_env, actor, compile_policy=compile_policy) if fused else None
        )

    @property
    def in_keys(self) -> list[NestedKey]:
        """The optional start-state entry of the input."""
        return [self.tensor_keys.observation]

    @property
    def out_keys(self) -> list[str]:
        keys = ["loss_objective", "expected_return", "frac_rejected", "resample_attempts"]
        return [*keys, "num_kept", *(["margin_q05"] if self._has_margin else [])]

    @property
    def _has_margin(self) -> bool:
        return self._base_env.task.margin_fn is not None

    def _start(self, tensordict: TensorDictBase | None) -> TensorDict:
        P, D = self._base_env.num_paths, self._base_env.task.obs_dim
        start = TensorDict(batch_size=[P], device=self._base_env.device)
        obs = None if tensordict is None else tensordict.get(self.tensor_keys.observation, None)
        if obs is not None:
            if obs.shape != (P, D):
                raise ValueError(
                    f"PILCOLoss: start states {self.tensor_keys.observation!r} must have shape "
                    f"(num_paths, obs_dim) = ({P}, {D}), got {tuple(obs.shape)}; pass one per "
                    "path, or none to draw x0 from the task's initial distribution."
                )
            start.set("observation", obs)
        return start

    @property
    def rollout(self) -> str:
        """``"fused"`` or ``"env"``: how this loss rolls out (see ``rollout=``)."""
        return "env" if self._fused is None else "fused"

    def _rollout(self, start: TensorDict) -> TensorDictBase:
        if self._fused is not None:
            return self._fused.rollout(self.horizon, start)
        env = self.model_env
        return env.rollout(
            self.horizon,
            self.actor_network,
            auto_reset=False,
            tensordict=env.reset(start),
            break_when_any_done=False,
        )

    def _violated(self, rollout: TensorDictBase) -> torch.Tensor:
        """The sticky flag ``(P, T, 1)``: violated at or before each step."""
        violated = rollout.get(("next", self.tensor_keys.violated), None)
        if violated is None:
            raise ValueError(
                f"PILCOLoss: mode={self.mode!r} needs ('next', {self.tensor_keys.violated!r}) in "
                "the rollout; wrap the model env as TransformedEnv(env, "
                "SafetyRejection(task.violation)) or set_keys(violated=...)."
            )
        return violated

    def _kept(self, rollout: TensorDictBase) -> torch.Tensor:
        """Bool ``(P,)``: the trajectories the estimate averages."""
        if self.mode != "rejection":
            return torch.ones(rollout.shape[0], dtype=torch.bool, device=rollout.device)
        return ~self._violated(rollout)[:, -1, 0]

    def _returns(self, rollout: TensorDictBase) -> torch.Tensor:
        """``(P,)``: each trajectory's summed ``R``, ended at its first violation in mode
        ``"penalty"`` (a kept trajectory of mode ``"rejection"`` never violates)."""
        rewards = rollout.get(("next", self.tensor_keys.task_reward))
        if self.mode != "none":
            rewards = rewards + rollout.get(("next", self.tensor_keys.penalty))
        if self.mode == "penalty":
            violated = self._violated(rollout)
            before = torch.cat([torch.zeros_like(violated[:, :1]), violated[:, :-1]], dim=1)
            rewards = torch.where(before, 0.0, rewards)
        return rewards.sum(dim=(-2, -1))

    def imagined_returns(
        self, tensordict: TensorDictBase | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One imagined rollout from the start states of ``tensordict`` (as in ``forward``),
        with no redraw: each trajectory's return ``R`` and whether the estimate keeps it.

        With the env's paths and the start states fixed, two policies scored by this meet
        the same functions and starts (common random numbers); run it under ``no_grad`` to
        score without a graph.

        Returns:
            ``returns`` ``(P,)`` in the env's dtype and ``kept`` ``(P,)`` bool (all ``True``
            outside mode ``"rejection"``).
        """
        returns, kept, _ = self._imagine(tensordict)
        return returns, kept

    def _imagine(
        self, tensordict: TensorDictBase | None
    ) -> tuple[torch.Tensor, torch.Tensor, TensorDictBase]:
        """:meth:`imagined_returns` and the rollout they come from."""
        rollout = self._rollout(self._start(tensordict))
        return self._returns(rollout), self._kept(rollout), rollout

    @torch.no_grad()
    def _margin_q05(self, rollout: TensorDictBase) -> torch.Tensor:
        """The 5 % quantile over the trajectories of each one's smallest margin."""
        states = rollout.get(("next", self.tensor_keys.observation))
        return torch.quantile(self._base_env.task.margin(states).amin(dim=(-2, -1)), 0.05)

    def forward(self, tensordict: TensorDictBase | None = None) -> TensorDict:
        base = self._base_env
        returns, kept, rollout = self._imagine(tensordict)
        attempts = 0
        # rejection mode: one host sync per rollout, not per step
        while self.mode == "rejection" and attempts < self.max_resample_attempts:
            if bool(kept.any()):
                break
            attempts += 1
            # a reset redraws the paths itself, or picks other functions of a pool
            if not base.resample_on_reset and base.pool_size == base.num_paths:
                base.resample()
            returns, kept, rollout = self._imagine(None)
        dtype = returns.dtype
        num_kept = kept.sum()
        skipped = self.mode == "rejection" and not bool(kept.any())
        if skipped:
            warnings.warn(
                f"PILCOLoss: every imagined trajectory violated the constraint after "
                f"{attempts} resample attempts; skipping this update (zero loss, no gradient).",
                RuntimeWarning,
                stacklevel=2,
            )
            expected_return = torch.zeros((), dtype=dtype, device=returns.device)
            loss = torch.zeros((), dtype=dtype, device=returns.device, requires_grad=True)
        else:
            expected_return = torch.where(kept, returns, 0.0).sum() / num_kept
            loss = -expected_return
        out = TensorDict(
            loss_objective=loss,
            expected_return=expected_return.detach(),
            frac_rejected=1.0 - num_kept.to(dtype) / kept.numel(),
            resample_attempts=torch.tensor(float(attempts), dtype=dtype, device=returns.device),
            num_kept=num_kept.to(dtype),
            batch_size=[],
        )
        if self._has_margin:  # of the last rollout only: a redraw's margins are not scored
            out.set("margin_q05", self._margin_q05(rollout))
        return out


__all__ = ["PILCOLoss"]
