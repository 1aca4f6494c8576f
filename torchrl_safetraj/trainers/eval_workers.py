"""A policy's evaluation rollouts on several processes: the same episodes, sooner.

After every update a run scores its new policy on ``eval_episodes`` real rollouts
(:func:`~.evaluate.evaluation_metrics`). On the Panda these are PyBullet episodes of a few
milliseconds a step, run one after another on one core while the run's other threads wait.
:class:`EvaluationWorkers` splits them between the calling process and ``processes - 1``
worker processes, each holding its own real env and a copy of the run's actor: episode ``i``
runs on process ``i % processes``, from the env seeded ``seed + i`` as on one process, so the
scores are the ones :func:`~.evaluate.evaluate_policy` gives, episode by episode.

A worker is a fresh interpreter (``python -m torchrl_safetraj.trainers.eval_workers``) that
talks to the run over a socket: it never imports the user's script, so a script without an
``if __name__ == "__main__"`` guard is safe. A worker that cannot build the run's task (one
registered only inside the user's script, say) or that dies leaves the episodes to the run's
own process, with one warning.
"""

from __future__ import annotations

import pickle
import socket
import subprocess
import sys
import warnings
from multiprocessing.connection import Connection
from typing import Any

import torch
from tensordict.nn import TensorDictModule

from torchrl_safetraj.tasks.base import Task
from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.evaluate import evaluate_policy, make_real_env


def _episodes(task: Task, actor, env, seed: int, indices: list[int]) -> list[dict[str, float]]:
    return [evaluate_policy(task, actor, episodes=1, seed=seed + i, env=env)[0][0] for i in indices]


def _send(conn: Connection, message: Any) -> None:
    # plain pickle: tensors travel as bytes (multiprocessing's pickler would share their
    # storage through a handshake of its own, which a process not started by it fails)
    conn.send_bytes(pickle.dumps(message))


def _recv(conn: Connection) -> Any:
    return pickle.loads(conn.recv_bytes())


def _serve(conn: Connection) -> None:
    """A worker: gets the run's ``sys.path`` and config, builds its task, real env and actor,
    then answers ``(policy state, seed, episode indices)`` with their scores until ``None``."""
    from torchrl_safetraj.trainers.experiment import make_actor

    torch.set_num_threads(1)
    try:
        path, config = _recv(conn)
        sys.path[:] = path  # the run's: a task given as "module:factory" imports here too
        resolved = TrainConfig.from_dict(config).resolve()
        task = resolved.make_task()
        _, actor = make_actor(resolved, task)
        env = make_real_env(task)
    except Exception as err:  # noqa: BLE001 - reported to the run, which evaluates alone
        _send(conn, ("error", f"{type(err).__name__}: {err}"))
        return
    _send(conn, ("ready", None))
    while (job := _recv(conn)) is not None:
        state, seed, indices = job
        try:
            actor.load_state_dict(state)
            _send(conn, ("done", _episodes(task, actor, env, seed, indices)))
        except Exception as err:  # noqa: BLE001
            _send(conn, ("error", f"{type(err).__name__}: {err}"))
    env.close()


class _WorkerFailed(Exception):
    pass


