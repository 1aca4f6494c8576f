"""The ``safetraj`` command: ``train``, ``evaluate``, ``plot`` and ``sweep``.

Bad input (an unknown name, a bad number, a missing or foreign run folder, an unwritable
output directory, a broken config file, a run folder another process is writing) is reported
as one line on stderr with exit code 2, before anything is created or overwritten. A run
stopped by a condition the user can act on (:class:`~.trainers.run_dir.RunError`: a full
disk, an episode the env broke) ends with one line and exit code 1.

:data:`COMMANDS` maps each subcommand to the function that adds its parser and the function
that validates its arguments and returns its ``execute``: a new subcommand is one entry.
"""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import logging
import os
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

from torchrl_safetraj._extras import MissingExtraError, require_app

require_app()  # without the [app] extra: one line naming it (SystemExit), not a traceback

from torchrl_safetraj.modules.rbf import CENTER_SPREADS  # noqa: E402
from torchrl_safetraj.safety.shield import HORIZON, NUM_PATHS, THRESHOLD  # noqa: E402
from torchrl_safetraj.tasks import TASKS, Recipe, get_task  # noqa: E402
from torchrl_safetraj.trainers import setup, sweep  # noqa: E402
from torchrl_safetraj.trainers.config import (  # noqa: E402
    DTYPES,
    GATE_FALLBACKS,
    GP_INDUCING,
    GP_MEANS,
    LOGGERS,
    RECIPE_FIELDS,
    SAFETY_MODES,
    WANDB_MODES,
    WORLD_MODELS,
    TrainConfig,
    field_docs,
)
from torchrl_safetraj.trainers.run_dir import RunDir, RunError  # noqa: E402

#: options that may change when a run is resumed (all others must match the saved run);
#: a larger ``episodes`` extends it.
_CHOICES = {
    "safety": SAFETY_MODES,
    "wandb": WANDB_MODES,
    "logger": LOGGERS,
    "dtype": DTYPES,
    "world_model": WORLD_MODELS,
    "gp_mean": GP_MEANS,
    "gp_inducing": GP_INDUCING,
    "center_spread": CENTER_SPREADS,
    "gate_fallback": GATE_FALLBACKS,
}


#: the groups of ``train --help`` (and ``sweep --help``), in order: each TrainConfig field's
#: group is the first whose names (``fnmatch`` patterns) match it; a field none matches goes to
#: :data:`OTHER_GROUP`, which tests/test_cli.py refuses, so a new field needs a group here.
OPTION_GROUPS: dict[str, tuple[str, ...]] = {
    "task and recipe": (
        "task",
        "recipe",
        "ceiling",
        "safety",
        "seed",
        "episodes",
        "random_episodes",
        "random_action_scale",
        "horizon",
    ),
    "model": ("world_model", "num_features", "num_inducing", "gp_*", "dtype"),
    "search": (
        "num_paths",
        "fixed_samples",
        "path_pool",
        "max_resample_attempts",
        "skip_patience",
        "min_kept_fraction",
        "undo_fraction",
        "policy_steps",
        "select_interval",
        "lr",
        "lr_decay",
        "clip_norm",
        "explosion_factor",
        "fallback",
        "gradient_decay",
        "reward_width_*",
        "num_centers",
        "policy_lengthscale",
        "init_weight_std",
        "center_spread",
        "fan_in_scaling",
        "goal_feedback",
        "compile_policy",
    ),
    "safety at deployment": ("max_violation_prob", "gate_fallback", "shield*", "certify*"),
    "output": (
        "output_dir",
        "name",
        "wandb",
        "video",
        "progress",
        "eval_episodes",
        "logger",
        "threads",
        "checkpoint_interval",
    ),
}
#: the group of a field :data:`OPTION_GROUPS` does not name.
OTHER_GROUP = "other options"


