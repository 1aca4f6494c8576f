"""The runtime shield's cost per real step at each task's defaults, against the control period
and the bare policy.

A shielded step is one call of :class:`~torchrl_safetraj.safety.SafetyShield` on the real
env's observation (batch ``[]``, float64 as the env gives it): the policy's action, an
``H``-step look-ahead on ``M`` paths under the policy, the violation check of the ``M H``
imagined states, the backup action and the ``torch.where`` (``its violation check``: ``task.violation`` of
``M H`` states alone). The bare policy is the same actor
called on the same TensorDict. The shield holds its paths between calls (they are drawn per
episode, :meth:`~torchrl_safetraj.safety.SafetyShield.resample`); ``draw`` is the cost of one
such draw, and ``step + draw`` what a shield that drew fresh paths at every call would pay.

Sizes (the defaults of ``safetraj train`` for the model, the policy and the dtype, and the
shield's own defaults H = 10, M = 64, threshold 0.05):

* ``cartpole``: a GP of 4 outputs fitted on N = 450 transitions of the true dynamics under
  random forces (``pathwise.cartpole_data``), 256 random features per path and output, the
  goal-feedback RBF policy, float32; control period 0.08 s;
* ``panda``: a GP of 14 outputs (the linear prior mean) fitted on N = 1300 synthetic
  transitions (joints around the ready pose, residuals uniform in the action bounds, a linear
  response plus noise: the look-ahead's cost depends on the sizes, not on the values), 256
  features, the RBF policy with the joint-limit clamp, the violation check through the
  torch forward kinematics, float32; control period 0.24 s.

The GP is fitted for 5 L-BFGS iterations per output. Times are the best of 5 means over 3
calls after a warm-up (``pathwise._timed``), all in this process.

Run: ``python benchmarks/shield_step.py`` (about a minute on 2 cores; ``--task`` picks one).
"""

from __future__ import annotations

import argparse
import time

import torch
from pathwise import _timed, cartpole_data
from tensordict import TensorDict

from torchrl_safetraj.safety import SafetyShield
from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.experiment import make_actor, make_world_model

NUM_DATA = {"cartpole": 450, "panda": 1300}


def panda_data(task, n: int, seed: int = 0) -> TensorDict:
    """``n`` synthetic Panda transitions: ``q`` within 0.3 rad of the ready pose, ``q_dot``
    within 0.2 rad/s of rest, residuals ``u`` uniform in the bounds; ``q' = q + 0.5 u``,
    ``q_dot' = 0.5 u / dt``, plus noise of 1 % of each delta's scale."""
    g = torch.Generator().manual_seed(seed)
    joints = task.action_dim
    obs = (
        task.init_mean.double()
        + torch.cat(
            [0.3 * torch.randn(n, joints, generator=g), 0.2 * torch.randn(n, joints, generator=g)],
            dim=-1,
        ).double()
    )
    low, high = task.action_low.double(), task.action_high.double()
    act = low + (high - low) * torch.rand(n, joints, generator=g, dtype=torch.float64)
    delta = torch.cat([0.5 * act, 0.5 * act / task.dt - obs[:, joints:]], dim=-1)
    noise = 0.01 * delta.std(0) * torch.randn(n, 2 * joints, generator=g, dtype=torch.float64)
    data = TensorDict(observation=obs, action=act, batch_size=[n])
    data["next", "observation"] = obs + delta + noise
    return data


def setup(task_name: str):
    """The run's task, actor and fitted model, and a shield of that model around the actor."""
    config = TrainConfig(task=task_name, gp_max_iter=5).resolve()
    task = config.make_task()
    torch.manual_seed(0)
    policy, actor = make_actor(config, task)
    n = NUM_DATA[task_name]
    if task_name == "cartpole":
        data = cartpole_data(n)
        with torch.no_grad():  # weights and gains off zero, so every term of the policy works
            policy.weights.normal_(0.0, 0.3)
            policy.feedback.gain.normal_(0.0, 1.0)
    else:
        data = panda_data(task, n)
    model, world_model = make_world_model(config, task)
    model.fit(data)
    shield = SafetyShield(
        actor, model, task, dtype=world_model.dtype, sample_kwargs=world_model.sample_kwargs
    )
    return config, task, actor, shield, data


def timings(task, actor, shield: SafetyShield, real: TensorDict) -> dict[str, float]:
    """Seconds per call of each row of the table, on the real state ``real``."""
    with torch.no_grad():
        bare = _timed(lambda: actor(real.clone()))
    step = _timed(lambda: shield(real.clone()))
    lookahead = (
        real["observation"]
        .to(shield.world_model.dtype)
        .expand(shield.num_paths * shield.horizon, task.obs_dim)
    )
    check = _timed(lambda: task.violation(lookahead))
    draw = _timed(shield.resample)
    return {
        "bare policy": bare,
        "shield step": step,
        "  its violation check": check,
        "draw (per episode)": draw,
        "step + draw": step + draw,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", choices=["cartpole", "panda", "both"], default="both")
    args = parser.parse_args()
    torch.set_flush_denormal(True)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    tasks = ["cartpole", "panda"] if args.task == "both" else [args.task]
    for task_name in tasks:
        tic = time.perf_counter()
        config, task, actor, shield, data = setup(task_name)
        print(
            f"\n{task_name}: H={shield.horizon} M={shield.num_paths} F={config.num_features} "
            f"N={NUM_DATA[task_name]} D={task.obs_dim} U={task.action_dim} {config.dtype}, "
            f"control period {task.dt * 1e3:.0f} ms (set-up {time.perf_counter() - tic:.0f} s)"
        )
        real = TensorDict(observation=data["observation"][0])  # a visited state, batch []
        rows = timings(task, actor, shield, real)
        for name, seconds in rows.items():
            print(
                f"  {name:22s} {seconds * 1e3:8.2f} ms  {100 * seconds / task.dt:6.2f} % of the "
                f"period  {seconds / rows['bare policy']:7.1f}x the bare policy"
            )


if __name__ == "__main__":
    main()
