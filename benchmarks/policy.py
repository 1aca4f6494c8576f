"""The RBF policy's kernels (Eq. 9) from GEMMs against the pairwise differences.

``RBFPolicy.kernels`` forms ``-|phi - c|^2 / (2 l^2)`` as ``phi . (c / l^2) - |phi / l|^2 / 2 -
|c / l|^2 / 2``: two GEMMs, and no tensor of the ``(B, U, N_c, F)`` differences that the
textbook form builds (the baseline here, a subclass overriding only ``kernels``, loaded with the
same parameters). Both are differentiated by autograd.

Sizes:

* ``network``: the policy alone, forward and backward of the summed actions to the observation
  and all parameters; the cart-pole's (B = 256 paths, U = 1, N_c = 100 centres, F = 5 features,
  with the goal feedback) and the Panda's (B = 20, U = 7, N_c = 30, F = 14) defaults;
* ``policy step``: ``PILCOLoss`` forward and backward at the cart-pole defaults (N = 400
  transitions, P = 256 paths, T = 50, float32; ``benchmarks/selection.py``'s set-up), the work
  of one of an update's K = 400 steps.

Random weights and gains, so no term is zero. Times are the best of 5 means over 3 calls
(``_timed`` of benchmarks/pathwise.py); the ratio is ``differences / ours``. The largest
difference of the two policies' actions is printed beside.

Run: ``OMP_NUM_THREADS=1 python benchmarks/policy.py`` (under a minute).
"""

from __future__ import annotations

import torch
from pathwise import _timed, cartpole_data
from selection import NUM_DATA, NUM_PATHS, cartpole_loss

from torchrl_safetraj import GPDynamics, RBFPolicy
from torchrl_safetraj.tasks import get_task

NETWORK_SIZES = {"cartpole": 256, "panda": 20}  # task -> rows B (the default number of paths)


class DifferenceRBFPolicy(RBFPolicy):
    """The baseline: the same policy with the kernels from the differences."""

    def kernels(self, phi: torch.Tensor) -> torch.Tensor:
        scaled = (phi[..., None, None, :] - self.centers) / self.lengthscale[:, None, :]
        return torch.exp(-0.5 * scaled.pow(2).sum(-1))  # (*batch, U, N_c)


def pair(task_name: str) -> tuple[RBFPolicy, RBFPolicy]:
    """``(differences, ours)`` with the same random parameters, float32."""
    torch.manual_seed(0)
    ours = RBFPolicy.for_task(get_task(task_name)).to(torch.float32)
    with torch.no_grad():
        ours.weights.normal_()
        if ours.feedback is not None:
            ours.feedback.gain.normal_()
    baseline = DifferenceRBFPolicy.for_task(get_task(task_name)).to(torch.float32)
    baseline.load_state_dict(ours.state_dict())
    return baseline, ours


def network_times(task_name: str, rows: int) -> tuple[float, float, float]:
    """Seconds per forward and backward of each policy, and their largest action gap."""
    task = get_task(task_name)
    obs = task.initial_distribution(dtype=torch.float32).sample((rows,))
    obs = obs + torch.randn_like(obs)  # off the start, so the kernels are not all near 1
    times = []
    for policy in pair(task_name):

        def call(policy=policy):
            policy.zero_grad()
            x = obs.clone().requires_grad_()
            policy(x).sum().backward()

        times.append(_timed(call, repeats=50))
    baseline, ours = pair(task_name)
    with torch.no_grad():
        gap = (baseline(obs) - ours(obs)).abs().max().item()
    return times[0], times[1], gap


def policy_step_time(policy: RBFPolicy, gp: GPDynamics) -> float:
    """Seconds per ``PILCOLoss`` forward and backward with ``policy`` (cart-pole defaults)."""
    loss, start = cartpole_loss(policy, gp)

    def step():
        policy.zero_grad()
        loss(start)["loss_objective"].backward()

    return _timed(step)


def main() -> None:
    torch.set_flush_denormal(True)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float32")
    print(f"{'':22s} {'differences':>12s} {'ours':>10s} {'ratio':>6s} {'max |gap|':>10s}")
    for task_name, rows in NETWORK_SIZES.items():
        slow, fast, gap = network_times(task_name, rows)
        label = f"network {task_name} B={rows}"
        print(
            f"{label:22s} {slow * 1e3:9.3f} ms {fast * 1e3:7.3f} ms {slow / fast:6.2f} {gap:10.1e}"
        )
    gp = GPDynamics(4, 1).fit(cartpole_data(NUM_DATA))
    slow, fast = (policy_step_time(policy, gp) for policy in pair("cartpole"))
    label = f"policy step N={NUM_DATA} P={NUM_PATHS}"
    print(f"{label:22s} {slow * 1e3:9.1f} ms {fast * 1e3:7.1f} ms {slow / fast:6.2f}")


if __name__ == "__main__":
    main()
