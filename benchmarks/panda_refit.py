"""Warm-started against restarted GP refits on a Panda run's data: fit quality and path gradients.

The measurement behind docs/panda_model.md#late-collapse. It loads the newest checkpoint of a
``safetraj train --task panda`` run folder (its replay buffer, its fitted GP and its policy),
then refits that GP on the buffer as the next update would: warm-started alone
(``restart=False``) and warm-started plus a fit from the default start, keeping the better per
output (``restart=True``). For each refit it prints

* per output: the signal variance ``sigma_f^2`` (standardised units), the shortest standardised
  length-scale and the loss per datum (negative log marginal likelihood, lower is better),
  all on the same standardisation;
* along ``P`` closed-loop imagined rollouts of the run's policy (float64 paths, 256 features,
  start states from the task's ``p(x_0)``, seed 0): the largest per-step Jacobian 2-norm of
  ``x_{t+1} = x_t + path(x_t, pi(x_t))``, the largest log10 of the norm of the 50-step product,
  and the median and largest norm over the paths of the gradient of each path's task return
  with respect to the policy's parameters (what a policy step back-propagates);
* the refit's wall time.

``--export FILE`` also writes the checkpoint's data, GP state and policy state to ``FILE``
(the fixture of ``tests/models/test_panda_refit.py``).

Reproducing the documented case (seed 1 under the defaults before the fix; about 10 minutes on
one core, then about a minute for this script)::

    safetraj train --task panda --seed 1 --episodes 14 --threads 1 --no-progress --no-video \\
        --no-gp-restart --num-inducing 0 --gp-max-iter 100 --gp-refine-iter 10 \\
        --init-weight-std 0.3 --explosion-factor 0 --output-dir runs-old
    OMP_NUM_THREADS=1 python benchmarks/panda_refit.py runs-old/panda-rejection-seed1
"""

from __future__ import annotations

import argparse
import copy
import math
import time
from pathlib import Path

import torch
from torch import Tensor
from torchrl.checkpoint import Checkpoint
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_safetraj.models import GPDynamics
from torchrl_safetraj.models._fit_strategy import Standardisation, warm_start
from torchrl_safetraj.models.base import column_statistics
from torchrl_safetraj.models.gp import _linear
from torchrl_safetraj.modules import RBFPolicy
from torchrl_safetraj.tasks.base import Task
from torchrl_safetraj.trainers.experiment import make_actor, make_world_model
from torchrl_safetraj.trainers.run_dir import RunDir

DATA_KEYS = ("observation", "action", ("next", "observation"))


def load_run(run_path: Path) -> tuple[Task, GPDynamics, RBFPolicy, object]:
    """The task, fitted GP, policy and transitions of a run folder's newest checkpoint."""
    config = RunDir.open(run_path).read_config()
    task = config.make_task()
    gp, _ = make_world_model(config, task)
    policy, actor = make_actor(config, task)
    checkpoint = RunDir.open(run_path).latest_checkpoint()
    capacity = (config.random_episodes + config.episodes) * task.horizon
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity))
    Checkpoint(policy=actor, replay_buffer=buffer, **{"trainer_module.gp": gp}).load(
        checkpoint, components=["policy", "replay_buffer", "trainer_module.gp"]
    )
    return task, gp, policy, buffer[:].select(*DATA_KEYS)


def output_report(gp: GPDynamics, reference: GPDynamics, data) -> list[tuple[float, float, float]]:
    """Per output ``(sigma_f^2, shortest standardised length-scale, loss per datum)``; losses
    on ``reference``'s standardisation of ``data``, so that two fits compare."""
    inputs, targets = reference._training_pairs(data)
    residuals = targets - _linear(inputs, reference.mean_weight, reference.mean_bias)
    stats = Standardisation(
        *column_statistics(inputs), *column_statistics(residuals, center=reference.center_targets)
    )
    x = (inputs - stats[0]) / stats[1]
    y = ((residuals - stats[2]) / stats[3]).T.contiguous()
    raw, _ = warm_start(gp._previous_fit(), stats)  # gp's hyper-parameters in these units
    losses = reference._staged_fit().output_losses(x, y, raw, None)
    shortest = (gp.lengthscale / gp.input_std).min(-1).values
    return [
        (float(s), float(ls), float(loss))
        for s, ls, loss in zip(gp.covar_module.outputscale.detach(), shortest, losses, strict=True)
    ]


