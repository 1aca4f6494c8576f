"""The certified bound against the real violation rate: coverage and a reliability plot.

A run with the deployment gate (``--max-violation-prob``; ``1`` certifies every policy and
holds none back) records in each policy episode's row the Clopper-Pearson bound of the
update's policy (``violation_bound``, confidence 0.95 by default) and the fraction of that
policy's evaluation rollouts on the real system that violated the constraint
(``violation_rate``, over ``eval_episodes`` rollouts). The bound is worth its *coverage*: the
fraction of policies whose real rate is at or below their bound, which a calibrated bound
keeps at or above its confidence. The real rate is itself an estimate (about +-0.05 from 100
rollouts near a rate of 0.1), so a point just above the diagonal is not yet a miss of the
probability: a *significant* miss is a real count that a system violating at the bound's rate
would reach with probability below :data:`SIGNIFICANCE` (the binomial tail at the bound), so
a calibrated bound has few of them whatever the number of rollouts.
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from scipy.stats import binom  # noqa: E402

from torchrl_safetraj.trainers.run_dir import RunDir  # noqa: E402

#: the binomial tail probability below which a real count above the bound is a significant miss
SIGNIFICANCE = 0.05


@dataclass(frozen=True)
class CalibrationPoint:
    """One certified policy: its bound and its real violation rate."""

    experiment: str
    seed: int
    episode: int
    bound: float
    rate: float
    rollouts: int

    @property
    def covered(self) -> bool:
        """Whether the real rate is at or below the bound."""
        return self.rate <= self.bound

    @property
    def significant_miss(self) -> bool:
        """Whether a system violating at the bound's rate would reach the real count (or
        more) with probability below :data:`SIGNIFICANCE`."""
        count = round(self.rate * self.rollouts)
        return bool(binom.sf(count - 1, self.rollouts, self.bound) < SIGNIFICANCE)


def calibration_points(runs: Sequence[RunDir]) -> list[CalibrationPoint]:
    """The certified policy episodes of ``runs`` (rows with a bound and a real rate).

    Raises:
        ValueError: if no run certified a policy (none ran with ``--max-violation-prob``).
    """
    points = []
    for run in runs:
        config = run.read_config()
        for row in run.read_metrics():
            bound, rate = row["violation_bound"], row["violation_rate"]
            if math.isfinite(bound) and math.isfinite(rate):
                points.append(
                    CalibrationPoint(
                        config.experiment,
                        config.seed,
                        int(row["episode"]),
                        bound,
                        rate,
                        config.eval_episodes,
                    )
                )
    if not points:
        names = ", ".join(str(run.path) for run in runs)
        raise ValueError(
            f"no certified policy in {names}: run with --max-violation-prob (1 certifies every "
            "policy and holds none back) to record each policy's bound."
        )
    return points


def coverage(points: Sequence[CalibrationPoint]) -> float:
    """The fraction of ``points`` whose real rate is at or below the bound.

    Examples:
        >>> pairs = [(0.5, 0.2), (0.1, 0.3), (0.2, 0.2)]  # (bound, real rate)
        >>> points = [CalibrationPoint("cartpole-none", 0, i, b, r, 100)
        ...           for i, (b, r) in enumerate(pairs)]
        >>> [p.covered for p in points], round(coverage(points), 3)
        ([True, False, True], 0.667)
        >>> [p.significant_miss for p in points]  # 30 of 100 at a rate of 0.1: p = 2e-7
        [False, True, False]
    """
    return sum(point.covered for point in points) / len(points)


def calibration_summary(points: Sequence[CalibrationPoint]) -> str:
    """A table: per experiment the policies, the coverage, the significant misses, the mean
    bound and real rate, and the misses (``seed/episode: rate > bound``)."""
    groups: dict[str, list[CalibrationPoint]] = defaultdict(list)
    for point in points:
        groups[point.experiment].append(point)
    lines = [
        "experiment | policies | coverage | significant misses | mean bound | mean real rate | "
        "misses"
    ]
    for name, members in [*sorted(groups.items()), ("all", list(points))]:
        misses = [p for p in members if not p.covered]
        shown = ", ".join(f"{p.seed}/{p.episode}: {p.rate:.2f} > {p.bound:.3f}" for p in misses[:6])
        more = f" (+{len(misses) - 6})" if len(misses) > 6 else ""
        lines.append(
            f"{name} | {len(members)} | {coverage(members):.3f} | "
            f"{sum(p.significant_miss for p in members)} | "
            f"{sum(p.bound for p in members) / len(members):.3f} | "
            f"{sum(p.rate for p in members) / len(members):.3f} | {shown or '-'}{more}"
        )
    return "\n".join(lines)


def plot_calibration(points: Sequence[CalibrationPoint], path: str | os.PathLike) -> Path:
    """The reliability plot: each policy's real violation rate against its bound, one colour
    per experiment; below the diagonal the bound covers the rate. Returns ``path``."""
    groups: dict[str, list[CalibrationPoint]] = defaultdict(list)
    for point in points:
        groups[point.experiment].append(point)
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot([0, 1], [0, 1], color="black", lw=1, ls=":", label="rate = bound")
    for color, (name, members) in zip(plt.cm.tab10.colors, sorted(groups.items()), strict=False):
        ax.scatter(
            [p.bound for p in members],
            [p.rate for p in members],
            color=color,
            s=18,
            alpha=0.7,
            label=f"{name}: {len(members)} policies, coverage {coverage(members):.2f}",
        )
    rollouts = sorted({p.rollouts for p in points})
    ax.set(
        xlabel="certified bound (the model's probability, or the functions' rate)",
        ylabel=f"real violation rate ({'/'.join(map(str, rollouts))} rollouts)",
        xlim=(-0.02, 1.02),
        ylim=(-0.02, 1.02),
        title=f"coverage of the bound: {coverage(points):.2f} of {len(points)} policies",
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


__all__ = [
    "CalibrationPoint",
    "calibration_points",
    "calibration_summary",
    "coverage",
    "plot_calibration",
]