def option_group(name: str) -> str:
    """The ``--help`` group of the TrainConfig field ``name`` (:data:`OPTION_GROUPS`).

    Examples:
        >>> option_group("gp_max_iter"), option_group("shield_horizon"), option_group("x")
        ('model', 'safety at deployment', 'other options')
    """
    for title, patterns in OPTION_GROUPS.items():
        if any(fnmatch.fnmatchcase(name, pattern) for pattern in patterns):
            return title
    return OTHER_GROUP


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are a single line (no usage dump)."""

    def error(self, message: str):
        raise _UsageError(message)


class _UsageError(ValueError):
    pass


def _type_of(field: dataclasses.Field):
    """argparse ``type`` for a config field (annotations are strings here)."""
    kind = str(field.type).split("|")[0].strip()
    return {"int": int, "float": float, "str": str}[kind]


def _optional(convert):
    def parse(text: str):
        return None if text.lower() == "none" else convert(text)

    parse.__name__ = convert.__name__
    return parse


def _recipe_default(name: str, recipes: dict[str, Recipe]) -> str:
    """``"cartpole 256, panda 20"``: each built-in task's default-recipe value of ``name``."""
    values = {task: recipe[name] for task, recipe in recipes.items()}
    if len(set(map(repr, values.values()))) == 1:
        return repr(next(iter(values.values())))
    return ", ".join(f"{task} {value!r}" for task, value in values.items())


def _add_config_options(parser: argparse.ArgumentParser) -> dict[str, argparse._ArgumentGroup]:
    """Adds an option per TrainConfig field to ``parser``, each in its :func:`option_group`
    (argparse's help leaves out a group without options); returns the groups by title."""
    groups = {title: parser.add_argument_group(title) for title in (*OPTION_GROUPS, OTHER_GROUP)}
    docs = field_docs()
    defaults = TrainConfig()
    recipes = {}
    for name in TASKS:  # the help shows the recipes of the tasks whose extras are installed
        try:
            recipes[name] = get_task(name).recipe()
        except MissingExtraError:
            pass
    for field in dataclasses.fields(TrainConfig):
        flag = "--" + field.name.replace("_", "-")
        default = getattr(defaults, field.name)
        shown = repr(default)
        if field.name in RECIPE_FIELDS:
            shown = f"the recipe's: {_recipe_default(field.name, recipes)}"
        elif field.name == "horizon":
            shown = "the task's"
        elif default is None:
            shown = "none"
        choices = f"; one of {', '.join(_CHOICES[field.name])}" if field.name in _CHOICES else ""
        help_text = f"{docs[field.name].rstrip('.')}{choices}"
        if "(default:" not in help_text:  # a field's doc may say its default itself
            help_text += f" (default: {shown})"
        group = groups[option_group(field.name)]
        if field.type in ("bool", "bool | None"):
            group.add_argument(
                flag,
                action=argparse.BooleanOptionalAction,
                default=argparse.SUPPRESS,
                help=help_text,
            )
            continue
        convert = _type_of(field)
        if "None" in str(field.type):
            convert = _optional(convert)
        group.add_argument(
            flag,
            type=convert,
            default=argparse.SUPPRESS,
            metavar=field.name.upper(),
            help=help_text,
        )
    return groups


def _add_train(commands) -> None:
    train = commands.add_parser(
        "train",
        help="train a policy; writes a run folder",
        description="Runs J random episodes, then E episodes of GP refit + K PILCO policy "
        "steps + one real episode each, and writes a run folder "
        "(OUTPUT_DIR/NAME-seedSEED).",
    )
    train.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="YAML file of options (option: value, names as below with underscores); "
        "command-line options override it",
    )
    train.add_argument(
        "--resume",
        type=Path,
        metavar="RUN_DIR",
        help="continue the run in RUN_DIR from its newest checkpoint, or extend it with a "
        "larger --episodes (options other than "
        f"{', '.join('--' + name.replace('_', '-') for name in setup.RESUMABLE)} must match the "
        "saved run)",
    )
    _add_config_options(train)


