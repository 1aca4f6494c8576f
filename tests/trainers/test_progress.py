"""The two progress bars (counts and live values), and the plain lines that replace them."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from torchrl_safetraj.trainers.progress import Progress


def loss_out(kept: float, expected: float, rejected: float) -> TensorDict:
    return TensorDict(
        num_kept=torch.tensor(kept),
        expected_return=torch.tensor(expected),
        frac_rejected=torch.tensor(rejected),
    )


def row(*, episode: int, ret: float, success: float, violation: float, rate: float) -> dict:
    """A metrics row with the columns the episode bar and line show."""
    update = math.isnan(rate)  # a random episode: no update before it
    return {
        "episode": episode,
        "phase": "random" if update else "policy",
        "return": ret,
        "success": success,
        "violation": violation,
        "success_rate": rate,
        "frac_rejected": math.nan if update else 0.125,
        "model_fit_s": math.nan if update else 2.04,
        "policy_opt_s": math.nan if update else 31.25,
    }


def test_bars_count_episodes_and_policy_steps():
    progress = Progress(total_episodes=4, policy_steps=2, initial=1, bars=True)
    assert progress.episodes.n == 1
    progress.episode(row(episode=-1, ret=1.5, success=0.0, violation=1.0, rate=math.nan))
    assert progress.episodes.n == 2 and progress.violations == 1
    postfix = str(progress.episodes.postfix)
    assert "ret=1.50" in postfix and "success=0" in postfix and "success_rate=-" in postfix
    progress.episode(row(episode=0, ret=9.0, success=1.0, violation=0.0, rate=0.35))
    postfix = str(progress.episodes.postfix)
    assert "success=1" in postfix and "success_rate=35%" in postfix
    progress.start_update(0.25)
    progress.policy_step(loss_out(3.0, 2.5, 0.25))
    assert progress.steps.n == 1 and "J=2.50" in progress.steps.postfix
    assert "rejected=25%" in progress.steps.postfix
    progress.policy_step(loss_out(0.0, 0.0, 1.0))  # a skipped step: no estimate
    assert "J=nan" in progress.steps.postfix
    progress.start_update(0.25, steps_done=1)  # an update resumed after its first step
    assert progress.steps.n == 1 and progress.steps.total == 2
    progress.close()
    assert progress.episodes is None and progress.steps is None


def test_without_bars_each_episode_is_one_plain_line(capsys):
    progress = Progress(total_episodes=3, policy_steps=2, bars=False)
    progress.episode(row(episode=-1, ret=-0.5, success=0.0, violation=1.0, rate=math.nan))
    progress.start_update(0.1)
    progress.policy_step(loss_out(1.0, 1.0, 0.0))
    progress.episode(row(episode=0, ret=12.3456, success=1.0, violation=0.0, rate=0.5))
    progress.close()
    captured = capsys.readouterr()
    assert captured.err == ""  # no bars
    assert captured.out.splitlines() == [
        "episode -1 (random): return -0.500, success no, violation yes, rejected -, "
        "fit -, update -",
        "episode 0 (policy): return 12.346, success yes, violation no, rejected 12%, "
        "fit 2.0 s, update 31.2 s",
    ]
    assert "\r" not in captured.out and "\x1b" not in captured.out
    assert progress.violations == 1
