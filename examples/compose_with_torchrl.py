"""Compose torchrl-safetraj's components in an ordinary TorchRL script.

Read top to bottom; every object is either a plain TorchRL one or one of ours:

1. the real constrained cart-pole, ``GymEnv("SafeCartPole-v0")``, with
   ``SafetyRejection(terminate=True)``: an episode ends at its first violation;
2. a ``Collector`` with ``trajs_per_batch=1`` runs random episodes into a
   ``TensorDictReplayBuffer(LazyTensorStorage)``;
3. ``GPDynamics.fit(buffer[:])`` learns the state deltas;
4. ``PathwiseModelEnv`` rolls out ``P`` GP function samples, flagged by ``SafetyRejection``;
5. ``PILCOLoss`` and ``torch.optim.Adam`` improve an ``RBFPolicy`` for 20 steps.

Run ``python examples/compose_with_torchrl.py`` (or ``--smoke`` for a tiny budget). It prints
one line per optimisation step; the loss goes down.

The loss optimises one fixed draw of paths and start states (``fixed_samples``), so the printed
loss is one deterministic objective. It uses ``mode="penalty"``: from PILCO's random initial
policy every imagined cart leaves the +-0.5 m bounds within the horizon, so
``--mode rejection`` has no trajectory left to average and skips its updates (it prints
``kept 0/P`` and ``resample attempts 10``) until the policy is safer. That is the difficulty
the paper reports for the constrained cart-pole (Sec. V-A); the penalty first teaches the
policy to stay inside.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.modules import RandomPolicy

import torchrl_safetraj.envs  # noqa: F401  (registers SafeCartPole-v0)
from torchrl_safetraj import (
    GPDynamics,
    PathwiseModelEnv,
    PathwiseWorldModel,
    PILCOLoss,
    RBFPolicy,
    SafetyRejection,
)
from torchrl_safetraj.tasks import get_task


@dataclass
class Config:
    episodes: int = 4  # random real episodes for the GP's data
    num_paths: int = 32  # P, imagined trajectories per loss evaluation
    horizon: int = 30  # T, imagined steps
    num_centers: int = 30  # RBF centres per action dimension
    steps: int = 20  # optimisation steps
    lr: float = 0.05  # Adam learning rate
    clip_norm: float = 1.0  # gradient-norm clipping (pathwise gradients are heavy-tailed)
    mode: str = "penalty"  # PILCOLoss mode: "penalty", "rejection" or "none" (see below)
    fixed_samples: bool = True  # one draw of paths and start states for all steps
    seed: int = 0

    @classmethod
    def smoke(cls) -> Config:
        """A budget small enough for the test suite."""
        return cls(episodes=2, num_paths=12, horizon=25, num_centers=10)


def collect(task, cfg: Config) -> TensorDictReplayBuffer:
    """Random episodes of the real env, each ended at its first violation."""
    env = TransformedEnv(GymEnv("SafeCartPole-v0"), SafetyRejection(task.violation, terminate=True))
    env.set_seed(cfg.seed)
    collector = Collector(
        env,
        RandomPolicy(env.action_spec),
        frames_per_batch=task.horizon,
        total_frames=-1,
        trajs_per_batch=1,
        traj_format="cat",
    )
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.episodes * task.horizon))
    for episode, trajectory in enumerate(collector):
        buffer.extend(trajectory)
        print(
            f"episode {episode}: {trajectory.numel()} steps, "
            f"violated: {bool(trajectory['next', 'violated'][-1])}"
        )
        if episode + 1 == cfg.episodes:
            break
    collector.shutdown()
    return buffer


def main(cfg: Config) -> list[float]:
    """Runs the script; returns the loss of every optimisation step."""
    torch.manual_seed(cfg.seed)
    task = get_task("cartpole")
    buffer = collect(task, cfg)
    gp = GPDynamics(task.obs_dim, task.action_dim).fit(buffer[:])

    model_env = TransformedEnv(
        PathwiseModelEnv(
            PathwiseWorldModel(gp),
            task=task,
            num_paths=cfg.num_paths,
            resample_on_reset=not cfg.fixed_samples,
        ),
        SafetyRejection(task.violation),  # flags only: the loss masks
    )
    # PILCO's random initial policy (the cart-pole's own default is the still, zero-weight one)
    policy = RBFPolicy.for_task(
        task, num_centers=cfg.num_centers, init_weight_std=0.3, init_lengthscale=1.0
    ).to(gp.dtype)
    actor = TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])
    loss_fn = PILCOLoss(actor, model_env, horizon=cfg.horizon, mode=cfg.mode)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=cfg.lr)

    start = None
    if cfg.fixed_samples:
        x0 = task.initial_distribution(dtype=gp.dtype).sample((cfg.num_paths,))
        start = TensorDict(observation=x0, batch_size=[cfg.num_paths])

    losses = []
    for step in range(cfg.steps):
        out = loss_fn(start)
        optim.zero_grad()
        out["loss_objective"].backward()
        torch.nn.utils.clip_grad_norm_(loss_fn.parameters(), cfg.clip_norm)
        optim.step()
        losses.append(float(out["loss_objective"].detach()))
        print(
            f"step {step:2d}  loss {losses[-1]:8.4f}  "
            f"kept {int(out['num_kept'])}/{cfg.num_paths}  "
            f"resample attempts {int(out['resample_attempts'])}"
        )
    print(f"loss {losses[0]:.4f} -> {losses[-1]:.4f}")
    return losses


def parse_args(argv: list[str] | None = None) -> Config:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="tiny budget (for tests)")
    for field in dataclasses.fields(Config):
        flag = f"--{field.name.replace('_', '-')}"
        if isinstance(field.default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None)
        else:
            parser.add_argument(flag, type=type(field.default))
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
