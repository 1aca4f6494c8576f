"""``safetraj sweep``: a grid of ``safetraj train`` runs (safety modes x seeds, and optionally
named variants of the options: an ablation) as Ray tasks.

Every run of the grid is one Ray task (by default one CPU and one torch thread) that runs
exactly what ``safetraj train`` runs, in the same run folder, so any run can be inspected, plotted,
evaluated or resumed alone. By default ``ray.init()`` starts a local Ray on this machine (as
many runs at once as there are cores); an address (``"auto"``, ``"HOST:PORT"``) joins an
existing cluster instead, whose nodes must see the output folder (a shared file system) and
have this package installed.

================================  ===========================================================
``OUTPUT_DIR/``                   what it holds
================================  ===========================================================
``<experiment>-seed<S>/``         one run folder per safety mode and seed (:mod:`.run_dir`);
                                  with ``--variants``, per variant too
``summary.csv``                   one row per run (:data:`SUMMARY_COLUMNS`), rewritten as
                                  each run ends
``plots.png``                     the paper's panels over all runs (:func:`.plots.plot_runs`)
``summary.png``                   one row of per-run scores per experiment
                                  (:func:`.plots.plot_summary`)
================================  ===========================================================

A run that fails (an exception, a killed worker) is reported and the others go on; ``--resume``
then re-runs only the unfinished runs, each from its last checkpoint (a killed run loses at
most what it did since its newest checkpoint). Ray is an optional dependency (``pip install
"torchrl-safetraj[sweep]"``), imported by :func:`connect` and nothing before it.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import math
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.run_dir import RunDir
from torchrl_safetraj.trainers.setup import RESUMABLE, prepare_train

#: columns of ``summary.csv``, one row per run.
SUMMARY_COLUMNS = (
    "experiment",
    "seed",
    "status",
    "episodes",
    "final_return",
    "first_success",
    "violating_episodes",
    "wall_time_s",
    "run_dir",
    "error",
)
#: the one-line error of ``safetraj sweep`` without Ray.
NO_RAY = 'safetraj sweep needs Ray: pip install "torchrl-safetraj[sweep]" (or pip install ray).'


# -- the grid -------------------------------------------------------------------------------
def parse_seeds(specs: Sequence[str]) -> list[int]:
    """Seeds from ``"0-7"``, ``"0,3,5"``, ``"2"`` or several of these.

    Raises:
        ValueError: on a malformed, empty or repeated seed.

    Examples:
        >>> parse_seeds(["0-3", "7"])
        [0, 1, 2, 3, 7]
        >>> parse_seeds(["3-1"])
        Traceback (most recent call last):
        ...
        ValueError: --seeds: '3-1' is an empty range; write LOW-HIGH with LOW <= HIGH.
    """
    seeds: list[int] = []
    for part in ",".join(specs).split(","):
        low, dash, high = part.strip().partition("-")
        if not (low.isdigit() and (high.isdigit() if dash else not high)):
            raise ValueError(
                f"--seeds: {part!r} is not a seed; give integers >= 0 or ranges like 0-7."
            )
        first, last = int(low), int(high if dash else low)
        if first > last:
            raise ValueError(
                f"--seeds: {part!r} is an empty range; write LOW-HIGH with LOW <= HIGH."
            )
        seeds.extend(range(first, last + 1))
    repeated = sorted({seed for seed in seeds if seeds.count(seed) > 1})
    if repeated:
        raise ValueError(f"--seeds: seed {repeated[0]} is given twice; give each seed once.")
    return seeds


@dataclass
class PlannedRun:
    """One run of the grid: its resolved config and what the sweep does with it.

    ``action`` is ``"start"`` (a new run folder), ``"restart"`` (a folder without a
    checkpoint whose run did not finish: started again), ``"resume"`` (from its checkpoint)
    or ``"done"`` (all its episodes in its checkpoint, or in its record: ``config.yaml`` and
    ``metrics.csv`` alone, as a finished sweep is kept in a repository).
    """

    config: TrainConfig
    action: str

    @property
    def run(self) -> RunDir:
        return RunDir(self.config.run_dir)


#: options a variant may not set: the sweep's own dimensions and folders.
VARIANT_FIXED = ("safety", "seed", "name", "output_dir")


def plan_sweep(
    options: dict,
    *,
    safety: Sequence[str],
    seeds: Sequence[int],
    output_dir: str,
    resume: bool,
    variants: dict[str, dict] | None = None,
) -> list[PlannedRun]:
    """Validates the grid and decides each run's action; reads files, writes nothing.

    Args:
        options: ``TrainConfig`` fields shared by all runs.
        safety: the safety modes.
        seeds: the seeds.
        output_dir: the sweep folder; run folders are ``output_dir/<experiment>-seed<S>``.
        resume: continue unfinished runs instead of refusing existing run folders.
        variants: optional ``name -> options``: each variant runs every mode and seed with
            its options over ``options``, as the experiment ``<name>-<safety>`` (an ablation:
            one variant per switch). ``None``: one grid of ``options``, experiments named
            ``<task>-<safety>``.

    Raises:
        ValueError: on a bad option, an existing run folder without ``resume``, or a run
            folder trained with other options, naming the folder and the option; a variant
            that sets one of :data:`VARIANT_FIXED`, or variants with ``--name``.

    Examples:
        >>> import tempfile
        >>> plan = plan_sweep(
        ...     {"episodes": 2}, safety=["penalty", "none"], seeds=[0, 1],
        ...     output_dir=tempfile.mkdtemp(), resume=False,
        ... )
        >>> [(p.config.run_name, p.action) for p in plan]  # doctest: +NORMALIZE_WHITESPACE
        [('cartpole-penalty-seed0', 'start'), ('cartpole-penalty-seed1', 'start'),
         ('cartpole-none-seed0', 'start'), ('cartpole-none-seed1', 'start')]
        >>> plan = plan_sweep(
        ...     {}, safety=["rejection"], seeds=[0], output_dir=tempfile.mkdtemp(), resume=False,
        ...     variants={"default": {}, "no-feedback": {"goal_feedback": False}},
        ... )
        >>> [(p.config.run_name, p.config.goal_feedback) for p in plan]
        [('default-rejection-seed0', True), ('no-feedback-rejection-seed0', False)]
    """
    if len(set(safety)) < len(safety):
        raise ValueError("--safety: a mode is given twice; give each mode once.")
    if options.get("name") is not None and (len(safety) > 1 or variants is not None):
        raise ValueError(
            "--name gives every run the same experiment name, so the safety modes (and "
            "variants) of a seed would share a run folder; leave --name out (runs are named "
            "<task>-<safety>, or <variant>-<safety> with --variants)."
        )
    for variant, changes in (variants or {}).items():
        fixed = sorted(set(changes) & set(VARIANT_FIXED))
        if fixed:
            raise ValueError(
                f"variant {variant!r} sets {', '.join(fixed)}, which the sweep itself sets "
                "(--safety, --seeds, the variant's name, --output-dir); remove it."
            )
    output_dir = os.path.abspath(output_dir)  # the same folder for every worker
    plan = []
    for variant, changes in (variants or {None: {}}).items():
        source = "options" if variant is None else f"variant {variant!r}"
        for mode in safety:
            name = None if variant is None else f"{variant}-{mode}"
            for seed in seeds:
                given = {**options, **changes, "safety": mode, "seed": seed}
                given.update(output_dir=output_dir, **({} if name is None else {"name": name}))
                config = TrainConfig.from_dict(given, source=source).resolve()
                plan.append(PlannedRun(config, _action(config, resume=resume)))
    return plan


def _action(config: TrainConfig, *, resume: bool) -> str:
    run = RunDir(config.run_dir)
    if not run.path.is_dir() or all(p.name == ".lock" for p in run.path.iterdir()):
        RunDir.check_new(run.path)  # a folder can be made there (a lone .lock is no run)
        return "start"
    if not resume:
        raise ValueError(
            f"run folder {run.path} already exists; continue the sweep with --resume and the "
            "same options, or choose another --output-dir."
        )
    saved = RunDir.open(run.path, need_checkpoint=False).read_config()
    for name, value in dataclasses.asdict(config).items():
        if name not in RESUMABLE and name != "output_dir" and getattr(saved, name) != value:
            raise ValueError(
                f"run folder {run.path} was trained with {name}={getattr(saved, name)!r}, got "
                f"{value!r}; resume a sweep with the options it started with."
            )
    total = config.random_episodes + config.episodes
    record = not run.has_checkpoint()  # config.yaml and metrics.csv alone
    if record:
        done = len(run.read_metrics())
        if done < saved.random_episodes + saved.episodes:  # cut off, no checkpoint to go on
            return "restart"
    else:
        run.check_metrics_columns()
        done = run.episodes_done()
    if done - config.random_episodes > config.episodes:
        raise ValueError(
            f"run folder {run.path} has already run {done - config.random_episodes} policy "
            f"episodes; --episodes must be at least that (more extends the runs), got "
            f"{config.episodes}."
        )
    if record and done < total:
        raise ValueError(
            f"run folder {run.path} holds only the record of a finished run (config.yaml and "
            f"metrics.csv, no checkpoint) of {done - config.random_episodes} policy episodes, "
            f"which cannot be extended to --episodes {config.episodes}; give the --episodes "
            "it ran, or move the folder away to run it again."
        )
    return "done" if done >= total else "resume"


# -- running --------------------------------------------------------------------------------
def connect(address: str | None) -> Callable[[], None]:
    """Starts a local Ray (``address=None``) or joins the cluster at ``address``.

    Returns:
        The function that disconnects (and stops a Ray started here).

    Raises:
        ValueError: without Ray installed (:data:`NO_RAY`), or if the cluster is not there.
    """
    try:
        import ray
    except ImportError:
        raise ValueError(NO_RAY) from None
    if ray.is_initialized():  # a program that runs sweeps on its own Ray
        return lambda: None
    quiet = {"logging_level": logging.WARNING, "log_to_driver": False}
    try:
        if address is None:  # workers import a "module:factory" task from here, as the CLI
            path = os.pathsep.join(p for p in (os.getcwd(), os.environ.get("PYTHONPATH")) if p)
            ray.init(
                include_dashboard=False, runtime_env={"env_vars": {"PYTHONPATH": path}}, **quiet
            )
        else:
            ray.init(address=address, **quiet)
    except (ConnectionError, RuntimeError, ValueError) as err:
        where = "start a local Ray" if address is None else f"connect to Ray at {address!r}"
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"cannot {where}: {first_line}") from None
    return ray.shutdown


def train_run(config: dict, action: str) -> dict:
    """One run, in a Ray worker: what ``safetraj train`` (``--resume``) runs.

    Args:
        config: the run's resolved ``TrainConfig`` as a dict.
        action: the :class:`PlannedRun` action, ``"start"``, ``"restart"`` or ``"resume"``.
            A resumed folder gets this config's resumable options (``--episodes``,
            ``--wandb``, ``--threads``, ...) in its ``config.yaml``, as with
            ``safetraj train --resume``.

    Returns:
        The run's :func:`run_summary`.
    """
    from torchrl_safetraj.trainers.loop import Run  # it sets torch's threads to config.threads

    logging.getLogger("torchrl").setLevel(logging.WARNING)
    resolved = TrainConfig.from_dict(config).resolve()
    if action == "restart":  # safetraj train has no way to start a folder again
        run = RunDir.open(resolved.run_dir, need_checkpoint=False)
        run.lock()
        run.truncate_metrics(0)  # the rows of episodes never checkpointed
        run.write_config(resolved)
    else:  # what safetraj train [--resume RUN_DIR] does: validate, lock, create or open
        resume = None if action == "start" else Path(resolved.run_dir)
        resolved, run, _ = prepare_train(config, resume=resume)
    Run(resolved, run, resume=action == "resume").train()
    return run_summary(resolved)


def run_summary(config: TrainConfig) -> dict:
    """The run's row of ``summary.csv`` (without ``status`` and ``error``), from its folder's
    ``metrics.csv``: learned episodes so far, the return of the last one, the first with a
    success (``None``: none), the violating ones, and the wall time of all its processes."""
    run = RunDir(config.run_dir)
    rows = run.read_metrics()
    learned = [row for row in rows if row["phase"] == "policy"]
    return {
        "experiment": config.experiment,
        "seed": config.seed,
        "episodes": len(learned),
        "final_return": learned[-1]["return"] if learned else math.nan,
        "first_success": next((row["episode"] for row in learned if row["success"]), None),
        "violating_episodes": int(sum(row["violation"] for row in learned)),
        "wall_time_s": rows[-1]["wall_time_s"] if rows else 0.0,
        "run_dir": str(run.path),
    }


def write_summary(path: Path, rows: Sequence[dict]) -> None:
    """Writes ``summary.csv`` (to a temporary file first, so a reader never sees half)."""
    partial = path.with_name(path.name + ".partial")
    with open(partial, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=SUMMARY_COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow(
                {key: "" if row.get(key) is None else row[key] for key in SUMMARY_COLUMNS}
            )
    os.replace(partial, path)


def _line(row: dict, *, before: bool = False) -> str:
    """One line per run as it ends (``before``: it had finished before this sweep)."""
    head = f"{row['experiment']} seed {row['seed']}"
    if row["status"] == "failed":
        return f"{head}: FAILED after {row['episodes']} episodes: {row['error']}"
    success = row["first_success"]
    success = "no success" if success is None else f"first success at episode {success}"
    return (
        f"{head}: return {row['final_return']:.3f}, {row['violating_episodes']}/"
        f"{row['episodes']} episodes violating, {success}, wall {row['wall_time_s']:.0f}s"
        + (" (finished before)" if before else "")
    )


def _error_line(err: Exception) -> str:
    cause = getattr(err, "cause", None)  # a RayTaskError wraps the run's own exception
    if isinstance(cause, BaseException):
        return f"{type(cause).__name__}: {cause}".splitlines()[0]
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def run_sweep(plan: Sequence[PlannedRun], output_dir: Path) -> int:
    """Runs the planned runs as Ray tasks on the connected Ray; prints a line per run and a
    bar over runs; writes ``summary.csv``, ``plots.png`` and ``summary.png``.

    Returns:
        0 if every run finished, 1 if one failed, 130 if interrupted.
    """
    import ray
    from tqdm.auto import tqdm

    task = ray.remote(num_cpus=1, max_retries=0)(train_run)
    rows = {}
    pending = {}
    for index, item in enumerate(plan):
        status = "finished" if item.action == "done" else "unfinished"
        rows[index] = {**run_summary(item.config), "status": status}
        if item.action != "done":
            name = f"safetraj {item.config.run_name}"  # the worker's process title
            ref = task.options(name=name, num_cpus=item.config.threads).remote(
                item.config.to_dict(), item.action
            )
            pending[ref] = index
    print(
        f"sweep: {len(plan)} runs in {output_dir}, {len(pending)} to run "
        f"({len(plan) - len(pending)} finished before)",
        flush=True,
    )
    summary_path = output_dir / "summary.csv"
    bar = tqdm(total=len(plan), initial=len(plan) - len(pending), desc="sweep", unit="run")
    for index, item in enumerate(plan):
        if item.action == "done":
            bar.write(_line(rows[index], before=True), file=sys.stdout)
    try:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            index = pending.pop(ref)
            try:
                rows[index] = {**ray.get(ref), "status": "finished"}
            except ray.exceptions.RayError as err:
                rows[index] = {
                    **run_summary(plan[index].config),
                    "status": "failed",
                    "error": _error_line(err),
                }
                print(f"{plan[index].config.run_name}: {err}", file=sys.stderr)
            bar.write(_line(rows[index]), file=sys.stdout)
            bar.update()
            write_summary(summary_path, [rows[i] for i in range(len(plan))])
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref, force=True)
        bar.close()
        write_summary(summary_path, [rows[i] for i in range(len(plan))])
        print("safetraj: interrupted; continue with the same command and --resume", file=sys.stderr)
        return 130
    bar.close()
    write_summary(summary_path, [rows[i] for i in range(len(plan))])
    print(f"summary: {summary_path}")
    runs = [item.run for item in plan if item.run.read_metrics()]
    if runs:
        from torchrl_safetraj.trainers.plots import plot_runs, plot_summary

        print(f"plot: {plot_runs(runs, output_dir / 'plots.png')}")
        learned = [run for run in runs if any(r["phase"] == "policy" for r in run.read_metrics())]
        if learned:
            print(f"plot: {plot_summary(learned, output_dir / 'summary.png')}")
    failed = [row for row in rows.values() if row["status"] == "failed"]
    if failed:
        print(
            f"{len(failed)} of {len(plan)} runs failed; run the same command with --resume to "
            "continue them from their checkpoints"
        )
        return 1
    return 0


# -- sweep folders --------------------------------------------------------------------------
def open_runs(paths: Sequence[str | os.PathLike]) -> tuple[list[RunDir], Path]:
    """The run folders of ``paths``, each a run folder or a sweep folder (every run folder
    directly inside it), and the default PNG for their plot: the run's or the sweep's
    ``plots.png`` for one folder, else ``./safetraj-plots.png``.

    Raises:
        ValueError: if a path is neither (it is named).
    """
    runs = []
    for path in map(Path, paths):
        if path.is_dir() and not (path / "config.yaml").exists():
            inside = sorted(p for p in path.iterdir() if (p / "config.yaml").is_file())
            if not inside:
                raise ValueError(
                    f"{path} is neither a run folder (no config.yaml) nor a sweep folder (no "
                    "run folder inside)."
                )
            runs.extend(RunDir.open(p, need_checkpoint=False) for p in inside)
        else:
            runs.append(RunDir.open(path, need_checkpoint=False))
    default = Path(paths[0]) / "plots.png" if len(paths) == 1 else Path("safetraj-plots.png")
    return runs, default


__all__ = [
    "NO_RAY",
    "SUMMARY_COLUMNS",
    "VARIANT_FIXED",
    "PlannedRun",
    "connect",
    "open_runs",
    "parse_seeds",
    "plan_sweep",
    "run_summary",
    "run_sweep",
    "train_run",
    "write_summary",
]
