"""Evaluation rollouts on two processes: the same scores as on one, and one process left to do
them when a worker cannot build the run's task."""

from __future__ import annotations

import subprocess
import sys
import types

import pytest
import torch

from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.eval_workers import EvaluationWorkers
from torchrl_safetraj.trainers.evaluate import evaluate_policy
from torchrl_safetraj.trainers.experiment import make_actor


def actor_of(config: TrainConfig):
    task = config.make_task()
    policy, actor = make_actor(config, task)
    with torch.no_grad():  # a policy that pushes the cart about: episodes of several lengths
        policy.weights.copy_(
            torch.randn(policy.weights.shape, generator=torch.Generator().manual_seed(3))
        )
    return task, actor


def test_two_processes_score_each_episode_as_one_process_does():
    config = TrainConfig(task="cartpole", init_weight_std=0.0).resolve()
    task, actor = actor_of(config)
    workers = EvaluationWorkers(config, task, actor, processes=2)
    try:
        expected, _ = evaluate_policy(task, actor, episodes=5, seed=11)
        assert len({r["task_return"] for r in expected}) == 5  # five different episodes
        assert workers.evaluate(seed=11, episodes=5) == expected
        assert workers.processes == 2  # the worker answered: no fall-back
        with torch.no_grad():  # the worker loads the actor's state at every call
            actor.module.weights.mul_(-1.0)
        again, _ = evaluate_policy(task, actor, episodes=5, seed=11)
        assert again != expected
        assert workers.evaluate(seed=11, episodes=5) == again
    finally:
        workers.close()
    assert workers.env is None and not workers._procs
    workers.close()  # idempotent


def assert_evaluates_alone(config: TrainConfig, *, match: str, processes: int = 2, kill=False):
    """The workers fail (as ``match`` says); the run's process scores every episode itself."""
    task, actor = actor_of(config)
    workers = EvaluationWorkers(config, task, actor, processes=processes)
    try:
        if kill:  # a worker that dies once it has built its env
            workers.evaluate(seed=0, episodes=processes)
            workers._procs[0].kill()
            workers._procs[0].wait()
        with pytest.warns(RuntimeWarning, match=match):
            results = workers.evaluate(seed=4, episodes=3)
        assert results == evaluate_policy(task, actor, episodes=3, seed=4)[0]
        assert workers.processes == 1 and not workers._procs
        assert workers.evaluate(seed=4, episodes=3) == results  # alone from then on
    finally:
        workers.close()


def test_a_worker_that_cannot_build_the_task_leaves_the_episodes_to_this_process(monkeypatch):
    # a task factory that lives only in this process's memory: a fresh interpreter lacks it
    module = types.ModuleType("in_memory_tasks")
    module.make = lambda **options: get_task("cartpole", **options)
    monkeypatch.setitem(sys.modules, "in_memory_tasks", module)
    config = TrainConfig(task="in_memory_tasks:make").resolve()
    assert_evaluates_alone(config, match="evaluation worker failed .*in_memory_tasks")


def test_a_worker_that_cannot_start_leaves_the_episodes_to_this_process(monkeypatch):
    # mocked: a platform whose subprocess cannot start the worker (no fd passing, say)
    def no_process(*args, **kwargs):
        raise OSError("no processes here")

    monkeypatch.setattr(subprocess, "Popen", no_process)
    config = TrainConfig(task="cartpole").resolve()
    assert_evaluates_alone(config, processes=3, match="cannot start its process: no processes")


def test_a_worker_that_dies_leaves_its_episodes_to_this_process():
    config = TrainConfig(task="cartpole").resolve()
    assert_evaluates_alone(config, kill=True, match=r"failed \(its process ended\)")


def test_processes_must_be_a_positive_integer():
    config = TrainConfig(task="cartpole").resolve()
    task, actor = actor_of(config)
    with pytest.raises(ValueError, match="processes must be a positive integer, got 0"):
        EvaluationWorkers(config, task, actor, processes=0)
