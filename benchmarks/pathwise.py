"""Pathwise GP trajectory sampling against its alternatives, in one process.

Sizes (issue 2): state D = 4, action U = 1 (the cart-pole), horizon T = 50, training set
N in {200, 1000} transitions of the real cart-pole dynamics under random forces, P in
{10, 100, 500} sampled trajectories. The policy is a small tanh MLP (4 -> 16 -> 1, squashed to
+-10 N); "fwd+bwd" is one 50-step rollout plus the backward pass of the mean return to the
policy's parameters, the work of one PILCO policy step.

Methods, each a callable ``step(observation, action, path_id) -> delta``:

* ``pathwise f64`` / ``pathwise f32``: :meth:`GPDynamics.sample_paths` (a basis per path,
  256 features), float64 and float32 paths;
* ``pathwise f32 shared``: one frequency basis shared by all paths;
* ``exact sequential``: :class:`SequentialConditioningSampler`, the exact joint sampler;
* ``marginals``: independent per-step marginals (wrong, but the cheapest);
* ``botorch``: botorch's ``draw_matheron_paths`` on the same posterior (benchmarks/_baselines.py);
* ``torchrl MM``: TorchRL's moment-matching ``GPWorldModel`` (variance scaling corrected, see
  benchmarks/_baselines.py); one Gaussian belief, so P plays no part. Its memory grows with
  N^2 per step, so it runs at N = 200 only, timed over 2 steps and scaled to 50.

Times are the best of 5 means over 3 calls after a warm-up call (the best of 3 single calls
for botorch and exact sequential, which take seconds). Ratios are ``method time / pathwise f32
time`` at the same (N, P). Memory is the peak growth of the process's resident set during the
rollout (sampled every millisecond), and the bytes that autograd saves for the backward pass.

Run: ``python benchmarks/pathwise.py`` (about 15 minutes on 2 cores; ``--quick`` skips the
slowest baselines at P = 500).
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import math
import time
from collections.abc import Callable
from functools import partial

import torch
from _baselines import _status_bytes, botorch_matheron_sampler, torchrl_moment_matching
from tensordict import TensorDict

from torchrl_safetraj.models import GPDynamics
from torchrl_safetraj.models.reference import MarginalSampler, SequentialConditioningSampler
from torchrl_safetraj.tasks.cartpole import CartPoleParams, cartpole_step

D, U, T = 4, 1, 50
NUM_DATA = (200, 1000)
NUM_PATHS = (10, 100, 500)
REPEATS = 3
ROUNDS = 5  # timings are the best of ROUNDS means over REPEATS calls...
SLOW_ROUNDS = 3  # ...or the best of SLOW_ROUNDS single calls for botorch and exact sequential
NUM_FEATURES = 256  # random features per output (and per path for ours), for every sampler
MM_NUM_DATA = (200,)  # TorchRL's moment matching needs O(N^2) memory per step: 6 GB at N=200
MM_STEPS = 2
MM_REFERENCE_PATHS = 100  # moment matching is compared with pathwise f32 at this P


def cartpole_data(n: int, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    scale = torch.tensor([0.5, 3.14, 2.0, 6.0], dtype=torch.float64)
    obs = (2 * torch.rand(n, D, generator=g, dtype=torch.float64) - 1) * scale
    act = (2 * torch.rand(n, U, generator=g, dtype=torch.float64) - 1) * 10.0
    nxt = cartpole_step(obs, act, CartPoleParams())
    return TensorDict({"observation": obs, "action": act, ("next", "observation"): nxt}, [n])


class _PeakRSS:
    """Peak growth of the resident set while the block runs, in MiB (Linux, glibc).

    Freed heap pages are handed back first and the kernel's high-water mark is reset, so the
    figure counts this block's tensors (autograd graph included), whatever ran before.
    """

    def __enter__(self):
        gc.collect()
        ctypes.CDLL("libc.so.6").malloc_trim(0)
        with open("/proc/self/clear_refs", "w") as refs:
            refs.write("5")
        self._before = _status_bytes("VmRSS")
        return self

    def __exit__(self, *exc):
        self.mib = (_status_bytes("VmHWM") - self._before) / 2**20


def _saved_bytes(fn: Callable[[], torch.Tensor]) -> tuple[torch.Tensor, float]:
    """Runs ``fn`` and counts the storage autograd keeps for the backward pass (MiB)."""
    storages: dict[int, int] = {}

    def pack(t):
        storages[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = fn()
    return out, sum(storages.values()) / 2**20


def make_policy(dtype: torch.dtype) -> torch.nn.Module:
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(D, 16), torch.nn.Tanh(), torch.nn.Linear(16, U))
    return net.to(dtype)


def rollout_return(step, policy, num_paths: int, dtype: torch.dtype) -> torch.Tensor:
    x = torch.zeros(num_paths, D, dtype=dtype)
    pid = torch.arange(num_paths)
    total = x.new_zeros(())
    for _ in range(T):
        u = 10.0 * torch.tanh(policy(x))
        x = x + step(x, u, pid)
        total = total + torch.exp(-x[:, :2].pow(2).sum(-1)).mean()
    return total


def _timed(fn, repeats: int = REPEATS, rounds: int = ROUNDS) -> float:
    """Seconds per call: the best of ``rounds`` means over ``repeats`` calls, after a warm-up.

    The minimum is the figure least disturbed by the rest of the machine (``timeit``'s
    advice); on these 2 shared cores single means of the same rollout vary by up to 1.5x.
    """
    fn()
    best = math.inf
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        best = min(best, (time.perf_counter() - start) / repeats)
    return best


def measure(make_step, dtype, num_paths, repeats=REPEATS, rounds=ROUNDS) -> dict[str, float]:
    """Draw, forward and forward+backward time (s) and memory of one method."""
    policy = make_policy(dtype)
    draw = _timed(make_step, repeats, rounds)
    step = make_step()

    def forward():
        with torch.no_grad():
            if hasattr(step, "reset"):
                step.reset()
            rollout_return(step, policy, num_paths, dtype)

    def forward_backward():
        if hasattr(step, "reset"):
            step.reset()
        policy.zero_grad()
        rollout_return(step, policy, num_paths, dtype).backward()

    fwd = _timed(forward, repeats, rounds)
    fwd_bwd = _timed(forward_backward, repeats, rounds)
    with _PeakRSS() as rss:
        if hasattr(step, "reset"):
            step.reset()
        out, saved = _saved_bytes(lambda: rollout_return(step, policy, num_paths, dtype))
        out.backward()
    return {"draw": draw, "fwd": fwd, "fwd_bwd": fwd_bwd, "rss": rss.mib, "saved": saved}


def methods(gp: GPDynamics, num_paths: int, quick: bool) -> dict[str, tuple[Callable, torch.dtype]]:
    draw = partial(gp.sample_paths, num_paths, num_features=NUM_FEATURES)
    out = {
        "pathwise f32": (lambda: draw(dtype=torch.float32), torch.float32),
        "pathwise f64": (lambda: draw(dtype=torch.float64), torch.float64),
        "pathwise f32 shared": (
            lambda: draw(dtype=torch.float32, shared_basis=True),
            torch.float32,
        ),
        "marginals": (lambda: MarginalSampler(gp), torch.float64),
        "botorch": (
            lambda: botorch_matheron_sampler(gp, num_paths, num_features=NUM_FEATURES),
            torch.float64,
        ),
        "exact sequential": (lambda: SequentialConditioningSampler(gp, num_paths), torch.float64),
    }
    if quick and num_paths >= 500:
        for slow in ("botorch", "exact sequential"):
            out.pop(slow)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="skip slow baselines at P=500")
    parser.add_argument("--num-data", type=int, nargs="+", default=list(NUM_DATA))
    parser.add_argument("--num-paths", type=int, nargs="+", default=list(NUM_PATHS))
    args = parser.parse_args()
    torch.set_flush_denormal(True)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; D={D} U={U} T={T}")
    header = (
        f"{'N':>5} {'P':>4} {'method':<20} {'draw ms':>9} {'fwd ms':>9} {'fwd+bwd ms':>11} "
        f"{'ratio':>7} {'RSS MiB':>8} {'saved MiB':>9}"
    )
    for n in args.num_data:
        data = cartpole_data(n)
        torch.manual_seed(0)
        start = time.perf_counter()
        gp = GPDynamics(D, U).fit(data)
        print(f"\nN={n}: GP fit {time.perf_counter() - start:.2f} s")
        print(header)
        reference = {}  # P -> pathwise f32 (fwd, fwd+bwd) seconds
        for p in args.num_paths:
            base = base_fwd = None
            for name, (make_step, dtype) in methods(gp, p, args.quick).items():
                slow = name in ("exact sequential", "botorch")  # seconds per call
                repeats, rounds = (1, SLOW_ROUNDS) if slow else (REPEATS, ROUNDS)
                r = measure(make_step, dtype, p, repeats, rounds)
                base, base_fwd = base or r["fwd_bwd"], base_fwd or r["fwd"]
                reference.setdefault(p, (base_fwd, base))
                print(
                    f"{n:>5} {p:>4} {name:<20} {1e3 * r['draw']:>9.1f} {1e3 * r['fwd']:>9.1f} "
                    f"{1e3 * r['fwd_bwd']:>11.1f} {r['fwd_bwd'] / base:>7.2f} "
                    f"{r['rss']:>8.1f} {r['saved']:>9.1f}",
                    flush=True,
                )
        if n in MM_NUM_DATA:
            p_ref = min(reference, key=lambda p: abs(p - MM_REFERENCE_PATHS))
            print_moment_matching(gp, data, n, p_ref, *reference[p_ref])


def print_moment_matching(gp, data, n, p_ref, base_fwd, base_fwd_bwd) -> None:
    """TorchRL's moment matching: one Gaussian belief, so P plays no part; timed over a few
    steps and scaled to a T-step rollout (its per-step cost is constant in t)."""
    mm = torchrl_moment_matching(gp, data)
    fwd = mm.step_time_and_peak_memory(MM_STEPS)
    bwd = mm.step_time_and_peak_memory(MM_STEPS, backward=True)
    fwd_s, fwd_bwd_s = T * fwd["seconds_per_step"], T * bwd["seconds_per_step"]
    per_step_mib = bwd["peak_memory_bytes"] / MM_STEPS / 2**20
    print(
        f"{n:>5} {'any':>4} {'torchrl MM':<20} {'-':>9} {1e3 * fwd_s:>9.1f} "
        f"{1e3 * fwd_bwd_s:>11.1f} {fwd_bwd_s / base_fwd_bwd:>7.1f} "
        f"{T * per_step_mib:>8.0f} {'-':>9}   ({MM_STEPS} steps timed, scaled to T={T}; "
        f"fwd ratio {fwd_s / base_fwd:.1f}; ratios vs pathwise f32 at P={p_ref})"
    )


if __name__ == "__main__":
    main()
