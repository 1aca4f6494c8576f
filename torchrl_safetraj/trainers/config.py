"""The configuration of a ``safetraj train`` run: one dataclass, one line of doc per field.

Fields left at ``None`` take the task's default from :data:`TASK_DEFAULTS` when the config is
:meth:`~TrainConfig.resolve`-d. The defaults are the paper's settings (Sec. V: ``J = 1`` random
episode, horizon ``T = 50``, ``P`` sampled paths, 10 re-sample attempts, RBF policy) plus the
optimiser settings of the pathwise-PILCO cart-pole (Adam, lr 0.01 decayed, clip-norm 1.0).
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from typing import Any

from torchrl_safetraj._validation import reject_unknown
from torchrl_safetraj.tasks import TASKS, Task, get_task

SAFETY_MODES = ("rejection", "penalty", "none")
WANDB_MODES = ("offline", "online", "disabled")
LOGGERS = ("wandb", "tensorboard", "csv")
DTYPES = ("float32", "float64")
WORLD_MODELS = ("gp", "ensemble")
GP_MEANS = ("zero", "linear")

#: Fields whose ``None`` takes the task's RBF-policy default (the task's attribute named here),
#: the same that :meth:`~torchrl_safetraj.modules.RBFPolicy.for_task` uses.
TASK_POLICY_FIELDS = {
    "num_centers": "policy_centers",
    "policy_lengthscale": "policy_lengthscale",
    "init_weight_std": "policy_init_weight_std",
}

#: Per-task values of the other fields whose default is ``None``.
TASK_DEFAULTS: dict[str, dict[str, Any]] = {
    "cartpole": {
        "episodes": 8,
        # the search that finds the swing-up and the hold within 8 episodes (docs/train.md):
        # 256 paths and start states drawn once per update, 400 Adam steps from lr 0.03 on a
        # reward that starts 1 m wide, steps that keep under 40 % of the trajectories undone,
        # the model's LQR feedback at the upright, each update ending with the best policy it
        # visited (scored every 20 steps), and GP refits that also start from scratch
        "num_paths": 256,
        "fixed_samples": True,
        "policy_steps": 400,
        "lr": 0.03,
        "reward_width_start": 1.0,
        "min_kept_fraction": 0.4,
        "goal_feedback": True,
        "select_interval": 20,
        "path_pool": 0,
        "gp_mean": "zero",
        "gp_min_lengthscale": 0.1,
        # a warm-started GP kept the cart's acceleration as noise and its paths called
        # violating policies safe (docs/notes/2026-12-22-gp-restart.md)
        "gp_restart": True,
        # measured without the guard; the penalty's gradient legitimately outgrows the
        # reward's by 240x when the cart nears a bound (docs/notes/2026-12-cartpole-study.md)
        "explosion_factor": 0.0,
    },
    "panda": {
        "episodes": 25,
        "num_paths": 20,
        # the reach is found in the first updates and then only refined: 60 steps keep a run
        # of 25 episodes under 30 minutes (docs/train.md)
        "policy_steps": 60,
        # drawing 100 functions once per update, not 20 per step, halves a policy step
        # (0.82 s to 0.42 s at N = 841) and the arm learns as fast (docs/train.md)
        "path_pool": 100,
        # the arm's deltas are nearly linear: a linear prior mean, and smooth residual GPs,
        # turn 50-step path Jacobians of 1e53 into about 2 (docs/panda_model.md)
        "gp_mean": "linear",
        "gp_min_lengthscale": 0.5,
        # a refit warm-started for 10 iterations drifted to hyper-parameters 0.1-0.9 nats per
        # datum and output worse than a fit from scratch, whose paths then exploded: keep the
        # better of both per output (docs/panda_model.md)
        "gp_restart": True,
        "fixed_samples": False,
        "lr": 0.01,
        "reward_width_start": None,
        "min_kept_fraction": 0.0,
        "goal_feedback": False,
        "select_interval": 0,
        # an update whose gradients exploded walked a reaching policy off its target
        # (docs/panda_model.md): fall back to the last policy that succeeded instead
        "explosion_factor": 1000.0,
    },
}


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
    task: str = "cartpole"  #: task name: "cartpole" or "panda".
    ceiling: float | None = None  #: panda only: ceiling height (m) above the robot base.
    safety: str = "rejection"  #: "rejection" (penalty + rejection), "penalty" or "none".
    seed: int = 0  #: seed of torch, numpy and the real env.
    episodes: int | None = None  #: E, real episodes run with the learned policy.
    random_episodes: int = 1  #: J, random-policy episodes that pre-train the GP.
    # -- the imagined side -------------------------------------------------------------
    world_model: str = "gp"  #: dynamics model: GPDynamics or the PETS EnsembleDynamics.
    num_paths: int | None = None  #: P, GP function samples per imagined rollout (Eq. 8).
    horizon: int | None = None  #: T, imagined rollout length (default: the task's horizon).
    num_features: int = 256  #: random Fourier features per path and output (Eq. 7 prior).
    fixed_samples: bool | None = None  #: one draw of paths and x0 per episode, not per policy step.
    path_pool: int | None = None  #: Q >= P functions drawn once per update, P per step; 0: no pool.
    max_resample_attempts: int = 10  #: redraws when every imagined trajectory is rejected.
    skip_patience: int = 3  #: steps in a row all rejected that end an update (docs/train.md).
    min_kept_fraction: float | None = None  #: undo a policy step keeping less than this share.
    # float32 for the Panda too: with the linear mean and the joint limits its 50-step gradients
    # stay near 1, and a policy step takes 0.46 s instead of 0.78 s at N = 950 (docs/train.md)
    dtype: str = "float32"  #: dtype of the paths, the model env and the policy.
    compile_policy: bool = False  #: torch.compile the policy in imagined rollouts (speed only).
    num_inducing: int | None = None  #: GP only: M inducing points (None: exact GP).
    gp_max_iter: int = 100  #: GP only: L-BFGS iterations per (re)fit and output, warm-started.
    gp_mean: str | None = None  #: GP only: prior mean of the deltas, "zero" or "linear" (ridge).
    gp_min_lengthscale: float | None = None  #: GP only: length-scale floor (standardised units).
    gp_restart: bool | None = None  #: GP only: refits start also from the default; best per output.
    # -- the policy and its optimiser ---------------------------------------------------
    num_centers: int | None = None  #: RBF centres per action dimension (Eq. 9).
    policy_lengthscale: float | None = None  #: initial length-scale of the RBF policy's features.
    init_weight_std: float | None = None  #: std of the initial RBF weights; 0: zero action.
    goal_feedback: bool | None = None  #: add LQR feedback at the task's goal, gain from the model.
    policy_steps: int | None = None  #: K, Adam steps on the PILCO loss per episode.
    select_interval: int | None = None  #: score every N steps, end with the best policy; 0: off.
    lr: float | None = None  #: Adam learning rate at the start of every episode's K steps.
    lr_decay: float = 0.1  #: factor the learning rate decays by over the K steps.
    clip_norm: float = 1.0  #: gradient-norm clipping threshold.
    explosion_factor: float | None = None  #: guard: drop norms over this x recent median; 0: off.
    gradient_decay: float = 1.0  #: lambda in (0, 1]: gradient through k imagined steps x lambda^k.
    reward_width_start: float | None = None  #: reward width at each update's start (task's: off).
    reward_width_steps: float = 0.6  #: fraction of K over which it narrows to the task's.
    reward_width_updates: int | None = None  #: updates, from the first, that start wide.
    # -- output ------------------------------------------------------------------------
    output_dir: str = "runs"  #: parent folder of the run folder.
    name: str | None = None  #: experiment name, W&B group (default: "<task>-<safety>").
    wandb: str = "offline"  #: W&B mode: "offline", "online" or "disabled" (CSV logger).
    video: bool = True  #: record a GIF of an evaluation episode after every policy update.
    progress: bool = True  #: show progress bars over episodes and policy steps.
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
        """The experiment (W&B group) name."""
        return self.name or f"{self.task}-{self.safety}"

    @property
    def run_name(self) -> str:
        """The run folder's name: one per experiment and seed."""
        return f"{self.experiment}-seed{self.seed}"

    @property
    def run_dir(self) -> str:
        """Where the run writes: ``output_dir / run_name``."""
        return os.path.join(self.output_dir, self.run_name)

    def resolve(self) -> TrainConfig:
        """A validated copy with the task defaults filled in.

        Raises:
            ValueError: naming the first invalid field, its value and what is expected.
        """
        if self.task not in TASKS:
            raise ValueError(
                f"unknown task {self.task!r}; choose one of: {', '.join(sorted(TASKS))}."
            )
        filled = {
            key: value
            for key, value in TASK_DEFAULTS[self.task].items()
            if getattr(self, key) is None
        }
        task = get_task(self.task)
        for key, attribute in TASK_POLICY_FIELDS.items():
            if getattr(self, key) is None:
                filled[key] = getattr(task, attribute)
        if self.horizon is None:
            filled["horizon"] = task.horizon
        cfg = dataclasses.replace(self, **filled)
        cfg._validate()
        return cfg

    def _validate(self) -> None:
        _choice("safety", self.safety, SAFETY_MODES)
        _choice("wandb", self.wandb, WANDB_MODES)
        _choice("logger", self.logger, LOGGERS)
        _choice("dtype", self.dtype, DTYPES)
        _choice("world_model", self.world_model, WORLD_MODELS)
        _choice("gp_mean", self.gp_mean, GP_MEANS)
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
            ("num_centers", 1),
            ("policy_steps", 0),
        ):
            _integer(name, getattr(self, name), minimum)
        if self.num_inducing is not None:
            _integer("num_inducing", self.num_inducing, 1)
        if self.ceiling is not None:
            if self.task != "panda":
                raise ValueError(
                    f"ceiling is an option of the panda task only (the height of its ceiling), "
                    f"got ceiling={self.ceiling!r} with task {self.task!r}."
                )
            if not _is_number(self.ceiling) or not self.ceiling > 0:
                raise ValueError(
                    f"ceiling must be a positive number of metres above the robot base, got "
                    f"{self.ceiling!r}."
                )
        if self.goal_feedback and get_task(self.task).goal_state is None:
            raise ValueError(
                f"goal_feedback needs a task with a goal_state to hold; {self.task!r} has none."
            )
        if self.threads is not None:
            _integer("threads", self.threads, 1)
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
        for name in ("lr", "clip_norm", "policy_lengthscale", "gp_min_lengthscale"):
            value = getattr(self, name)
            if not _is_number(value) or not value > 0:
                raise ValueError(f"{name} must be a positive number, got {value!r}.")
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
        for name in ("lr_decay", "gradient_decay"):
            value = getattr(self, name)
            if not _is_number(value) or not 0 < value <= 1:
                raise ValueError(f"{name} must be a number in (0, 1], got {value!r}.")
        for name in ("fixed_samples", "video", "progress", "goal_feedback", "gp_restart"):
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
    "GP_MEANS",
    "LOGGERS",
    "SAFETY_MODES",
    "TASK_DEFAULTS",
    "TASK_POLICY_FIELDS",
    "TrainConfig",
    "WANDB_MODES",
    "WORLD_MODELS",
    "field_docs",
]
