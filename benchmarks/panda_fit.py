"""A Panda refit: the exact GP refined on all the data against subset-only fits and greedy
inducing inputs, by time and by the next episode's predictions.

The data are a Panda run's transitions in the order they were collected: by default the
fixture of ``tests/models/data`` (a default run of seed 1 after 14 episodes, N = 750), or the
newest checkpoint of a run folder given as ``RUN_DIR`` (a 25-episode run: N = 1300). The last
episode (50 transitions) is held out. Each variant is fitted on the first ``N - 100`` and
refitted on the first ``N - 50`` transitions, as a run's update refits after one more
episode; the time is the refit's alone. The held-out scores are of the latent posterior plus
the noise, per transition and output: the RMSE in standardised units and the mean negative
log predictive density (lower is better for both).

Variants (each ``GPDynamics(14, 7, mean="linear", min_lengthscale=0.5)``, the Panda's, with
refits restarted):

* ``exact, refined``: the exact GP, 100 L-BFGS iterations on a subset of 300 then 10 on all
  the data, both from the default start and (10 on all) from the warm start
  (``refine_iter=10``; the Panda's default before 2026-12-24): the baseline;
* ``exact, subset``: the exact GP with ``refine_iter=0``: the warm start kept as it is, 100
  iterations from the default start on the subset, all the data picking per output;
* ``greedy M=400, subset``: the same hyper-parameters, then up to 400 inducing inputs per
  output picked by pivoted Cholesky (``inducing="greedy"``);
* ``the recipe's``: that with 50 iterations, the Panda's default recipe.

``ratio`` is the baseline's refit time over the row's. A policy step's time on the greedy GP
is in ``benchmarks/policy_step.py --task panda``.

Run: ``OMP_NUM_THREADS=1 python benchmarks/panda_fit.py [RUN_DIR]`` (about 2 minutes with the
fixture, 4 with a 25-episode run).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import torch
from panda_refit import load_run
from tensordict import TensorDict

from torchrl_safetraj.models import GPDynamics
from torchrl_safetraj.models._inducing import FAR

FIXTURE = Path(__file__).parents[1] / "tests/models/data/panda_seed1_episode13.pt"
EPISODE = 50
VARIANTS = {
    "exact, refined": {},
    "exact, subset": {"refine_iter": 0},
    "greedy M=400, subset": {"refine_iter": 0, "num_inducing": 400, "inducing": "greedy"},
    "the recipe's": {
        "refine_iter": 0,
        "num_inducing": 400,
        "inducing": "greedy",
        "max_iter": 50,
    },
}
BASELINE = "exact, refined"


def scores(gp: GPDynamics, test: TensorDict) -> tuple[float, float]:
    """``(RMSE in standardised units, mean negative log predictive density)`` on ``test``."""
    obs, act = test["observation"], test["action"]
    delta = test["next", "observation"] - obs
    mean, var = gp.predict(obs, act)
    var = var + gp.noise
    rmse = ((mean - delta) / gp.target_std).pow(2).mean().sqrt()
    nll = 0.5 * ((mean - delta).pow(2) / var + var.log() + math.log(2 * math.pi)).mean()
    return rmse.item(), nll.item()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path, nargs="?", help="a Panda run folder (optional)")
    args = parser.parse_args()
    torch.set_flush_denormal(True)
    if args.run_dir is None:
        data = TensorDict(torch.load(FIXTURE, weights_only=False)["data"]).auto_batch_size_(1)
        source = FIXTURE.name
    else:
        data, source = load_run(args.run_dir)[3], str(args.run_dir)
    data = data.to(torch.float64)
    n = data.shape[0]
    first, refit, test = data[: n - 2 * EPISODE], data[: n - EPISODE], data[n - EPISODE :]
    print(
        f"{source}: refit on N = {n - EPISODE} transitions after a fit on {n - 2 * EPISODE}, "
        f"scored on the next {EPISODE}; torch {torch.__version__}, "
        f"{torch.get_num_threads()} thread(s)"
    )
    print("| variant | refit | ratio | held-out RMSE | held-out NLL | inducing inputs used |")
    print("|---|---|---|---|---|---|")
    times = {}
    for name, options in VARIANTS.items():
        torch.manual_seed(0)
        gp = GPDynamics(14, 7, mean="linear", min_lengthscale=0.5, **options).fit(first)
        tic = time.perf_counter()
        gp.fit(refit)
        times[name] = seconds = time.perf_counter() - tic
        rmse, nll = scores(gp, test)
        used = "all N"
        if gp.num_inducing is not None:
            picked = (gp.inducing_points[..., 0] < FAR / 2).sum(-1)
            used = f"{int(picked.min())}-{int(picked.max())} of {gp.num_inducing}"
        print(
            f"| {name} | {seconds:.1f} s | {times[BASELINE] / seconds:.2f}x | {rmse:.4f} | "
            f"{nll:.3f} | {used} |"
        )


if __name__ == "__main__":
    main()
