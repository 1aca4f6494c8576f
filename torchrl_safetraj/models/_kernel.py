"""The squared-exponential (ARD RBF) kernel of Eq. 3: the one reference implementation.

Inputs are divided by their length-scales beforehand (``a = x / lambda``), so
``k(a, b) = sigma_f^2 exp(-||a - b||^2 / 2)``. The squared distance takes the batched GEMM form
``|a|^2 + |b|^2 - 2 a b^T``, the fast one on CPU, clamped at zero to absorb its rounding error.

The GP's fitting objectives, posteriors and reference samplers call these functions. Two hot
paths keep a fused form of the same kernel, each tested against :func:`rbf`
(tests/models/test_kernel.py): the evaluation of pathwise samples
(:class:`~torchrl_safetraj.models.pathwise.BoundPaths`: the exponent as one GEMM with the
squared norms folded in, in base 2 for ``exp2``) and the RBF policy's
(:meth:`~torchrl_safetraj.modules.rbf.RBFPolicy.kernels`: two GEMMs over all action networks).

``min_exponent`` clamps the exponent from below (the fit uses ``-600``, ``exp(-600) ~ 1e-261``):
far-apart inputs then never produce subnormal floats, whose arithmetic is slow on x86 CPUs
without flush-to-zero (docs/gp_dynamics.md#numerics).
"""

from __future__ import annotations

from torch import Tensor


def squared_distance(a: Tensor, b: Tensor) -> Tensor:
    """Pairwise squared distances (differentiable).

    Args:
        a: ``(*batch, n, E)``.
        b: ``(*batch, m, E)``.

    Returns:
        ``(*batch, n, m)``, non-negative.
    """
    a2 = a.pow(2).sum(-1, keepdim=True)
    b2 = b.pow(2).sum(-1).unsqueeze(-2)
    return (a2 + b2 - 2.0 * a @ b.transpose(-1, -2)).clamp_min_(0.0)


def correlation(a: Tensor, b: Tensor, *, min_exponent: float | None = None) -> Tensor:
    """``exp(-||a - b||^2 / 2)`` on length-scale-normalised inputs, ``(*batch, n, m)``.

    Args:
        a: ``(*batch, n, E)``.
        b: ``(*batch, m, E)``.
        min_exponent: if given, the exponent is clamped from below at this value.

    Examples:
        >>> import torch
        >>> a = torch.tensor([[0.0, 0.0], [3.0, 4.0]], dtype=torch.float64)
        >>> correlation(a, a)
        tensor([[1.0000e+00, 3.7267e-06],
                [3.7267e-06, 1.0000e+00]], dtype=torch.float64)
        >>> far = correlation(a, 20 * a, min_exponent=-600.0)[1, 1]  # exponent -4512.5
        >>> bool(far == torch.tensor(-600.0, dtype=torch.float64).exp())
        True
    """
    exponent = squared_distance(a, b).mul_(-0.5)
    if min_exponent is not None:
        exponent = exponent.clamp_min_(min_exponent)
    return exponent.exp_()


def rbf(a: Tensor, b: Tensor, outputscale: Tensor, *, min_exponent: float | None = None) -> Tensor:
    """ARD RBF kernel matrix ``sigma_f^2 exp(-||a - b||^2 / 2)`` on normalised inputs.

    Args:
        a: ``(*batch, n, E)``.
        b: ``(*batch, m, E)``.
        outputscale: ``sigma_f^2`` broadcastable to ``(*batch, 1, 1)``.
        min_exponent: see :func:`correlation`.

    Returns:
        ``(*batch, n, m)``.
    """
    return outputscale * correlation(a, b, min_exponent=min_exponent)
