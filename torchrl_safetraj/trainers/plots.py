"""The paper's two panels (Figs. 2 and 4) and the evaluation rates, from run folders.

(a) the cumulative reward ``sum_t R(x_t)`` of each real episode: per experiment, the mean
over its runs (seeds) and a band of one standard deviation (and the min-max range, lighter);
(b) the number of constraint-violating trajectories per episode, summed over the runs: one
bar per experiment, side by side;
(c) the ``success_rate`` and ``violation_rate`` of the policy each episode ran, on its
evaluation rollouts, mean over the runs (random episodes have none), and with the deployment
gate the certified ``violation_bound`` of the update's policy beside them
(:mod:`.calibration` compares the two policy by policy). :func:`plot_summary` draws instead
one row of per-run scores per experiment (an ablation's table).
Runs are grouped by experiment name (``<task>-<safety>`` by default), so
``safetraj plot runs/*`` (or a ``safetraj sweep`` folder) compares the safety modes like the
paper does. Episode ticks are integers; a series of one episode is drawn as a marker (with
its spread as an error bar).
"""

from __future__ import annotations

import os
import warnings
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from torchrl_safetraj.trainers.run_dir import RunDir  # noqa: E402


def episode_table(runs: Sequence[RunDir], column: str) -> tuple[np.ndarray, np.ndarray]:
    """``(episodes (E,), values (R, E))`` of ``column`` over ``R`` runs, NaN where a run is
    shorter; episodes are the union of the runs' episode indices."""
    tables = [{int(row["episode"]): row[column] for row in run.read_metrics()} for run in runs]
    episodes = np.array(sorted(set().union(*tables)), dtype=int)
    values = np.full((len(runs), len(episodes)), np.nan)
    for r, table in enumerate(tables):
        for e, episode in enumerate(episodes):
            values[r, e] = table.get(int(episode), np.nan)
    return episodes, values


def experiment_colors(count: int) -> list[tuple[float, ...]]:
    """``count`` distinct colours, one per experiment: tab10's, tab20's beyond 10, and evenly
    spaced ones of a continuous colour map beyond 20 (an ablation's variants)."""
    if count <= 10:
        return list(plt.cm.tab10.colors[:count])
    if count <= 20:
        return list(plt.cm.tab20.colors[:count])
    return [tuple(c) for c in plt.cm.turbo(np.linspace(0.05, 0.95, count))]


