"""The safety layers of a run's real episodes: the deployment gate and the shield.

After each policy update (and its evaluation), :class:`GateHook` asks the run's
:class:`~torchrl_safetraj.safety.DeploymentGate` what the next real episode runs, and records
the certified bound and the choice in that episode's metrics row (``violation_bound``,
``deployed``). The collector runs the gate as its policy, so the episode runs what it chose:
the update's policy, the last certified one, or the task's backup action. With a
:class:`~torchrl_safetraj.safety.SafetyShield` around it, :class:`ShieldRefresh` draws the
shield's paths afresh from the refitted model before each policy episode; the episode's row
counts its ``interventions``.
"""

from __future__ import annotations

from tensordict import TensorDictBase

from torchrl_safetraj.safety import DeploymentGate, SafetyShield
from torchrl_safetraj.trainers.bookkeeping import RunState


class GateHook:
    """At ``post_steps_log``: the gate's decision for the next episode, into its row.

    Args:
        gate: the run's deployment gate (the collector's policy after the warm-up).
        state: the :class:`~.bookkeeping.RunState` (the next row's update columns).
    """

    def __init__(self, gate: DeploymentGate, state: RunState) -> None:
        self.gate = gate
        self.state = state

    def __call__(self, batch: TensorDictBase) -> None:
        if not self.state.update:  # no update ran after this episode: no episode follows
            return
        decision = self.gate.decide()
        self.state.update["violation_bound"] = decision.bound
        self.state.update["deployed"] = decision.deployed


class ShieldRefresh:
    """At ``post_steps_log``: fresh shield paths of the model the update refitted.

    Args:
        shield: the run's shield (the collector's policy after the warm-up).
        state: the :class:`~.bookkeeping.RunState`.
    """

    def __init__(self, shield: SafetyShield, state: RunState) -> None:
        self.shield = shield
        self.state = state

    def __call__(self, batch: TensorDictBase) -> None:
        if self.state.update:  # an episode follows
            self.shield.resample()


__all__ = ["GateHook", "ShieldRefresh"]