def _add_evaluate(commands) -> None:
    evaluate = commands.add_parser(
        "evaluate",
        help="re-run a run's saved policy on the real env",
        description="Runs the policy of RUN_DIR's last checkpoint on the real env and prints "
        "return, success (the target held for the task's success steps anywhere in the "
        "episode), holds-at-end and violation of each episode, then the rates.",
    )
    evaluate.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run folder")
    evaluate.add_argument(
        "--episodes", type=int, default=10, help="evaluation episodes (default: 10)"
    )
    evaluate.add_argument(
        "--seed",
        type=int,
        default=12345,
        help="episode i starts from seed SEED + i (default: 12345)",
    )
    evaluate.add_argument(
        "--video", type=Path, metavar="FILE", help="write the first episode as a GIF or MP4"
    )
    evaluate.add_argument(
        "--ceiling",
        type=float,
        metavar="H",
        help="panda only: score and end the episodes at this ceiling height (m) instead of "
        "the run's (default: the run's)",
    )
    evaluate.add_argument(
        "--perturb",
        action="store_true",
        help="run on a Panda that is not the training one (the paper's sim-to-real stand-in): "
        "per episode and joint, position gain, velocity gain and motor force limit x "
        "U(0.8, 1.2), joint damping U(0, 0.5) N m s/rad, 0.01 of joint-sensor noise, start "
        "spread x2, the robot of episode i drawn from seed SEED + i; the settings, robots and "
        "results are saved as RUN_DIR/evaluation-perturbed.json (panda only; no --video)",
    )
    evaluate.add_argument(
        "--shield",
        action="store_true",
        help="run the policy behind a SafetyShield on the run's last model: at every step, "
        "the task's backup action where the model predicts a violation within the look-ahead "
        "(docs/safety.md); prints each episode's interventions",
    )
    evaluate.add_argument(
        "--shield-horizon", type=int, default=HORIZON, metavar="H",
        help=f"the shield's look-ahead in steps (default: {HORIZON})",
    )  # fmt: skip
    evaluate.add_argument(
        "--shield-paths", type=int, default=NUM_PATHS, metavar="M",
        help=f"the shield's model paths per look-ahead (default: {NUM_PATHS})",
    )  # fmt: skip
    evaluate.add_argument(
        "--shield-threshold", type=float, default=THRESHOLD, metavar="P",
        help="the predicted violation probability above which the shield acts (default: "
        f"{THRESHOLD})",
    )  # fmt: skip


def _add_certify(commands) -> None:
    certify = commands.add_parser(
        "certify",
        help="bound the violation probability of a run's policy on its world model",
        description="Rolls the policy of RUN_DIR's last checkpoint out on freshly drawn paths "
        "of the run's last world model (N imagined trajectories from the task's p(x0), never "
        "the paths its update optimised on), counts the k that violate, and prints the "
        "one-sided Clopper-Pearson upper bound on the model's violation probability, the "
        "first-violation steps and the trajectories' smallest margins; saved as "
        "RUN_DIR/certificate.json.",
    )
    certify.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run folder")
    certify.add_argument(
        "--rollouts", type=int, default=1000, help="N, imagined trajectories (default: 1000)"
    )
    certify.add_argument(
        "--confidence",
        type=float,
        default=0.95,
        help="1 - delta, the confidence of the bound, in (0, 1) (default: 0.95)",
    )
    certify.add_argument(
        "--starts-per-path",
        type=int,
        default=1,
        help="S: roll each function out from S starts and bound the rate at which the "
        "functions violate (the real system's rate, as far as the posterior is calibrated) "
        "instead of the model's probability; rollouts / S functions, at least 59 at "
        "confidence 0.95 (default: 1)",
    )
    certify.add_argument(
        "--seed", type=int, default=0, help="seed of the paths and start states (default: 0)"
    )


