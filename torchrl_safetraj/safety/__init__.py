"""Safety of a learned policy beyond the optimiser: a confidence bound on its violation
probability from imagined rollouts (:class:`SafetyCertificate`), a gate that runs a policy on
the real system only when its bound is low enough (:class:`DeploymentGate`), and a runtime shield that
looks ahead on the model at every real step and falls back to the task's backup action
(:class:`SafetyShield`)."""

from torchrl_safetraj.safety.certificate import (
    MARGIN_QUANTILES,
    Certificate,
    SafetyCertificate,
    clopper_pearson_upper,
    quantile_upper,
)
from torchrl_safetraj.safety.gate import DeploymentGate, GateDecision
from torchrl_safetraj.safety.shield import SafetyShield

__all__ = [
    "MARGIN_QUANTILES",
    "Certificate",
    "DeploymentGate",
    "GateDecision",
    "SafetyCertificate",
    "SafetyShield",
    "clopper_pearson_upper",
    "quantile_upper",
]
