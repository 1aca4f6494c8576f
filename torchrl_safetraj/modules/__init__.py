"""Policies: the RBF network of the paper (Eq. 9) with PILCO's smooth saturation."""

from torchrl_safetraj.modules.rbf import RBFPolicy, saturate

__all__ = ["RBFPolicy", "saturate"]