class EvaluationWorkers:
    """Evaluates a run's actor on real rollouts, on ``processes`` processes in all.

    The workers are started once, at :meth:`start` or the first call (each builds the task,
    the real env and an actor from the run's config), and then get the actor's state at
    every call.

    Args:
        config: the run's resolved config (the workers build their task and actor from it).
        task: the run's task.
        actor: the run's actor, the module whose state the workers load at every call.
        processes: processes that share the episodes, this one included; ``1`` spawns none.

    Raises:
        ValueError: if ``processes`` is not a positive integer.

    Examples:
        >>> from torchrl_safetraj.trainers.experiment import make_actor
        >>> config = TrainConfig(task="cartpole").resolve()
        >>> task = config.make_task()
        >>> _, actor = make_actor(config, task)
        >>> workers = EvaluationWorkers(config, task, actor, processes=1)
        >>> results = workers.evaluate(seed=0, episodes=2)
        >>> len(results), sorted(results[0])[:3]
        (2, ['env_steps', 'final_distance', 'holds_at_end'])
        >>> workers.close()
    """

    def __init__(
        self, config: TrainConfig, task: Task, actor: TensorDictModule, *, processes: int
    ) -> None:
        if not (isinstance(processes, int) and processes >= 1):
            raise ValueError(f"processes must be a positive integer, got {processes!r}.")
        self.config = config
        self.task = task
        self.actor = actor
        self.processes = processes
        self.env = None
        self._conns: list[Connection] = []
        self._procs: list[subprocess.Popen] = []
        self._ready = False

    def start(self) -> None:
        """Starts the workers, if not yet, and returns while they build their envs (a run
        starts them before its first update, so that this overlaps the update)."""
        if self.env is not None:
            return
        self.env = make_real_env(self.task)
        for _ in range(self.processes - 1):
            ours, theirs = socket.socketpair()
            fd = theirs.fileno()
            code = f"from {__name__} import _main; _main({fd})"
            try:
                proc = subprocess.Popen(
                    [sys.executable, "-c", code], pass_fds=(fd,), stdout=subprocess.DEVNULL
                )
            except (OSError, ValueError) as err:  # no process, or no fd to pass on this OS
                ours.close()
                theirs.close()
                self._alone(f"cannot start its process: {err}")
                return
            theirs.close()
            conn = Connection(ours.detach())
            _send(conn, (list(sys.path), self.config.to_dict()))
            self._conns.append(conn)
            self._procs.append(proc)

    def _receive(self, conn: Connection) -> Any:
        try:
            status, payload = _recv(conn)
        except (EOFError, OSError):
            raise _WorkerFailed("its process ended") from None
        if status == "error":
            raise _WorkerFailed(payload)
        return payload

    def _alone(self, reason: str) -> None:
        warnings.warn(
            f"an evaluation worker failed ({reason}); this run evaluates its policies in its "
            "own process from now on (the same episodes, one after another).",
            RuntimeWarning,
            stacklevel=3,
        )
        self._stop_workers()
        self.processes = 1

    def evaluate(self, *, seed: int, episodes: int) -> list[dict[str, float]]:
        """Scores the actor as it is now on ``episodes`` real rollouts from the env seeded
        ``seed, seed + 1, ...``.

        Returns:
            one :func:`~.evaluate.episode_metrics` dict per episode, in episode order.

        A worker that fails or dies leaves its episodes to this process (one warning).
        """
        self.start()
        state = {k: v.detach().cpu().clone() for k, v in self.actor.state_dict().items()}
        try:
            if not self._ready:  # each worker reports once that it has built its env
                for conn in self._conns:
                    self._receive(conn)
                self._ready = True
            shares = self._shares(episodes)
            for conn, share in zip(self._conns, shares[1:], strict=True):
                try:
                    _send(conn, (state, seed, share))
                except OSError:
                    raise _WorkerFailed("its process ended") from None
        except _WorkerFailed as err:
            self._alone(str(err))
            shares = self._shares(episodes)
        results = {}
        for index, share in enumerate(shares):
            if index == 0:
                results.update(self._local(seed, share))
                continue
            try:
                results.update(zip(share, self._receive(self._conns[index - 1]), strict=True))
            except _WorkerFailed as err:
                self._alone(str(err))
                results.update(self._local(seed, [i for s in shares[index:] for i in s]))
                break
        return [results[i] for i in range(episodes)]

    def _shares(self, episodes: int) -> list[list[int]]:
        return [list(range(p, episodes, self.processes)) for p in range(self.processes)]

    def _local(self, seed: int, indices: list[int]) -> dict[int, dict[str, float]]:
        return dict(
            zip(indices, _episodes(self.task, self.actor, self.env, seed, indices), strict=True)
        )

    def _stop_workers(self) -> None:
        for conn in self._conns:
            try:
                _send(conn, None)
            except OSError:  # a worker that ended has closed its end
                pass
        for proc in self._procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for conn in self._conns:
            conn.close()
        self._conns, self._procs, self._ready = [], [], False

    def close(self) -> None:
        """Stops the workers and closes the env (idempotent)."""
        self._stop_workers()
        if self.env is not None:
            self.env.close()
            self.env = None


def _main(fd: int) -> None:
    """A worker process's entry: serves the run at the other end of the socket ``fd``."""
    with Connection(fd) as conn:
        try:
            _serve(conn)
        except (EOFError, OSError):  # the run ended without a goodbye
            pass


__all__ = ["EvaluationWorkers"]
