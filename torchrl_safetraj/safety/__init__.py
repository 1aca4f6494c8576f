"""Safety of a learned policy beyond the optimiser: a confidence bound on its violation
probability from imagined rollouts (:class:`SafetyCertificate`)."""

from torchrl_safetraj.safety.certificate import (
    MARGIN_QUANTILES,
    Certificate,
    SafetyCertificate,
    clopper_pearson_upper,
)

__all__ = ["MARGIN_QUANTILES", "Certificate", "SafetyCertificate", "clopper_pearson_upper"]
