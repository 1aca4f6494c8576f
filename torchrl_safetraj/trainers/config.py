"""The configuration of a ``safetraj train`` run: one dataclass, one line of doc per field.

Fields left at ``None`` take the value of the task's recipe (:class:`~torchrl_safetraj.tasks.
recipe.Recipe`, ``--recipe``, ``"default"`` unless told otherwise) when the config is
:meth:`~TrainConfig.resolve`-d; the horizon is the task's. docs/recipes.md lists the values.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from dataclasses import dataclass
from typing import Any

from torchrl_safetraj._validation import reject_unknown
from torchrl_safetraj.modules.rbf import CENTER_SPREADS
from torchrl_safetraj.safety.certificate import CONFIDENCE, ROLLOUTS, splits_into_functions
from torchrl_safetraj.safety.shield import HORIZON, NUM_PATHS, THRESHOLD
from torchrl_safetraj.tasks import BASE, Task, get_task
from torchrl_safetraj.trainers.evaluate import EVAL_EPISODES

SAFETY_MODES = ("rejection", "penalty", "none")
WANDB_MODES = ("offline", "online", "disabled")
LOGGERS = ("wandb", "tensorboard", "csv")
DTYPES = ("float32", "float64")
WORLD_MODELS = ("gp", "ensemble")
GP_MEANS = ("zero", "linear")
GP_INDUCING = ("learned", "greedy")
GATE_FALLBACKS = ("certified", "shielded")

#: Options a recipe sets (:data:`~torchrl_safetraj.tasks.recipe.BASE`): a run's ``None`` takes
#: the value of its task's recipe.
RECIPE_FIELDS: tuple[str, ...] = tuple(BASE)
#: Recipe options whose ``None`` is a value of its own (off), not "unset".
NONE_MEANS_OFF = ("reward_width_start", "reward_width_updates")


@dataclass
class TrainConfig:
    """Everything a training run needs; saved as the run's ``config.yaml``.

    Examples:
        >>> cfg = TrainConfig(task="cartpole", seed=3).resolve()
        >>> cfg.num_paths, cfg.horizon, cfg.run_name
        (256, 50, 'cartpole-rejection-seed3')
        >>> TrainConfig(episodes=-1).resolve()
        Traceback (most recent call last):
        ...
        ValueError: episodes must be an integer >= 1, got -1.
    """

    # -- what to run -------------------------------------------------------------------
    task: str = "cartpole"  #: "cartpole", "panda", or "module:factory" of your own task.
    recipe: str = "default"  #: the task's recipe of defaults: "default" or "paper" (built-ins).
    ceiling: float | None = None  #: panda only: ceiling height (m) above the robot base.
    safety: str = "rejection"  #: "rejection" (penalty + rejection), "penalty" or "none".
    seed: int = 0  #: seed of torch, numpy and the real env.
    episodes: int | None = None  #: E, real episodes run with the learned policy.
    random_episodes: int | None = None  #: J, random-policy episodes that pre-train the GP.
    random_action_scale: float | None = None  #: their actions span this fraction of the range.
    # -- the imagined side -------------------------------------------------------------
    world_model: str = "gp"  #: dynamics model: GPDynamics or the PETS EnsembleDynamics.
    num_paths: int | None = None  #: P, GP function samples per imagined rollout (Eq. 8).
    horizon: int | None = None  #: T, imagined rollout length (default: the task's horizon).
    num_features: int | None = None  #: random Fourier features per path, output (Eq. 7).
    fixed_samples: bool | None = None  #: one draw of paths and x0 per update, not per policy step.
    path_pool: int | None = None  #: Q >= P functions drawn once per update, P per step; 0: no pool.
    max_resample_attempts: int | None = None  #: redraws when every trajectory is rejected.
    skip_patience: int | None = None  #: all-rejected steps in a row that end an update.
    min_kept_fraction: float | None = None  #: undo a policy step keeping less than this share.
    undo_fraction: float | None = None  #: how far an undo goes back to the last kept point; 1: all.
    dtype: str | None = None  #: dtype of the paths, the model env and the policy.
    compile_policy: bool = False  #: torch.compile the policy in imagined rollouts (speed only).
    num_inducing: int | None = None  #: GP only: M inducing points of a sparse GP; 0: exact GP.
    gp_inducing: str | None = None  #: GP only: sparse GP's inducing inputs "learned" or "greedy".
    gp_max_iter: int | None = None  #: GP only: L-BFGS iterations per (re)fit and output.
    gp_refine_iter: int | None = None  #: GP only: then iterations on all data; 0: the subset only.
    gp_mean: str | None = None  #: GP only: prior mean of the deltas, "zero" or "linear" (ridge).
    gp_min_lengthscale: float | None = None  #: GP only: length-scale floor; 0: none.
    gp_restart: bool | None = None  #: GP only: refits start also from the default; best per output.
    # -- the policy and its optimiser ---------------------------------------------------
    num_centers: int | None = None  #: RBF centres per action dimension (Eq. 9).
    policy_lengthscale: float | None = None  #: initial length-scale of the RBF policy's features.
    init_weight_std: float | None = None  #: std of the initial RBF weights; 0: zero action.
    center_spread: str | None = None  #: RBF centres in the task's "operating" region or p(x0).
    fan_in_scaling: bool | None = None  #: RBF sum over sqrt(centres); off: Eq. 9.
    goal_feedback: bool | None = None  #: add LQR feedback at the task's goal, gain from the model.
    policy_steps: int | None = None  #: K, Adam steps on the PILCO loss per episode.
    select_interval: int | None = None  #: score every N steps, end with the best policy; 0: off.
    lr: float | None = None  #: Adam learning rate at the start of every episode's K steps.
    lr_decay: float | None = None  #: factor the learning rate decays by over the K steps.
    clip_norm: float | None = None  #: gradient-norm clipping threshold.
    explosion_factor: float | None = None  #: guard: drop norms over this x recent median; 0: off.
    fallback: bool | None = None  #: all-rejected updates restart from the last safe policy.
    gradient_decay: float | None = None  #: lambda in (0, 1]: gradient through k steps x lambda^k.
    reward_width_start: float | None = None  #: reward width at each update's start (task's: off).
    reward_width_steps: float | None = None  #: fraction of K over which it narrows.
    reward_width_updates: int | None = None  #: updates, from the first, that start wide.
    # -- safety at deployment ------------------------------------------------------------
    max_violation_prob: float | None = None  #: gate: run a policy if its bound <= it; 1: certify.
    gate_fallback: str = "certified"  #: held back: run the last "certified" one, or it "shielded".
    certify_starts: int = 1  #: gate: starts per model function, S; >1 bounds the functions' rates.
    shield: bool = False  #: run the policy episodes behind a SafetyShield (docs/safety.md).
    shield_horizon: int = HORIZON  #: the shield's look-ahead in steps (H).
    shield_paths: int = NUM_PATHS  #: the shield's model paths per look-ahead (M).
    shield_threshold: float = THRESHOLD  #: predicted violation probability it acts above.
    # -- output ------------------------------------------------------------------------
    output_dir: str = "runs"  #: parent folder of the run folder.
    name: str | None = None  #: experiment name, W&B group (default: "<task>-<safety>").
    wandb: str = "offline"  #: W&B mode: "offline", "online" or "disabled" (CSV logger).
    video: bool = True  #: record a GIF of an evaluation episode after every policy update.
    progress: bool = True  #: show progress bars over episodes and policy steps.
    eval_episodes: int = EVAL_EPISODES  #: real rollouts that score each new policy.
    logger: str = "wandb"  #: "wandb" (in the --wandb mode), "tensorboard" or "csv".
    threads: int | None = None  #: torch threads (default: $OMP_NUM_THREADS, else all cores).
    checkpoint_interval: float = 180.0  #: seconds between checkpoints inside a policy update.

    def task_options(self) -> dict[str, Any]:
        """The task factory's keyword arguments this config sets (``get_task(task, **...)``)."""
        return {} if self.ceiling is None else {"ceiling": self.ceiling}

    def make_task(self) -> Task:
        """The task this config trains on: ``get_task(self.task, **self.task_options())``."""
        return get_task(self.task, **self.task_options())

    @property
    def experiment(self) -> str:
        """The experiment (W&B group) name; a ``module:factory`` task names it by both."""
        task = re.sub(r"[^\w.-]+", "-", self.task)
        return self.name or f"{task}-{self.safety}"

    @property
    def run_name(self) -> str:
        """The run folder's name: one per experiment and seed."""
        return f"{self.experiment}-seed{self.seed}"

    @property
    def run_dir(self) -> str:
        """Where the run writes: ``output_dir / run_name``."""
        return os.path.join(self.output_dir, self.run_name)

    def resolve(self) -> TrainConfig:
        """A validated copy with the task's recipe filled in (and the task's horizon).

        Raises:
            ValueError: naming the first invalid field, its value and what is expected; an
                unknown task; a task without the recipe, or a recipe that sets an unknown
                option or leaves one unset.
        """
        if self.ceiling is not None:
            _check_ceiling(self.ceiling, get_task(self.task))
        task = self.make_task()
        recipe = task.recipe(self.recipe)
        unknown = sorted(set(recipe) - set(RECIPE_FIELDS))
        if unknown:
            raise ValueError(
                f"recipe {recipe.name!r} of task {self.task!r} sets {', '.join(unknown)}, which "
                f"a recipe cannot set; it sets these options: {', '.join(RECIPE_FIELDS)}."
            )
        missing = [
            key
            for key in RECIPE_FIELDS
            if key not in recipe and key not in NONE_MEANS_OFF and getattr(self, key) is None
        ]
        if missing:
            raise ValueError(
                f"recipe {recipe.name!r} of task {self.task!r} leaves {', '.join(missing)} "
                "unset; derive it from torchrl_safetraj.tasks.BASE, which sets every option "
                "(docs/tasks.md#writing-a-task)."
            )
        filled = {key: value for key, value in recipe.items() if getattr(self, key) is None}
        if self.horizon is None:
            filled["horizon"] = task.horizon
        cfg = dataclasses.replace(self, **filled)
        cfg._validate(task)
        return cfg

    def _validate(self, task: Task) -> None:
        _choice("safety", self.safety, SAFETY_MODES)
        _choice("center_spread", self.center_spread, CENTER_SPREADS)
        _choice("wandb", self.wandb, WANDB_MODES)
        _choice("logger", self.logger, LOGGERS)
        _choice("dtype", self.dtype, DTYPES)
        _choice("world_model", self.world_model, WORLD_MODELS)
        _choice("gp_mean", self.gp_mean, GP_MEANS)
        _choice("gp_inducing", self.gp_inducing, GP_INDUCING)
        if self.gp_refine_iter == 0 and self.gp_restart is False:
            raise ValueError(
                "gp_refine_iter 0 keeps a refit's warm start as it is and needs gp_restart (the "
                "fit from scratch on the subset): drop --no-gp-restart or set --gp-refine-iter."
            )
        _choice("gate_fallback", self.gate_fallback, GATE_FALLBACKS)
        if self.gate_fallback != "certified" and self.max_violation_prob is None:
            raise ValueError(
                f"gate_fallback {self.gate_fallback!r} is what the deployment gate runs for a "
                "policy it holds back; set max_violation_prob (--max-violation-prob EPS) too."
            )
        _integer("certify_starts", self.certify_starts, 1)
        if self.certify_starts > 1:
            if self.max_violation_prob is None:
                raise ValueError(
                    f"certify_starts {self.certify_starts} sets the deployment gate's "
                    "certificate; set max_violation_prob (--max-violation-prob EPS) too."
                )
            if not splits_into_functions(ROLLOUTS, self.certify_starts, CONFIDENCE):
                valid = [s for s in range(1, 60) if splits_into_functions(ROLLOUTS, s, CONFIDENCE)]
                raise ValueError(
                    f"certify_starts must split the gate's {ROLLOUTS} rollouts into enough "
                    f"functions to bound their {CONFIDENCE:g} quantile: one of "
                    f"{', '.join(map(str, valid))}, got {self.certify_starts}."
                )
        _integer("shield_horizon", self.shield_horizon, 1)
        _integer("shield_paths", self.shield_paths, 1)
        if not _is_number(self.shield_threshold) or not 0 <= self.shield_threshold <= 1:
            raise ValueError(
                f"shield_threshold must be a probability in [0, 1], got {self.shield_threshold!r}."
            )
        for name, minimum in (
            ("seed", 0),
            ("episodes", 1),
            ("random_episodes", 1),
            ("num_paths", 1),
            ("horizon", 1),
            ("num_features", 1),
            ("max_resample_attempts", 0),
            ("skip_patience", 1),
            ("gp_max_iter", 1),
            ("gp_refine_iter", 0),
            ("num_inducing", 0),
            ("num_centers", 1),
            ("policy_steps", 0),
        ):
            _integer(name, getattr(self, name), minimum)
        if self.goal_feedback and task.goal_state is None:
            raise ValueError(
                f"goal_feedback needs a task with a goal_state to hold; {self.task!r} has none."
            )
        if task.env_id is None:
            raise ValueError(
                f"task {self.task!r} has no real environment to train on: give the Task an "
                "env_id, a gymnasium id its module registers (docs/tasks.md#writing-a-task)."
            )
        if self.max_violation_prob is not None and not (
            _is_number(self.max_violation_prob) and 0 < self.max_violation_prob <= 1
        ):
            raise ValueError(
                "max_violation_prob must be a probability in (0, 1] (a policy runs on the real "
                "system if its certified violation bound is at most it; 1 certifies every policy "
                f"and holds none back) or none, got {self.max_violation_prob!r}."
            )
        if self.threads is not None:
            _integer("threads", self.threads, 1)
        _integer("eval_episodes", self.eval_episodes, 1)
        if not _is_number(self.checkpoint_interval) or self.checkpoint_interval < 0:
            raise ValueError(
                f"checkpoint_interval must be a number of seconds >= 0, got {self.checkpoint_interval!r}."
            )
        if self.reward_width_updates is not None:
            _integer("reward_width_updates", self.reward_width_updates, 1)
        if self.path_pool != 0 and not (
            isinstance(self.path_pool, int)
            and not isinstance(self.path_pool, bool)
            and self.path_pool >= self.num_paths
        ):
            raise ValueError(
                f"path_pool must be 0 (no pool) or an integer >= num_paths "
                f"({self.num_paths}), got {self.path_pool!r}."
            )
        for name in ("lr", "clip_norm", "policy_lengthscale"):
            value = getattr(self, name)
            if not _is_number(value) or not value > 0:
                raise ValueError(f"{name} must be a positive number, got {value!r}.")
        if not _is_number(self.gp_min_lengthscale) or self.gp_min_lengthscale < 0:
            raise ValueError(
                "gp_min_lengthscale must be a number >= 0 (0: no floor), got "
                f"{self.gp_min_lengthscale!r}."
            )
        if not _is_number(self.explosion_factor) or not (
            self.explosion_factor == 0 or self.explosion_factor > 1
        ):
            raise ValueError(
                "explosion_factor must be 0 (no guard) or a number > 1 (times the run's recent "
                f"median gradient norm), got {self.explosion_factor!r}."
            )
        if not _is_number(self.init_weight_std) or self.init_weight_std < 0:
            raise ValueError(
                f"init_weight_std must be a number >= 0, got {self.init_weight_std!r}."
            )
        if self.reward_width_start is not None and not (
            _is_number(self.reward_width_start) and self.reward_width_start > 0
        ):
            raise ValueError(
                "reward_width_start must be a positive number or none, got "
                f"{self.reward_width_start!r}."
            )
        if not _is_number(self.reward_width_steps) or not 0 <= self.reward_width_steps <= 1:
            raise ValueError(
                f"reward_width_steps must be a number in [0, 1], got {self.reward_width_steps!r}."
            )
        if not _is_number(self.min_kept_fraction) or not 0 <= self.min_kept_fraction < 1:
            raise ValueError(
                f"min_kept_fraction must be a number in [0, 1), got {self.min_kept_fraction!r}."
            )
        if (
            isinstance(self.select_interval, bool)
            or not isinstance(self.select_interval, int)
            or self.select_interval < 0
        ):
            raise ValueError(
                "select_interval must be an integer >= 0 (policy steps between scores; 0: "
                f"the update ends with its last policy), got {self.select_interval!r}."
            )
        for name in ("lr_decay", "gradient_decay", "random_action_scale", "undo_fraction"):
            value = getattr(self, name)
            if not _is_number(value) or not 0 < value <= 1:
                raise ValueError(f"{name} must be a number in (0, 1], got {value!r}.")
        for name in (
            "fixed_samples",
            "video",
            "progress",
            "goal_feedback",
            "gp_restart",
            "fallback",
            "fan_in_scaling",
            "shield",
        ):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}.")
        for name in ("output_dir", "name"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, str) or not value):
                raise ValueError(f"{name} must be a non-empty string, got {value!r}.")
        if self.name is not None and os.sep in self.name:
            raise ValueError(f"name must not contain {os.sep!r}, got {self.name!r}.")

    # -- (de)serialisation ---------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain-data view (what ``config.yaml`` holds)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "config") -> TrainConfig:
        """Builds a config from a mapping, rejecting unknown keys.

        Raises:
            ValueError: on an unknown key (named, with the valid ones) or a non-mapping.
        """
        if not isinstance(data, dict):
            raise ValueError(
                f"{source} must be a mapping of option: value, got {type(data).__name__}."
            )
        reject_unknown(data, [f.name for f in dataclasses.fields(cls)], what="option", where=source)
        return cls(**data)


