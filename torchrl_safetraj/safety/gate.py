"""A deployment gate: certify each new policy before it runs on the real system.

The policy search of the paper (Sec. IV) proposes a policy after every model refit and runs it
on the real system. The gate puts a :class:`~torchrl_safetraj.safety.SafetyCertificate`
between the two: the update's policy runs only if the one-sided Clopper-Pearson bound on its
violation probability under the model, from ``N`` rollouts on fresh paths, is at most
``max_violation_prob``. Otherwise the episode runs the last policy that was certified, or,
before any was, the task's backup action (:meth:`~torchrl_safetraj.tasks.base.Task.
backup_action`): an initial policy is not safe by itself.

==========================  ============================================================
``deployed``                what the real episode runs
==========================  ============================================================
``"learned"``               the update's policy: its bound is ``<= max_violation_prob``
``"certified"``             the last policy whose bound was (a copy the gate keeps)
``"backup"``                ``task.backup_action(x)`` at every step (no policy certified)
``"shielded"``              with a ``fallback`` shield, in place of the two above: the
                            update's policy behind the shield (fresh paths of the model)
==========================  ============================================================

A gate that holds the update's policy back runs something the search has seen before, so the
next model learns little from that episode. The shielded fallback runs the update's own
policy and lets a :class:`~torchrl_safetraj.safety.SafetyShield` brake the steps it predicts
unsafe: certified policies run free, and uncertified ones still bring their own data.

The search goes on from the update's policy either way: the gate chooses what runs on the
robot, not what the optimiser starts from. ``max_violation_prob=1`` certifies every policy and
holds none back (every bound is at most 1): a run that records each policy's bound beside its
real violation rate, to measure the bound's coverage (docs/safety.md#calibration).
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_safetraj.safety.certificate import (
    CONFIDENCE,
    ROLLOUTS,
    Certificate,
    SafetyCertificate,
)
from torchrl_safetraj.tasks.base import Task


@dataclass(frozen=True)
class GateDecision:
    """The gate's verdict on one policy: what runs, and the certificate behind it."""

    deployed: str
    certificate: Certificate

    @property
    def bound(self) -> float:
        """The certified upper bound on the update's policy's violation probability."""
        return self.certificate.bound


