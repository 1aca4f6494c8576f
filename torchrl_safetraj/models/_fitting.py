"""Maximum marginal likelihood for ``D`` independent GPs with ARD RBF kernels (Eq. 4).

The objectives take the ``D`` outputs as one batch (one batched kernel, one batched Cholesky
factorisation per evaluation) and return the sum of their per-datum losses. :class:`GPDynamics`
calls them one output at a time, with its own L-BFGS run for each: the sum is separable, but one
run on it shares a line search and a curvature history between outputs of different scales.

==========================================  ================================================
paper / Titsias [21]                        here
==========================================  ================================================
Eq. 4  ``log p(y | X, theta)``              :func:`exact_objective`, with the analytic gradient
                                            ``1/2 tr((K^{-1} - a a^T) dK / d theta)``
collapsed bound ``log N(y | 0, Q + s^2 I)`` :func:`sparse_objective` (autograd), with ``Q =
``- tr(K - Q) / (2 s^2)``                   K_xz K_zz^{-1} K_zx``
==========================================  ================================================

The hyper-parameters travel as one raw tensor ``(D, E + 2)``: ``E`` raw length-scales, the raw
signal variance and the raw noise variance, mapped to their values by gpytorch's softplus
constraints (so the fitted modules' state dicts are gpytorch's). The kernel is
:func:`._kernel.correlation` times the signal variance, with its exponent clamped at ``-600``
(``exp(-600) ~ 1e-261``): far-apart inputs then never produce subnormal floats, whose
arithmetic slows the fit down on CPUs without flush-to-zero (docs/gp_dynamics.md#numerics).

:func:`minimise` runs L-BFGS on one objective until the loss changes by less than
``tolerance`` per datum and output, or for ``max_iter`` iterations; the staged fit that calls
it (a subset, then all the data; warm starts and restarts) is :mod:`._fit_strategy`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor
from torch.nn.functional import softplus

from torchrl_safetraj.models._kernel import correlation

_MIN_EXPONENT = -600.0


def _values(raw: Tensor, lengthscale_floor: float, noise_floor: float):
    """Length-scales ``(D, E)``, signal and noise variances ``(D,)`` from the raw tensor."""
    return (
        softplus(raw[:, :-2]) + lengthscale_floor,
        softplus(raw[:, -2]),
        softplus(raw[:, -1]) + noise_floor,
    )


def exact_objective(
    x: Tensor, y: Tensor, *, lengthscale_floor: float, noise_floor: float
) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
    """The exact GP's negative log marginal likelihood per datum, summed over outputs.

    Args:
        x: standardised inputs, ``(N, E)``.
        y: standardised targets, ``(D, N)``.
        lengthscale_floor: lower bound of the length-scales.
        noise_floor: lower bound of the noise variances.

    Returns:
        ``raw (D, E + 2) -> (loss, d loss / d raw)``, ``+inf`` (and a zero gradient) where a
        kernel matrix is not positive definite. The constant ``log 2 pi / 2`` is left out.
    """
    num_data = x.shape[0]
    y_col = y.unsqueeze(-1)

    def objective(raw: Tensor) -> tuple[Tensor, Tensor]:
        lengthscale, outputscale, _ = values = _values(raw, lengthscale_floor, noise_floor)
        a, corr, chol, info = _factor(x, *values)
        if bool(info.any()):
            return torch.tensor(float("inf"), dtype=x.dtype), torch.zeros_like(raw)
        alpha = torch.cholesky_solve(y_col, chol)  # (D, N, 1)
        log_det = chol.diagonal(dim1=-2, dim2=-1).log().sum()
        loss = (0.5 * (y_col * alpha).sum() + log_det) / num_data
        # d loss / d theta = tr(W dK / d theta) / (2 N), W = K^{-1} - alpha alpha^T
        weights = torch.cholesky_inverse(chol).sub_(alpha * alpha.transpose(-1, -2))
        grad_noise = weights.diagonal(dim1=-2, dim2=-1).sum(-1)
        m = weights.mul_(corr)  # W * R
        grad_scale = m.sum((-1, -2))
        row_sums = m.sum(-1, keepdim=True)  # (D, N, 1)
        # sum_ij M_ij (a_ie - a_je)^2 = 2 sum_i a_ie^2 (M 1)_i - 2 a_e^T M a_e; dK / dl = s R d^2 / l
        spread = 2.0 * (a.pow(2) * row_sums).sum(-2) - 2.0 * (a * (m @ a)).sum(-2)  # (D, E)
        grad_lengthscale = outputscale.unsqueeze(-1) * spread / lengthscale
        grad = torch.cat(
            [grad_lengthscale, grad_scale.unsqueeze(-1), grad_noise.unsqueeze(-1)], dim=-1
        )
        return loss, grad.mul_(torch.sigmoid(raw)).div_(2.0 * num_data)

    return objective


def exact_losses(
    x: Tensor, y: Tensor, raw: Tensor, *, lengthscale_floor: float, noise_floor: float
) -> Tensor:
    """Each output's term of :func:`exact_objective` at ``raw``, without its gradient.

    Args:
        x: standardised inputs, ``(N, E)``.
        y: standardised targets, ``(D, N)``.
        raw: raw hyper-parameters, ``(D, E + 2)``.
        lengthscale_floor: lower bound of the length-scales.
        noise_floor: lower bound of the noise variances.

    Returns:
        ``(D,)``, ``+inf`` for an output whose kernel matrix is not positive definite.
    """
    _, _, chol, info = _factor(x, *_values(raw, lengthscale_floor, noise_floor))
    half_quad = 0.5 * torch.linalg.solve_triangular(chol, y.unsqueeze(-1), upper=False).pow(2)
    log_det = chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    losses = (half_quad.sum((-1, -2)) + log_det) / x.shape[0]
    return losses.masked_fill(info != 0, float("inf"))


def _factor(x: Tensor, lengthscale: Tensor, outputscale: Tensor, noise: Tensor):
    """``(a, R, chol, info)`` of the exact GP at these values: the scaled inputs ``(D, N, E)``,
    the correlations ``R``, the Cholesky factor of ``s R + noise I`` and its error codes."""
    a = x / lengthscale.unsqueeze(1)
    corr = correlation(a, a, min_exponent=_MIN_EXPONENT)
    gram = corr * outputscale[:, None, None]
    gram.diagonal(dim1=-2, dim2=-1).add_(noise.unsqueeze(-1))
    chol, info = torch.linalg.cholesky_ex(gram)
    return a, corr, chol, info


def sparse_objective(
    x: Tensor, y: Tensor, *, lengthscale_floor: float, noise_floor: float, jitter: float
) -> Callable[[Tensor, Tensor], tuple[Tensor, Tensor, Tensor]]:
    """Minus Titsias' collapsed evidence lower bound per datum, summed over outputs.

    Args:
        x: standardised inputs, ``(N, E)``.
        y: standardised targets, ``(D, N)``.
        lengthscale_floor: lower bound of the length-scales.
        noise_floor: lower bound of the noise variances.
        jitter: diagonal added to ``K_zz``.

    Returns:
        ``(raw (D, E + 2), inducing (D, M, E)) -> (loss, d loss / d raw, d loss / d inducing)``
        (``+inf`` and zero gradients where a factorisation fails). The constant is left out.
    """
    num_data = x.shape[0]

    def objective(raw: Tensor, inducing: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        raw, inducing = raw.detach().requires_grad_(), inducing.detach().requires_grad_()
        with torch.enable_grad():
            lengthscale, outputscale, noise = _values(raw, lengthscale_floor, noise_floor)
            scale = lengthscale.unsqueeze(1)
            a, z = x / scale, inducing / scale
            eye = torch.eye(z.shape[-2], dtype=x.dtype, device=x.device)
            k_zz = correlation(z, z, min_exponent=_MIN_EXPONENT) * outputscale[:, None, None]
            k_zz = k_zz + jitter * eye
            chol_zz, info_zz = torch.linalg.cholesky_ex(k_zz)
            noise_std = noise.sqrt()[:, None, None]
            k_zx = correlation(z, a, min_exponent=_MIN_EXPONENT) * outputscale[:, None, None]
            proj = torch.linalg.solve_triangular(chol_zz, k_zx, upper=False) / noise_std
            chol_b, info_b = torch.linalg.cholesky_ex(eye + proj @ proj.transpose(-1, -2))
            if bool(info_zz.any() or info_b.any()):
                return torch.tensor(float("inf"), dtype=x.dtype), *map(
                    torch.zeros_like, (raw, inducing)
                )
            c = torch.linalg.solve_triangular(chol_b, proj @ y.unsqueeze(-1), upper=False)
            quad = (y.pow(2).sum(-1) / noise - c.pow(2).sum((-1, -2)) / noise).sum()
            log_det = (
                chol_b.diagonal(dim1=-2, dim2=-1).log().sum() + 0.5 * num_data * noise.log().sum()
            )
            trace = (num_data * outputscale / noise).sum() - proj.pow(2).sum()
            loss = (0.5 * quad + log_det + 0.5 * trace) / num_data
            grad_raw, grad_inducing = torch.autograd.grad(loss, (raw, inducing))
        return loss.detach(), grad_raw, grad_inducing

    return objective


def minimise(
    objective: Callable[..., tuple[Tensor, ...]],
    params: list[Tensor],
    *,
    max_iter: int,
    tolerance: float,
) -> tuple[list[Tensor], Tensor, int]:
    """L-BFGS with a strong-Wolfe line search on ``objective(*params) -> (loss, *grads)``.

    Returns:
        The optimised parameters (new tensors), the final loss (``+inf`` or NaN if the run ended
        at an invalid point) and the number of objective evaluations.
    """
    leaves = [p.detach().clone().requires_grad_() for p in params]
    optimiser = torch.optim.LBFGS(
        leaves,
        lr=1.0,
        max_iter=max_iter,
        history_size=20,
        line_search_fn="strong_wolfe",
        tolerance_change=tolerance,
        tolerance_grad=1e-7,
    )
    count = [0]

    def closure():
        count[0] += 1
        loss, *grads = objective(*(leaf.detach() for leaf in leaves))
        for leaf, grad in zip(leaves, grads, strict=True):
            leaf.grad = grad
        return loss

    optimiser.step(closure)
    final, *_ = objective(*(leaf.detach() for leaf in leaves))
    return [leaf.detach() for leaf in leaves], final, count[0] + 1
