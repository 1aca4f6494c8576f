"""Inducing inputs chosen from the data: greedy selection by pivoted Cholesky.

For :class:`~torchrl_safetraj.models.gp.GPDynamics` with ``inducing="greedy"``: the
hyper-parameters are fitted as for the exact GP, and then each output takes as its ``M``
inducing inputs the training inputs that a pivoted Cholesky factorisation of its correlation
matrix ``R`` picks, one at a time, each where the residual variance ``R_ii - Q_ii`` of the
Nystrom approximation ``Q`` over the points already picked is largest (the incomplete
Cholesky factorisation of Fine and Scheinberg, 2001; the greedy conditional-variance choice that
Burt, Rasmussen and van der Wilk, 2020, recommend for Titsias' bound). Its cost is ``O(N M^2)``
per output, with no gradient.

A point whose residual variance is at most ``tolerance`` adds almost nothing the others do not
explain, and would make ``K_zz`` nearly singular (its inverse multiplies the pathwise update
of Eq. 7). An output whose data are explained before ``M`` picks fills its remaining slots with
padding: points ``FAR`` standardised units from the data and from each other, whose kernel with
every input underflows to zero, so that they change neither the posterior nor a path.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchrl_safetraj.models._kernel import correlation

#: distance of the padding inputs, in standardised units, from the origin and from each other
FAR = 1e8


def greedy_inducing(
    inputs: Tensor, lengthscale: Tensor, num_inducing: int, *, tolerance: Tensor | float
) -> Tensor:
    """``M`` inducing inputs per output, picked from ``inputs`` by pivoted Cholesky.

    Args:
        inputs: standardised training inputs, ``(N, E)``.
        lengthscale: each output's standardised length-scales, ``(D, E)``.
        num_inducing: ``M``.
        tolerance: the smallest residual correlation variance a picked point may have, a
            float or one per output ``(D,)``.

    Returns:
        ``(D, M, E)`` in the units of ``inputs``: each output's picked inputs in the order
        picked, then its padding (module docstring).

    Examples:
        >>> import torch
        >>> x = torch.tensor([[0.0], [0.0], [3.0]], dtype=torch.float64)  # a duplicate
        >>> z = greedy_inducing(x, torch.ones(1, 1, dtype=torch.float64), 3, tolerance=1e-6)
        >>> z[0, :2].flatten().tolist(), bool(z[0, 2, 0] >= 1e8)
        ([0.0, 3.0], True)
    """
    num_outputs, (num_data, num_inputs) = lengthscale.shape[0], inputs.shape
    scaled = inputs.unsqueeze(0) / lengthscale.unsqueeze(1)  # (D, N, E)
    tolerance = torch.as_tensor(tolerance, dtype=inputs.dtype).expand(num_outputs)
    outputs = torch.arange(num_outputs)
    residual = scaled.new_ones(num_outputs, num_data)  # R_ii - Q_ii; R_ii = 1
    factor = scaled.new_zeros(num_outputs, num_inducing, num_data)  # L^T: R ~ L L^T
    padding = FAR * torch.arange(1, num_inducing + 1, dtype=inputs.dtype).unsqueeze(-1)
    chosen = padding.expand(num_inducing, num_inputs).repeat(num_outputs, 1, 1)
    for j in range(min(num_inducing, num_data)):
        variance, pivot = residual.max(-1)
        keep = variance > tolerance  # (D,): stays False once False, as residuals only shrink
        point = scaled[outputs, pivot].unsqueeze(1)  # (D, 1, E)
        cross = correlation(scaled, point).squeeze(-1)  # (D, N)
        picked = factor[:, :j]  # (D, j, N), contiguous
        projected = (picked[outputs, :, pivot].unsqueeze(1) @ picked).squeeze(1)
        column = (cross - projected) * (keep / variance.clamp_min(1e-300).sqrt()).unsqueeze(-1)
        factor[:, j] = column
        residual = (residual - column.pow(2)).index_put_((outputs, pivot), residual.new_zeros(()))
        chosen[:, j] = torch.where(keep.unsqueeze(-1), inputs[pivot], chosen[:, j])
    return chosen
