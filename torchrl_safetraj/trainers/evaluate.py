"""The real side of a run: the constrained env, per-episode metrics and evaluation rollouts.

The real env is the registered gymnasium env in TorchRL's ``GymEnv`` with
:class:`~torchrl_safetraj.transforms.SafetyRejection` ``(terminate=True)``: an episode ends at
its first constraint violation (paper, Sec. IV-B). Episode metrics follow the paper's two
panels (Figs. 2 and 4): the cumulative reward ``sum_t R(x_t)`` with ``R = r + c`` as the env
reports it, and whether the trajectory violated the constraint. After every policy update the
new policy is also scored on :data:`EVAL_EPISODES` real rollouts from fixed seeds
(:func:`evaluation_metrics`), so that the success and violation rates of different policies
are measured on the same start states.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import imageio.v2 as imageio
import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont
from tensordict import TensorDictBase
from torchrl.envs import Compose, EnvBase, GymEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.record import PixelRenderTransform

import torchrl_safetraj.envs  # noqa: F401  (registers the gymnasium ids)
from torchrl_safetraj.safety import SafetyShield
from torchrl_safetraj.tasks.base import Task
from torchrl_safetraj.transforms.safety import SafetyRejection

#: real rollouts that score each new policy during training (:func:`evaluation_metrics`).
EVAL_EPISODES = 20


def make_real_env(
    task: Task, *, render: bool = False, env_kwargs: dict[str, Any] | None = None
) -> EnvBase:
    """The task's real env (``task.env_id``), ended at the first violation; ``render`` adds
    ``"pixels"``.

    The gymnasium env is given ``task`` (its ``task`` keyword), so the real episodes score,
    and end, by the same reward and constraint as the imagined ones (a Panda task with another
    ceiling, say). ``env_kwargs`` go to the constructor too (e.g. a perturbed Panda's gains,
    :class:`~torchrl_safetraj.trainers.perturb.PandaPerturbation`, with its own task).

    Examples:
        >>> from torchrl_safetraj.tasks import get_task
        >>> env = make_real_env(get_task("cartpole"))
        >>> sorted(env.observation_spec.keys())
        ['cost', 'observation', 'violated', 'violation']
    """
    if task.env_id is None:
        raise ValueError(
            f"task {task.name!r} has no real environment: give the Task an env_id, a gymnasium "
            "id its module registers (docs/tasks.md#writing-a-task)."
        )
    transforms = [SafetyRejection(task.violation, terminate=True)]
    if render:
        transforms.append(PixelRenderTransform())
    env_kwargs = {"task": task, **(env_kwargs or {})}  # the env scores with this very task
    base = GymEnv(task.env_id, render_mode="rgb_array" if render else None, **env_kwargs)
    return TransformedEnv(base, Compose(*transforms))


def check_renders(task: Task) -> None:
    """Renders one frame of the task's real env, so a run that records videos fails before it
    starts when the env cannot render (a missing renderer such as pygame, say).

    Raises:
        ValueError: naming the env, the renderer's error and the two ways out.
    """
    env = None
    try:
        env = make_real_env(task, render=True)
        env.reset()
    except Exception as err:  # noqa: BLE001 - any failure to render means: no video
        detail = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise ValueError(
            f"--video: the real env {task.env_id!r} cannot render frames ({type(err).__name__}: "
            f"{detail}); install what it names, or pass --no-video."
        ) from None
    finally:
        if env is not None:
            env.close()


def episode_metrics(task: Task, episode: TensorDictBase) -> dict[str, float]:
    """Scores one real episode.

    Args:
        task: the task (its reward and success criterion).
        episode: a real trajectory of batch size ``[T]`` with ``"observation"``,
            ``("next", "observation")``, ``("next", "reward")`` and ``("next", "violated")``.

    Returns:
        ``return`` (sum of the env reward ``R = r + c``), ``task_return`` (sum of ``r``),
        ``violation`` (0/1: the episode broke the constraint), ``success`` and
        ``holds_at_end`` (0/1: :meth:`Task.success` and :meth:`Task.holds_at_end` on the
        visited states ``x_0 .. x_T``), ``final_distance`` (``task.target_distance(x_T)``),
        ``min_margin`` (the smallest :meth:`Task.margin` over ``x_0 .. x_T``: how close the
        episode came to the constraint, ``<= 0`` if it broke it), ``env_steps`` (``T``) and
        ``interventions`` (the steps a :class:`~torchrl_safetraj.safety.SafetyShield` replaced
        the policy's action, its ``"shield_intervened"``; 0 without a shield).

    Examples:
        >>> from torchrl_safetraj.tasks import get_task
        >>> task = get_task("cartpole")
        >>> env = make_real_env(task)
        >>> _ = env.set_seed(0)
        >>> no_force = lambda td: td.set("action", torch.zeros(1))  # random forces may exit
        >>> m = episode_metrics(task, env.rollout(5, no_force))
        >>> m["env_steps"], m["violation"], m["task_return"] < 0.1, 0 < m["min_margin"] < 0.5
        (5, 0.0, True, True)
    """
    obs = episode.get("observation")
    next_obs = episode.get(("next", "observation"))
    states = torch.cat([obs[:1], next_obs], dim=0).to(torch.float64)
    return {
        "return": float(episode.get(("next", "reward")).sum()),
        "task_return": float(task.reward(next_obs.to(torch.float64)).sum()),
        "violation": float(episode.get(("next", "violated"))[-1].any()),
        "success": float(task.success(states)),
        "holds_at_end": float(task.holds_at_end(states)),
        "final_distance": float(task.target_distance(states[-1])),
        "min_margin": float(task.margin(states).min()),
        "env_steps": int(episode.numel()),
        "interventions": int(episode.get("shield_intervened", torch.zeros(())).sum()),
    }


def evaluate_policy(
    task: Task,
    policy: Callable[[TensorDictBase], TensorDictBase],
    *,
    episodes: int,
    seed: int,
    video_path: str | Path | None = None,
    env: EnvBase | None = None,
) -> tuple[list[dict[str, float]], np.ndarray | None]:
    """Runs ``policy`` on the real env for ``episodes`` episodes and scores each.

    Args:
        task: the task.
        policy: a TensorDict module writing ``"action"`` from ``"observation"``.
        episodes: number of evaluation episodes.
        seed: episode ``i`` starts from the env seeded with ``seed + i``: the same initial
            states for any policy.
        video_path: if given, the first episode is rendered and written there (GIF or MP4,
            by the suffix).
        env: the env to run on (default: a fresh :func:`make_real_env`, rendering when
            ``video_path`` is given).

    Returns:
        one :func:`episode_metrics` dict per episode, and the first episode's frames
        ``(T + 1, H, W, 3)`` uint8 (``None`` without ``video_path``).

    A :class:`~torchrl_safetraj.safety.SafetyShield` policy draws fresh paths for each
    episode (:meth:`~torchrl_safetraj.safety.SafetyShield.resample`).
    """
    if env is None:
        env = make_real_env(task, render=video_path is not None)
    results, frames = [], None
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for index in range(episodes):
            env.set_seed(seed + index)
            if isinstance(policy, SafetyShield):
                policy.resample()
            traj = env.rollout(task.horizon, policy, break_when_any_done=True)
            results.append(episode_metrics(task, traj))
            if index == 0 and video_path is not None:
                frames = write_video(video_path, traj, fps=1.0 / task.dt)
    return results, frames


def write_video(path: str | Path, traj: TensorDictBase, *, fps: float) -> np.ndarray:
    """Writes the frames ``pixels[0], next.pixels[0..T-1]`` of ``traj``, each captioned
    with :func:`frame_captions` (step, return so far, violation); returns them.

    Returns:
        the captioned frames, ``(T + 1, H, W, 3)`` uint8.
    """
    frames = torch.cat([traj.get("pixels")[:1], traj.get(("next", "pixels"))], dim=0)
    frames = caption_frames(frames.cpu().numpy(), frame_captions(traj))
    path = Path(path)
    if path.suffix == ".gif":
        imageio.mimsave(path, list(frames), duration=1000.0 / fps, loop=0)
    else:
        imageio.mimsave(path, list(frames), fps=math.ceil(fps))
    return frames


def frame_captions(traj: TensorDictBase) -> list[str]:
    """The caption of each frame of a real episode: frame ``t`` shows the state after ``t``
    steps, the return ``sum`` of the first ``t`` rewards and whether the constraint has been
    violated by then.

    Args:
        traj: a trajectory of batch size ``[T]`` with ``("next", "reward")`` and
            ``("next", "violated")``.

    Returns:
        ``T + 1`` strings.

    Examples:
        >>> from tensordict import TensorDict
        >>> traj = TensorDict({("next", "reward"): torch.tensor([[0.5], [0.25]]),
        ...                    ("next", "violated"): torch.tensor([[False], [True]])}, [2])
        >>> frame_captions(traj)
        ['step 0  return 0.00  violation no', 'step 1  return 0.50  violation no', 'step 2  return 0.75  violation YES']
    """
    returns = [0.0, *torch.cumsum(traj.get(("next", "reward")).reshape(-1).double(), 0).tolist()]
    violated = [False, *traj.get(("next", "violated")).reshape(-1).tolist()]
    return [
        f"step {t}  return {ret:.2f}  violation {'YES' if bad else 'no'}"
        for t, (ret, bad) in enumerate(zip(returns, violated, strict=True))
    ]


def caption_frames(frames: np.ndarray, captions: list[str]) -> np.ndarray:
    """Draws each caption in a white box at the top left of its frame.

    Args:
        frames: ``(N, H, W, 3)`` uint8.
        captions: ``N`` strings.

    Returns:
        new ``(N, H, W, 3)`` uint8 frames; only the caption box differs from ``frames``.
    """
    if len(captions) != len(frames):
        raise ValueError(f"caption_frames: {len(frames)} frames but {len(captions)} captions.")
    font = ImageFont.load_default()
    out = []
    for frame, caption in zip(frames, captions, strict=True):
        image = Image.fromarray(frame)
        draw = ImageDraw.Draw(image)
        left, top, right, bottom = draw.textbbox((4, 4), caption, font=font)
        draw.rectangle((left - 2, top - 2, right + 2, bottom + 2), fill=(255, 255, 255))
        draw.text((4, 4), caption, fill=(0, 0, 0), font=font)
        out.append(np.asarray(image))
    return np.stack(out)


def summarise(results: list[dict[str, float]]) -> dict[str, float]:
    """Means and rates over ``results`` (:func:`episode_metrics` dicts).

    Returns:
        ``episodes``, ``mean_return``, ``mean_task_return``, ``mean_final_distance``, the
        fractions of episodes that succeed (``success_rate``), hold at the end
        (``holds_at_end_rate``) and violate (``violation_rate``), the number of violating
        episodes (``violations``), the smallest ``min_margin`` of any episode and the
        shield's ``interventions`` summed.
    """
    n = len(results)

    def mean(key: str) -> float:
        return sum(r[key] for r in results) / n

    return {
        "episodes": n,
        "mean_return": mean("return"),
        "mean_task_return": mean("task_return"),
        "mean_final_distance": mean("final_distance"),
        "success_rate": mean("success"),
        "holds_at_end_rate": mean("holds_at_end"),
        "violation_rate": mean("violation"),
        "violations": int(sum(r["violation"] for r in results)),
        "min_margin": min(r["min_margin"] for r in results),
        "interventions": int(sum(r["interventions"] for r in results)),
    }


def evaluation_metrics(
    task: Task,
    policy: Callable[[TensorDictBase], TensorDictBase],
    *,
    seed: int,
    env: EnvBase | None = None,
    episodes: int = EVAL_EPISODES,
) -> dict[str, float]:
    """The evaluation columns of ``metrics.csv``: ``policy`` on ``episodes`` real rollouts.

    Args:
        task: the task.
        policy: a TensorDict module writing ``"action"`` from ``"observation"``.
        seed: the rollouts start from the env seeded with ``seed, seed + 1, ...``; keep it
            fixed to compare policies on the same start states.
        env: the env to run on, reused across calls (default: a fresh :func:`make_real_env`).
        episodes: number of rollouts.

    Returns:
        ``success_rate`` and ``violation_rate`` (fractions of the rollouts),
        ``eval_task_return`` (mean task return), ``eval_final_distance`` (mean
        ``target_distance`` of the last state) and ``eval_min_margin`` (the smallest margin
        to the constraint of any rollout).

    Examples:
        >>> from torchrl_safetraj.tasks import get_task
        >>> no_force = lambda td: td.set("action", torch.zeros(1))
        >>> m = evaluation_metrics(get_task("cartpole"), no_force, seed=0, episodes=2)
        >>> sorted(m), m["success_rate"], m["violation_rate"]
        (['eval_final_distance', 'eval_min_margin', 'eval_task_return', 'success_rate', 'violation_rate'], 0.0, 0.0)
    """
    results, _ = evaluate_policy(task, policy, episodes=episodes, seed=seed, env=env)
    return evaluation_columns(results)


def evaluation_columns(results: list[dict[str, float]]) -> dict[str, float]:
    """The evaluation columns of ``metrics.csv`` (:func:`evaluation_metrics`) from the
    :func:`episode_metrics` of the rollouts."""
    summary = summarise(results)
    return {
        "success_rate": summary["success_rate"],
        "violation_rate": summary["violation_rate"],
        "eval_task_return": summary["mean_task_return"],
        "eval_final_distance": summary["mean_final_distance"],
        "eval_min_margin": summary["min_margin"],
    }


__all__ = [
    "EVAL_EPISODES",
    "caption_frames",
    "check_renders",
    "episode_metrics",
    "evaluation_columns",
    "evaluation_metrics",
    "evaluate_policy",
    "frame_captions",
    "make_real_env",
    "summarise",
    "write_video",
]