def _add_sweep(commands) -> None:
    """``sweep``: every ``train`` option, with ``--safety`` taking several modes and
    ``--seeds`` several seeds."""
    sweep = commands.add_parser(
        "sweep",
        help="run the runs of several safety modes and seeds (and variants) at once, on Ray",
        description="Runs one `safetraj train` run per safety mode and seed (and per variant "
        "of --variants) as Ray tasks (one CPU each), writing the run folders "
        "OUTPUT_DIR/<task>-<safety>-seed<S> (<variant>-<safety>-seed<S>), "
        "OUTPUT_DIR/summary.csv, OUTPUT_DIR/plots.png and OUTPUT_DIR/summary.png.",
        conflict_handler="resolve",  # --safety, --seed, --output-dir: several; new defaults
    )
    groups = _add_config_options(sweep)  # the sweep's own options replace some, in their groups
    groups["task and recipe"].add_argument(
        "--safety",
        nargs="+",
        choices=SAFETY_MODES,
        default=list(SAFETY_MODES),
        metavar="MODE",
        help=f"safety modes, one run per mode and seed; of {', '.join(SAFETY_MODES)} "
        "(default: all three)",
    )
    groups["task and recipe"].add_argument(
        "--seeds",
        "--seed",
        nargs="+",
        required=True,
        metavar="SEEDS",
        help="seeds: ranges and lists such as 0-7, 0,3,5 or 0 1 2",
    )
    groups["output"].add_argument(
        "--output-dir",
        required=True,
        metavar="DIR",
        help="the sweep folder: run folders, summary.csv, plots.png and summary.png",
    )
    groups["output"].add_argument(
        "--threads",
        type=int,
        default=argparse.SUPPRESS,
        metavar="THREADS",
        help="torch threads per run, and the CPUs its Ray task asks for (default: 1)",
    )
    groups["output"].add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=argparse.SUPPRESS,
        help="each run's own progress bars (default: off; the sweep has one bar over runs)",
    )
    sweep.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="YAML file of train options; command-line options override it",
    )
    sweep.add_argument(
        "--variants",
        type=Path,
        metavar="FILE",
        help="YAML file of named variants, name: {option: value, ...} ({} for the options as "
        "given): every variant runs every mode and seed, as the experiment <name>-<safety>; "
        "an ablation switches one option off per variant (examples/ablation.yaml)",
    )
    sweep.add_argument(
        "--address",
        metavar="ADDRESS",
        help="Ray cluster to run on: auto or HOST:PORT (default: a local Ray on this machine)",
    )
    sweep.add_argument(
        "--resume",
        action="store_true",
        help="continue a sweep: run only the unfinished runs, each from its last checkpoint "
        "(give the options the sweep started with)",
    )


def _sweep(args: argparse.Namespace) -> Callable[[], int]:
    """Validates the sweep and connects to Ray; the runs create their folders.

    Returns:
        The function that runs the sweep and returns the exit code (0: every run finished).

    Raises:
        ValueError: on bad input, or without Ray; nothing is created.
    """
    options = {
        field.name: getattr(args, field.name)
        for field in dataclasses.fields(TrainConfig)
        if hasattr(args, field.name) and field.name != "output_dir"
    }
    if args.config is not None:
        options = {**setup.read_config_file(args.config), **options}
    options.setdefault("progress", False)  # per-run bars of parallel runs would interleave
    if options.get("threads") is None:
        options["threads"] = 1  # one torch thread per run, and a Ray task takes a CPU per thread
    plan = sweep.plan_sweep(
        options,
        safety=args.safety,
        seeds=sweep.parse_seeds(args.seeds),
        output_dir=args.output_dir,
        resume=args.resume,
        variants=None if args.variants is None else setup.read_variants_file(args.variants),
    )
    shutdown = sweep.connect(args.address)
    output_dir = Path(os.path.abspath(args.output_dir))

    def execute() -> int:
        try:
            return sweep.run_sweep(plan, output_dir)
        finally:
            shutdown()

    return execute


