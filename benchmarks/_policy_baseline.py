"""The RBF policy as commit 8fe72b8 evaluated it: the baseline of ``benchmarks/policy_step.py``.

:class:`StepwiseRBF` holds an :class:`~torchrl_safetraj.modules.RBFPolicy` and evaluates it
from the same parameters the way the policy did before ``RBFPolicy.bind``: every call forms the
length-scales, the scaled centres, the two kernel GEMMs, the weighted sum and the goal
feedback's gate from scratch, so an imagined rollout repeats the parameter-only work at each of
its ``T`` steps. Its values are the policy's to float32 round-off (checked at set-up).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from torchrl_safetraj.modules import RBFPolicy
from torchrl_safetraj.modules.rbf import _SATURATION_SLOPE, saturate


class StepwiseRBF(nn.Module):
    """``policy(x)`` with no work shared between calls (the 8fe72b8 forward)."""

    def __init__(self, policy: RBFPolicy) -> None:
        super().__init__()
        self.policy = policy

    def _feedback(self, observation: Tensor) -> Tensor:
        fb = self.policy.feedback
        e = fb.error(observation)
        gate = torch.exp(-0.5 * (e * fb.inv_gate_width).pow(2).sum(-1, keepdim=True))
        return -gate * (e[..., None, :] * fb.gain).sum(-1)

    def forward(self, observation: Tensor) -> Tensor:
        p = self.policy
        phi = observation if p.features is None else p.features(observation)
        inv_sq = p.lengthscale.pow(-2)
        scaled = p.centers * inv_sq.unsqueeze(-2)
        cross = phi @ scaled.flatten(0, 1).T
        half_sq = 0.5 * (phi * phi) @ inv_sq.T
        exponent = cross.unflatten(-1, p.centers.shape[:2]) - half_sq.unsqueeze(-1)
        exponent = exponent - 0.5 * (scaled * p.centers).sum(-1)
        z = (torch.exp(exponent.clamp_max(0.0)) * p.weights).sum(-1) * p.fan_in_scale
        if p.feedback is not None:
            z = z + self._feedback(observation) / (_SATURATION_SLOPE * p.action_scale)
        action = p.action_loc + p.action_scale * saturate(z)
        if p.action_limits is None:
            return action
        return torch.clamp(action, *p.action_limits(observation))


__all__ = ["StepwiseRBF"]
