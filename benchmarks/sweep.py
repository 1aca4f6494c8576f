"""``safetraj sweep`` against the same runs one after another, from one process.

Sizes: 4 cart-pole runs (safety modes penalty and rejection x seeds 0 and 1), each with
``--episodes 3 --policy-steps 50 --num-paths 10`` (J = 1 random episode, T = 50, the other
options at their defaults), ``--wandb disabled --no-video``, one torch thread per run. The
baseline runs them as 4 ``safetraj train`` commands one after another; the sweep runs them as
``safetraj sweep`` on a local Ray (as many at once as there are cores). Both are timed from
the command's start to its exit (interpreter start, imports, Ray start-up included), in fresh
temporary folders. ``ratio`` is the sweep's wall time over the baseline's. The 1-minute load
average is printed before and after each half: on shared cores, other jobs change both.

Run: ``python benchmarks/sweep.py`` (about 5 minutes on 2 cores; ``--policy-steps`` and
``--episodes`` change the run length).
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import tempfile
import time

MODES = ("penalty", "rejection")
SEEDS = (0, 1)


def timed(argv: list[str]) -> float:
    """Seconds ``python -m torchrl_safetraj ARGV`` takes; raises if it fails."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_SILENT": "true"}
    start = time.perf_counter()
    result = subprocess.run(
        [sys.executable, "-m", "torchrl_safetraj", *argv], capture_output=True, text=True, env=env
    )
    wall = time.perf_counter() - start
    if result.returncode != 0:
        raise RuntimeError(f"safetraj {' '.join(argv)} failed:\n{result.stderr[-3000:]}")
    return wall


def load() -> str:
    return f"load average {os.getloadavg()[0]:.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--policy-steps", type=int, default=50)
    args = parser.parse_args()
    run = ["--episodes", str(args.episodes), "--policy-steps", str(args.policy_steps)]
    run += ["--num-paths", "10", "--wandb", "disabled", "--no-video", "--threads", "1"]
    print(
        f"4 cart-pole runs ({', '.join(MODES)} x seeds {SEEDS}): {' '.join(run)}; "
        f"{os.cpu_count()} cores",
        flush=True,
    )
    with tempfile.TemporaryDirectory() as folder:
        one_by_one = 0.0
        print(f"one after another, {load()}", flush=True)
        for mode in MODES:
            for seed in SEEDS:
                argv = ["train", "--safety", mode, "--seed", str(seed), "--no-progress", *run]
                wall = timed([*argv, "--output-dir", f"{folder}/one-by-one"])
                print(f"  safetraj train --safety {mode} --seed {seed}: {wall:.1f} s", flush=True)
                one_by_one += wall
        seeds = ",".join(map(str, SEEDS))
        sweep = ["sweep", "--safety", *MODES, "--seeds", seeds, *run]
        print(f"safetraj sweep, {load()}", flush=True)
        at_once = timed([*sweep, "--output-dir", f"{folder}/sweep"])
        print(f"done, {load()}", flush=True)
        with open(f"{folder}/sweep/summary.csv", newline="") as f:
            for row in csv.DictReader(f):  # each run's own wall time inside the sweep
                seconds = float(row["wall_time_s"])
                print(f"  {row['experiment']} seed {row['seed']} in the sweep: {seconds:.1f} s")
    print(f"one after another: {one_by_one:.1f} s")
    print(f"safetraj sweep:    {at_once:.1f} s")
    print(f"ratio:             {at_once / one_by_one:.2f}")


if __name__ == "__main__":
    main()
