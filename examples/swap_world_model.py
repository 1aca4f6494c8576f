"""Swap the world model: the same PILCO loop on PETS's ensemble and on a model of your own.

Read top to bottom. The imagined env (``PathwiseModelEnv``), the constraint flags
(``SafetyRejection``) and the loss (``PILCOLoss``) do not care what the world model is, as
long as it follows the contract of docs/components.md: a ``TensorDictModuleBase`` reading
``"observation"``, ``"action"`` and ``"path_id"`` and writing ``("next", "observation")``,
with an optional ``resample(num_paths)``.

1. Random episodes of the real constrained cart-pole (each ended at its first violation).
2. ``ensemble_world_model``: ``EnsembleDynamics`` (PETS's probabilistic ensemble) fitted on
   them, wrapped by ``PathwiseWorldModel``; a path is one member and one fixed noise draw.
3. ``LinearPathsModel``: a user-written model, Bayesian linear regression of the state delta
   on a few features; a path is one draw of the weights. Nothing of ours but the contract.
4. ``improve``: 20 Adam steps of ``PILCOLoss`` through each model; the loss goes down.

Run ``python examples/swap_world_model.py`` (or ``--smoke`` for a tiny budget).
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.envs import GymEnv, TransformedEnv

import torchrl_safetraj.envs  # noqa: F401  (registers SafeCartPole-v0)
from torchrl_safetraj import (
    EnsembleDynamics,
    PathwiseModelEnv,
    PathwiseWorldModel,
    PILCOLoss,
    RBFPolicy,
    SafetyRejection,
)
from torchrl_safetraj.tasks import get_task


@dataclass
class Config:
    episodes: int = 4  # random real episodes for the models' data
    num_paths: int = 32  # P, imagined trajectories per loss evaluation
    horizon: int = 30  # T, imagined steps
    num_centers: int = 30  # RBF centres per action dimension
    steps: int = 20  # optimisation steps per world model
    lr: float = 0.05  # Adam learning rate
    num_members: int = 5  # ensemble members
    hidden: int = 200  # width of the ensemble's three hidden layers
    max_epochs: int = 200  # ensemble training epochs (early-stopped on held-out data)
    seed: int = 0

    @classmethod
    def smoke(cls) -> Config:
        """A budget small enough for the test suite."""
        return cls(
            episodes=2, num_paths=12, horizon=20, num_centers=10, steps=10, hidden=32, max_epochs=30
        )


def collect(task, cfg: Config) -> TensorDict:
    """Transitions of random episodes, each ended at its first violation."""
    env = TransformedEnv(GymEnv("SafeCartPole-v0"), SafetyRejection(task.violation, terminate=True))
    env.set_seed(cfg.seed)
    episodes = [env.rollout(task.horizon, break_when_any_done=True) for _ in range(cfg.episodes)]
    return torch.cat(episodes).select("observation", "action", ("next", "observation"))


# -- the ensemble: a library model behind PathwiseWorldModel ---------------------------
def ensemble_world_model(data: TensorDict, task, cfg: Config) -> PathwiseWorldModel:
    model = EnsembleDynamics(
        task.obs_dim,
        task.action_dim,
        num_members=cfg.num_members,
        hidden_sizes=(cfg.hidden,) * 3,
        max_epochs=cfg.max_epochs,
    )
    return PathwiseWorldModel(model.fit(data), dtype=torch.float64)  # float64 paths


# -- a user-written model: the contract and nothing else -------------------------------
class LinearPathsModel(TensorDictModuleBase):
    """Bayesian linear regression of the delta on features ``phi(x, u)``; path ``i`` is the
    weight draw ``W_i ~ N(W_mean, noise * (Phi^T Phi + I)^-1)`` (a fixed function)."""

    def __init__(self, data: TensorDict, *, noise: float = 1e-4):
        super().__init__()
        self.in_keys = ["observation", "action", "path_id"]
        self.out_keys = [("next", "observation")]
        obs, act = data["observation"].double(), data["action"].double()
        phi = self.features(obs, act)
        precision = phi.T @ phi + torch.eye(phi.shape[-1], dtype=phi.dtype)
        delta = data["next", "observation"].double() - obs
        self.register_buffer("mean", torch.linalg.solve(precision, phi.T @ delta))  # (F, D)
        self.register_buffer("chol", torch.linalg.cholesky(noise * torch.linalg.inv(precision)))
        self.register_buffer("weights", self.mean[None])  # (P, F, D), set by resample

    @staticmethod
    def features(obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        theta = obs[..., 1:2]
        return torch.cat([obs, torch.sin(theta), torch.cos(theta), act, torch.ones_like(act)], -1)

    def resample(self, num_paths: int) -> None:  # the env calls it for fresh functions
        eps = torch.randn(num_paths, *self.mean.shape, dtype=self.mean.dtype)
        self.weights = self.mean + self.chol @ eps

    def forward(self, td: TensorDict) -> TensorDict:
        obs, phi = td["observation"], self.features(td["observation"], td["action"])
        delta = (phi.unsqueeze(-2) @ self.weights[td["path_id"]]).squeeze(-2)
        td["next", "observation"] = obs + delta
        return td


# -- the same loop for any world model ---------------------------------------------------
def improve(world_model: TensorDictModuleBase, task, cfg: Config, name: str) -> list[float]:
    """``cfg.steps`` Adam steps of the penalised PILCO loss on one fixed draw of paths."""
    env = TransformedEnv(
        PathwiseModelEnv(world_model, task=task, num_paths=cfg.num_paths, resample_on_reset=False),
        SafetyRejection(task.violation),
    )
    torch.manual_seed(cfg.seed)
    policy = RBFPolicy.for_task(task, num_centers=cfg.num_centers).to(env.dtype)
    actor = TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])
    loss_fn = PILCOLoss(actor, env, horizon=cfg.horizon, mode="penalty")
    optim = torch.optim.Adam(loss_fn.parameters(), lr=cfg.lr)
    x0 = task.initial_distribution(dtype=env.dtype).sample((cfg.num_paths,))
    start = TensorDict(observation=x0, batch_size=[cfg.num_paths])
    losses = []
    for _ in range(cfg.steps):
        loss = loss_fn(start)["loss_objective"]
        optim.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(loss_fn.parameters(), 1.0)
        optim.step()
        losses.append(float(loss.detach()))
    print(f"{name}: loss {losses[0]:.4f} -> {losses[-1]:.4f} in {cfg.steps} steps")
    return losses


def main(cfg: Config) -> dict[str, list[float]]:
    """Runs the script; returns each world model's losses."""
    torch.manual_seed(cfg.seed)
    task = get_task("cartpole")
    data = collect(task, cfg)
    print(f"{data.numel()} real transitions from {cfg.episodes} random episodes")
    return {
        "ensemble": improve(ensemble_world_model(data, task, cfg), task, cfg, "ensemble"),
        "user_model": improve(LinearPathsModel(data), task, cfg, "user model"),
    }


def parse_args(argv: list[str] | None = None) -> Config:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="tiny budget (for tests)")
    for field in dataclasses.fields(Config):
        parser.add_argument(f"--{field.name.replace('_', '-')}", type=type(field.default))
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
