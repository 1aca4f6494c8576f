"""TorchRL transforms: constraint flags and episode termination (:class:`SafetyRejection`),
a soft horizon for gradients through imagined rollouts (:class:`GradientDecay`)."""

from torchrl_safetraj.transforms.gradient import GradientDecay
from torchrl_safetraj.transforms.safety import SafetyRejection

__all__ = ["GradientDecay", "SafetyRejection"]
