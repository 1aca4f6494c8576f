"""A runtime safety shield for the real system: a short look-ahead on the world model at every
step, the task's backup action when a violation is likely (issue 35, item 4).

The paper keeps safety inside the policy search (Sec. IV-B, IV-C): violating imagined
trajectories are penalised or dropped, and nothing watches the real episode. The shield adds
that watch with the same function samples. Each path is a fixed function (Eq. 7), so ``M``
paths rolled ``H`` steps ahead from the current real state under the policy are ``M``
independent trajectories of the model, and the fraction that violates is a binomial estimate
of the model's probability of a violation within ``H`` steps (as in
:class:`~torchrl_safetraj.safety.SafetyCertificate`, from one state instead of ``p(x_0)``):

=====================================  ==================================================
symbol                                 here
=====================================  ==================================================
:math:`x_t`, :math:`u_t = \\pi(x_t)`    the real ``"observation"`` and the policy's action
:math:`\\hat x_{j,k}`, ``k = 1 .. H``   path ``j``'s imagined states from
                                       :math:`\\hat x_{j,0} = x_t`:
                                       :math:`\\hat x_{j,k+1} = \\hat x_{j,k} +
                                       f_j(\\hat x_{j,k}, \\hat u_{j,k})` with
                                       :math:`\\hat u_{j,0} = u_t`,
                                       :math:`\\hat u_{j,k} = \\pi(\\hat x_{j,k})`
:math:`\\hat p_t`                       ``"violation_prob"``: the fraction of the ``M``
                                       paths with ``task.violation`` at some ``k``
emitted action                         ``task.backup_action(x_t)`` if
                                       :math:`\\hat p_t >` ``threshold``, else :math:`u_t`
=====================================  ==================================================

The estimate is the model's: it protects the real system only as far as the model is
calibrated where the policy goes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import Tensor, nn

from torchrl_safetraj.models.world_model import PathwiseWorldModel
from torchrl_safetraj.safety._checks import check_count
from torchrl_safetraj.tasks.base import Task

#: the shield's defaults: look-ahead steps ``H``, paths ``M`` and threshold.
HORIZON, NUM_PATHS, THRESHOLD = 10, 64, 0.05


class SafetyShield(TensorDictModuleBase):
    """A policy wrapped in an ``H``-step look-ahead on ``M`` function samples of a world model.

    At every call it computes the policy's action, rolls the model ``H`` steps ahead from the
    observed state on ``M`` paths (the policy's action first, then the policy on the imagined
    states), and replaces the action by ``task.backup_action(observation)`` wherever the
    fraction of paths that violate the constraint within ``H`` steps exceeds ``threshold``.
    The choice is a ``torch.where``, row by row, with no branch on values.

    Args:
        policy: the policy, a TensorDict module writing the action key from the observation
            key; in the look-ahead it sees imagined states only (under the observation key,
            in the pipeline dtype), so its action must depend on the observation alone.
        model: a dynamics model of the documented contract (``predict`` and
            ``sample_paths(P, *, dtype=...)``): :class:`~torchrl_safetraj.models.GPDynamics`,
            :class:`~torchrl_safetraj.models.EnsembleDynamics` or a user's own. Its paths are
            drawn into a world model of the shield's own (the :attr:`world_model`
            submodule), so a training run's draw is untouched.
        task: the task (its state dimension, its ``violation`` and its ``backup_action``).

    Keyword Args:
        horizon: ``H``, look-ahead steps.
        num_paths: ``M``, function samples per look-ahead; ``violation_prob`` is a multiple
            of ``1 / M``.
        threshold: the backup action replaces the policy's where ``violation_prob >
            threshold``; ``0`` intervenes whenever one path violates, ``1`` never. The
            default, ``0.05``, is the risk the certificate's default confidence (0.95)
            admits.
        dtype: the pipeline dtype of the look-ahead (default: the model's); observations
            and actions are cast to it at the shield's boundary.
        sample_kwargs: extra arguments of ``model.sample_paths`` (e.g. ``num_features``).

    When paths are drawn: at the first call, and at every :meth:`resample`; in between the
    ``M`` paths stay fixed, so within an episode the shield's decision is a deterministic
    function of the state (no chatter from Monte Carlo noise between steps). Call
    :meth:`resample` at the start of each real episode, and always after the model is
    refitted: paths drawn before a fit keep the old posterior.

    Reads the policy's ``in_keys`` and the observation ``(*batch, D)``; writes the action
    ``(*batch, U)`` (the policy's or the backup, in the policy's dtype), ``"shield_intervened"``
    bool ``(*batch, 1)`` and ``"violation_prob"`` ``(*batch, 1)`` in the pipeline dtype (keys
    configurable with :meth:`set_keys`). A batch of states shares the ``M`` paths. Runs under
    ``torch.no_grad``. The counts of interventions and of shielded states are buffers
    (:attr:`interventions`, :attr:`steps`, :meth:`reset_counts`), so they move with
    ``.to()`` and are saved by ``state_dict()``.

    Raises:
        ValueError: for ``horizon`` or ``num_paths`` below 1, a ``threshold`` outside
            ``[0, 1]`` or a policy that is not a TensorDict module; at a call, for an
            observation whose last dimension is not the task's ``D`` or a policy that wrote
            no action key.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_safetraj.models import GPDynamics
        >>> from torchrl_safetraj.tasks import get_task
        >>> from torchrl_safetraj.tasks.cartpole import CartPoleParams, cartpole_step
        >>> task = get_task("cartpole")
        >>> _ = torch.manual_seed(0)
        >>> obs = torch.rand(80, 4, dtype=torch.float64) * torch.tensor([1.0, 6.0, 6.0, 6.0]) - 0.5
        >>> act = 4 * torch.rand(80, 1, dtype=torch.float64) - 2
        >>> data = TensorDict(observation=obs, action=act, batch_size=[80])
        >>> data["next", "observation"] = cartpole_step(obs, act, CartPoleParams())
        >>> gp = GPDynamics(4, 1).fit(data)
        >>> still = TensorDictModule(lambda x: torch.zeros_like(x[..., :1]), ["observation"],
        ...                          ["action"])
        >>> shield = SafetyShield(still, gp, task, horizon=10, num_paths=16)
        >>> at_rest = shield(TensorDict(observation=torch.zeros(4, dtype=torch.float64)))
        >>> at_rest["shield_intervened"], at_rest["violation_prob"]
        (tensor([False]), tensor([0.], dtype=torch.float64))
        >>> speeding = torch.tensor([0.3, 0.0, 2.0, 0.0], dtype=torch.float64)  # to x = 0.5
        >>> out = shield(TensorDict(observation=speeding))
        >>> out["shield_intervened"], out["violation_prob"]
        (tensor([True]), tensor([1.], dtype=torch.float64))
        >>> bool(out["action"] == task.backup_action(speeding)), shield.interventions
        (True, 1)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (set with :meth:`SafetyShield.set_keys`).

        Attributes:
            observation: the real state the shield looks ahead from, and under which the
                policy reads imagined states. Defaults to ``"observation"``.
            action: the policy's action, which the shield overwrites. Defaults to
                ``"action"``.
            intervened: whether the backup action was emitted. Defaults to
                ``"shield_intervened"``.
            violation_prob: the predicted violation probability. Defaults to
                ``"violation_prob"``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        intervened: NestedKey = "shield_intervened"
        violation_prob: NestedKey = "violation_prob"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        policy: TensorDictModuleBase,
        model: nn.Module,
        task: Task,
        *,
        horizon: int = HORIZON,
        num_paths: int = NUM_PATHS,
        threshold: float = THRESHOLD,
        dtype: torch.dtype | None = None,
        sample_kwargs: dict | None = None,
    ) -> None:
        super().__init__()
        check_count(
            "SafetyShield", "horizon", horizon, fix="; pass the look-ahead's steps, e.g. 10"
        )
        check_count(
            "SafetyShield", "num_paths", num_paths, fix="; pass the paths per look-ahead, e.g. 64"
        )
        if isinstance(threshold, bool) or not (
            isinstance(threshold, (int, float)) and 0.0 <= threshold <= 1.0
        ):
            raise ValueError(
                f"SafetyShield: threshold must be a probability in [0, 1], got {threshold!r}; "
                "the backup action replaces the policy's where the predicted violation "
                "probability exceeds it (0: whenever a path violates, 1: never)."
            )
        if not TensorDictModuleBase.is_tdmodule_compatible(policy):
            raise ValueError(
                f"SafetyShield: policy must be a TensorDict module (with in_keys and out_keys) "
                f"writing the action, got {type(policy).__name__}; wrap a tensor policy in "
                "TensorDictModule(policy, in_keys=['observation'], out_keys=['action'])."
            )
        self.policy = policy
        self.world_model = PathwiseWorldModel(model, dtype=dtype, sample_kwargs=sample_kwargs)
        self.task = task
        self.horizon = horizon
        self.num_paths = num_paths
        self.threshold = float(threshold)
        self.register_buffer("intervention_count", torch.zeros((), dtype=torch.int64))
        self.register_buffer("step_count", torch.zeros((), dtype=torch.int64))
        self.tensor_keys = self._AcceptedKeys()
        self._set_in_out_keys()

    def set_keys(self, **kwargs: NestedKey | None) -> None:
        """Sets tensordict key names (``None`` restores a default); see :class:`_AcceptedKeys`.

        Raises:
            ValueError: for a name that is not an accepted key.
        """
        fields = self._AcceptedKeys.__dataclass_fields__
        for name, value in kwargs.items():
            if name not in fields:
                raise ValueError(
                    f"SafetyShield.set_keys: {name!r} is not an accepted key; the keys are "
                    f"{list(fields)}."
                )
            setattr(
                self.tensor_keys,
                name,
                getattr(self.default_keys(), name) if value is None else value,
            )
        self._set_in_out_keys()

    def _set_in_out_keys(self) -> None:
        keys = self.tensor_keys
        policy_in = [unravel_key(k) for k in self.policy.in_keys]
        policy_out = [unravel_key(k) for k in self.policy.out_keys]
        action = unravel_key(keys.action)
        observation = unravel_key(keys.observation)
        self.in_keys = policy_in + [observation] * (observation not in policy_in)
        extra = [unravel_key(keys.intervened), unravel_key(keys.violation_prob)]
        self.out_keys = policy_out + [k for k in extra if k not in policy_out]
        # a plain tensor module of the observation is called without a TensorDict per step
        self._plain = isinstance(self.policy, TensorDictModule) and (policy_in, policy_out) == (
            [observation],
            [action],
        )

    @property
    def interventions(self) -> int:
        """How many states got the backup action since construction or :meth:`reset_counts`."""
        return int(self.intervention_count)

    @property
    def steps(self) -> int:
        """How many states the shield decided on (each row of a batch counts)."""
        return int(self.step_count)

    def reset_counts(self) -> None:
        """Sets :attr:`interventions` and :attr:`steps` to zero."""
        self.intervention_count.zero_()
        self.step_count.zero_()

    def idle(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the shield's outputs of a step it did not decide on (another policy acted,
        e.g. a random warm-up): not intervened, probability 0, shaped like the action's rows."""
        keys = self.tensor_keys
        action = tensordict.get(keys.action)
        shape = (*action.shape[:-1], 1)
        tensordict.set(keys.intervened, torch.zeros(shape, dtype=torch.bool, device=action.device))
        dtype = self.world_model.dtype or action.dtype
        return tensordict.set(
            keys.violation_prob, torch.zeros(shape, dtype=dtype, device=action.device)
        )

    def resample(self) -> None:
        """Draws ``M`` fresh paths of the model (its current fit) for the look-ahead."""
        self.world_model.resample(self.num_paths)

    def _act(self, observation: Tensor) -> Tensor:
        """The policy's action at imagined states ``(R, D)``, ``(R, U)`` in their dtype."""
        if self._plain:
            action = self.policy.module(observation)
        else:
            td = TensorDict(
                {self.tensor_keys.observation: observation}, batch_size=observation.shape[:1]
            )
            action = self.policy(td).get(self.tensor_keys.action)
        return action.to(observation.dtype)

    @torch.no_grad()
    def violation_probability(self, observation: Tensor, action: Tensor) -> Tensor:
        """The fraction of the ``M`` paths that violate within ``H`` steps from ``observation``
        ``(*batch, D)`` when the first action is ``action`` ``(*batch, U)`` and the policy's
        after; ``(*batch, 1)`` in the pipeline dtype. Draws paths first if none are drawn."""
        if self.world_model.paths is None:
            self.resample()
        M, D, U = self.num_paths, self.task.obs_dim, self.task.action_dim
        dtype, batch = self.world_model.dtype, observation.shape[:-1]
        rows = batch.numel() * M
        x = observation.to(dtype).unsqueeze(-2).expand(*batch, M, D).reshape(rows, D)
        u = action.to(dtype).unsqueeze(-2).expand(*batch, M, U).reshape(rows, U)
        step = self.world_model.bind(torch.arange(M, device=x.device).repeat(batch.numel()))
        states = []
        for k in range(self.horizon):
            if k:
                u = self._act(x)
            x = step(x, u)
            states.append(x)
        violated = self.task.violation(torch.stack(states, dim=-2)).any(dim=-2)  # (rows, 1)
        return violated.reshape(*batch, M).to(dtype).mean(dim=-1, keepdim=True)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        observation = tensordict.get(keys.observation)
        if observation.shape[-1:] != (self.task.obs_dim,):
            raise ValueError(
                f"SafetyShield: {keys.observation!r} must have shape (*batch, "
                f"{self.task.obs_dim}) like the task {self.task.name!r}'s state, got "
                f"{tuple(observation.shape)}; pass the full state, or set_keys(observation=...) "
                "to the key that holds it."
            )
        tensordict = self.policy(tensordict)
        action = tensordict.get(keys.action, None)
        if action is None:
            raise ValueError(
                f"SafetyShield: the policy wrote no {keys.action!r} (it writes "
                f"{list(self.policy.out_keys)}); set_keys(action=...) to the key it writes."
            )
        probability = self.violation_probability(observation, action)
        intervened = probability > self.threshold
        backup = self.task.backup_action(observation).to(action)
        tensordict.set(keys.action, torch.where(intervened, backup, action))
        tensordict.set(keys.intervened, intervened)
        tensordict.set(keys.violation_prob, probability)
        self.intervention_count += intervened.sum()
        self.step_count += intervened.numel()
        return tensordict


__all__ = ["SafetyShield"]