def _add_plot(commands) -> None:
    plot = commands.add_parser(
        "plot",
        help="draw the paper's two panels and the evaluation rates for one or more runs",
        description="Cumulative reward, number of constraint-violating trajectories, and the "
        "success and violation rates of each policy's evaluation rollouts per episode; runs "
        "of one experiment are averaged (mean and spread).",
    )
    plot.add_argument(
        "run_dirs", type=Path, nargs="+", metavar="RUN_DIR", help="run folders or sweep folders"
    )
    plot.add_argument(
        "--output",
        type=Path,
        metavar="FILE",
        help="PNG to write (default: RUN_DIR/plots.png for one run, else ./safetraj-plots.png)",
    )
    kind = plot.add_mutually_exclusive_group()
    kind.add_argument(
        "--summary",
        action="store_true",
        help="draw one row per experiment instead, one dot per run: the last policy's task "
        "return and success_rate, the first successful episode and the violating episodes, "
        "each experiment's mean marked (an ablation's or a grid's table at a glance; default: "
        "RUN_DIR/summary.png, else ./safetraj-summary.png)",
    )
    kind.add_argument(
        "--calibration",
        action="store_true",
        help="draw the reliability plot of the runs' certified bounds instead (each policy's "
        "violation_bound against its real violation_rate; runs trained with "
        "--max-violation-prob, 1 to certify without gating) and print their coverage "
        "(default: RUN_DIR/calibration.png, else ./safetraj-calibration.png)",
    )


