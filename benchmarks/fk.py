"""Panda forward kinematics: ``end_effector_position`` against pytorch-kinematics, in one process.

Both evaluate the same chain (``panda_link0 -> panda_grasptarget`` of pybullet_data's
``franka_panda/panda.urdf``, parsed by pytorch-kinematics): the baseline is the parsed chain's
own ``forward_kinematics`` (all 11 frames, then the end-effector's translation; its backward
is pytorch-kinematics' analytical Jacobian), ours the folded product of
:func:`torchrl_safetraj.tasks.panda.end_effector_position`.

Sizes: batches of B in {1, 20, 100, 1000} joint configurations (20 is the Panda's default
number of paths, so one imagined step's call; 1 is one real step's), float64 and float32.
"fwd" is one call; "fwd+bwd" is a call plus the backward of the sum of the positions to the
joint angles. Times are the best of 5 means over 200 calls (20 for B = 1000) after a warm-up
call (``_timed`` of benchmarks/pathwise.py); the ratio is ``pytorch-kinematics time / ours``.

Run: ``OMP_NUM_THREADS=1 python benchmarks/fk.py`` (about half a minute).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from functools import partial

import torch
from pathwise import _timed

from torchrl_safetraj.tasks.panda import NUM_JOINTS, _chain, end_effector_position

BATCHES = (1, 20, 100, 1000)
DTYPES = (torch.float64, torch.float32)
ROUNDS = 5


def pk_position(chain, states: torch.Tensor) -> torch.Tensor:
    return chain.forward_kinematics(states[:, :NUM_JOINTS]).get_matrix()[:, :3, 3]


def time_pair(chain, states: torch.Tensor, *, backward: bool, calls: int) -> tuple[float, float]:
    """``(pytorch-kinematics, ours)`` seconds per call, with or without the backward pass."""

    def run(fk: Callable[[torch.Tensor], torch.Tensor]) -> float:
        def call() -> None:
            out = fk(states)
            if backward:
                out.sum().backward()

        with torch.set_grad_enabled(backward):
            return _timed(call, repeats=calls, rounds=ROUNDS)

    return run(partial(pk_position, chain)), run(end_effector_position)


def main() -> None:
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s)")
    print(f"{'dtype':8} {'B':>5} {'pass':8} {'pytorch-kin ms':>15} {'ours ms':>9} {'ratio':>7}")
    for dtype in DTYPES:
        chain = copy.deepcopy(_chain()).to(dtype=dtype)  # pytorch-kinematics' .to() is in place
        for batch in BATCHES:
            states = (2.0 * torch.randn(batch, 2 * NUM_JOINTS, dtype=dtype)).requires_grad_(True)
            calls = 20 if batch >= 1000 else 200
            for name, backward in (("fwd", False), ("fwd+bwd", True)):
                theirs, ours = time_pair(chain, states, backward=backward, calls=calls)
                print(
                    f"{str(dtype).removeprefix('torch.'):8} {batch:5d} {name:8} "
                    f"{1e3 * theirs:15.3f} {1e3 * ours:9.3f} {theirs / ours:7.2f}"
                )


if __name__ == "__main__":
    main()
