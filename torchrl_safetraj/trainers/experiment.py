"""The components of a run, built from its config: env, data, model, imagined env, policy, loss.

=======================================  ===========================================================
paper (Sec. IV, V)                       here (TorchRL part)
=======================================  ===========================================================
real system, episode ends at violation   ``GymEnv`` + ``SafetyRejection(terminate=True)``
J random episodes pre-train the model    :class:`~.warmup.WarmupPolicy` in the same ``Collector``
data of all episodes                     ``TensorDictReplayBuffer(LazyTensorStorage)``
GP dynamics (Eqs. 3-6), refit per ep.    :class:`~torchrl_safetraj.models.gp.GPDynamics`, warm-started
                                         (``--world-model ensemble``: :class:`~torchrl_safetraj.models.ensemble.EnsembleDynamics`)
P pathwise samples (Eq. 7), horizon T    ``PathwiseModelEnv`` + ``SafetyRejection`` (flags only)
expected return (Eq. 8), rejection       :class:`~torchrl_safetraj.objectives.pilco.PILCOLoss`
RBF policy (Eq. 9)                       :class:`~torchrl_safetraj.modules.rbf.RBFPolicy`
policy search                            K Adam steps per episode, clipped, lr decayed
=======================================  ===========================================================

The Trainer's batch is one real episode (``Collector(..., frames_per_batch=1,
trajs_per_batch=1)``: one frame per collector iteration, so an episode never starts with
a policy that is about to be replaced). :func:`load_policy` and :func:`load_model` read the
components of a finished run back from its checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.checkpoint import Checkpoint
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, EnvBase, TransformedEnv

from torchrl_safetraj.envs.model_env import PathwiseModelEnv
from torchrl_safetraj.models.ensemble import EnsembleDynamics
from torchrl_safetraj.models.gp import GPDynamics
from torchrl_safetraj.models.world_model import PathwiseWorldModel
from torchrl_safetraj.modules.rbf import RBFPolicy
from torchrl_safetraj.objectives.pilco import PILCOLoss
from torchrl_safetraj.safety.gate import DeploymentGate
from torchrl_safetraj.safety.shield import SafetyShield
from torchrl_safetraj.tasks.base import Task
from torchrl_safetraj.trainers.bookkeeping import RunState
from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.evaluate import make_real_env
from torchrl_safetraj.trainers.run_dir import RunDir
from torchrl_safetraj.trainers.warmup import WarmupPolicy
from torchrl_safetraj.transforms.gradient import GradientDecay
from torchrl_safetraj.transforms.safety import SafetyRejection

#: the deployment gate's certificates draw from ``seed + GATE_SEED_OFFSET + i`` (decision
#: ``i``), a stream of their own: a gated run draws its updates' paths as an ungated one.
GATE_SEED_OFFSET = 30_000


@dataclass
class Experiment:
    """Everything a run is made of (built by :func:`build`)."""

    config: TrainConfig
    task: Task
    env: EnvBase
    replay_buffer: TensorDictReplayBuffer
    model: GPDynamics | EnsembleDynamics
    world_model: PathwiseWorldModel
    model_env: TransformedEnv
    policy: RBFPolicy
    actor: TensorDictModule
    loss: PILCOLoss
    optimizer: torch.optim.Optimizer
    collector: Collector
    state: RunState
    gate: DeploymentGate | None = None
    shield: SafetyShield | None = None


def build(config: TrainConfig) -> Experiment:
    """Builds the components of a run from a resolved config (no files are touched).

    Examples:
        >>> exp = build(TrainConfig(episodes=1, policy_steps=1, num_paths=4).resolve())
        >>> exp.model_env.batch_size, exp.loss.mode
        (torch.Size([4]), 'rejection')
        >>> exp.collector.shutdown()
    """
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    task = config.make_task()
    state = RunState(random_episodes=config.random_episodes, episodes=config.episodes)
    env = make_real_env(task)
    replay_buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(state.total_episodes * task.horizon)
    )
    model, world_model = make_world_model(config, task)
    model_env = TransformedEnv(
        PathwiseModelEnv(
            world_model,
            task=task,
            num_paths=config.num_paths,
            pool_size=config.path_pool or None,
            # a pool is drawn once per update (ModelRefit), never per step
            resample_on_reset=not (config.fixed_samples or config.path_pool),
        ),
        Compose(
            SafetyRejection(task.violation),  # flags only: the loss masks, never resets
            # lambda = 1 would pass the gradient unchanged: no transform in the hot loop then
            *([GradientDecay(config.gradient_decay)] if config.gradient_decay < 1 else []),
        ),
    )
    policy, actor = make_actor(config, task)
    loss = PILCOLoss(
        actor,
        model_env,
        horizon=config.horizon,
        mode=config.safety,
        max_resample_attempts=config.max_resample_attempts,
        compile_policy=config.compile_policy,
    )
    optimizer = torch.optim.Adam(loss.parameters(), lr=config.lr)
    shield_options = {
        "horizon": config.shield_horizon,
        "num_paths": config.shield_paths,
        "threshold": config.shield_threshold,
    }
    gate = None
    if config.max_violation_prob is not None:
        fallback = None
        if config.gate_fallback == "shielded":
            fallback = make_shield(actor, world_model, task, **shield_options)
        gate = DeploymentGate(
            actor,
            model,
            task,
            max_violation_prob=config.max_violation_prob,
            horizon=config.horizon,
            starts_per_path=config.certify_starts,
            dtype=world_model.dtype,
            sample_kwargs=world_model.sample_kwargs,
            fallback=fallback,
            seed=config.seed + GATE_SEED_OFFSET,
        )
    deployed = actor if gate is None else gate
    shield = make_shield(deployed, world_model, task, **shield_options) if config.shield else None
    collector = Collector(
        env,
        WarmupPolicy(
            deployed if shield is None else shield,
            env.action_spec,
            state,
            scale=config.random_action_scale,
        ),
        frames_per_batch=1,
        total_frames=-1,
        trajs_per_batch=1,
        traj_format="cat",
        auto_register_policy_transforms=False,  # the RBF policy is stateless
    )
    return Experiment(
        config=config,
        task=task,
        env=env,
        replay_buffer=replay_buffer,
        model=model,
        world_model=world_model,
        model_env=model_env,
        policy=policy,
        actor=actor,
        loss=loss,
        optimizer=optimizer,
        collector=collector,
        state=state,
        gate=gate,
        shield=shield,
    )


def make_shield(
    policy: TensorDictModuleBase, world_model: PathwiseWorldModel, task: Task, **options
) -> SafetyShield:
    """``policy`` behind a :class:`SafetyShield` on ``world_model``'s dynamics model (its
    dtype and path options); ``options`` are the shield's (``horizon``, ``num_paths``,
    ``threshold``)."""
    return SafetyShield(
        policy,
        world_model.model,
        task,
        dtype=world_model.dtype,
        sample_kwargs=world_model.sample_kwargs,
        **options,
    )


def make_world_model(
    config: TrainConfig, task: Task
) -> tuple[GPDynamics | EnsembleDynamics, PathwiseWorldModel]:
    """The dynamics model of ``config.world_model`` (not fitted) and its world model.

    The world model draws its paths in the pipeline dtype, lazily: the model env's first
    reset comes after :class:`~.refit.ModelRefit`'s first fit.

    Examples:
        >>> from torchrl_safetraj.tasks import get_task
        >>> config = TrainConfig(world_model="ensemble").resolve()
        >>> model, world_model = make_world_model(config, get_task("cartpole"))
        >>> type(model).__name__, world_model.dtype, world_model.num_paths
        ('EnsembleDynamics', torch.float32, None)
    """
    dtype = getattr(torch, config.dtype)
    if config.world_model == "ensemble":
        model = EnsembleDynamics(task.obs_dim, task.action_dim)
        return model, PathwiseWorldModel(model, dtype=dtype)
    gp = GPDynamics(
        task.obs_dim,
        task.action_dim,
        num_inducing=config.num_inducing or None,  # 0: the exact GP
        inducing=config.gp_inducing,
        min_lengthscale=config.gp_min_lengthscale,
        mean=config.gp_mean,
        restart=config.gp_restart,
        max_iter=config.gp_max_iter,
        refine_iter=config.gp_refine_iter,
    )
    return gp, PathwiseWorldModel(
        gp, sample_kwargs={"num_features": config.num_features}, dtype=dtype
    )


def make_actor(config: TrainConfig, task: Task) -> tuple[RBFPolicy, TensorDictModule]:
    """The RBF policy (in the pipeline dtype) and its TensorDict actor."""
    policy = RBFPolicy.for_task(
        task,
        recipe=config.recipe,
        num_centers=config.num_centers,
        init_weight_std=config.init_weight_std,
        init_lengthscale=config.policy_lengthscale,
        goal_feedback=config.goal_feedback,
        center_spread=config.center_spread,
        fan_in_scaling=config.fan_in_scaling,
    ).to(getattr(torch, config.dtype))
    return policy, TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])


def load_policy(config: TrainConfig, run: RunDir) -> tuple[Task, TensorDictModule]:
    """The task and the actor of ``run``'s last (whole) checkpoint.

    Raises:
        ValueError: if the checkpoint has no policy that fits the config.
    """
    task = config.make_task()
    _, actor = make_actor(config, task)
    _load_component(run, "policy", actor, what="policy")
    return task, actor


def load_model(
    config: TrainConfig, run: RunDir
) -> tuple[GPDynamics | EnsembleDynamics, PathwiseWorldModel]:
    """The dynamics model of ``run``'s last (whole) checkpoint (the one the last policy
    update used) and a world model of it built as the run's (no paths drawn).

    Raises:
        ValueError: if the checkpoint has no model that fits the config.
    """
    model, world_model = make_world_model(config, config.make_task())
    name = f"trainer_module.{config.world_model}"
    _load_component(run, name, model, what=f"{config.world_model} model")
    return model, world_model


def _load_component(run: RunDir, name: str, value, *, what: str) -> None:
    """Loads the component ``name`` of ``run``'s last checkpoint into ``value``."""
    try:
        Checkpoint(**{name: value}).load(run.latest_checkpoint(), components=[name])
    except Exception as err:  # a foreign or damaged checkpoint
        raise ValueError(f"cannot load the {what} of {run.path}: {err}") from None


__all__ = [
    "Experiment",
    "build",
    "load_model",
    "load_policy",
    "make_actor",
    "make_world_model",
]
