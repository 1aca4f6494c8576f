"""An imagined rollout in one torch loop: ``env.rollout`` of a model env, without its machinery.

=====================  ========================================================
symbol (paper)         here
=====================  ========================================================
:math:`x_{i,0}`        ``env.reset(tensordict)``: start states, path ids and the
                       reset's flags, exactly as the TorchRL rollout draws them
:math:`u_{i,t}`        ``policy(x_{i,t})``, the actor's module on the state tensor (its
                       ``bind()`` where it has one, e.g. ``RBFPolicy.bind``)
:math:`x_{i,t+1}`      ``x_{i,t} + f_{path_id}(x_{i,t}, u_{i,t})`` (Eq. 7), the world
                       model's ``bind(path_id)``: the rows' paths are gathered once
:math:`r, c`           the task's reward and penalty of all ``P T`` next states in one call
violation              the constraint of all next states in one call; ``"violated"`` is
                       its running ``or`` from the reset's flag (Sec. IV-D)
=====================  ========================================================

A TorchRL rollout of :class:`~torchrl_safetraj.envs.model_env.PathwiseModelEnv` builds a
TensorDict, checks specs and runs every transform at each of the ``T`` steps, and scores each
state as it comes. Here only the dynamics are stepwise; scores and flags depend on the state
alone, so they are computed once over the stacked ``(P, T, D)`` states. The result is the same
TensorDict, key for key and value for value, as ``env.rollout(T, actor, auto_reset=False,
tensordict=env.reset(td), break_when_any_done=False)`` (tested), at a fraction of the cost.

Supported stacks: a ``PathwiseModelEnv`` under any number of
:class:`~torchrl_safetraj.transforms.SafetyRejection` (``terminate=False``) and
:class:`~torchrl_safetraj.transforms.GradientDecay` transforms, and an actor whose ``in_keys``
are among ``"observation"`` and ``"path_id"`` and which writes ``"action"``.
:meth:`FusedRollout.unsupported` names what else a stack holds; the caller then uses the
TorchRL rollout.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import unravel_key
from torch import Tensor, nn
from torchrl.envs import Compose, EnvBase, TransformedEnv

from torchrl_safetraj.envs.model_env import PathwiseModelEnv
from torchrl_safetraj.transforms.gradient import GradientDecay
from torchrl_safetraj.transforms.safety import SafetyRejection

_ACTOR_KEYS = ("observation", "path_id")


def unwrap(env: EnvBase) -> tuple[EnvBase, list]:
    """The base env under ``env`` and every transform stacked on it, innermost first."""
    transforms, stack = [], []
    while isinstance(env, TransformedEnv):
        stack.append(env.transform)
        env = env.base_env
    while stack:
        transform = stack.pop()
        if isinstance(transform, Compose):
            stack.extend(reversed(transform.transforms))
        else:
            transforms.append(transform)
    return env, transforms


class FusedRollout:
    """``env.rollout`` of a pathwise model env as one loop over the dynamics.

    Args:
        env: a :class:`~torchrl_safetraj.envs.model_env.PathwiseModelEnv`, possibly in a
            ``TransformedEnv`` of ``SafetyRejection`` / ``GradientDecay`` transforms.
        actor: the policy, a TensorDict module reading ``"observation"`` (and optionally
            ``"path_id"``) and writing ``"action"``.

    Keyword Args:
        compile_policy: run the actor's module through ``torch.compile`` (its forward and
            backward become a few fused kernels instead of some 30 small ones per step; the
            first call of each kind, with and without gradients, compiles for several
            seconds). If compiling fails the policy runs eagerly, with one warning.

    Raises:
        ValueError: if the stack holds anything else (:meth:`unsupported` says what).

    ``rollout(horizon, tensordict)`` resets the env from ``tensordict`` (its start states;
    ``None`` draws them), runs ``horizon`` steps and returns the rollout TensorDict of batch
    size ``(P, T)``, differentiable in the actor's parameters like the TorchRL one.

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
        >>> data["next", "observation"] = obs + 0.1 * torch.sin(obs) + 0.01 * act
        >>> gp = GPDynamics(4, 1).fit(data)
        >>> env = TransformedEnv(
        ...     PathwiseModelEnv(
        ...         PathwiseWorldModel(gp), task=task, num_paths=8, resample_on_reset=False
        ...     ),
        ...     SafetyRejection(task.violation),
        ... )
        >>> policy = RBFPolicy.for_task(task, num_centers=10, init_weight_std=1.0).double()
        >>> actor = TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])
        >>> start = TensorDict(observation=task.initial_distribution(dtype=torch.float64).sample((8,)),
        ...                    batch_size=[8])
        >>> fused = FusedRollout(env, actor).rollout(10, start.clone())
        >>> reference = env.rollout(10, actor, auto_reset=False, tensordict=env.reset(start.clone()),
        ...                         break_when_any_done=False)
        >>> fused.batch_size, bool((fused == reference).all())
        (torch.Size([8, 10]), True)
    """

    def __init__(
        self, env: EnvBase, actor: TensorDictModuleBase, *, compile_policy: bool = False
    ) -> None:
        problem = self.unsupported(env, actor)
        if problem is not None:
            raise ValueError(f"FusedRollout: {problem}; roll it out with env.rollout instead.")
        self.env = env
        self.actor = actor
        self.base_env, transforms = unwrap(env)
        self._rejections = [t for t in transforms if isinstance(t, SafetyRejection)]
        self._decays = [t for t in transforms if isinstance(t, GradientDecay)]
        plain = (
            isinstance(actor, TensorDictModule)
            and [unravel_key(k) for k in actor.in_keys] == ["observation"]
            and [unravel_key(k) for k in actor.out_keys] == ["action"]
        )
        self._policy = None
        if plain:
            self._policy = CompiledOrEager(actor.module) if compile_policy else actor.module

    @staticmethod
    def unsupported(env: EnvBase, actor: TensorDictModuleBase) -> str | None:
        """Why ``FusedRollout(env, actor)`` cannot stand for the TorchRL rollout, or ``None``."""
        base, transforms = unwrap(env)
        if not isinstance(base, PathwiseModelEnv):
            return f"the base env is a {type(base).__name__}, not a PathwiseModelEnv"
        for transform in transforms:
            if isinstance(transform, SafetyRejection):
                if transform.terminate or unravel_key(transform.in_keys[0]) != "observation":
                    return "a SafetyRejection with terminate=True or another in_key"
            elif isinstance(transform, GradientDecay):
                if [unravel_key(k) for k in transform.in_keys] != ["observation"]:
                    return "a GradientDecay of keys other than 'observation'"
            else:
                return f"the transform {type(transform).__name__}"
        in_keys = [unravel_key(k) for k in getattr(actor, "in_keys", [])]
        out_keys = [unravel_key(k) for k in getattr(actor, "out_keys", [])]
        if any(key not in _ACTOR_KEYS for key in in_keys) or "action" not in out_keys:
            return (
                f"an actor reading {in_keys} and writing {out_keys} (it may read only "
                f"{list(_ACTOR_KEYS)} and must write 'action')"
            )
        return None

    def _actions(self, dtype: torch.dtype) -> Callable[[Tensor, Tensor], Tensor]:
        """One rollout's ``(state, path_id) -> action``: a policy module's ``bind(dtype)``
        where it has one (its parameter-only work done once for the ``T`` steps)."""
        if self._policy is None:
            actor = self.actor

            def act(obs: Tensor, path_id: Tensor) -> Tensor:
                td = TensorDict(observation=obs, path_id=path_id, batch_size=obs.shape[:1])
                return actor(td).get("action")

            return act
        bind = getattr(self._policy, "bind", None)
        policy = self._policy if bind is None else bind(dtype)
        return lambda obs, path_id: policy(obs)

    def _decay(self, obs: Tensor) -> Tensor:
        for transform in self._decays:
            frozen = obs.detach()
            obs = frozen + transform.decay * (obs - frozen)
        return obs

    def rollout(self, horizon: int, tensordict: TensorDictBase | None = None) -> TensorDictBase:
        """Resets from ``tensordict`` and rolls out ``horizon`` steps; see the class."""
        base = self.base_env
        reset = self.env.reset(tensordict)
        obs, path_id = reset.get("observation"), reset.get("path_id")
        step = base.dynamics(path_id)
        act = self._actions(obs.dtype)
        actions, raw_next, next_states = [], [], []
        for _ in range(horizon):
            action = act(obs, path_id)
            following = step(obs, action)
            obs = self._decay(following)
            actions.append(action)
            raw_next.append(following)
            next_states.append(obs)
        return self._assemble(reset, actions, raw_next, next_states)

    def _assemble(self, reset, actions, raw_next, next_states) -> TensorDictBase:
        """The ``(P, T)`` rollout TensorDict: scores and flags of all states at once."""
        base = self.base_env
        P, T = base.num_paths, len(actions)
        raw = torch.stack(raw_next, dim=1)  # (P, T, D): what the env scores and flags
        # the decayed states (equal in value) carry the gradient the next steps saw
        next_obs = torch.stack(next_states, dim=1) if self._decays else raw
        scores = base._scores(raw)
        reward = scores["task_reward"]
        if base.include_penalty:
            reward = reward + scores["penalty"]
        done = torch.zeros(P, T, 1, dtype=torch.bool, device=base.device)
        following = TensorDict(
            observation=next_obs,
            path_id=reset.get("path_id").unsqueeze(1).expand(P, T),
            reward=reward,
            **scores,
            done=done,
            terminated=done.clone(),
            batch_size=[P, T],
            device=base.device,
        )
        current = TensorDict(
            observation=_shift(reset.get("observation"), next_obs),  # x_t = x'_{t-1}
            action=torch.stack(actions, dim=1),
            path_id=following.get("path_id"),
            **{key: _shift(reset.get(key), scores[key]) for key in scores},
            done=done.clone(),
            terminated=done.clone(),
            batch_size=[P, T],
            device=base.device,
        )
        for transform in self._rejections:
            violation_key, violated_key, cost_key = transform.out_keys
            violation = transform._violation(raw)
            violated = torch.cummax(violation | reset.get(violated_key).unsqueeze(1), dim=1)[0]
            following.update(
                {
                    violation_key: violation,
                    violated_key: violated,
                    cost_key: violation.to(raw.dtype),
                }
            )
            for key in (violation_key, violated_key, cost_key):
                current.set(key, _shift(reset.get(key), following.get(key)))
        current.set("next", following)
        return current


class CompiledOrEager:
    """``torch.compile(module)``, or ``module`` itself once compiling has failed (one warning).

    A failure to compile (no C++ compiler, an unsupported op, a backend error) surfaces at the
    first call of each new graph; the call is then repeated eagerly, so an error of the module
    itself is raised by the eager call as it would be without compiling.
    """

    def __init__(self, module: nn.Module) -> None:
        self.module = module
        self._compiled = torch.compile(module, dynamic=False)

    def __call__(self, *args: Tensor) -> Tensor:
        if self._compiled is None:
            return self.module(*args)
        try:
            return self._compiled(*args)
        except Exception as err:  # noqa: BLE001 - any compiler failure means: run eagerly
            self._compiled = None
            warnings.warn(
                f"torch.compile of {type(self.module).__name__} failed ({type(err).__name__}: "
                f"{str(err).splitlines()[0] if str(err) else ''}); it runs eagerly from now on.",
                RuntimeWarning,
                stacklevel=2,
            )
            return self.module(*args)


def _shift(first: Tensor, later: Tensor) -> Tensor:
    """``(P, T, ...)``: ``first`` ``(P, ...)`` at step 0, then ``later[:, :-1]``."""
    return torch.cat([first.unsqueeze(1), later[:, :-1]], dim=1)


__all__ = ["FusedRollout", "unwrap"]