def _mean_over_runs(values: np.ndarray) -> np.ndarray:
    """``(E,)`` mean over the runs ``(R, E)``, NaN where every run is NaN (no warning)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # "Mean of empty slice"
        return np.nanmean(values, 0)


def plot_runs(runs: Sequence[RunDir], path: str | os.PathLike) -> Path:
    """Draws the four panels for ``runs`` into the PNG at ``path`` and returns the path: (a)
    the return, (b) the violations summed over runs, (c) the evaluation rates, (d) each
    episode's closest approach to the constraint (``min_margin``), the smallest over runs.

    Raises:
        ValueError: if no run has a finished episode yet, or a run's ``metrics.csv`` lacks
            this version's columns (:meth:`~.run_dir.RunDir.check_metrics_columns`).
    """
    groups: dict[str, list[RunDir]] = defaultdict(list)
    for run in runs:
        run.check_metrics_columns()
        if run.read_metrics():
            groups[run.read_config().experiment].append(run)
    if not groups:
        names = ", ".join(str(run.path) for run in runs)
        raise ValueError(f"no finished episode to plot in {names}; metrics.csv is empty.")
    fig, (ax_ret, ax_vio, ax_rate, ax_margin) = plt.subplots(1, 4, figsize=(21, 4))
    bar_width = 0.8 / len(groups)
    shown: set[int] = set()  # every episode index drawn
    for index, (color, (name, members)) in enumerate(
        zip(experiment_colors(len(groups)), sorted(groups.items()), strict=True)
    ):
        episodes, returns = episode_table(members, "return")
        shown.update(episodes.tolist())
        mean, std = _mean_over_runs(returns), np.nanstd(returns, 0)
        label = f"{name} ({len(members)} run{'s' * (len(members) > 1)})"
        ax_ret.plot(episodes, mean, color=color, marker="o", ms=3, label=label)
        if len(members) > 1 and len(episodes) == 1:  # no band to draw: an error bar
            ax_ret.errorbar(episodes, mean, yerr=std, color=color, capsize=4)
        elif len(members) > 1:
            ax_ret.fill_between(episodes, mean - std, mean + std, color=color, alpha=0.25)
            low, high = np.nanmin(returns, 0), np.nanmax(returns, 0)
            ax_ret.fill_between(episodes, low, high, color=color, alpha=0.1)
        _, violations = episode_table(members, "violation")
        offset = (index - (len(groups) - 1) / 2) * bar_width
        ax_vio.bar(episodes + offset, np.nansum(violations, 0), bar_width, color=color, label=name)
        for column, style in (("success_rate", "-"), ("violation_rate", "--")):
            _, rates = episode_table(members, column)
            rate = _mean_over_runs(rates)
            label = f"{name}: {column.replace('_', ' ')}"
            ax_rate.plot(episodes, rate, style, color=color, marker="o", ms=3, label=label)
        _, bounds = episode_table(members, "violation_bound")
        if not np.isnan(bounds).all():  # a gated run: the bound beside the real rate
            bound = _mean_over_runs(bounds)
            label = f"{name}: violation bound"
            ax_rate.plot(episodes, bound, ":", color=color, marker="x", ms=4, label=label)
        _, margins = episode_table(members, "min_margin")
        closest = np.full(margins.shape[1], np.nan)
        seen = ~np.isnan(margins).all(0)
        closest[seen] = np.nanmin(margins[:, seen], 0)
        ax_margin.plot(episodes, closest, color=color, marker="o", ms=3, label=name)
    ax_ret.set(
        xlabel="episode (negative: random)",
        ylabel="cumulative reward  sum R",
        title="(a) return of the executed policy",
    )
    ax_vio.set(
        xlabel="episode (negative: random)",
        ylabel="violating trajectories",
        title="(b) constraint-violating trajectories, summed over runs",
    )
    ax_rate.set(
        xlabel="episode (negative: random)",
        ylabel="fraction of evaluation rollouts",
        ylim=(-0.05, 1.05),
        title="(c) success and violation rate of each policy",
    )
    ax_margin.axhline(0.0, color="black", lw=1, ls=":", label="constraint")
    ax_margin.set(
        xlabel="episode (negative: random)",
        ylabel="smallest min_margin over runs",
        title="(d) closest approach to the constraint",
    )
    ax_vio.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax_vio.set_ylim(0, max(1.0, ax_vio.get_ylim()[1]))  # counts: from 0, even with none
    for ax in (ax_ret, ax_vio, ax_rate, ax_margin):
        ax.set_xlim(min(shown) - 0.6, max(shown) + 0.6)  # whole episodes, even just one
        ax.xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def run_scores(run: RunDir) -> dict[str, float | int | None]:
    """What :func:`plot_summary` draws of one run, from its learned (``"policy"``) episodes:
    ``episodes``, the last one's ``task_return`` and ``success_rate``, ``first_success`` (the
    first episode with a success, ``None`` if none) and ``violating`` (how many violated).

    Raises:
        ValueError: if the run has no learned episode yet.
    """
    learned = [row for row in run.read_metrics() if row["phase"] == "policy"]
    if not learned:
        raise ValueError(f"run folder {run.path} has no learned episode to summarise yet.")
    return {
        "episodes": len(learned),
        "task_return": float(learned[-1]["task_return"]),
        "success_rate": float(learned[-1]["success_rate"]),
        "first_success": next((int(r["episode"]) for r in learned if r["success"] == 1), None),
        "violating": int(sum(row["violation"] == 1 for row in learned)),
    }


def plot_summary(runs: Sequence[RunDir], path: str | os.PathLike) -> Path:
    """Draws one row per experiment and one dot per run (seed) into the PNG at ``path`` and
    returns the path: (a) the last learned episode's task return, (b) the first episode
    with a success (``none`` right of the last episode), (c) the last ``success_rate``, (d)
    the violating learned episodes. A vertical tick marks each experiment's mean (of (a),
    (c) and (d)); (d)'s label gives each experiment's total. This is an ablation's or a
    grid's table (``summary.csv``) at a glance.

    Raises:
        ValueError: if a run has no learned episode yet, or its ``metrics.csv`` lacks this
            version's columns.
    """
    groups: dict[str, list[dict]] = defaultdict(list)
    for run in runs:
        run.check_metrics_columns()
        groups[run.read_config().experiment].append(run_scores(run))
    names = sorted(groups)
    never = max(score["episodes"] for scores in groups.values() for score in scores)
    fig, axes = plt.subplots(1, 4, figsize=(18, 1.5 + 0.45 * len(names)), sharey=True)
    panels = (
        ("task_return", "(a) task return of the last policy"),
        ("first_success", "(b) first successful episode"),
        ("success_rate", "(c) success_rate of the last policy"),
        ("violating", "(d) violating episodes (total)"),
    )
    for row, (color, name) in enumerate(zip(experiment_colors(len(names)), names, strict=True)):
        scores = groups[name]
        jitter = np.linspace(-0.15, 0.15, len(scores)) if len(scores) > 1 else np.zeros(1)
        for ax, (key, _) in zip(axes, panels, strict=True):
            values = np.array([never if s[key] is None else s[key] for s in scores], dtype=float)
            ax.scatter(values, row + jitter, color=color, s=22, zorder=3)
            if key != "first_success":
                ax.plot([values.mean()] * 2, [row - 0.3, row + 0.3], color=color, lw=2)
            if key == "violating":
                ax.annotate(
                    f"{int(values.sum())}", (values.max(), row), xytext=(8, -3),
                    textcoords="offset points", fontsize=8,
                )  # fmt: skip
    for ax, (_, title) in zip(axes, panels, strict=True):
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].set_yticks(range(len(names)), [f"{n} ({len(groups[n])})" for n in names])
    axes[0].invert_yaxis()
    axes[1].set_xticks(range(never + 1), [*map(str, range(never)), "none"])
    axes[2].set_xlim(-0.05, 1.05)
    axes[3].xaxis.set_major_locator(MaxNLocator(integer=True))
    axes[3].set_xlim(-0.5, None)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


__all__ = ["episode_table", "experiment_colors", "plot_runs", "plot_summary", "run_scores"]
