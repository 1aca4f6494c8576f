"""Progress bars of a run: one over real episodes, one over each update's policy steps."""

from __future__ import annotations

import math

from tensordict import TensorDictBase
from tqdm.auto import tqdm


class Progress:
    """Two ``tqdm`` bars: episodes (live return, success, the success rate of the policy's
    evaluation rollouts, violations) and policy steps (live imagined return ``J`` and
    rejection rate).

    Args:
        total_episodes: ``J + E``.
        policy_steps: ``K``.
        initial: episodes already done (on resume).
        enabled: ``False`` makes every method a no-op.
    """

    def __init__(
        self, *, total_episodes: int, policy_steps: int, initial: int = 0, enabled: bool = True
    ) -> None:
        self.enabled = enabled
        self.policy_steps = policy_steps
        self.violations = 0
        self.steps = None
        self.episodes = (
            tqdm(total=total_episodes, initial=initial, desc="episodes", unit="ep", position=0)
            if enabled
            else None
        )

    def episode(self, row: dict) -> None:
        """Advances the episode bar by one episode's metrics row."""
        self.violations += int(row["violation"])
        if self.episodes is None:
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

    def start_update(self, gp_fit_s: float) -> None:
        """Opens the policy-step bar of one update."""
        if not self.enabled:
            return
        self.close_update()
        self.steps = tqdm(
            total=self.policy_steps,
            desc=f"policy (GP fit {gp_fit_s:.1f}s)",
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


__all__ = ["Progress"]
