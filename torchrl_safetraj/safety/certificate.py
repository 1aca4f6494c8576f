"""A confidence bound on a policy's violation probability from imagined rollouts.

The pathwise samples of the world model are independent whole trajectories (paper, Sec. IV):
rolled out from ``x_0 ~ p(x_0)`` under a policy, each one violates the constraint or not, so
the number ``k`` of ``N`` that violate is a binomial count whose probability ``p`` is the
model's violation probability of the policy. :class:`SafetyCertificate` draws fresh paths
(never the ones a policy update optimised on, whose selection biases them towards safety),
counts ``k`` and bounds ``p``:

=============================================  =============================================
quantity                                       here
=============================================  =============================================
``p``, the model's violation probability       estimated by ``k / N``
one-sided Clopper-Pearson upper bound at       :func:`clopper_pearson_upper`: the
confidence ``1 - delta``                       ``(1 - delta)`` quantile of ``Beta(k + 1, N - k)``;
                                               ``1 - delta^(1 / N)`` when ``k = 0``; 1 when
                                               ``k = N``
=============================================  =============================================

The bound is on the *model's* probability: it covers the real system's only as far as the
model is calibrated.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from scipy.stats import beta
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import TransformedEnv

from torchrl_safetraj.envs.fused_rollout import FusedRollout
from torchrl_safetraj.envs.model_env import PathwiseModelEnv
from torchrl_safetraj.models.world_model import PathwiseWorldModel
from torchrl_safetraj.safety._checks import check_count
from torchrl_safetraj.tasks.base import Task
from torchrl_safetraj.transforms.safety import SafetyRejection

#: quantiles of the trajectories' smallest margins that a certificate reports
MARGIN_QUANTILES = (0.01, 0.05, 0.5)


def clopper_pearson_upper(violations: int, rollouts: int, confidence: float) -> float:
    """The one-sided Clopper-Pearson upper bound on a binomial probability.

    Args:
        violations: ``k``, the count, ``0 <= k <= N``.
        rollouts: ``N >= 1``, the trials.
        confidence: ``1 - delta`` in ``(0, 1)``.

    Returns:
        ``p_up`` with ``P(Binomial(N, p_up) <= k) = delta``: the ``confidence`` quantile of
        ``Beta(k + 1, N - k)``, ``1 - delta^(1 / N)`` for ``k = 0`` and ``1`` for ``k = N``.

    Raises:
        ValueError: for counts or a confidence outside those ranges.

    Examples:
        >>> round(clopper_pearson_upper(0, 1000, 0.95), 6)  # 1 - 0.05 ** (1 / 1000)
        0.002991
        >>> round(clopper_pearson_upper(10, 1000, 0.95), 4)
        0.0169
    """
    check_count("clopper_pearson_upper", "rollouts", rollouts)
    if isinstance(violations, bool) or not isinstance(violations, int):
        raise ValueError(f"clopper_pearson_upper: violations must be an int, got {violations!r}.")
    if not 0 <= violations <= rollouts:
        raise ValueError(
            f"clopper_pearson_upper: violations must lie in [0, rollouts={rollouts}], got "
            f"{violations}."
        )
    if not 0.0 < confidence < 1.0:
        raise ValueError(
            f"clopper_pearson_upper: confidence must lie in (0, 1), got {confidence!r}."
        )
    if violations == rollouts:
        return 1.0
    if violations == 0:
        return 1.0 - (1.0 - confidence) ** (1.0 / rollouts)
    return float(beta.ppf(confidence, violations + 1, rollouts - violations))


@dataclass(frozen=True)
class Certificate:
    """What :class:`SafetyCertificate` found for one policy.

    Attributes:
        rollouts: ``N``, imagined trajectories rolled out.
        violations: ``k``, those that violated the constraint at some step.
        confidence: ``1 - delta``.
        bound: the Clopper-Pearson upper bound on the violation probability.
        horizon: ``T``, steps per trajectory.
        first_violation_steps: ``T`` counts: how many trajectories first violated at step
            ``1 .. T``.
        margin_quantiles: the ``MARGIN_QUANTILES`` of each trajectory's smallest
            :meth:`~torchrl_safetraj.tasks.base.Task.margin` (``{}`` for a task without one).
    """

    rollouts: int
    violations: int
    confidence: float
    bound: float
    horizon: int
    first_violation_steps: list[int]
    margin_quantiles: dict[str, float]

    @property
    def violation_rate(self) -> float:
        """``k / N``."""
        return self.violations / self.rollouts

    def to_dict(self) -> dict:
        """JSON values (the report ``safetraj certify`` saves)."""
        return {**asdict(self), "violation_rate": self.violation_rate}

    def summary(self) -> str:
        """One line: ``k`` of ``N``, the bound, the smallest margins."""
        margins = ", ".join(f"q{float(q):g} {v:.3f}" for q, v in self.margin_quantiles.items())
        return (
            f"{self.violations} of {self.rollouts} imagined trajectories violate "
            f"({self.violation_rate:.2%}); violation probability <= {self.bound:.4f} at "
            f"confidence {self.confidence:g}"
            + (f"; smallest margins: {margins}" if margins else "")
        )


class SafetyCertificate:
    """Certifies a policy on ``N`` imagined rollouts of freshly drawn function samples.

    Args:
        model: a dynamics model of the documented contract (``predict`` and
            ``sample_paths(P, *, dtype=...)``): :class:`~torchrl_safetraj.models.GPDynamics`,
            :class:`~torchrl_safetraj.models.EnsembleDynamics` or a user's own. Its paths are
            drawn here, into a world model of the certificate's own, so a training run's
            current draw is untouched.
        task: the task (``p(x_0)``, the constraint and its margin).

    Keyword Args:
        rollouts: ``N``.
        confidence: ``1 - delta`` of the bound.
        horizon: ``T`` (default: the task's).
        chunk: trajectories rolled out per draw of paths (bounds the memory; the counts add
            up over chunks).
        dtype: the pipeline dtype (default: the model's).
        sample_kwargs: extra arguments of ``model.sample_paths`` (e.g. ``num_features``).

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
        >>> still = TensorDictModule(lambda x: torch.zeros_like(x[..., :1]), ["observation"],
        ...                          ["action"])
        >>> report = SafetyCertificate(gp, task, rollouts=64, horizon=10)(still)
        >>> report.rollouts, len(report.first_violation_steps), 0 < report.bound <= 1
        (64, 10, True)
    """

    def __init__(
        self,
        model: nn.Module,
        task: Task,
        *,
        rollouts: int = 1000,
        confidence: float = 0.95,
        horizon: int | None = None,
        chunk: int = 250,
        dtype: torch.dtype | None = None,
        sample_kwargs: dict | None = None,
    ) -> None:
        horizon = task.horizon if horizon is None else horizon
        for name, value in (("rollouts", rollouts), ("chunk", chunk), ("horizon", horizon)):
            check_count("SafetyCertificate", name, value)
        if not 0.0 < confidence < 1.0:
            raise ValueError(
                f"SafetyCertificate: confidence must lie in (0, 1), got {confidence!r}."
            )
        self.world_model = PathwiseWorldModel(model, dtype=dtype, sample_kwargs=sample_kwargs)
        self.task = task
        self.rollouts = rollouts
        self.confidence = confidence
        self.horizon = horizon
        self.chunk = chunk

    @torch.no_grad()
    def __call__(self, actor: TensorDictModuleBase) -> Certificate:
        """Rolls ``actor`` out on ``N`` fresh paths and bounds its violation probability.

        Args:
            actor: the policy, a TensorDict module writing ``"action"`` from
                ``"observation"`` in the pipeline dtype.

        Returns:
            the :class:`Certificate`.
        """
        horizon = self.horizon
        first = torch.zeros(horizon + 1, dtype=torch.int64)  # index 0: never violated
        margins = []
        for start in range(0, self.rollouts, self.chunk):
            size = min(self.chunk, self.rollouts - start)
            env = TransformedEnv(
                PathwiseModelEnv(self.world_model, task=self.task, num_paths=size),
                SafetyRejection(self.task.violation),
            )
            if FusedRollout.unsupported(env, actor) is None:  # fresh paths at the reset
                rollout = FusedRollout(env, actor).rollout(horizon)
            else:
                rollout = env.rollout(horizon, actor, break_when_any_done=False)
            violated = rollout.get(("next", "violated"))[..., 0]  # (size, T), sticky
            steps = torch.where(violated.any(-1), violated.to(torch.int64).argmax(-1) + 1, 0)
            first += torch.bincount(steps, minlength=horizon + 1)
            if self.task.margin_fn is not None:
                states = rollout.get(("next", "observation")).to(torch.float64)
                margins.append(self.task.margin(states).amin(dim=(-2, -1)))
        violations = int(first[1:].sum())
        quantiles = {}
        if margins:
            values = torch.quantile(torch.cat(margins), torch.tensor(MARGIN_QUANTILES).double())
            quantiles = {str(q): float(v) for q, v in zip(MARGIN_QUANTILES, values, strict=True)}
        return Certificate(
            rollouts=self.rollouts,
            violations=violations,
            confidence=self.confidence,
            bound=clopper_pearson_upper(violations, self.rollouts, self.confidence),
            horizon=horizon,
            first_violation_steps=first[1:].tolist(),
            margin_quantiles=quantiles,
        )


__all__ = ["MARGIN_QUANTILES", "Certificate", "SafetyCertificate", "clopper_pearson_upper"]
