"""What a run records: the columns of ``metrics.csv`` and the statistics of one policy update.

One row per real episode (docs/train.md describes each column). Its update columns, from
``expected_return`` on, describe the policy update that produced the policy the episode ran;
:class:`UpdateStats` accumulates them over the update's policy steps. It is the one record
the update's hooks share: :class:`~.stepper.PolicyStepper` writes each step's loss outputs
into it, :class:`~.search_rules.UpdateGuard` reads them to undo or end,
:class:`~.search_rules.ExplosionGuard` counts the steps whose gradient it dropped, and
:class:`~.bookkeeping.PolicyEvaluation` summarises them into the row.
"""

from __future__ import annotations

import math

from tensordict import TensorDictBase

#: columns of metrics.csv, in order (docs/train.md describes each).
METRIC_COLUMNS = (
    "episode",
    "phase",
    "return",
    "task_return",
    "violation",
    "success",
    "holds_at_end",
    "final_distance",
    "min_margin",
    "env_steps",
    "interventions",
    "total_env_steps",
    "wall_time_s",
    "expected_return",
    "success_rate",
    "violation_rate",
    "eval_task_return",
    "eval_final_distance",
    "eval_min_margin",
    "frac_rejected",
    "imagined_margin_q05",
    "resample_attempts",
    "skipped_updates",
    "safe_fallbacks",
    "grad_norm",
    "grad_norm_max",
    "nonfinite_grads",
    "exploded_steps",
    "explosion_fallbacks",
    "model_fit_s",
    "policy_opt_s",
    "num_data",
    "goal_states",
    "selected_step",
    "violation_bound",
    "deployed",
)
#: the columns that describe the policy update before the episode (NaN after none).
UPDATE_COLUMNS = METRIC_COLUMNS[METRIC_COLUMNS.index("expected_return") :]


class UpdateStats:
    """Accumulates the PILCO loss outputs of one policy update (K steps).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> stats = UpdateStats()
        >>> out = TensorDict(num_kept=torch.tensor(0.0), frac_rejected=torch.tensor(1.0),
        ...                  expected_return=torch.tensor(0.0), resample_attempts=torch.tensor(10.0),
        ...                  grad_norm=torch.tensor(0.0))
        >>> stats.add(out)
        >>> stats.last_num_kept, stats.last_kept_fraction, stats.summary()["skipped_updates"]
        (0.0, 0.0, 1)
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.steps = 0
        self.skipped = 0
        self.safe_fallbacks = 0
        self.expected_return = math.nan
        self.frac_rejected = 0.0
        self.resample_attempts = 0.0
        self.grad_norm = 0.0
        self.grad_norm_max = 0.0
        self.nonfinite_grads = 0
        self.exploded_steps = 0  # finite gradients dropped by the ExplosionGuard
        self.explosion_fallbacks = 0
        self.last_num_kept = 0.0  # of the latest step's (last, re-drawn) rollout
        self.last_kept_fraction = 0.0
        self.margin_q05 = math.nan  # of the latest step's rollout

    def add(self, out: TensorDictBase) -> None:
        """Records one step's loss outputs (``num_kept``, ``frac_rejected``,
        ``expected_return``, ``resample_attempts``, ``grad_norm``, and ``margin_q05`` if
        the loss gives one)."""
        self.steps += 1
        kept = float(out["num_kept"])
        self.skipped += kept == 0
        if kept > 0:
            self.expected_return = float(out["expected_return"])
        self.last_num_kept = kept
        if "margin_q05" in out.keys():
            self.margin_q05 = float(out["margin_q05"])
        self.last_kept_fraction = 1.0 - float(out["frac_rejected"])
        self.frac_rejected += float(out["frac_rejected"])
        self.resample_attempts += float(out["resample_attempts"])
        norm = float(out["grad_norm"])
        if math.isfinite(norm):
            self.grad_norm += norm
            self.grad_norm_max = max(self.grad_norm_max, norm)
        else:
            self.nonfinite_grads += 1

    def summary(self) -> dict[str, float]:
        """The update columns this record fills (see :data:`UPDATE_COLUMNS`)."""
        n = max(self.steps, 1)
        return {
            "expected_return": self.expected_return,
            "frac_rejected": self.frac_rejected / n,
            "imagined_margin_q05": self.margin_q05,
            "resample_attempts": self.resample_attempts,
            "skipped_updates": self.skipped,
            "safe_fallbacks": self.safe_fallbacks,
            "grad_norm": self.grad_norm / max(self.steps - self.nonfinite_grads, 1),
            "grad_norm_max": self.grad_norm_max,
            "nonfinite_grads": self.nonfinite_grads,
            "exploded_steps": self.exploded_steps,
            "explosion_fallbacks": self.explosion_fallbacks,
        }


__all__ = ["METRIC_COLUMNS", "UPDATE_COLUMNS", "UpdateStats"]
