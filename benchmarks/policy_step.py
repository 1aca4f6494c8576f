"""One policy step of ``safetraj train`` at each task's defaults: TorchRL's rollout against the fused one.

A policy step is what every one of an update's K steps runs: ``PILCOLoss`` forward (one
imagined rollout of T steps on P paths, scores, rejection), backward to the policy's
parameters, gradient clipping and the Adam step. The loss, the env stack, the policy and the
optimiser are those ``build(TrainConfig(task=...).resolve())`` makes, so the sizes are the
defaults':

* ``cartpole``: P = 256 paths drawn once per update, T = 50, 256 random features per path
  and output, N = 450 transitions (the data of the last update of an 8-episode run), 4
  outputs, the goal-feedback RBF policy with 100 centres, rejection, float32; the default
  recipe's sparse GP of M = 100 inducing points;
* ``panda``: P = 20 paths of a pool of 100, T = 50, 256 features, N = 1300 transitions (a
  25-episode run's last update), 14 outputs with the linear prior mean, the RBF policy with
  the joint-limit clamp, rejection, float32; the default recipe's sparse GP of M = 400
  inducing inputs picked from the data (``inducing="greedy"``).

Each task's components are built twice: with the default recipe's GP, and with the exact GP
on the same N transitions (the GP of commit 8fe72b8, whose data term has N support points).
The GP is fitted for 5 L-BFGS iterations per output (a step's cost does not depend on the
hyper-parameters' values). The cart-pole's on transitions of its true dynamics under random
forces, with random policy weights and feedback gains; the Panda's on real PyBullet episodes
of a default run's episode-13 policy with exploration noise (``panda_data``), and that policy
(no imagined trajectory is rejected, so no redraws).

``env (8fe72b8)`` is the step of commit 8fe72b8, the baseline (the exact GP;
``PILCOLoss(rollout="env")``: TorchRL's ``env.rollout`` of the model env,
:class:`~torchrl_safetraj.models.pathwise.GPSamplePaths` evaluated per step, gathering each
row's path tensors at every step, and the policy evaluated as it was then, every
parameter-only product at every step: ``_policy_baseline.StepwiseRBF``); ``fused, exact GP``
is today's rollout on that GP (:class:`~torchrl_safetraj.envs.fused_rollout.FusedRollout`,
bound paths, the policy's ``bind``); ``fused`` is today's default step (the fused rollout on
the recipe's sparse GP); ``fused, stepwise policy`` is that with the 8fe72b8 policy (the share
of the policy's ``bind``); ``fused compiled`` adds ``compile_policy=True``. All run in this
process. Times are the best of 5 means over a few steps after a warm-up
(``pathwise._timed``).

Operation counts are of one step, counted by a dispatch mode: matrix products as ``2 m n k``,
every pointwise op and reduction as one operation per element (transcendentals included),
memory ops (gathers, copies, views) as none. The machine's matrix-product rate is the best of a
1024 x 1024 x 1024 float32 ``torch.mm`` at the same threads; ``of peak`` is the step's
operations per second over that rate.

Run: ``python benchmarks/policy_step.py`` (about 3 minutes on 2 cores; ``--task`` picks one;
``--num-inducing M`` sets the GP of the variants not marked "exact GP": M inducing points, 0
the exact GP).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from _policy_baseline import StepwiseRBF
from pathwise import _timed, cartpole_data
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from torchrl_safetraj import PILCOLoss
from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.evaluate import make_real_env
from torchrl_safetraj.trainers.experiment import build

NUM_DATA = {"cartpole": 450, "panda": 1300}
PANDA_FIXTURE = Path(__file__).parents[1] / "tests/models/data/panda_seed1_episode13.pt"
VARIANTS = {  # name -> (the GP: "exact" or the recipe's, the 8fe72b8 policy, PILCOLoss options)
    "env (8fe72b8)": ("exact", True, {"rollout": "env"}),
    "fused, exact GP": ("exact", False, {"rollout": "fused"}),
    "fused": ("default", False, {"rollout": "fused"}),
    "fused, stepwise policy": ("default", True, {"rollout": "fused"}),
    "fused compiled": ("default", False, {"rollout": "fused", "compile_policy": True}),
}
BASELINE = "env (8fe72b8)"


def panda_data(exp, n: int, seed: int = 0) -> TensorDict:
    """``n`` real Panda transitions (PyBullet): the episode-13 policy of a default run
    (``tests/models/data``) with Gaussian exploration of 0.03 rad on each residual."""
    fixture = torch.load(PANDA_FIXTURE, weights_only=False)
    exp.policy.load_state_dict(fixture["policy"])
    env, g = make_real_env(exp.task), torch.Generator().manual_seed(seed)

    def explore(td: TensorDict) -> TensorDict:
        with torch.no_grad():
            action = exp.actor(td.clone())["action"]
        noise = 0.03 * torch.randn(action.shape, generator=g, dtype=action.dtype)
        low, high = exp.task.action_limits(td["observation"].to(action.dtype))
        return td.set("action", torch.clamp(action + noise, low, high))

    parts, total = [], 0
    env.set_seed(seed)
    while total < n:
        traj = env.rollout(exp.task.horizon, explore, break_when_any_done=True)
        parts.append(traj.select("observation", "action", ("next", "observation")))
        total += traj.shape[0]
    env.close()
    return torch.cat(parts)[:n].to(torch.float64)


def setup(task_name: str, num_inducing: int | None = None):
    """The run's components with a fitted GP and drawn paths; the policy made non-trivial."""
    config = TrainConfig(
        task=task_name,
        gp_max_iter=5,
        num_inducing=num_inducing,
        wandb="disabled",
        video=False,
    ).resolve()
    exp = build(config)
    exp.collector.shutdown()
    n = NUM_DATA[task_name]
    if task_name == "cartpole":
        data = cartpole_data(n)
        torch.manual_seed(0)
        with torch.no_grad():  # weights and gains off zero, so every term of the step has work
            exp.policy.weights.normal_(0.0, 0.3)
            exp.policy.feedback.gain.normal_(0.0, 1.0)
    else:
        data = panda_data(exp, n)  # and the learned policy that collected it
    exp.model.fit(data)
    base = exp.loss._base_env
    base.resample()
    start = TensorDict(batch_size=[base.num_paths])
    if config.fixed_samples:
        p0 = exp.task.initial_distribution(dtype=base.dtype)
        start.set("observation", p0.sample((base.num_paths,)))
    return config, exp, start


