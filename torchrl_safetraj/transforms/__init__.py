"""TorchRL transforms: constraint flags and episode termination (:class:`SafetyRejection`)."""

from torchrl_safetraj.transforms.safety import SafetyRejection

__all__ = ["SafetyRejection"]
