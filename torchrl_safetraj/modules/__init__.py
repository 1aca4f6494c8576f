"""Policies: the RBF network of the paper (Eq. 9) with PILCO's smooth saturation, and the
gated linear feedback at a task's goal whose gain an LQR of the model gives."""

from torchrl_safetraj.modules.feedback import GoalFeedback, linearise, lqr_gain
from torchrl_safetraj.modules.rbf import RBFPolicy, saturate

__all__ = ["GoalFeedback", "RBFPolicy", "linearise", "lqr_gain", "saturate"]