def field_docs() -> dict[str, str]:
    """One line of documentation per field (the ``#:`` comments), for ``--help``."""
    import inspect

    docs = {}
    for line in inspect.getsource(TrainConfig).splitlines():
        name, sep, doc = line.strip().partition("#:")
        if sep and ":" in name:
            docs[name.split(":")[0].strip()] = doc.strip()
    return docs


def _check_ceiling(ceiling: Any, task: Task) -> None:
    if not hasattr(task, "ceiling"):
        raise ValueError(
            f"ceiling is an option of a task with a ceiling (the panda), got ceiling={ceiling!r} "
            f"with task {task.name!r}."
        )
    if not _is_number(ceiling) or not ceiling > 0:
        raise ValueError(
            f"ceiling must be a positive number of metres above the robot base, got {ceiling!r}."
        )


def _choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"unknown {name} {value!r}; choose one of: {', '.join(choices)}.")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _integer(name: str, value: Any, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}.")


__all__ = [
    "DTYPES",
    "GATE_FALLBACKS",
    "GP_INDUCING",
    "GP_MEANS",
    "LOGGERS",
    "NONE_MEANS_OFF",
    "RECIPE_FIELDS",
    "SAFETY_MODES",
    "TrainConfig",
    "WANDB_MODES",
    "WORLD_MODELS",
    "field_docs",
]
