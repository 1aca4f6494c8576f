"""What a run shows while it trains: progress bars on a terminal, else one line per episode."""

from __future__ import annotations

import math
import sys
from typing import TextIO

from tensordict import TensorDictBase
from tqdm.auto import tqdm


def episode_line(row: dict) -> str:
    """One plain line for a metrics row: episode, return, success, violation, rejected
    fraction, model fit and update time (``-`` where no update preceded the episode).

    Examples:
        >>> row = {"episode": 2, "phase": "policy", "return": 12.3456, "success": 1.0,
        ...        "violation": 0.0, "frac_rejected": 0.25, "model_fit_s": 3.21,
        ...        "policy_opt_s": 40.08}
        >>> episode_line(row)
        'episode 2 (policy): return 12.346, success yes, violation no, rejected 25%, fit 3.2 s, update 40.1 s'
    """

    def number(key: str, text: str) -> str:
        return "-" if math.isnan(row[key]) else text.format(row[key])

    return (
        f"episode {row['episode']} ({row['phase']}): return {row['return']:.3f}, "
        f"success {'yes' if row['success'] else 'no'}, "
        f"violation {'yes' if row['violation'] else 'no'}, "
        f"rejected {number('frac_rejected', '{:.0%}')}, "
        f"fit {number('model_fit_s', '{:.1f} s')}, update {number('policy_opt_s', '{:.1f} s')}"
    )


class Progress:
    """Two ``tqdm`` bars, or one plain line per real episode (:func:`episode_line`).

    The bars: episodes (live return, success, the success rate of the policy's evaluation
    rollouts, violations) and policy steps (live imagined return ``J`` and rejection rate).
    Without bars (``--no-progress``, or stdout not a terminal: a log file) each finished
    episode prints one line to ``stream`` instead, with no carriage returns or cursor codes.

    Args:
        total_episodes: ``J + E``.
        policy_steps: ``K``.
        initial: episodes already done (on resume).
        bars: show the bars; ``False`` prints lines.
        stream: where the lines go (default: ``sys.stdout``).
    """

    def __init__(
        self,
        *,
        total_episodes: int,
        policy_steps: int,
        initial: int = 0,
        bars: bool = True,
        stream: TextIO | None = None,
    ) -> None:
        self.bars = bars
        self.stream = stream
        self.policy_steps = policy_steps
        self.violations = 0
        self.steps = None
        self.episodes = (
            tqdm(total=total_episodes, initial=initial, desc="episodes", unit="ep", position=0)
            if bars
            else None
        )

    def episode(self, row: dict) -> None:
        """Advances the episode bar by one episode's metrics row (or prints its line)."""
        self.violations += int(row["violation"])
        if not self.bars:
            print(episode_line(row), file=self.stream or sys.stdout, flush=True)
            return
        self.episodes.update(1)
        rate = row["success_rate"]  # NaN for a random episode: no policy was evaluated
        self.episodes.set_postfix(
            ep=row["episode"],
            ret=f"{row['return']:.2f}",
            success=bool(row["success"]),
            success_rate="-" if math.isnan(rate) else f"{rate:.0%}",
            violations=self.violations,
        )

    def note(self, message: str) -> None:
        """Prints one line (above the bars, if any): an event the user should see."""
        if self.bars:
            tqdm.write(message)
        else:
            print(message, file=self.stream or sys.stdout, flush=True)

    def start_update(self, fit_s: float, *, steps_done: int = 0) -> None:
        """Opens the policy-step bar of one update (``steps_done`` of them already run: an
        update resumed from a checkpoint)."""
        if not self.bars:
            return
        self.close_update()
        self.steps = tqdm(
            total=self.policy_steps,
            initial=steps_done,
            desc=f"policy (fit {fit_s:.1f}s)",
            unit="step",
            position=1,
            leave=False,
        )

    def policy_step(self, out: TensorDictBase) -> None:
        """Advances the policy-step bar by one PILCO loss output."""
        if self.steps is None:
            return
        kept = float(out["num_kept"])
        value = float(out["expected_return"]) if kept > 0 else math.nan
        self.steps.update(1)
        self.steps.set_postfix(J=f"{value:.2f}", rejected=f"{float(out['frac_rejected']):.0%}")

    def close_update(self) -> None:
        if self.steps is not None:
            self.steps.close()
            self.steps = None

    def close(self) -> None:
        self.close_update()
        if self.episodes is not None:
            self.episodes.close()
            self.episodes = None


__all__ = ["Progress", "episode_line"]
