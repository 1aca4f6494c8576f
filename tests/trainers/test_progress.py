"""The two progress bars: counts and live values."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from torchrl_safetraj.trainers.progress import Progress


def loss_out(kept: float, expected: float, rejected: float) -> TensorDict:
    return TensorDict(
        num_kept=torch.tensor(kept),
        expected_return=torch.tensor(expected),
        frac_rejected=torch.tensor(rejected),
    )


def test_bars_count_episodes_and_policy_steps():
    progress = Progress(total_episodes=3, policy_steps=2, initial=1)
    assert progress.episodes.n == 1
    progress.episode({"episode": 0, "return": 1.5, "success": 0.0, "violation": 1.0})
    assert progress.episodes.n == 2 and progress.violations == 1
    assert "ret=1.50" in str(progress.episodes.postfix)
    progress.start_update(0.25)
    progress.policy_step(loss_out(3.0, 2.5, 0.25))
    assert progress.steps.n == 1 and "J=2.50" in progress.steps.postfix
    assert "rejected=25%" in progress.steps.postfix
    progress.policy_step(loss_out(0.0, 0.0, 1.0))  # a skipped step: no estimate
    assert "J=nan" in progress.steps.postfix
    progress.close()
    assert progress.episodes is None and progress.steps is None


def test_disabled_progress_is_silent(capsys):
    progress = Progress(total_episodes=3, policy_steps=2, enabled=False)
    progress.episode({"episode": 0, "return": 1.0, "success": 1.0, "violation": 0.0})
    progress.start_update(0.1)
    progress.policy_step(loss_out(1.0, 1.0, 0.0))
    progress.close()
    assert capsys.readouterr().err == ""
