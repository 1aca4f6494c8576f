"""Train a safe cart-pole policy on ``torchrl.trainers.Trainer``: the paper's episodic loop.

Read top to bottom. One Trainer batch is one real episode, and each stage of the paper's loop
(Sec. IV) is one of the library's public hooks (``torchrl_safetraj.trainers``: ``bookkeeping``,
``refit``, ``search_rules``, ``schedules``, ``stepper``, ``warmup``) at its Trainer stage:

1. a ``Collector`` (``trajs_per_batch=1``) runs the real constrained cart-pole, ended at its
   first violation (``make_real_env``: ``GymEnv("SafeCartPole-v0")`` +
   ``SafetyRejection(terminate=True)``); ``WarmupPolicy`` acts at random for the first ``J``
   episodes, then runs the ``RBFPolicy``;
2. ``batch_process``: ``ReplayBufferTrainer.extend`` adds the episode to a
   ``TensorDictReplayBuffer``; ``pre_steps_log``: ``EpisodeLog`` scores it and hands the row
   to ``write`` below (one printed line per episode);
3. ``pre_optim_steps``: ``ModelRefit`` fits the dynamics model on all data (``GPDynamics``, or
   ``EnsembleDynamics`` with ``--world-model ensemble``) and redraws the ``P`` paths of the
   imagined env, a ``PathwiseModelEnv`` whose trajectories ``SafetyRejection`` flags;
4. ``optim_steps_per_batch=K`` steps of ``PolicyStepper`` (TorchRL's default step, clipped)
   on ``PILCOLoss`` with Adam. ``UpdateGuard`` undoes a step that keeps no imagined trajectory
   and ends an update that keeps none for a few steps in a row; one that keeps none from its
   start restarts from ``LastSafePolicy``, the last policy that ran a real episode without
   violation. TorchRL's ``LRSchedulerHook`` decays the learning rate after every step;
   ``ModelRefit`` restarts it before every update;
5. ``post_steps``: ``UpdateWeights`` hands the new policy to the collector; ``post_steps_log``:
   ``PolicyEvaluation`` puts the update's stats into the next episode's row.

``safetraj train`` runs this loop with run folders, checkpoints, loggers and evaluation
rollouts (``torchrl_safetraj.trainers.loop``; its hooks and their order: ``trainers.stages``); the
defaults here are its cart-pole settings.
Run ``python examples/train_with_trainer.py`` (or ``--smoke`` for a tiny budget).
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.trainers import ReplayBufferTrainer, Trainer, UpdateWeights

from torchrl_safetraj import (
    EnsembleDynamics,
    GPDynamics,
    PathwiseModelEnv,
    PathwiseWorldModel,
    PILCOLoss,
    RBFPolicy,
    SafetyRejection,
)
from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.trainers.bookkeeping import EpisodeLog, PolicyEvaluation, RunState
from torchrl_safetraj.trainers.evaluate import make_real_env
from torchrl_safetraj.trainers.metrics import UpdateStats
from torchrl_safetraj.trainers.refit import ModelRefit
from torchrl_safetraj.trainers.schedules import make_lr_schedule, restart_lr_schedule
from torchrl_safetraj.trainers.search_rules import LastSafePolicy, UpdateGuard
from torchrl_safetraj.trainers.stepper import PolicyStepper
from torchrl_safetraj.trainers.warmup import WarmupPolicy


@dataclass
class Config:
    world_model: str = "gp"  # "gp" (GPDynamics) or "ensemble" (EnsembleDynamics)
    random_episodes: int = 1  # J, random real episodes before the first update
    episodes: int = 8  # E, real episodes of the learned policy
    policy_steps: int = 250  # K, Adam steps on the PILCO loss after every episode
    num_paths: int = 30  # P, imagined trajectories per loss evaluation
    horizon: int = 50  # T, imagined steps
    num_centers: int | None = None  # RBF centres per action dimension (None: the task's, 50)
    num_features: int = 256  # random Fourier features per GP path and output
    gp_max_iter: int = 100  # L-BFGS iterations per GP fit (warm-started)
    safety: str = "rejection"  # PILCOLoss mode: "rejection", "penalty" or "none"
    lr: float = 0.01  # Adam learning rate at the start of every update
    lr_decay: float = 0.1  # factor the learning rate decays by over the K steps
    clip_norm: float = 1.0  # gradient-norm clipping (pathwise gradients are heavy-tailed)
    seed: int = 0

    @classmethod
    def smoke(cls) -> Config:
        """A budget small enough for the test suite."""
        return cls(
            episodes=2, policy_steps=3, num_paths=4, horizon=15, num_centers=10,
            num_features=64, gp_max_iter=20,
        )  # fmt: skip


def main(cfg: Config) -> list[dict]:
    """Runs the loop; returns the metrics row of every real episode (``EpisodeLog``'s)."""
    if cfg.world_model not in ("gp", "ensemble"):
        raise ValueError(f"world_model must be 'gp' or 'ensemble', got {cfg.world_model!r}.")
    torch.manual_seed(cfg.seed)
    task = get_task("cartpole")
    dtype = torch.float32  # of the paths, the imagined env and the policy
    state = RunState(random_episodes=cfg.random_episodes, episodes=cfg.episodes)

    env = make_real_env(task)
    env.set_seed(cfg.seed)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(state.total_episodes * task.horizon))
    if cfg.world_model == "ensemble":
        model = EnsembleDynamics(task.obs_dim, task.action_dim)
        world_model = PathwiseWorldModel(model, dtype=dtype)
    else:
        model = GPDynamics(task.obs_dim, task.action_dim, max_iter=cfg.gp_max_iter)
        world_model = PathwiseWorldModel(
            model, sample_kwargs={"num_features": cfg.num_features}, dtype=dtype
        )
    # not fitted yet: the env draws its paths at ModelRefit's first fit
    model_env = TransformedEnv(
        PathwiseModelEnv(world_model, task=task, num_paths=cfg.num_paths, dtype=dtype),
        SafetyRejection(task.violation),  # flags only: the loss masks, never resets
    )
    policy = RBFPolicy.for_task(task, num_centers=cfg.num_centers).to(dtype)
    actor = TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])
    loss = PILCOLoss(actor, model_env, horizon=cfg.horizon, mode=cfg.safety)
    optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.lr)
    # one frame per iteration: an episode never starts with a policy about to be replaced
    collector = Collector(
        env, WarmupPolicy(actor, env.action_spec, state), frames_per_batch=1, total_frames=-1,
        trajs_per_batch=1, traj_format="cat", auto_register_policy_transforms=False,
    )  # fmt: skip

    stats = UpdateStats()
    trainer = Trainer(
        collector=collector,
        total_frames=state.total_episodes * task.horizon,  # EpisodeLog stops it sooner
        frame_skip=1,
        optim_steps_per_batch=cfg.policy_steps,
        loss_module=loss,
        optimizer=optimizer,
        optimization_stepper=PolicyStepper(stats),
        clip_norm=cfg.clip_norm,
        progress_bar=False,
    )
    rows: list[dict] = []
    safe_policy = LastSafePolicy(policy)

    def write(row: dict) -> None:
        safe_policy.record(row)  # a policy episode without violation: the fallback
        rows.append(row)
        print(
            f"episode {row['episode']:3d} ({row['phase']})  task return "
            f"{row['task_return']:7.3f}  violation {int(row['violation'])}  "
            f"expected return {row['expected_return']:7.3f}"
        )

    lr_schedule = make_lr_schedule(optimizer, decay=cfg.lr_decay, steps=cfg.policy_steps)
    refit = ModelRefit(
        state=state, model=model, replay_buffer=buffer, model_env=model_env, task=task,
        fixed_samples=False, stats=stats, on_start=lambda fit_s: restart_lr_schedule(lr_schedule),
    )  # fmt: skip
    guard = UpdateGuard(stats, policy.parameters(), skip_patience=3, fallback=safe_policy.restore)
    trainer.register_op("batch_process", ReplayBufferTrainer(buffer).extend)
    EpisodeLog(state=state, task=task, write=write).register(trainer)
    refit.register(trainer)
    guard.register(trainer)  # after the refit's start states, before the schedule
    lr_schedule.register(trainer)
    UpdateWeights(collector, update_weights_interval=1).register(trainer)
    PolicyEvaluation(state=state, refit=refit, stats=stats).register(trainer)
    trainer.train()
    print(f"{len(buffer)} real transitions in the replay buffer")
    return rows


def parse_args(argv: list[str] | None = None) -> Config:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="tiny budget (for tests)")
    for field in dataclasses.fields(Config):
        kind = int if field.default is None else type(field.default)  # None: num_centers
        parser.add_argument(f"--{field.name.replace('_', '-')}", type=kind)
    args = parser.parse_args(argv)
    cfg = Config.smoke() if args.smoke else Config()
    overrides = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(Config)
        if getattr(args, f.name) is not None
    }
    return dataclasses.replace(cfg, **overrides)


if __name__ == "__main__":
    main(parse_args())