def policy_step(loss: PILCOLoss, optimizer, params, start: TensorDict, clip: float):
    def step():
        optimizer.zero_grad()
        loss(start.clone())["loss_objective"].backward()
        torch.nn.utils.clip_grad_norm_(params, clip)
        optimizer.step()

    return step


class PointwiseCounter(TorchDispatchMode):
    """Counts one operation per element of every pointwise op's output and reduction's input."""

    def __init__(self) -> None:
        super().__init__()
        self.ops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        tags = getattr(func, "tags", ())
        if torch.Tag.pointwise in tags and isinstance(out, torch.Tensor):
            self.ops += out.numel()
        elif func.name().split("::")[-1].split(".")[0] in ("sum", "amax", "amin", "cumsum"):
            first = args[0] if args else None
            if isinstance(first, torch.Tensor):
                self.ops += first.numel()
        return out


def count_ops(step) -> tuple[float, float]:
    """``(matrix-product FLOP, pointwise ops)`` of one call of ``step``."""
    with FlopCounterMode(display=False) as flops:
        step()
    with PointwiseCounter() as pointwise:
        step()
    return float(flops.get_total_flops()), float(pointwise.ops)


def matmul_rate() -> float:
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    return 2 * 1024**3 / _timed(lambda: torch.mm(a, b), repeats=10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", choices=["cartpole", "panda", "both"], default="both")
    parser.add_argument(
        "--num-inducing",
        type=int,
        default=None,
        metavar="M",
        help="the GP of the variants not marked 'exact GP': a sparse GP on M inducing points "
        "(the paths' data term then has M, not N, support points), 0 the exact GP; default: "
        "the task's default recipe's",
    )
    args = parser.parse_args()
    torch.set_flush_denormal(True)
    rate = matmul_rate()
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads; float32 matrix product "
        f"{rate / 1e9:.1f} GFLOP/s"
    )
    tasks = ["cartpole", "panda"] if args.task == "both" else [args.task]
    for task_name in tasks:
        setups = {}
        for gp in ("exact", "default"):
            tic = time.perf_counter()
            setups[gp] = config, exp, start = setup(
                task_name, 0 if gp == "exact" else args.num_inducing
            )
            base = exp.loss._base_env
            print(
                f"\n{task_name}, {gp} GP: P={base.num_paths} (pool {base.pool_size}) "
                f"T={config.horizon} F={config.num_features} N={NUM_DATA[task_name]} "
                f"M={config.num_inducing or 'none'} D={exp.task.obs_dim} U={exp.task.action_dim} "
                f"{config.dtype}, {config.safety} (set-up {time.perf_counter() - tic:.0f} s)"
            )
        config, exp, start = setups["default"]
        x = exp.task.initial_distribution(dtype=exp.loss._base_env.dtype).sample((64,))
        with torch.no_grad():
            gap = (StepwiseRBF(exp.policy)(x) - exp.policy(x)).abs().max().item()
        print(f"  the 8fe72b8 policy against today's: largest action difference {gap:.1e}")
        times = {}
        for name, (gp, old_policy, kwargs) in VARIANTS.items():
            config, exp, start = setups[gp]
            params = list(exp.policy.parameters())
            actor = exp.actor
            if old_policy:
                actor = TensorDictModule(StepwiseRBF(exp.policy), actor.in_keys, actor.out_keys)
            loss = PILCOLoss(
                actor,
                exp.model_env,
                horizon=config.horizon,
                mode=config.safety,
                max_resample_attempts=config.max_resample_attempts,
                **kwargs,
            )
            optimizer = torch.optim.Adam(params, lr=1e-9)  # the step's work, the policy kept
            step = policy_step(loss, optimizer, params, start, config.clip_norm)
            tic = time.perf_counter()
            step()  # the first call compiles, if anything does
            first = time.perf_counter() - tic
            times[name] = seconds = _timed(step, repeats=3)
            gemm, pointwise = count_ops(step)
            total = gemm + pointwise
            print(
                f"  {name:22s} {seconds * 1e3:7.1f} ms  (first call {first:5.1f} s)  "
                f"{gemm / 1e6:6.1f} MFLOP matmul + {pointwise / 1e6:5.1f} M pointwise = "
                f"{total / seconds / 1e9:5.2f} G/s, {100 * total / seconds / rate:4.1f} % of peak"
            )
        for name in list(VARIANTS)[1:]:
            print(f"  {BASELINE} / {name} = {times[BASELINE] / times[name]:.2f}x")


if __name__ == "__main__":
    main()