class DeploymentGate(nn.Module):
    """Certifies the update's policy and decides what the next real episode runs.

    Args:
        actor: the learned policy as a TensorDict module writing the action from the
            observation (its parameters are the ones certified, kept and swapped).
        model: the dynamics model the updates optimise on (the documented contract; refit
            in place between decisions, its paths drawn afresh for each).
        task: the task (``p(x_0)``, the constraint, the backup action).

    Keyword Args:
        max_violation_prob: the largest bound a policy may have to run (``EPS`` in ``(0, 1]``;
            ``1``: certify only).
        rollouts: ``N``, imagined rollouts per certificate.
        confidence: ``1 - delta`` of the bound.
        horizon: ``T`` (default: the task's).
        starts_per_path: ``S`` of the certificate: ``1`` bounds the model's violation
            probability, ``S > 1`` the functions' violation rates
            (:class:`~torchrl_safetraj.safety.SafetyCertificate`).
        dtype: the pipeline dtype (default: the model's).
        sample_kwargs: extra arguments of ``model.sample_paths``.
        fallback: optional :class:`~torchrl_safetraj.safety.SafetyShield` around ``actor``:
            what an episode runs when the update's policy fails its certificate (instead of
            the last certified policy or the backup action); its paths are drawn afresh at
            each decision that deploys it. Steps of the other choices write the shield's
            outputs as :meth:`idle`, so every episode carries the same keys.
        seed: if given, decision ``i`` (from 0) draws its paths and start states, and the
            fallback's paths, from ``torch.manual_seed(seed + i)`` inside
            :func:`torch.random.fork_rng`: the global random stream is left as it was, so a
            run with a gate draws every path of its updates as the same run without one;
            ``None`` draws from the global stream.

    ``forward(tensordict)`` is the policy the real episode runs: what the last
    :meth:`decide` deployed (the actor before any decision). The kept copy and the decision are
    in the module's state (``state_dict``), so a checkpoint resumes with them.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_safetraj.models import GPDynamics
        >>> from torchrl_safetraj.tasks import get_task
        >>> task = get_task("cartpole")
        >>> _ = torch.manual_seed(0)
        >>> obs = 0.1 * torch.randn(40, 4, dtype=torch.float64)
        >>> act = torch.randn(40, 1, dtype=torch.float64)
        >>> data = TensorDict(observation=obs, action=act, batch_size=[40])
        >>> data["next", "observation"] = obs + 0.05 * torch.sin(obs) + 0.01 * act
        >>> gp = GPDynamics(4, 1).fit(data)
        >>> push = TensorDictModule(torch.nn.Linear(4, 1).double(), ["observation"], ["action"])
        >>> _ = push.module.bias.data.fill_(10.0)  # full force to the right: leaves the track
        >>> gate = DeploymentGate(push, gp, task, max_violation_prob=0.05, rollouts=64, horizon=20)
        >>> decision = gate.decide()
        >>> decision.deployed, decision.bound > 0.05  # nothing certified yet: the brake runs
        ('backup', True)
        >>> at = TensorDict(observation=torch.tensor([0.2, 0.0, 0.0, 0.0], dtype=torch.float64))
        >>> gate(at).get("action")  # the brake toward the centre: -20 N/m x 0.2 m
        tensor([-4.], dtype=torch.float64)
    """

    def __init__(
        self,
        actor: TensorDictModuleBase,
        model: nn.Module,
        task: Task,
        *,
        max_violation_prob: float,
        rollouts: int = ROLLOUTS,
        confidence: float = CONFIDENCE,
        horizon: int | None = None,
        starts_per_path: int = 1,
        dtype: torch.dtype | None = None,
        sample_kwargs: dict | None = None,
        fallback: TensorDictModuleBase | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        if isinstance(max_violation_prob, bool) or not (
            isinstance(max_violation_prob, (int, float)) and 0.0 < max_violation_prob <= 1.0
        ):
            raise ValueError(
                "DeploymentGate: max_violation_prob must be a probability in (0, 1], got "
                f"{max_violation_prob!r}; a policy runs if its certified bound is at most it "
                "(1: certify only)."
            )
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise ValueError(f"DeploymentGate: seed must be an int or None, got {seed!r}.")
        self.actor = actor
        self.task = task
        self.max_violation_prob = float(max_violation_prob)
        self.certify = SafetyCertificate(
            model,
            task,
            rollouts=rollouts,
            confidence=confidence,
            horizon=horizon,
            starts_per_path=starts_per_path,
            dtype=dtype,
            sample_kwargs=sample_kwargs,
        )
        self.certified_actor = copy.deepcopy(actor)  # holds the last certified parameters
        self.has_certified = False
        self.deployed = "learned"
        if fallback is not None and not (
            hasattr(fallback, "idle") and hasattr(fallback, "resample")
        ):
            raise ValueError(
                "DeploymentGate: fallback must be a SafetyShield around the actor (with idle() "
                f"and resample()), got {type(fallback).__name__}."
            )
        self.fallback = fallback
        self.seed = seed
        self.decisions = 0  # decisions made, the offset of the next one's seed
        self.in_keys = actor.in_keys if fallback is None else fallback.in_keys
        self.out_keys = actor.out_keys if fallback is None else fallback.out_keys

    def decide(self) -> GateDecision:
        """Certifies the actor's current parameters under the model (fresh paths), keeps a copy
        if they pass, and sets what :meth:`forward` runs until the next decision."""
        with self._draws():
            certificate = self.certify(self.actor)
            if certificate.bound <= self.max_violation_prob:
                self.certified_actor.load_state_dict(self.actor.state_dict())
                self.has_certified = True
                self.deployed = "learned"
            elif self.fallback is not None:
                self.fallback.resample()
                self.deployed = "shielded"
            else:
                self.deployed = "certified" if self.has_certified else "backup"
        self.decisions += 1
        return GateDecision(self.deployed, certificate)

    @contextlib.contextmanager
    def _draws(self) -> Iterator[None]:
        """The random stream of one decision: ``seed + i`` of its own, or the global one."""
        if self.seed is None:
            yield
            return
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed + self.decisions)
            yield

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.deployed == "shielded":  # a Python string, set once per episode
            return self.fallback(tensordict)
        if self.deployed == "learned":
            tensordict = self.actor(tensordict)
        elif self.deployed == "certified":
            tensordict = self.certified_actor(tensordict)
        else:
            observation = tensordict.get(self.actor.in_keys[0])
            tensordict.set(self.actor.out_keys[0], self.task.backup_action(observation))
        return self.idle(tensordict)

    def idle(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The fallback shield's outputs of a step it did not decide on (none without one)."""
        return tensordict if self.fallback is None else self.fallback.idle(tensordict)

    def get_extra_state(self) -> dict:
        return {
            "has_certified": self.has_certified,
            "deployed": self.deployed,
            "decisions": self.decisions,
        }

    def set_extra_state(self, state: dict) -> None:
        self.has_certified, self.deployed = state["has_certified"], state["deployed"]
        self.decisions = state["decisions"]


__all__ = ["DeploymentGate", "GateDecision"]
