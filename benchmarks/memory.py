"""Draw time and peak memory of ``GPDynamics.sample_paths`` against P and F (issue 17, item 1).

Model: the exact GP fitted on N = 150 cart-pole transitions (``cartpole_data`` of
``benchmarks/pathwise.py``), D = 4 outputs, 5 inputs; float32 paths with a basis per path (the
default) unless the row says ``shared``. For each (P, F):

* ``draw s``: one ``sample_paths(P, num_features=F, dtype=torch.float32)`` after a warm-up draw
  at P = 10 (so no first-call cost is counted);
* ``draw MiB``: the peak growth of the resident set during that draw (``VmHWM`` after resetting
  it), against ``peak MiB``, the bound :func:`path_memory` states, and ``held MiB``, what the
  paths hold;
* ``eval ms`` / ``eval MiB``: one evaluation of all P paths at one input each (B = P rows) with
  the backward pass to the inputs, and its peak growth;
* ``QR s`` and ``ratio``: the pre-issue way to make the same orthogonal frequencies, a batched
  LAPACK QR of ``P x D x ceil(F / 10)`` 5 x 5 matrices, timed in the same process, and its time
  over the whole new draw's (the new draw makes them by a vectorised Gram-Schmidt).

Run: ``python benchmarks/memory.py`` (about 5 minutes on 2 cores; ``--no-qr`` skips the QR
baseline, ``--num-paths`` and ``--num-features`` choose the sizes).
"""

from __future__ import annotations

import argparse
import time

import torch
from pathwise import D, U, _PeakRSS, cartpole_data

from torchrl_safetraj.models import GPDynamics
from torchrl_safetraj.models.pathwise import path_memory

NUM_DATA = 150
NUM_PATHS = (100, 1000)
NUM_FEATURES = (256, 1024, 4096)


def qr_frequencies(num_paths: int, num_features: int, dim: int) -> float:
    """Seconds to make the orthogonal frequencies of a draw by batched QR (the old way)."""
    frequencies = (num_features + 1) // 2
    blocks = (frequencies + dim - 1) // dim
    start = time.perf_counter()
    gaussian = torch.randn(num_paths, D, blocks, dim, dim, dtype=torch.float64)
    q, r = torch.linalg.qr(gaussian)
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)
    del q, r, gaussian
    return time.perf_counter() - start


def measure(gp: GPDynamics, num_paths: int, num_features: int, shared: bool) -> dict:
    kwargs = {"num_features": num_features, "dtype": torch.float32, "shared_basis": shared}
    gp.sample_paths(10, **kwargs)
    with _PeakRSS() as draw_rss:
        start = time.perf_counter()
        paths = gp.sample_paths(num_paths, **kwargs)
        draw = time.perf_counter() - start
    obs = torch.randn(num_paths, D, requires_grad=True)
    act = torch.randn(num_paths, U)
    pid = torch.arange(num_paths)
    with _PeakRSS() as eval_rss:
        start = time.perf_counter()
        paths(obs, act, pid).sum().backward()
        evaluation = time.perf_counter() - start
    held, peak = path_memory(
        num_paths=num_paths,
        num_features=num_features,
        num_outputs=D,
        num_inputs=D + U,
        num_support=NUM_DATA,
        shared_basis=shared,
        dtype=torch.float32,
        solve_dtype=torch.float64,
    )
    return {
        "draw": draw,
        "draw_mib": draw_rss.mib,
        "held_mib": held / 2**20,
        "peak_mib": peak / 2**20,
        "eval": evaluation,
        "eval_mib": eval_rss.mib,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--num-paths", type=int, nargs="+", default=list(NUM_PATHS))
    parser.add_argument("--num-features", type=int, nargs="+", default=list(NUM_FEATURES))
    parser.add_argument("--no-qr", action="store_true", help="skip the batched-QR baseline")
    args = parser.parse_args()
    torch.set_flush_denormal(True)
    torch.manual_seed(0)
    gp = GPDynamics(D, U).fit(cartpole_data(NUM_DATA))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; N={NUM_DATA} D={D} E=5")
    print(
        f"{'P':>5} {'F':>5} {'basis':<9} {'draw s':>8} {'draw MiB':>9} {'peak MiB':>9} "
        f"{'held MiB':>9} {'eval ms':>8} {'eval MiB':>9} {'QR s':>7} {'ratio':>6}"
    )
    for p in args.num_paths:
        for f in args.num_features:
            for shared in (False, True):
                r = measure(gp, p, f, shared)
                qr = "-"
                ratio = "-"
                if not shared and not args.no_qr:
                    seconds = qr_frequencies(p, f, D + U)
                    qr, ratio = f"{seconds:.2f}", f"{seconds / r['draw']:.1f}"
                print(
                    f"{p:>5} {f:>5} {'shared' if shared else 'per path':<9} {r['draw']:>8.2f} "
                    f"{r['draw_mib']:>9.1f} {r['peak_mib']:>9.1f} {r['held_mib']:>9.1f} "
                    f"{1e3 * r['eval']:>8.1f} {r['eval_mib']:>9.1f} {qr:>7} {ratio:>6}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
