"""Setting a run up: a config from options and a config file, its folder created or reopened.

Shared by ``safetraj train`` and ``safetraj sweep`` (and any script that starts runs): the
config file's format, the options a resumed run may change (:data:`RESUMABLE`) and the checks
that refuse anything else, before a folder is created or changed.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import yaml

from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.evaluate import check_renders
from torchrl_safetraj.trainers.run_dir import RunDir

#: options a resumed run may change (the rest must match its ``config.yaml``)
RESUMABLE = (
    "episodes",
    "wandb",
    "logger",
    "video",
    "progress",
    "eval_episodes",
    "threads",
    "checkpoint_interval",
    "compile_policy",
)


def read_config_file(path: str | Path) -> dict:
    """The options of a YAML config file (``option: value``, dashes or underscores).

    Raises:
        ValueError: if the file cannot be read or is not a mapping.
    """
    data = _read_mapping(path, "config file", "a mapping of option: value")
    return {str(key).replace("-", "_"): value for key, value in data.items()}


def _read_mapping(path: str | Path, what: str, shape: str) -> dict:
    """The YAML mapping in ``path`` (``{}`` for an empty file)."""
    try:
        with open(path) as f:
            data = yaml.safe_load(f)
    except OSError as err:
        raise ValueError(f"cannot read {what} {path}: {err.strerror}.") from None
    except yaml.YAMLError as err:
        problem = str(err).splitlines()[0]
        raise ValueError(f"{what} {path} is not valid YAML: {problem}.") from None
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ValueError(f"{what} {path} must hold {shape}.")
    return data


def read_variants_file(path: str | Path) -> dict[str, dict]:
    """The variants of a YAML file: ``name: {option: value, ...}`` (an empty mapping: the
    sweep's options as they are), options with dashes or underscores.

    Raises:
        ValueError: if the file cannot be read, is not such a mapping, or is empty.

    Examples:
        >>> import tempfile
        >>> with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as f:
        ...     _ = f.write("default: {}\\nno-feedback: {goal-feedback: false}\\n")
        >>> read_variants_file(f.name)
        {'default': {}, 'no-feedback': {'goal_feedback': False}}
    """
    data = _read_mapping(path, "variants file", "a mapping of name: {option: value}")
    if not data:
        raise ValueError(f"variants file {path} names no variant; write name: {{option: value}}.")
    variants = {}
    for name, options in data.items():
        options = {} if options is None else options
        if not isinstance(options, dict):
            raise ValueError(
                f"variants file {path}: variant {name!r} must be a mapping of option: value "
                f"(or {{}} for the sweep's options as they are), got {options!r}."
            )
        variants[str(name)] = {str(key).replace("-", "_"): value for key, value in options.items()}
    return variants


def prepare_train(
    options: dict[str, Any],
    *,
    config_file: str | Path | None = None,
    resume: str | Path | None = None,
) -> tuple[TrainConfig, RunDir, bool]:
    """Validates everything and creates (or opens) the run folder; nothing before.

    Args:
        options: ``TrainConfig`` fields given explicitly (they override ``config_file``).
        config_file: a YAML file of options (:func:`read_config_file`).
        resume: a run folder to continue instead of creating one; then ``options`` other
            than :data:`RESUMABLE` (and ``output_dir``) must match its config.

    The run folder is returned locked (:meth:`RunDir.lock`). On resume, a larger
    ``episodes`` extends the run, and changed options of :data:`RESUMABLE` are saved to
    its ``config.yaml``.

    Returns:
        ``(config, run folder, resume)``.

    Raises:
        ValueError: on any bad input (another process writing the folder included, or a
            real env that cannot render the videos asked for), with nothing created or
            changed.
    """
    fields = {field.name for field in dataclasses.fields(TrainConfig)}
    given = {name: value for name, value in options.items() if name in fields}
    if config_file is not None:
        given = {**read_config_file(config_file), **given}
    if resume is None:
        config = TrainConfig.from_dict(given, source="options").resolve()
        if config.video:
            check_renders(config.make_task())
        return config, RunDir.create(config.run_dir, config), False  # validates first
    run = RunDir.open(resume)
    run.check_metrics_columns()
    saved = run.read_config()
    for name, value in given.items():
        if name in RESUMABLE or name == "output_dir":
            continue
        if value != getattr(saved, name):
            what = "from another task" if name == "task" else "different"
            raise ValueError(
                f"resume folder {run.path} is {what}: it was trained with {name}="
                f"{getattr(saved, name)!r}, got {value!r}."
            )
    overrides = {name: given[name] for name in RESUMABLE if name in given}
    config = dataclasses.replace(saved, **overrides).resolve()
    if config.video:
        check_renders(config.make_task())
    run.lock()  # a second writer stops here
    try:
        policy_done = run.episodes_done() - config.random_episodes
        if policy_done > config.episodes:
            raise ValueError(
                f"resume folder {run.path} has already run {policy_done} policy episodes; "
                f"--episodes must be at least {policy_done} (more extends the run), got "
                f"{config.episodes}."
            )
        if config != saved:
            run.write_config(config)
    except BaseException:
        run.unlock()
        raise
    return config, run, True


__all__ = ["RESUMABLE", "prepare_train", "read_config_file", "read_variants_file"]