def closed_loop(
    gp: GPDynamics, policy: RBFPolicy, task: Task, *, num_paths: int, seed: int
) -> dict[str, float]:
    """Jacobian norms and per-path return gradients of closed-loop rollouts on ``gp``'s paths."""
    generator = torch.Generator().manual_seed(seed)
    paths = gp.sample_paths(num_paths, generator=generator)
    policy = copy.deepcopy(policy).double()
    torch.manual_seed(seed)
    x = task.initial_distribution(dtype=torch.float64).sample((num_paths,))
    ids = torch.arange(num_paths)
    dim = x.shape[-1]
    largest = x.new_zeros(num_paths)
    log_product = x.new_zeros(num_paths)
    product = torch.eye(dim, dtype=x.dtype).expand(num_paths, dim, dim)
    returns: Tensor = x.new_zeros(num_paths)
    for _ in range(task.horizon):
        state = x.detach().requires_grad_(True)
        nxt = state + paths(state, policy(state), ids)
        rows = [
            torch.autograd.grad(nxt[:, i].sum(), state, retain_graph=True)[0] for i in range(dim)
        ]
        jacobian = torch.stack(rows, dim=1)
        largest = torch.maximum(largest, torch.linalg.matrix_norm(jacobian, ord=2))
        product = jacobian @ product
        norm = torch.linalg.matrix_norm(product, ord=2)
        log_product = log_product + norm.log10()
        product = product / norm[:, None, None]  # carry the log: chaotic products overflow
        x = x + paths(x, policy(x), ids)
        returns = returns + task.reward(x).squeeze(-1)
    params = [p for p in policy.parameters() if p.requires_grad]
    grads = []
    for p in range(num_paths):
        parts = torch.autograd.grad(returns[p], params, retain_graph=True)
        grads.append(math.sqrt(sum(float(g.pow(2).sum()) for g in parts)))
    grads_t = torch.tensor(grads)
    return {
        "largest_jacobian": largest.max().item(),
        "log_product": log_product.max().item(),
        "grad_median": grads_t.median().item(),
        "grad_max": grads_t.max().item(),
        "return": returns.mean().item(),
    }


def refit(gp: GPDynamics, data, *, restart: bool) -> tuple[GPDynamics, float]:
    fitted = copy.deepcopy(gp)
    fitted.restart = restart
    tic = time.perf_counter()
    fitted.fit(data)
    return fitted, time.perf_counter() - tic


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path, help="a Panda run folder")
    parser.add_argument("--paths", type=int, default=20, help="closed-loop rollouts")
    parser.add_argument("--seed", type=int, default=0, help="of the paths and start states")
    parser.add_argument("--export", type=Path, default=None, help="write the test fixture here")
    args = parser.parse_args()
    torch.set_flush_denormal(True)  # far-apart kernel rows are subnormal: slow fits
    task, gp, policy, data = load_run(args.run_dir)
    print(
        f"{args.run_dir}: N = {len(data)} transitions, GP fitted on {gp.num_data}; "
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s)"
    )
    if args.export is not None:
        torch.save(
            {
                "data": data.to_dict(),
                "gp": gp.state_dict(),
                "policy": policy.state_dict(),
                "source": str(args.run_dir),
            },
            args.export,
        )
        print(f"wrote {args.export}")
    fits = {name: refit(gp, data, restart=name == "restart") for name in ("warm", "restart")}
    reference = fits["restart"][0]
    reports = {name: output_report(fit, reference, data) for name, (fit, _) in fits.items()}
    print("| output | warm: sigma_f^2, shortest l, loss | restart: sigma_f^2, shortest l, loss |")
    print("|---|---|---|")
    for d in range(task.obs_dim):
        cells = [f"{s:.1f}, {ls:.2f}, {loss:.3f}" for s, ls, loss in (reports[n][d] for n in fits)]
        print(f"| {d} | " + " | ".join(cells) + " |")
    print(
        "| refit | time (s) | max per-step |J| | max log10 |prod J| | path gradient median / max |"
    )
    print("|---|---|---|---|---|")
    for name, (fit, seconds) in fits.items():
        loop = closed_loop(fit, policy, task, num_paths=args.paths, seed=args.seed)
        print(
            f"| {name} | {seconds:.1f} | {loop['largest_jacobian']:.2f} | "
            f"{loop['log_product']:.1f} | {loop['grad_median']:.3g} / {loop['grad_max']:.3g} |"
        )


if __name__ == "__main__":
    main()
