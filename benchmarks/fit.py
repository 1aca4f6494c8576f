"""GP fit time and held-out log-likelihood against N, exact and sparse (issue 17, item 2).

Data: cart-pole transitions (``cartpole_data`` of ``benchmarks/pathwise.py``: uniform states,
uniform forces, the true dynamics), D = 4 outputs, 5 inputs, and 500 held-out transitions of
the same distribution. The held-out score is the mean predictive log density (noise included)
per transition and output, in the units of the data: higher is better.

Rows, each timed once in this process (a fit takes seconds):

* ``exact``: ``GPDynamics(4, 1).fit(train)`` from scratch;
* ``exact warm``: the refit after a fit on the first N - 50 transitions (one episode less), as
  the training loop refits before every episode (``restart=False``, ``safetraj train``'s
  default); the time is the refit's alone;
* ``exact restart``: the same refit with ``restart=True`` (the class's default): also from the
  default start, each output keeping the better of the two;
* ``previous``: this library's fit before issue 17 (gpytorch, 100 L-BFGS iterations on all the
  data; ``benchmarks/_fit_baselines.py``), at N <= 1000 only (it takes minutes beyond);
* ``botorch``: ``fit_gpytorch_mll`` on a ``ModelListGP`` of four ``SingleTaskGP`` (N <= 1000);
* ``sparse`` / ``sparse warm`` / ``sparse restart`` / ``sparse previous``: the same with ``num_inducing=256``.

``ratio`` is the row's time over the ``botorch`` time at the same N (exact rows) or over the
``sparse previous`` time (sparse rows, where run).

Run: ``python benchmarks/fit.py`` (about 15 minutes on 2 cores); ``--exact-n`` and
``--sparse-n`` choose the sizes, ``--no-baselines`` skips the slow baselines.
"""

from __future__ import annotations

import argparse
import time

import torch
from _fit_baselines import (
    botorch_fit,
    botorch_held_out_log_likelihood,
    held_out_log_likelihood,
    previous_fit,
)
from pathwise import D, U, cartpole_data

from torchrl_safetraj.models import GPDynamics

NUM_TEST = 500
EPISODE = 50  # transitions in one cart-pole episode: the warm refit's data grow by this
EXACT_N = (200, 500, 1000)
SPARSE_N = (1000, 10000)
NUM_INDUCING = 256
BASELINE_MAX_N = {"exact": 1000, "sparse": 1000}


def _timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def rows(n: int, kind: str, baselines: bool) -> list[tuple[str, float, float]]:
    """``(name, seconds, held-out log-likelihood)`` of each method at ``n`` training points."""
    data = cartpole_data(n + NUM_TEST, seed=1)
    train, test = data[:n], data[n:]
    kwargs = {} if kind == "exact" else {"num_inducing": NUM_INDUCING}
    torch.manual_seed(0)
    gp, seconds = _timed(lambda: GPDynamics(D, U, **kwargs).fit(train))
    out = [(kind, seconds, held_out_log_likelihood(gp, test))]
    for name, restart in (("warm", False), ("restart", True)):
        torch.manual_seed(0)
        refit = GPDynamics(D, U, restart=restart, **kwargs).fit(train[: n - EPISODE])
        _, seconds = _timed(lambda refit=refit: refit.fit(train))
        out.append((f"{kind} {name}", seconds, held_out_log_likelihood(refit, test)))
    if baselines and n <= BASELINE_MAX_N[kind]:
        torch.manual_seed(0)
        old, seconds = _timed(lambda: previous_fit(train, D, U, **kwargs))
        out.append((f"{kind} previous", seconds, held_out_log_likelihood(old, test)))
        if kind == "exact":
            model, seconds = _timed(lambda: botorch_fit(train))
            out.append(("botorch", seconds, botorch_held_out_log_likelihood(model, test)))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--exact-n", type=int, nargs="*", default=list(EXACT_N))
    parser.add_argument("--sparse-n", type=int, nargs="*", default=list(SPARSE_N))
    parser.add_argument("--no-baselines", action="store_true")
    args = parser.parse_args()
    torch.set_flush_denormal(True)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; D={D}, 5 inputs")
    print(f"{'N':>6} {'method':<16} {'fit s':>8} {'ratio':>7} {'held-out LL':>12}")
    for kind, sizes in (("exact", args.exact_n), ("sparse", args.sparse_n)):
        base_name = "botorch" if kind == "exact" else "sparse previous"
        for n in sizes:
            results = rows(n, kind, not args.no_baselines)
            base = dict((name, s) for name, s, _ in results).get(base_name)
            for name, seconds, score in results:
                ratio = f"{seconds / base:>7.2f}" if base else f"{'-':>7}"
                print(f"{n:>6} {name:<16} {seconds:>8.2f} {ratio} {score:>12.4f}", flush=True)


if __name__ == "__main__":
    main()
