"""The paper's constrained tasks as batched torch functions (see :class:`Task`)."""

from __future__ import annotations

from collections.abc import Callable

from torchrl_safetraj.tasks.base import Task


def _cartpole(**kwargs) -> Task:
    from torchrl_safetraj.tasks.cartpole import make_cartpole_task

    return make_cartpole_task(**kwargs)


def _panda(**kwargs) -> Task:
    from torchrl_safetraj.tasks.panda import make_panda_task

    return make_panda_task(**kwargs)


TASKS: dict[str, Callable[..., Task]] = {"cartpole": _cartpole, "panda": _panda}


def get_task(name: str, **kwargs) -> Task:
    """Returns the task registered under ``name``.

    Args:
        name: one of ``"cartpole"``, ``"panda"``.
        **kwargs: forwarded to the task's factory.

    Raises:
        ValueError: if ``name`` is not a registered task.

    Examples:
        >>> task = get_task("cartpole")
        >>> task.obs_dim, task.action_dim, task.horizon
        (4, 1, 50)
    """
    try:
        factory = TASKS[name]
    except KeyError:
        raise ValueError(
            f"Unknown task {name!r}; valid tasks are: {', '.join(sorted(TASKS))}."
        ) from None
    return factory(**kwargs)


__all__ = ["TASKS", "Task", "get_task"]
