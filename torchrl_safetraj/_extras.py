"""The optional extras of ``pip install torchrl-safetraj[...]`` and the error that names one.

The core (the components: models, envs, modules, transforms, objectives, tasks, safety) needs
only torch, torchrl, tensordict, gpytorch, gymnasium, numpy and scipy. A module that needs an
extra imports it where it is used and turns a missing module into :func:`missing_extra`'s
error, which says what to install.
"""

from __future__ import annotations

import importlib.util

#: extra -> what it adds (pyproject.toml lists the packages)
EXTRAS = {
    "app": "the safetraj command and its trainers (W&B, TensorBoard, plots, GIFs, configs)",
    "panda": "the Panda reach task and its PyBullet env",
    "sweep": "safetraj sweep on Ray",
}


class MissingExtraError(ModuleNotFoundError):
    """A module of an extra is not installed; the message names the extra to install."""


def missing_extra(extra: str, needs: str, error: ModuleNotFoundError) -> MissingExtraError:
    """The error to raise ``from error`` when a module of ``extra`` is not installed.

    A caller that imports another guarded module in the same ``try`` re-raises its
    :class:`MissingExtraError` as it is (``except MissingExtraError: raise`` first).

    Args:
        extra: the extra that installs the module (a key of :data:`EXTRAS`).
        needs: what needs it, as the start of a sentence ("the Panda task needs PyBullet").
        error: the ``ModuleNotFoundError`` of the failed import.

    Examples:
        >>> try:
        ...     import no_such_module_of_the_panda  # noqa: F401
        ... except ModuleNotFoundError as e:
        ...     print(missing_extra("panda", "the Panda task needs PyBullet", e))
        the Panda task needs PyBullet: pip install 'torchrl-safetraj[panda]' (No module named 'no_such_module_of_the_panda')
    """
    if extra not in EXTRAS:
        raise ValueError(f"Unknown extra {extra!r}; valid extras are: {', '.join(EXTRAS)}.")
    return MissingExtraError(
        f"{needs}: pip install 'torchrl-safetraj[{extra}]' ({error})", name=error.name
    )


#: the message of the Panda task and env
PANDA_NEEDS = "the Panda task needs PyBullet and pytorch-kinematics"

#: module -> distribution of every package the ``[app]`` extra installs (what the safetraj
#: command and its trainers import, torchrl's TensorBoard logger included)
APP_MODULES = {
    "imageio": "imageio",
    "matplotlib": "matplotlib",
    "PIL": "pillow",
    "tensorboard": "tensorboard",
    "tqdm": "tqdm",
    "wandb": "wandb",
    "yaml": "pyyaml",
}


def require_app() -> None:
    """Exits with one line naming ``pip install 'torchrl-safetraj[app]'`` if a package of the
    ``[app]`` extra is missing; ``torchrl_safetraj.cli`` calls it before importing the trainers,
    so the ``safetraj`` command says what to install instead of a traceback.

    Raises:
        SystemExit: with the message (Python prints it on stderr and exits with code 1).
    """
    missing = [
        dist for module, dist in APP_MODULES.items() if importlib.util.find_spec(module) is None
    ]
    if missing:
        raise SystemExit(
            f"safetraj: the command line needs the [app] extra (missing: {', '.join(missing)}): "
            "pip install 'torchrl-safetraj[app]'"
        )


__all__ = [
    "APP_MODULES",
    "EXTRAS",
    "PANDA_NEEDS",
    "MissingExtraError",
    "missing_extra",
    "require_app",
]
