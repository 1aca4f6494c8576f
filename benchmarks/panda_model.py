"""Panda world model: one-step and open-loop errors and path Jacobians of ``GPDynamics``.

The measurement behind docs/panda_model.md. Data: random episodes of the real Panda reach
(``make_real_env(get_task("panda"))``, actions ``env.action_spec.rand()``, 50 steps), seeded
by ``--seed``: 6 training episodes (more if ``--episodes`` asks), then 3 held-out ones. A
held-out episode that ends early (a violation) is skipped and the next one drawn, so that the
open-loop errors cover the whole horizon. The model is ``GPDynamics(14, 7, mean=...,
min_lengthscale=...)`` in float64, other options at their defaults, fitted on the first 1, 3
and 6 training episodes (``--episodes``): each from scratch, or with ``--warm`` refitted
1 -> 3 -> 6 from the previous hyper-parameters, as ``safetraj train`` does.

One row per episode count, the columns of docs/panda_model.md:

* length-scales on the floor: the fraction of the 14 x 21 standardised length-scales within
  1 % of ``min_lengthscale``;
* one-step nRMSE: the RMSE of the predicted delta on the held-out transitions over each
  dimension's delta std, averaged over the 14 dimensions; then the RMSE of ``q`` (rad) and
  ``q̇`` (rad/s);
* T steps: open loop from each held-out start under that episode's actions, the RMSE over the 7
  joint angles at the last step against the real arm, for the posterior-mean rollout and for
  32 sampled paths (256 features, averaged over paths), averaged over the episodes; the paths'
  spread is their std at the last step, averaged over the joints and episodes;
* Jacobians ``J_t = d x_{t+1} / d x_t`` along the sampled rollouts (autograd through the paths):
  the largest 2-norm over steps, paths and episodes, and the largest log10 of the norm of the
  T-step product (how much a gradient can grow); the last column is the same for a zero action
  from the first held-out start, where the real arm holds still.

Run: ``OMP_NUM_THREADS=1 python benchmarks/panda_model.py`` (the paper's zero-mean GP; about
1-2 minutes on one core), with ``--mean linear --min-lengthscale 0.5`` and/or ``--warm`` for the
other rows; ``--episodes`` chooses the episode counts. ``--smoke`` runs a tiny budget (10-step
episodes, 1 held-out, 4 paths of 32 features) to check that the script works.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import Tensor

from torchrl_safetraj.models import GPDynamics
from torchrl_safetraj.models.pathwise import GPSamplePaths
from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.trainers.evaluate import make_real_env

OBS_DIM, ACTION_DIM, NUM_JOINTS = 14, 7, 7
EPISODES = (1, 3, 6)
NUM_TRAIN = 6  # at least this many, so the held-out episodes do not depend on --episodes
ZERO_ACTION_STREAM = 99  # generator offset of the zero-action paths, apart from the episodes'


@dataclass(frozen=True)
class Budget:
    """Episode length, held-out episodes, and the paths drawn per rollout."""

    horizon: int = 50
    num_held_out: int = 3
    num_paths: int = 32
    num_features: int = 256


SMOKE = Budget(horizon=10, num_held_out=1, num_paths=4, num_features=32)


def collect(num_train: int, budget: Budget, seed: int) -> tuple[list[TensorDict], list[TensorDict]]:
    """``(training, held-out)`` random episodes, float64 TensorDicts of batch ``[T]``."""
    env = make_real_env(get_task("panda"))
    env.set_seed(seed)
    torch.manual_seed(seed)
    train, held_out = [], []
    while len(held_out) < budget.num_held_out:
        episode = env.rollout(budget.horizon)
        episode = episode.select("observation", "action", ("next", "observation"))
        if len(train) < num_train:
            train.append(episode.to(torch.float64))
        elif len(episode) == budget.horizon:
            held_out.append(episode.to(torch.float64))
    env.close()
    return train, held_out


def floor_fraction(gp: GPDynamics) -> float:
    """Fraction of the standardised length-scales within 1 % of ``min_lengthscale``."""
    standardised = gp.lengthscale / gp.input_std
    return (standardised <= 1.01 * gp.min_lengthscale).double().mean().item()


def one_step_errors(gp: GPDynamics, transitions: TensorDict) -> tuple[float, float, float]:
    """``(nRMSE averaged over dimensions, RMSE of q, RMSE of q̇)`` of the predicted deltas."""
    obs = transitions["observation"]
    with torch.no_grad():
        mean, _ = gp.predict(obs, transitions["action"])
    delta = transitions["next", "observation"] - obs
    error = mean - delta
    nrmse = (error.pow(2).mean(0).sqrt() / delta.std(0)).mean().item()
    rmse_q = error[:, :NUM_JOINTS].pow(2).mean().sqrt().item()
    rmse_qdot = error[:, NUM_JOINTS:].pow(2).mean().sqrt().item()
    return nrmse, rmse_q, rmse_qdot


def mean_rollout(gp: GPDynamics, x0: Tensor, actions: Tensor) -> Tensor:
    """States ``(T + 1, D)`` of the posterior-mean model from ``x0`` under ``actions``."""
    states = [x0]
    with torch.no_grad():
        for u in actions:
            delta, _ = gp.predict(states[-1], u)
            states.append(states[-1] + delta)
    return torch.stack(states)


def path_rollout(
    paths: GPSamplePaths, x0: Tensor, actions: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """All paths from ``x0`` under ``actions``, with their state Jacobians.

    Returns:
        states ``(T + 1, P, D)``; per path, the largest per-step ``|J_t|_2`` ``(P,)`` and
        ``log10 |J_T ... J_1|_2`` ``(P,)``.
    """
    num_paths, dim = paths.num_paths, x0.shape[-1]
    ids = torch.arange(num_paths)
    x = x0.expand(num_paths, dim).clone()
    states = [x]
    product = torch.eye(dim, dtype=x.dtype).expand(num_paths, dim, dim)
    largest = x.new_zeros(num_paths)
    log_product = x.new_zeros(num_paths)
    for u in actions:
        x = x.detach().requires_grad_(True)
        nxt = x + paths(x, u.expand(num_paths, -1), ids)
        rows = [torch.autograd.grad(nxt[:, i].sum(), x, retain_graph=True)[0] for i in range(dim)]
        jacobian = torch.stack(rows, dim=1)  # (P, D, D), row i = d nxt_i / d x
        largest = torch.maximum(largest, torch.linalg.matrix_norm(jacobian, ord=2))
        product = jacobian @ product
        norm = torch.linalg.matrix_norm(product, ord=2)
        log_product = log_product + norm.log10()
        # renormalise and carry the log: chaotic products overflow float64 (10^53 and more)
        product = product / norm[:, None, None]
        x = nxt.detach()
        states.append(x)
    return torch.stack(states), largest, log_product


def joint_rmse(states: Tensor, reference: Tensor) -> Tensor:
    """RMSE over the joint angles, ``(..., D)`` against a broadcastable reference."""
    return (states[..., :NUM_JOINTS] - reference[..., :NUM_JOINTS]).pow(2).mean(-1).sqrt()


def open_loop_metrics(
    gp: GPDynamics, held_out: list[TensorDict], budget: Budget, seed: int
) -> dict[str, float]:
    """Last-step errors, spread and Jacobian norms of open-loop rollouts, over the episodes."""
    mean_error, path_error, spread, largest, log_product = [], [], [], [], []
    for h, episode in enumerate(held_out):
        real = torch.cat([episode["observation"][:1], episode["next", "observation"]])
        actions = episode["action"]
        mean_error.append(joint_rmse(mean_rollout(gp, real[0], actions)[-1], real[-1]))
        generator = torch.Generator().manual_seed(seed + h)
        paths = gp.sample_paths(
            budget.num_paths, num_features=budget.num_features, generator=generator
        )
        states, step_norm, product_norm = path_rollout(paths, real[0], actions)
        # a path that overflows gives nan; the Jacobian columns say why
        path_error.append(joint_rmse(states[-1], real[-1]).nanmean())
        spread.append(states[-1, :, :NUM_JOINTS].std(0).mean())
        largest.append(step_norm.max())
        log_product.append(product_norm.max())
    return {
        "mean_error": torch.stack(mean_error).mean().item(),
        "path_error": torch.stack(path_error).mean().item(),
        "spread": torch.stack(spread).mean().item(),
        "largest": torch.stack(largest).max().item(),
        "log_product": torch.stack(log_product).max().item(),
    }


def zero_action_jacobians(
    gp: GPDynamics, x0: Tensor, budget: Budget, seed: int
) -> tuple[float, float]:
    """``(largest |J_t|_2, largest log10 |J_T ... J_1|_2)`` of the paths under zero action."""
    generator = torch.Generator().manual_seed(seed + ZERO_ACTION_STREAM)
    paths = gp.sample_paths(budget.num_paths, num_features=budget.num_features, generator=generator)
    actions = x0.new_zeros(budget.horizon, ACTION_DIM)
    _, step_norm, product_norm = path_rollout(paths, x0, actions)
    return step_norm.max().item(), product_norm.max().item()


def fitted_models(
    train: list[TensorDict], episodes: list[int], gp_kwargs: dict, *, warm: bool, seed: int
) -> Iterator[tuple[int, GPDynamics]]:
    """Yields ``(k, gp)`` fitted on the first ``k`` training episodes, for each ``k``."""
    gp = None
    for k in episodes:
        torch.manual_seed(seed)
        if gp is None or not warm:
            gp = GPDynamics(OBS_DIM, ACTION_DIM, **gp_kwargs)
        yield k, gp.fit(torch.cat(train[:k]))


def table_header(horizon: int) -> str:
    columns = [
        "`mean`, `min_lengthscale`",
        "episodes (N)",
        "length-scales on the floor",
        "one-step nRMSE",
        "one-step RMSE q (rad) / q̇ (rad/s)",
        f"{horizon} steps, mean: q RMSE (rad)",
        f"{horizon} steps, paths: q RMSE (rad)",
        f"paths' spread at step {horizon} (rad)",
        "max per-step ‖J‖₂",
        f"max log10 ‖J_{horizon}⋯J_1‖₂",
        "zero action: max ‖J‖₂, log10 ‖∏J‖₂",
    ]
    return "| " + " | ".join(columns) + " |\n" + "|---" * len(columns) + "|"


def table_row(
    label: str, k: int, gp: GPDynamics, held_out: list[TensorDict], budget: Budget, seed: int
) -> str:
    nrmse, rmse_q, rmse_qdot = one_step_errors(gp, torch.cat(held_out))
    loop = open_loop_metrics(gp, held_out, budget, seed)
    zero_largest, zero_log = zero_action_jacobians(gp, held_out[0]["observation"][0], budget, seed)
    cells = [
        label,
        f"{k} ({gp.num_data})",
        f"{100 * floor_fraction(gp):.1f} %",
        f"{nrmse:.3f}",
        f"{rmse_q:.4f} / {rmse_qdot:.3f}",
        f"{loop['mean_error']:.3f}",
        f"{loop['path_error']:.3f}",
        f"{loop['spread']:.3f}",
        f"{loop['largest']:.2f}",
        f"{loop['log_product']:.1f}",
        f"{zero_largest:.2f}, {zero_log:.1f}",
    ]
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mean", choices=("zero", "linear"), default="zero", help="prior mean")
    parser.add_argument(
        "--min-lengthscale", type=float, default=0.1, help="length-scale floor (standardised)"
    )
    parser.add_argument("--warm", action="store_true", help="refit each model from the last")
    parser.add_argument(
        "--episodes", type=int, nargs="+", default=list(EPISODES), help="training episodes per fit"
    )
    parser.add_argument("--seed", type=int, default=0, help="of the episodes, fits and paths")
    parser.add_argument("--smoke", action="store_true", help="a tiny budget, to check it runs")
    args = parser.parse_args()
    # far-apart inputs fill the kernel matrices with subnormals, which are slow on these CPUs
    torch.set_flush_denormal(True)
    budget = SMOKE if args.smoke else Budget()
    train, held_out = collect(max(NUM_TRAIN, *args.episodes), budget, args.seed)
    label = f"{args.mean}, {args.min_lengthscale:g}" + (", warm" if args.warm else "")
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads; seed {args.seed}; "
        f"{len(train)} training + {len(held_out)} held-out episodes of {budget.horizon} steps; "
        f"{budget.num_paths} paths x {budget.num_features} features; float64"
    )
    print(table_header(budget.horizon))
    gp_kwargs = {"mean": args.mean, "min_lengthscale": args.min_lengthscale}
    for k, gp in fitted_models(train, args.episodes, gp_kwargs, warm=args.warm, seed=args.seed):
        print(table_row(label, k, gp, held_out, budget, args.seed), flush=True)


if __name__ == "__main__":
    main()