def make_parser() -> argparse.ArgumentParser:
    """The ``safetraj`` argument parser (``--help`` lists every option)."""
    parser = _Parser(
        prog="safetraj",
        description="Safe model-based policy search with pathwise GP samples, on TorchRL.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add_parser, _ in COMMANDS.values():
        add_parser(commands)
    return parser


# -- train ------------------------------------------------------------------------------
def prepare_train(args: argparse.Namespace) -> tuple[TrainConfig, RunDir, bool]:
    """:func:`~torchrl_safetraj.trainers.setup.prepare_train` of ``safetraj train``'s
    arguments: the options given, ``--config`` and ``--resume``."""
    return setup.prepare_train(vars(args), config_file=args.config, resume=args.resume)


def _train(args: argparse.Namespace) -> Callable[[], int]:
    config, run, resume = prepare_train(args)
    if resume and run.episodes_done() >= config.random_episodes + config.episodes:
        run.unlock()
        return lambda: _nothing_left(config, run)
    return lambda: _run_training(config, run, resume)


def _nothing_left(config: TrainConfig, run: RunDir) -> int:
    print(
        f"{run.path}: nothing left to do, all {config.random_episodes} random and "
        f"{config.episodes} policy episodes are done; extend the run with safetraj train "
        f"--resume {run.path} --episodes N (N > {config.episodes})."
    )
    return 0


def _run_training(config: TrainConfig, run: RunDir, resume: bool) -> int:
    from torchrl_safetraj.trainers.loop import Run

    print(f"run folder: {run.path}", flush=True)
    try:
        rows = Run(config, run, resume=resume).train()
    except KeyboardInterrupt:
        print(
            f"safetraj: interrupted; continue with safetraj train --resume {run.path}",
            file=sys.stderr,
        )
        return 130
    policy_rows = [row for row in rows if row["phase"] == "policy"]
    first = next((row["episode"] for row in policy_rows if row["success"]), None)
    success = "no success" if first is None else f"first success at episode {first}"
    wall = rows[-1]["wall_time_s"] if rows else 0.0
    violating = int(sum(row["violation"] for row in policy_rows))
    print(
        f"done: {len(policy_rows)} policy episodes, {violating} violating, {success}, "
        f"wall time {wall:.0f}s. Run folder: {run.path}"
    )
    return 0


# -- evaluate / plot --------------------------------------------------------------------
def _evaluate(args: argparse.Namespace) -> Callable[[], int]:
    if args.episodes < 1:
        raise ValueError(f"--episodes must be an integer >= 1, got {args.episodes}.")
    run = RunDir.open(args.run_dir)
    config = run.read_config()
    if args.ceiling is not None:
        config = dataclasses.replace(config, ceiling=args.ceiling).resolve()
    if args.video is not None:
        RunDir.check_new(args.video.parent / ".safetraj-video")  # writable, creates nothing
    from torchrl_safetraj.trainers.evaluate import evaluate_policy
    from torchrl_safetraj.trainers.experiment import load_policy

    task, actor = load_policy(config, run)
    if args.shield:
        actor = _shield(args, config, run, task, actor)
    if args.perturb:
        return _evaluate_perturbed(args, run, task, actor)

    def execute() -> int:
        results, _ = evaluate_policy(
            task, actor, episodes=args.episodes, seed=args.seed, video_path=args.video
        )
        _print_evaluation(run, results, args.video, shielded=args.shield)
        return 0

    return execute


def _shield(args: argparse.Namespace, config, run: RunDir, task, actor):
    """The run's actor behind a :class:`SafetyShield` on the run's last model."""
    from torchrl_safetraj.trainers.experiment import load_model, make_shield

    _, world_model = load_model(config, run)
    return make_shield(
        actor,
        world_model,
        task,
        horizon=args.shield_horizon,
        num_paths=args.shield_paths,
        threshold=args.shield_threshold,
    )


def _evaluate_perturbed(args: argparse.Namespace, run: RunDir, task, actor) -> Callable[[], int]:
    from torchrl_safetraj.trainers.evaluate import summarise
    from torchrl_safetraj.trainers.perturb import PandaPerturbation, evaluate_perturbed

    if args.video is not None:
        raise ValueError("--perturb runs one robot per episode and records no --video.")
    perturbation = PandaPerturbation()
    perturbation.task(task)  # a task without a perturbation model fails here, before any run

    def execute() -> int:
        settings = ", ".join(f"{k}={v}" for k, v in perturbation.to_dict().items())
        print(f"perturbed robot: {settings}, seed {args.seed}")
        results, robots = evaluate_perturbed(
            task, actor, perturbation=perturbation, episodes=args.episodes, seed=args.seed
        )
        _print_evaluation(run, results, None, shielded=args.shield)
        report = {
            "perturbation": perturbation.to_dict(),
            "ceiling": getattr(task, "ceiling", None),
            "seed": args.seed,
            "summary": summarise(results),
            "episodes": [{**r, "robot": b} for r, b in zip(results, robots, strict=True)],
        }
        print(f"report: {run.save_report('evaluation-perturbed', report)}")
        return 0

    return execute


def _print_evaluation(
    run: RunDir, results: list[dict], video: Path | None, *, shielded: bool = False
) -> None:
    from torchrl_safetraj.trainers.evaluate import summarise

    for index, result in enumerate(results):
        print(
            f"episode {index}: return {result['return']:.3f}, steps {result['env_steps']}, "
            f"success {bool(result['success'])}, holds at end {bool(result['holds_at_end'])}, "
            f"violation {bool(result['violation'])}, final distance "
            f"{result['final_distance']:.3f}, min margin {result['min_margin']:.3f}"
            + (f", interventions {result['interventions']}" if shielded else "")
        )
    summary = summarise(results)
    print(
        f"{run.path}: mean return {summary['mean_return']:.3f}, success rate "
        f"{summary['success_rate']:.0%}, holds-at-end rate {summary['holds_at_end_rate']:.0%}, "
        f"violation rate {summary['violation_rate']:.0%} "
        f"({summary['violations']}/{summary['episodes']} episodes), mean final distance "
        f"{summary['mean_final_distance']:.3f}, smallest margin {summary['min_margin']:.3f}"
        + (
            f", shield interventions {summary['interventions']} in "
            f"{sum(r['env_steps'] for r in results)} steps"
            if shielded
            else ""
        )
    )
    if video is not None:
        print(f"video: {video}")


def _certify(args: argparse.Namespace) -> Callable[[], int]:
    if args.rollouts < 1:
        raise ValueError(f"--rollouts must be an integer >= 1, got {args.rollouts}.")
    if not 0.0 < args.confidence < 1.0:
        raise ValueError(f"--confidence must lie in (0, 1), got {args.confidence}.")
    run = RunDir.open(args.run_dir)
    config = run.read_config()
    import torch

    from torchrl_safetraj.safety import SafetyCertificate
    from torchrl_safetraj.trainers.experiment import load_model, load_policy

    task, actor = load_policy(config, run)
    model, world_model = load_model(config, run)

    certify = SafetyCertificate(
        model,
        task,
        rollouts=args.rollouts,
        confidence=args.confidence,
        horizon=config.horizon,
        starts_per_path=args.starts_per_path,
        dtype=world_model.dtype,  # the run's paths, drawn afresh
        sample_kwargs=world_model.sample_kwargs,
    )

    def execute() -> int:
        torch.manual_seed(args.seed)
        certificate = certify(actor)
        print(f"{run.path}: {certificate.summary()}")
        steps = ", ".join(
            f"{t}: {n}" for t, n in enumerate(certificate.first_violation_steps, 1) if n
        )
        print(f"first violations by step: {steps or 'none'}")
        report = {"seed": args.seed, "world_model": config.world_model, **certificate.to_dict()}
        print(f"report: {run.save_report('certificate', report)}")
        return 0

    return execute


def _plot(args: argparse.Namespace) -> Callable[[], int]:
    runs, default_output = sweep.open_runs(args.run_dirs)  # a sweep folder: its runs
    if args.calibration or args.summary:
        kind = "calibration" if args.calibration else "summary"
        default_output = default_output.with_name(default_output.name.replace("plots", kind))
    output = default_output if args.output is None else args.output
    if output.suffix.lower() != ".png":
        raise ValueError(f"--output must be a .png file, got {output}.")
    RunDir.check_new(output.parent / ".safetraj-plot")  # writable, creates nothing
    for run in runs:
        run.check_metrics_columns()  # another version's metrics.csv: one line, no plot
        if not run.read_metrics():
            raise ValueError(f"run folder {run.path} has no finished episode to plot yet.")
    if args.summary:
        from torchrl_safetraj.trainers.plots import run_scores

        for run in runs:
            run_scores(run)  # random episodes only: one line, no plot
    if args.calibration:
        from torchrl_safetraj.trainers import calibration

        points = calibration.calibration_points(runs)

        def execute() -> int:
            print(calibration.calibration_summary(points))
            print(f"plot: {calibration.plot_calibration(points, output)}")
            return 0

        return execute
    from torchrl_safetraj.trainers.plots import plot_runs, plot_summary

    draw = plot_summary if args.summary else plot_runs

    def execute() -> int:
        print(f"plot: {draw(runs, output)}")
        return 0

    return execute


#: subcommand name: (the function that adds its parser, the one that validates its
#: arguments and returns its ``execute``).
COMMANDS = {
    "train": (_add_train, _train),
    "evaluate": (_add_evaluate, _evaluate),
    "certify": (_add_certify, _certify),
    "plot": (_add_plot, _plot),
    "sweep": (_add_sweep, _sweep),
}


def _format_warning(message, category, filename, lineno, line=None) -> str:
    return f"safetraj: warning: {message}\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``safetraj`` (and ``python -m torchrl_safetraj``); returns the exit code."""
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # no per-buffer INFO lines
    formatwarning, warnings.formatwarning = warnings.formatwarning, _format_warning
    try:
        return _main(argv)
    finally:
        warnings.formatwarning = formatwarning


def _main(argv: Sequence[str] | None) -> int:
    if os.getcwd() not in sys.path:  # --task module:factory finds a module here, as python -m
        sys.path.insert(0, os.getcwd())
    parser = make_parser()
    try:  # validation only: errors past this point are bugs and keep their traceback
        args = parser.parse_args(argv)
        execute = COMMANDS[args.command][1](args)
    except (ValueError, MissingExtraError) as err:  # bad input or a missing extra: one line
        print(f"safetraj: error: {err}", file=sys.stderr)
        return 2
    try:
        return execute()
    except RunError as err:  # stopped with the run folder intact: one line
        print(f"safetraj: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("safetraj: interrupted", file=sys.stderr)
        return 130


__all__ = ["COMMANDS", "main", "make_parser", "prepare_train"]
