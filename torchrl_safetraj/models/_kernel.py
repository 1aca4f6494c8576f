"""The ARD RBF kernel of Eq. 3 on pre-scaled inputs.

Inputs are divided by their length-scales beforehand (``a = x / lambda``), so
``k(a, b) = sigma_f^2 exp(-||a - b||^2 / 2)``. The batched GEMM form used here is the fast one on
CPU; the squared distance is clamped at zero to absorb its rounding error.
"""

from __future__ import annotations

import torch
from torch import Tensor


def squared_distance(a: Tensor, b: Tensor) -> Tensor:
    """Pairwise squared distances.

    Args:
        a: ``(*batch, n, E)``.
        b: ``(*batch, m, E)``.

    Returns:
        ``(*batch, n, m)``, non-negative.
    """
    a2 = a.pow(2).sum(-1, keepdim=True)
    b2 = b.pow(2).sum(-1).unsqueeze(-2)
    return (a2 + b2 - 2.0 * a @ b.transpose(-1, -2)).clamp_min_(0.0)


def rbf(a: Tensor, b: Tensor, outputscale: Tensor) -> Tensor:
    """ARD RBF kernel matrix on length-scale-normalised inputs.

    Args:
        a: ``(*batch, n, E)``.
        b: ``(*batch, m, E)``.
        outputscale: ``sigma_f^2`` broadcastable to ``(*batch, 1, 1)``.

    Returns:
        ``(*batch, n, m)``.
    """
    return outputscale * torch.exp(-0.5 * squared_distance(a, b))
