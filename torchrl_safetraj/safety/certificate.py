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

That bound is on the *model's* probability, the chance that a trajectory of a function drawn
from the posterior violates. The real system is one function: from a narrow ``p(x_0)`` it
violates from nearly every start or from nearly none, so a posterior that puts 30 % of its
functions on the violating side gives ``p = 0.3`` for a system whose real rate is 0 or 1.
With ``starts_per_path = S > 1`` the certificate bounds the real system's rate instead, as far
as the posterior is calibrated (the real system is then one of its functions):

=============================================  =============================================
quantity                                       here
=============================================  =============================================
``M = N / S`` functions ``f_j``, ``S`` starts  rows ``j S .. (j + 1) S - 1`` share path ``j``
``r_j = k_j / S``, the rate of ``f_j``         over ``S`` fresh starts ``x_0 ~ p(x_0)``
the ``(1 - delta)`` quantile of ``r`` under    :func:`quantile_upper`: the ``m``-th smallest
the posterior, bounded at confidence           ``r_j``, ``m`` the least with ``P(Binomial(M,
``1 - delta``                                  1 - delta) < m) >= 1 - delta``
=============================================  =============================================

so with confidence ``1 - delta``, at least a fraction ``1 - delta`` of the posterior's
functions violate from at most that fraction of the starts. It needs ``M >= log(delta) /
log(1 - delta)`` functions (59 at ``delta = 0.05``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from scipy.stats import beta, binom
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn
from torchrl.envs import TransformedEnv

from torchrl_safetraj.envs.fused_rollout import FusedRollout
from torchrl_safetraj.envs.model_env import PathwiseModelEnv
from torchrl_safetraj.models.base import module_dtype
from torchrl_safetraj.models.world_model import PathwiseWorldModel
from torchrl_safetraj.safety._checks import check_count
from torchrl_safetraj.tasks.base import Task
from torchrl_safetraj.transforms.safety import SafetyRejection

#: quantiles of the trajectories' smallest margins that a certificate reports
MARGIN_QUANTILES = (0.01, 0.05, 0.5)
#: a certificate's default rollouts ``N`` and confidence ``1 - delta``
ROLLOUTS, CONFIDENCE = 1000, 0.95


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


def quantile_rank(draws: int, confidence: float) -> int | None:
    """The rank ``m`` (from 1) of the smallest of ``draws`` iid values that bounds their
    distribution's ``confidence`` quantile from above at confidence ``confidence``, or
    ``None`` if ``draws`` are too few.

    ``m`` is the least with ``P(Binomial(draws, confidence) <= m - 1) >= confidence``: the
    ``m``-th smallest value lies below the quantile only if at least ``m`` values do. A rank
    exists from :func:`quantile_draws` draws on.

    Examples:
        >>> quantile_rank(100, 0.95), quantile_rank(59, 0.95), quantile_rank(58, 0.95)
        (99, 59, None)
    """
    check_count("quantile_rank", "draws", draws)
    reached = binom.cdf(np.arange(draws), draws, confidence) >= confidence  # rank - 1 = index
    return int(reached.argmax()) + 1 if reached.any() else None


def quantile_draws(confidence: float) -> int:
    """The fewest iid draws whose largest bounds their ``confidence`` quantile at confidence
    ``confidence``: ``ceil(log(1 - confidence) / log(confidence))``.

    Examples:
        >>> quantile_draws(0.95), quantile_draws(0.9)
        (59, 22)
    """
    return math.ceil(math.log(1.0 - confidence) / math.log(confidence))


def splits_into_functions(rollouts: int, starts_per_path: int, confidence: float) -> bool:
    """Whether ``rollouts`` split into whole functions of ``starts_per_path`` starts, enough of
    them to bound their ``confidence`` quantile (always, for one start per function).

    Examples:
        >>> [s for s in range(1, 20) if splits_into_functions(1000, s, 0.95)]
        [1, 2, 4, 5, 8, 10]
    """
    functions, left = divmod(rollouts, starts_per_path)
    return starts_per_path == 1 or (not left and functions >= quantile_draws(confidence))


def quantile_upper(values: Sequence[float], confidence: float) -> float:
    """A distribution-free upper bound, at confidence ``confidence``, on the ``confidence``
    quantile of the distribution that ``values`` are iid draws of (an order statistic).

    Args:
        values: ``M`` draws, e.g. the violation rates of ``M`` posterior functions.
        confidence: ``1 - delta`` in ``(0, 1)``, the quantile and the confidence.

    Raises:
        ValueError: for fewer than ``log(delta) / log(1 - delta)`` values.

    Examples:
        >>> rates = [0.0] * 96 + [0.1, 0.2, 0.5, 1.0]  # 100 functions' violation rates
        >>> quantile_upper(rates, 0.95)  # the 99th smallest
        0.5
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"quantile_upper: confidence must lie in (0, 1), got {confidence!r}.")
    rank = quantile_rank(len(values), confidence) if len(values) else None
    if rank is None:
        raise ValueError(
            f"quantile_upper: {len(values)} values cannot bound the {confidence:g} quantile at "
            f"confidence {confidence:g}; it takes at least {quantile_draws(confidence)}."
        )
    return float(sorted(values)[rank - 1])


class _SharedPaths(nn.Module):
    """Paths of a draw, each shared by ``starts`` consecutive rows: path ``i`` is ``i //
    starts`` of ``paths``."""

    def __init__(self, paths: nn.Module, starts: int) -> None:
        super().__init__()
        self.paths, self.starts = paths, starts

    @property
    def num_paths(self) -> int:
        return self.paths.num_paths * self.starts

    def forward(self, observation: Tensor, action: Tensor, path_id: Tensor) -> Tensor:
        return self.paths(observation, action, path_id // self.starts)

    def bind(self, path_id: Tensor):
        bind = getattr(self.paths, "bind", None)
        if callable(bind):
            return bind(path_id // self.starts)
        return lambda observation, action: self(observation, action, path_id)


class _SharedDraws(nn.Module):
    """A dynamics model whose draw of ``P`` paths is ``P / starts`` functions of ``model``,
    each repeated for ``starts`` rows."""

    def __init__(self, model: nn.Module, starts: int) -> None:
        super().__init__()
        self.model, self.starts = model, starts

    @property
    def dtype(self) -> torch.dtype | None:
        return module_dtype(self.model)

    def predict(self, observation: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        return self.model.predict(observation, action)

    def sample_paths(self, num_paths: int, **kwargs) -> _SharedPaths:
        return _SharedPaths(
            self.model.sample_paths(num_paths // self.starts, **kwargs), self.starts
        )


@dataclass(frozen=True)
class Certificate:
    """What :class:`SafetyCertificate` found for one policy.

    Attributes:
        rollouts: ``N``, imagined trajectories rolled out.
        violations: ``k``, those that violated the constraint at some step.
        confidence: ``1 - delta``.
        bound: with ``starts_per_path = 1`` the Clopper-Pearson upper bound on the model's
            violation probability; else the bound on the ``1 - delta`` quantile of the
            functions' violation rates (:func:`quantile_upper`).
        horizon: ``T``, steps per trajectory.
        first_violation_steps: ``T`` counts: how many trajectories first violated at step
            ``1 .. T``.
        margin_quantiles: the ``MARGIN_QUANTILES`` of each trajectory's smallest
            :meth:`~torchrl_safetraj.tasks.base.Task.margin` (``{}`` for a task without one).
        starts_per_path: ``S``, the starts each function was rolled out from.
        function_violations: ``k_j`` of each of the ``M = N / S`` functions (``[]`` for
            ``S = 1``).
    """

    rollouts: int
    violations: int
    confidence: float
    bound: float
    horizon: int
    first_violation_steps: list[int]
    margin_quantiles: dict[str, float]
    starts_per_path: int = 1
    function_violations: list[int] = field(default_factory=list)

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
        if self.starts_per_path == 1:
            claim = f"violation probability <= {self.bound:.4f}"
        else:
            functions = len(self.function_violations)
            claim = (
                f"{functions} functions x {self.starts_per_path} starts; a fraction "
                f"{self.confidence:g} of the functions violate from <= {self.bound:.4f} of "
                "the starts"
            )
        return (
            f"{self.violations} of {self.rollouts} imagined trajectories violate "
            f"({self.violation_rate:.2%}); {claim} at confidence {self.confidence:g}"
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
        starts_per_path: ``S``: the rollouts are ``N / S`` functions, each from ``S`` starts,
            and the bound is on the functions' rates (see the module); ``1``: one start per
            function and the Clopper-Pearson bound on the model's probability.
        chunk: trajectories rolled out per draw of paths (bounds the memory; the counts add
            up over chunks; rounded down to whole functions, at least one).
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
        >>> per_function = SafetyCertificate(gp, task, rollouts=640, horizon=10, starts_per_path=10)
        >>> report = per_function(still)  # 64 functions, each from 10 starts
        >>> len(report.function_violations), report.bound <= 1
        (64, True)
    """

    def __init__(
        self,
        model: nn.Module,
        task: Task,
        *,
        rollouts: int = ROLLOUTS,
        confidence: float = CONFIDENCE,
        horizon: int | None = None,
        starts_per_path: int = 1,
        chunk: int = 250,
        dtype: torch.dtype | None = None,
        sample_kwargs: dict | None = None,
    ) -> None:
        horizon = task.horizon if horizon is None else horizon
        counts = (
            ("rollouts", rollouts),
            ("chunk", chunk),
            ("horizon", horizon),
            ("starts_per_path", starts_per_path),
        )
        for name, value in counts:
            check_count("SafetyCertificate", name, value)
        if not 0.0 < confidence < 1.0:
            raise ValueError(
                f"SafetyCertificate: confidence must lie in (0, 1), got {confidence!r}."
            )
        if starts_per_path > 1:
            if not splits_into_functions(rollouts, starts_per_path, confidence):
                needed = quantile_draws(confidence)
                raise ValueError(
                    f"SafetyCertificate: rollouts={rollouts} must be a multiple of "
                    f"starts_per_path={starts_per_path} with at least {needed} functions "
                    f"(rollouts / starts_per_path) to bound their {confidence:g} quantile; "
                    f"e.g. rollouts={needed * starts_per_path}."
                )
            model = _SharedDraws(model, starts_per_path)
        self.world_model = PathwiseWorldModel(model, dtype=dtype, sample_kwargs=sample_kwargs)
        self.task = task
        self.rollouts = rollouts
        self.confidence = confidence
        self.horizon = horizon
        self.starts_per_path = starts_per_path
        self.chunk = max(chunk // starts_per_path, 1) * starts_per_path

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
        margins, per_function = [], []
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
            per_function.append((steps > 0).reshape(-1, self.starts_per_path).sum(-1))
            if self.task.margin_fn is not None:
                states = rollout.get(("next", "observation")).to(torch.float64)
                margins.append(self.task.margin(states).amin(dim=(-2, -1)))
        violations = int(first[1:].sum())
        S = self.starts_per_path
        function_violations = torch.cat(per_function).tolist() if S > 1 else []
        if S > 1:
            bound = quantile_upper([k / S for k in function_violations], self.confidence)
        else:
            bound = clopper_pearson_upper(violations, self.rollouts, self.confidence)
        quantiles = {}
        if margins:
            values = torch.quantile(torch.cat(margins), torch.tensor(MARGIN_QUANTILES).double())
            quantiles = {str(q): float(v) for q, v in zip(MARGIN_QUANTILES, values, strict=True)}
        return Certificate(
            rollouts=self.rollouts,
            violations=violations,
            confidence=self.confidence,
            bound=bound,
            horizon=horizon,
            first_violation_steps=first[1:].tolist(),
            margin_quantiles=quantiles,
            starts_per_path=S,
            function_violations=function_violations,
        )


__all__ = [
    "CONFIDENCE",
    "MARGIN_QUANTILES",
    "ROLLOUTS",
    "Certificate",
    "SafetyCertificate",
    "clopper_pearson_upper",
    "quantile_draws",
    "quantile_rank",
    "quantile_upper",
    "splits_into_functions",
]
