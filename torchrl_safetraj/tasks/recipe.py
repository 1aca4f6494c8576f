"""Recipes: a task's training defaults, as one named object.

A :class:`Recipe` maps ``safetraj train`` option names (the fields of
:class:`~torchrl_safetraj.trainers.config.TrainConfig`) to values. A task carries its recipes
(:attr:`Task.recipes <torchrl_safetraj.tasks.base.Task.recipes>`); every option a run leaves
unset takes its recipe's value, and :meth:`RBFPolicy.for_task
<torchrl_safetraj.modules.RBFPolicy.for_task>` builds the same policy from it, so a script
and the command start from one set of values. Recipes are plain data: this module imports
nothing of the trainers, and a recipe's names are checked against the options when a
config is resolved.

Every task has a ``"default"`` recipe (the method as tuned here) and the built-in tasks a
``"paper"`` one (the algorithm as the paper publishes it, :data:`PAPER`); a recipe sets every
option of :data:`BASE`, and a new task's recipes start from it (:meth:`Recipe.derive`).
docs/recipes.md lists the values and the reason for each.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any


@dataclass(frozen=True)
class Recipe(Mapping[str, Any]):
    """A named, read-only set of training defaults: option name -> value.

    Args:
        name: the recipe's name, e.g. ``"default"`` or ``"paper"`` (``--recipe NAME``).
        settings: ``safetraj train`` option names (``TrainConfig`` fields) and their values.
        description: one line on what the recipe is for.
        notes: optional per-option reasons (option name -> why this value), shown by the docs.

    Examples:
        >>> base = Recipe("default", {"num_paths": 256, "lr": 0.03}, description="tuned")
        >>> base["num_paths"], len(base)
        (256, 2)
        >>> paper = base.derive("paper", description="as published", lr=0.01)
        >>> paper["lr"], paper["num_paths"], base["lr"]
        (0.01, 256, 0.03)
    """

    name: str
    settings: Mapping[str, Any]
    description: str = ""
    notes: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"a recipe needs a non-empty name, got {self.name!r}.")
        object.__setattr__(self, "settings", dict(self.settings))
        object.__setattr__(self, "notes", dict(self.notes))

    def __getitem__(self, key: str) -> Any:
        return self.settings[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.settings)

    def __len__(self) -> int:
        return len(self.settings)

    def derive(
        self,
        name: str,
        *,
        description: str,
        notes: Mapping[str, str] | None = None,
        **changes: Any,
    ) -> Recipe:
        """A new recipe: this one's settings with ``changes``; the notes of the settings it
        keeps, and ``notes`` for the new ones."""
        kept = {key: note for key, note in self.notes.items() if key not in changes}
        return Recipe(
            name,
            {**self.settings, **changes},
            description=description,
            notes={**kept, **(notes or {})},
        )


#: A complete recipe to derive a new task's from: the paper's values where it gives them (one
#: random episode, 10 re-sample attempts; Sec. V), the pathwise-PILCO reference's optimiser
#: (Adam from lr 0.01 decayed 10x, gradients clipped at norm 1) and the library's safeguards
#: (refits from scratch too, a fall-back to the last safe policy, a still initial policy).
BASE = Recipe(
    "base",
    {
        "episodes": 10,
        "random_episodes": 1,
        "random_action_scale": 1.0,
        "num_paths": 64,
        "num_features": 256,
        "fixed_samples": False,
        "path_pool": 0,
        "max_resample_attempts": 10,
        "skip_patience": 3,
        "min_kept_fraction": 0.0,
        "undo_fraction": 1.0,
        "dtype": "float32",
        "num_inducing": 0,
        "gp_inducing": "learned",
        "gp_max_iter": 100,
        "gp_refine_iter": 10,
        "gp_mean": "zero",
        "gp_min_lengthscale": 0.1,
        "gp_restart": True,
        "num_centers": 50,
        "policy_lengthscale": 1.0,
        "init_weight_std": 0.0,
        "center_spread": "operating",
        "fan_in_scaling": True,
        "goal_feedback": False,
        "policy_steps": 200,
        "select_interval": 0,
        "lr": 0.01,
        "lr_decay": 0.1,
        "clip_norm": 1.0,
        "explosion_factor": 0.0,
        "gradient_decay": 1.0,
        "fallback": True,
        "reward_width_start": None,
        "reward_width_steps": 0.6,
        "reward_width_updates": None,
    },
    description="a complete starting point for a new task's recipes",
)

#: The paper's algorithm (Sec. IV-V), as options over :data:`BASE`: Eq. 9's RBF policy with
#: centres from ``p(x_0)`` and no goal feedback, fresh paths and start states every policy
#: step, plain Adam on Eq. 8 (no selection, no reward-width schedule, no undo beyond skipping
#: a step whose trajectories were all rejected, no early end, no guard, no fall-back), GP
#: refits warm-started from the last fit with a zero prior mean and no length-scale floor.
#: Where the paper gives no value, the pathwise-PILCO reference's (j-wilson/GPflowPILCO:
#: its example's 128 paths, 256 features and 500 steps; lr 0.01 decayed 100x; 30 centres)
#: or PILCO's (initial weights of std 0.1). docs/recipes.md lists what cannot be turned off.
PAPER: Mapping[str, Any] = MappingProxyType(
    {
        "num_paths": 128,
        "num_features": 256,
        "fixed_samples": False,
        "path_pool": 0,
        "policy_steps": 500,
        "lr": 0.01,
        "lr_decay": 0.01,
        "skip_patience": 500,
        "min_kept_fraction": 0.0,
        "undo_fraction": 1.0,
        "select_interval": 0,
        "reward_width_start": None,
        "goal_feedback": False,
        "fallback": False,
        "explosion_factor": 0.0,
        "gp_restart": False,
        "gp_mean": "zero",
        "gp_min_lengthscale": 0.0,
        "num_centers": 30,
        "policy_lengthscale": 1.0,
        "init_weight_std": 0.1,
        "center_spread": "initial",
        "fan_in_scaling": False,
    }
)


__all__ = ["BASE", "PAPER", "Recipe"]
