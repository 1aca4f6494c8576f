"""One policy step on the ensemble against the GP, in one process.

Sizes (issue 16): the cart-pole (D = 4, U = 1), N = 1000 transitions of its true dynamics under
random forces (``benchmarks/pathwise.py``'s data), P = 100 paths, horizon T = 50.

Two measurements, each for float32 and float64 paths:

* ``paths``: the rollout of ``benchmarks/pathwise.py`` (a 4 -> 16 -> 1 tanh MLP policy, the
  mean return, backward to the policy) on ``sample_paths(P)``: draw, fwd and fwd+bwd times and
  the bytes autograd saves, the same figures as that script's table;
* ``PILCOLoss``: one step of the library's loop, ``PILCOLoss(mode="penalty")`` forward and
  backward through ``TransformedEnv(PathwiseModelEnv(PathwiseWorldModel(model)),
  SafetyRejection)`` with ``RBFPolicy.for_task(task, num_centers=30)``, on one fixed draw.

Models: ``GPDynamics(4, 1)`` (exact GP, 256 random features and a basis per path) and
``EnsembleDynamics(4, 1)`` at its defaults (5 members, 3 x 200 SiLU, PETS). Ratios are
``ensemble time / GP time`` at the same dtype. Times are the best of 5 means over 3 calls after a
warm-up (``pathwise._timed``). Fit times are single fits from scratch.

Run: ``python benchmarks/world_models.py`` (a few minutes on 2 cores).
"""

from __future__ import annotations

import time

import torch
from pathwise import NUM_FEATURES, T, _timed, cartpole_data, measure
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv

from torchrl_safetraj import (
    EnsembleDynamics,
    GPDynamics,
    PathwiseModelEnv,
    PathwiseWorldModel,
    PILCOLoss,
    RBFPolicy,
    SafetyRejection,
)
from torchrl_safetraj.tasks import get_task

NUM_DATA, NUM_PATHS = 1000, 100
DTYPES = (torch.float32, torch.float64)


def loss_step_seconds(model, dtype: torch.dtype, sample_kwargs: dict) -> float:
    """Seconds of one PILCOLoss forward + backward (T = 50, P = 100) on one fixed draw; the
    penalty mode keeps every trajectory, so the backward runs through all of them (a
    rejection-mode step with every row rejected would skip its backward)."""
    task = get_task("cartpole")
    world_model = PathwiseWorldModel(model, dtype=dtype, sample_kwargs=sample_kwargs)
    env = TransformedEnv(
        PathwiseModelEnv(world_model, task=task, num_paths=NUM_PATHS, resample_on_reset=False),
        SafetyRejection(task.violation),
    )
    torch.manual_seed(0)
    policy = RBFPolicy.for_task(task, num_centers=30).to(dtype)
    actor = TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])
    loss = PILCOLoss(actor, env, horizon=T, mode="penalty")  # every row backpropagates
    x0 = task.initial_distribution(dtype=dtype).sample((NUM_PATHS,))
    start = TensorDict(observation=x0, batch_size=[NUM_PATHS])

    def step():
        policy.zero_grad()
        loss(start)["loss_objective"].backward()

    return _timed(step)


def main() -> None:
    torch.set_flush_denormal(True)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads; D=4 U=1 T={T} "
        f"N={NUM_DATA} P={NUM_PATHS}"
    )
    data = cartpole_data(NUM_DATA)
    models = {}
    for name, make, kwargs in (
        ("GP", lambda: GPDynamics(4, 1), {"num_features": NUM_FEATURES}),
        ("ensemble", lambda: EnsembleDynamics(4, 1), {}),
    ):
        torch.manual_seed(0)
        start = time.perf_counter()
        model = make().fit(data)
        fit_s = time.perf_counter() - start
        models[name] = (model, kwargs)
        epochs = len(getattr(model, "history", {}).get("train_nll", ()))
        print(f"{name} fit: {fit_s:.1f} s" + (f" ({epochs} epochs)" if epochs else ""))
    header = (
        f"{'model':<9} {'dtype':<8} {'draw ms':>8} {'fwd ms':>8} {'fwd+bwd ms':>11} "
        f"{'saved MiB':>9} {'PILCOLoss ms':>13} {'ratio f+b':>9} {'ratio loss':>10}"
    )
    print(header)
    for dtype in DTYPES:
        rows = {}
        for name, (model, kwargs) in models.items():
            torch.manual_seed(0)
            figures = measure(
                lambda m=model, k=kwargs, d=dtype: m.sample_paths(NUM_PATHS, dtype=d, **k),
                dtype,
                NUM_PATHS,
            )
            figures["loss"] = loss_step_seconds(model, dtype, kwargs)
            rows[name] = figures
        for name, f in rows.items():
            gp = rows["GP"]
            print(
                f"{name:<9} {str(dtype).removeprefix('torch.'):<8} {1e3 * f['draw']:8.1f} "
                f"{1e3 * f['fwd']:8.1f} {1e3 * f['fwd_bwd']:11.1f} {f['saved']:9.1f} "
                f"{1e3 * f['loss']:13.1f} {f['fwd_bwd'] / gp['fwd_bwd']:9.2f} "
                f"{f['loss'] / gp['loss']:10.2f}"
            )


if __name__ == "__main__":
    main()
