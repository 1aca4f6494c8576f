"""What ``--select-interval`` costs: one score of ``BestImaginedPolicy`` against one policy step.

Sizes (the cart-pole defaults of docs/train.md): D = 4, U = 1, N = 400 transitions of the true
dynamics under random forces (``benchmarks/pathwise.py``'s data), an exact ``GPDynamics(4, 1)``,
P = 256 paths of 256 random features drawn once (``--fixed-samples``), T = 50, float32, the
goal-feedback ``RBFPolicy.for_task`` with 100 centres, rejection mode.

* ``step``: ``PILCOLoss`` forward and backward (what every policy step runs, Adam aside);
* ``score``: ``PILCOLoss.imagined_returns`` under ``no_grad`` at the task's reward width (what
  ``BestImaginedPolicy`` runs every ``--select-interval`` steps).

The ratio ``score / step`` times ``1 / interval`` is the share of an update the scores add.
Times are the best of 5 means over 3 calls after a warm-up (``pathwise._timed``).

Run: ``python benchmarks/selection.py`` (under a minute on 2 cores).
"""

from __future__ import annotations

import torch
from pathwise import T, _timed, cartpole_data
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv

from torchrl_safetraj import (
    GPDynamics,
    PathwiseModelEnv,
    PathwiseWorldModel,
    PILCOLoss,
    RBFPolicy,
    SafetyRejection,
)
from torchrl_safetraj.tasks import get_task

NUM_DATA, NUM_PATHS, INTERVAL = 400, 256, 20


def cartpole_loss(policy: RBFPolicy, gp: GPDynamics) -> tuple[PILCOLoss, TensorDict]:
    """The cart-pole defaults' ``PILCOLoss`` (rejection, P paths drawn once) around ``policy``,
    and ``P`` start states from ``p(x0)``: what one policy step evaluates."""
    task = get_task("cartpole")
    base = PathwiseModelEnv(
        PathwiseWorldModel(gp, dtype=torch.float32),
        task=task,
        num_paths=NUM_PATHS,
        resample_on_reset=False,
    )
    env = TransformedEnv(base, SafetyRejection(task.violation))
    actor = TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])
    x0 = task.initial_distribution(dtype=torch.float32).sample((NUM_PATHS,))
    return PILCOLoss(actor, env, horizon=T), TensorDict(observation=x0, batch_size=[NUM_PATHS])


def main() -> None:
    torch.set_flush_denormal(True)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads; D=4 U=1 T={T} "
        f"N={NUM_DATA} P={NUM_PATHS} float32"
    )
    gp = GPDynamics(4, 1).fit(cartpole_data(NUM_DATA))
    torch.manual_seed(0)
    policy = RBFPolicy.for_task(get_task("cartpole")).to(torch.float32)
    loss, start = cartpole_loss(policy, gp)

    def step():
        policy.zero_grad()
        loss(start)["loss_objective"].backward()

    def score():
        with torch.no_grad():
            loss.imagined_returns(start)

    step_s, score_s = _timed(step), _timed(score)
    ratio = score_s / step_s
    print(f"step  {step_s * 1e3:8.1f} ms   (PILCOLoss forward + backward)")
    print(f"score {score_s * 1e3:8.1f} ms   (imagined_returns, no_grad)")
    print(f"score / step = {ratio:.2f}; every {INTERVAL} steps: +{100 * ratio / INTERVAL:.1f} %")


if __name__ == "__main__":
    main()
