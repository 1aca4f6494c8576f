"""The paper's constrained tasks as batched torch functions (see :class:`Task`)."""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable

from torchrl_safetraj._extras import MissingExtraError
from torchrl_safetraj._validation import reject_unknown
from torchrl_safetraj.tasks.base import Task
from torchrl_safetraj.tasks.recipe import BASE, PAPER, Recipe

#: task name -> "module:factory"; modules are imported on first use (the panda task loads
#: pytorch-kinematics and a URDF).
TASKS: dict[str, str] = {
    "cartpole": "torchrl_safetraj.tasks.cartpole:make_cartpole_task",
    "panda": "torchrl_safetraj.tasks.panda:make_panda_task",
    "panda-low-ceiling": "torchrl_safetraj.tasks.panda:make_low_ceiling_panda_task",
}


def get_task(name: str, **kwargs) -> Task:
    """Returns the task registered under ``name``, or made by the factory ``name`` names.

    Args:
        name: one of ``"cartpole"``, ``"panda"``, ``"panda-low-ceiling"``, or ``"package.module:factory"``: a function
            (importable from ``sys.path``, e.g. a module in the working directory) that takes
            the task options as keywords and returns a :class:`Task`
            (docs/tasks.md#writing-a-task).
        **kwargs: forwarded to the task's factory (physical parameters, bounds, ...).

    Raises:
        ValueError: if ``name`` is neither a registered task nor an importable factory, a
            keyword is not one of the factory's options, or the factory returns no Task.

    Examples:
        >>> task = get_task("cartpole")
        >>> task.obs_dim, task.action_dim, task.horizon
        (4, 1, 50)
        >>> get_task("pendulum")
        Traceback (most recent call last):
        ...
        ValueError: Unknown task 'pendulum'; valid tasks are: cartpole, panda, panda-low-ceiling, or 'package.module:factory' for a task of your own.
    """
    factory = task_factory(name)
    options = inspect.signature(factory).parameters
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in options.values()):
        reject_unknown(kwargs, options, what=f"{name} task option")
    task = factory(**kwargs)
    if not isinstance(task, Task):
        raise ValueError(f"the task factory {name!r} returned a {type(task).__name__}, not a Task.")
    return task


def task_factory(name: str) -> Callable[..., Task]:
    """The factory of task ``name`` (a registered name or ``"module:factory"``), imported.

    Raises:
        ValueError: if ``name`` is neither, or its module or factory cannot be imported.
    """
    spec = TASKS.get(name, name)
    module_name, sep, factory_name = spec.partition(":")
    if not sep or not module_name or not factory_name:
        raise ValueError(
            f"Unknown task {name!r}; valid tasks are: {', '.join(sorted(TASKS))}, or "
            "'package.module:factory' for a task of your own."
        )
    try:
        module = importlib.import_module(module_name)
    except MissingExtraError:  # a task of an extra that is not installed: the error names it
        raise
    except ImportError as error:
        raise ValueError(
            f"cannot import the module {module_name!r} of task {name!r} ({error}); is it on "
            "sys.path (e.g. run from its folder)?"
        ) from error
    factory = getattr(module, factory_name, None)
    if not callable(factory):
        raise ValueError(f"module {module_name!r} has no task factory {factory_name!r}.")
    return factory


__all__ = ["BASE", "PAPER", "TASKS", "Recipe", "Task", "get_task", "task_factory"]
