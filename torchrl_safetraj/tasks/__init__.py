"""The paper's constrained tasks as batched torch functions (see :class:`Task`)."""

from __future__ import annotations

import importlib
import inspect

from torchrl_safetraj._validation import reject_unknown
from torchrl_safetraj.tasks.base import Task

#: task name -> "module:factory"; modules are imported on first use (the panda task loads
#: pytorch-kinematics and a URDF).
TASKS: dict[str, str] = {
    "cartpole": "torchrl_safetraj.tasks.cartpole:make_cartpole_task",
    "panda": "torchrl_safetraj.tasks.panda:make_panda_task",
}


def get_task(name: str, **kwargs) -> Task:
    """Returns the task registered under ``name``.

    Args:
        name: one of ``"cartpole"``, ``"panda"``.
        **kwargs: forwarded to the task's factory (physical parameters, bounds, ...).

    Raises:
        ValueError: if ``name`` is not a registered task, or a keyword is not one of the
            factory's options.

    Examples:
        >>> task = get_task("cartpole")
        >>> task.obs_dim, task.action_dim, task.horizon
        (4, 1, 50)
        >>> get_task("pendulum")
        Traceback (most recent call last):
        ...
        ValueError: Unknown task 'pendulum'; valid tasks are: cartpole, panda.
    """
    try:
        module, factory_name = TASKS[name].split(":")
    except KeyError:
        raise ValueError(
            f"Unknown task {name!r}; valid tasks are: {', '.join(sorted(TASKS))}."
        ) from None
    factory = getattr(importlib.import_module(module), factory_name)
    options = inspect.signature(factory).parameters
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in options.values()):
        reject_unknown(kwargs, options, what=f"{name} task option")
    return factory(**kwargs)


__all__ = ["TASKS", "Task", "get_task"]
