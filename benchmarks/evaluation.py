"""A run's evaluation rollouts after an update: one process against two.

After each update a run scores the new policy on ``eval_episodes`` (20) real rollouts from
fixed seeds; :class:`~torchrl_safetraj.trainers.eval_workers.EvaluationWorkers` shares them
between the run's process and ``threads - 1`` worker processes. This times one such
evaluation of a policy of the task's default recipe (RBF weights of std 0.3 from seed 0, so
that the policy moves), both ways in this process, after one call that lets the workers build
their envs, and checks that both give the same scores, episode by episode.

Sizes: 20 episodes of the task's horizon (cart-pole 50 steps of 0.08 s; Panda 50 steps of
0.24 s, 60 PyBullet steps each), from the seeds ``20000 + i``, as a run of seed 0 evaluates.

Run: ``python benchmarks/evaluation.py [--task panda] [--processes 2] [--repeats 3]`` on an
idle machine with at least ``--processes`` cores.
"""

from __future__ import annotations

import argparse
import time

import torch

from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.eval_workers import EvaluationWorkers
from torchrl_safetraj.trainers.evaluate import EVAL_EPISODES
from torchrl_safetraj.trainers.experiment import make_actor

SEED = 20_000


def best_time(workers: EvaluationWorkers, repeats: int) -> tuple[float, list[dict]]:
    times, results = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        results = workers.evaluate(seed=SEED, episodes=EVAL_EPISODES)
        times.append(time.perf_counter() - start)
    return min(times), results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="panda", help="cartpole or panda (default: panda)")
    parser.add_argument("--processes", type=int, default=2, help="the workers' count with ours")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per variant")
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = TrainConfig(task=args.task, threads=args.processes).resolve()
    task = config.make_task()
    policy, actor = make_actor(config, task)
    with torch.no_grad():
        weights = torch.randn(policy.weights.shape, generator=torch.Generator().manual_seed(0))
        policy.weights.copy_(0.3 * weights)
    alone = EvaluationWorkers(config, task, actor, processes=1)
    shared = EvaluationWorkers(config, task, actor, processes=args.processes)
    try:
        alone.evaluate(seed=SEED, episodes=1)
        shared.evaluate(seed=SEED, episodes=args.processes)  # the workers build their envs
        one_s, one = best_time(alone, args.repeats)
        many_s, many = best_time(shared, args.repeats)
    finally:
        alone.close()
        shared.close()
    steps = sum(r["env_steps"] for r in one)
    print(f"{args.task}: {EVAL_EPISODES} evaluation episodes, {steps} real steps in all")
    print(f"  1 process:  {one_s:7.3f} s  ({1e3 * one_s / steps:.2f} ms a step)")
    print(f"  {args.processes} processes: {many_s:7.3f} s  ratio {one_s / many_s:.2f}x")
    print(f"  the same scores, episode by episode: {many == one}")


if __name__ == "__main__":
    main()
