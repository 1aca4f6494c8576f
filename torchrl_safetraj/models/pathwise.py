"""Function samples from the GP posterior by pathwise conditioning (Matheron's rule, Eq. 7).

============================================  ====================================================
paper (Eq. 7)                                 here, per output ``d`` and path ``p``
============================================  ====================================================
prior ``f(.)`` (random Fourier features)      ``sum_f w_pdf cos(omega_pdf . a_d(z) + b_pdf)``
update ``k(., X)(K + s^2 I)^{-1}(y-f(X)-e)``  ``sum_s k(a_d(z), X_ds) v_pds`` (``X``: data or
                                              inducing points, see :mod:`.posterior`)
``Delta_t = x_t - x_{t-1}``                   ``target_mean + target_std * (prior + update)``
============================================  ====================================================

``a_d(z) = (z - input_mean) / (input_std * lengthscale_d)`` is the normalised input of output
``d``. Normalisation, amplitudes and output scaling are folded into the stored tensors when the
paths are drawn:

* ``basis`` ``(P, E + 1, D F)`` (``P = 1`` if shared): each path's frequencies on the raw input
  ``z``, with the phases as the last row, so the prior's phases are ``[z, 1] @ basis``;
* ``input_scale`` and ``input_offset`` ``(D, 1, E + 1)``: ``[z, 1] * input_scale + input_offset``
  is ``[a_d(z), 1]``;
* ``support_aug`` ``(D, E + 2, S)``: ``log2(e)`` times ``X_d^T`` over a row of
  ``(1 - |X_ds|^2) / 2`` and a row of ``-1/2``, so ``[a, 1, |a|^2 + 1] @ support_aug`` is the
  kernel's exponent ``-|a - X_ds|^2 / 2`` in base 2, for ``exp2``; ``support_t`` is ``X_d^T``;
* ``update_weights`` ``(D, P, S)`` and ``prior_weights`` ``(P, D, F)``: ``v`` and ``w``.

A step is a gather of each path-indexed tensor, two small GEMMs, a ``cos``, an ``exp2`` and two
sums. With gradients, a ``sin`` and two contractions more give the Jacobian in ``z``.

Frequencies are orthogonal random features (each row marginally standard normal, rows of a
block orthogonal), which keeps the kernel estimate unbiased at lower variance. With
``shared_basis=False`` (default) every path has its own frequencies, so the first two moments of
the samples are exact in expectation; with ``shared_basis=True`` one basis serves all paths (a
single GEMM per step, but the random-feature error becomes a bias shared by all paths).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

_CHUNK_ELEMENTS = 1 << 18  # 1 MiB of float32 features per chunk: cache-sized
_LOG2E = math.log2(math.e)  # exp(x) = exp2(x log2 e); torch's exp2 is the faster kernel


def orthogonal_gaussian(
    shape: tuple[int, ...], dim: int, *, generator: torch.Generator | None = None, **factory
) -> Tensor:
    """Orthogonal random features: rows marginally ``N(0, I)``, orthogonal within blocks.

    Args:
        shape: leading shape, the last entry being the number of rows ``F``.
        dim: row dimension ``E``.
        generator: optional random generator.
        **factory: ``dtype`` / ``device``.

    Returns:
        ``(*shape, E)``.
    """
    *lead, rows = shape
    blocks = -(-rows // dim)
    gaussian = torch.randn(*lead, blocks, dim, dim, generator=generator, **factory)
    q, r = torch.linalg.qr(gaussian)
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)  # Haar-distributed
    norms = torch.randn(*lead, blocks, dim, dim, generator=generator, **factory).norm(dim=-1)
    rows_ = (q.transpose(-1, -2) * norms.unsqueeze(-1)).reshape(*lead, blocks * dim, dim)
    return rows_[..., :rows, :]


class _PathEvaluation(torch.autograd.Function):
    """``delta = target_mean + prior(z) + update(z)``, with its Jacobian formed in the forward.

    Only ``z`` receives a gradient. When it needs one, the forward also forms the transposed
    Jacobian ``(d delta / d z)^T`` ``(B, E, D)`` from the tensors it already holds and keeps
    only that, so the backward is one small batched product and a step saves ``B E D`` numbers
    (autograd would keep the distances, the exponentials and the products).
    """

    @staticmethod
    def forward(ctx, z, path_id, paths):
        with_jacobian = ctx.needs_input_grad[0]
        z_aug = nn.functional.pad(z, (0, 1), value=1.0)  # [z, 1]
        prior, minus_prior_jac = paths._prior(z_aug, path_id, with_jacobian)
        update, update_jac = paths._update(z_aug, path_id, with_jacobian)
        if with_jacobian:
            ctx.save_for_backward(update_jac.permute(1, 2, 0).sub_(minus_prior_jac))  # (B, E, D)
        return prior.add_(update.t()).add_(paths.target_mean)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        (jacobian_t,) = ctx.saved_tensors
        return torch.bmm(jacobian_t, grad_out.unsqueeze(-1)).squeeze(-1), None, None


class GPSamplePaths(nn.Module):
    """``P`` function samples of the state delta, evaluated row by row.

    Built by :meth:`GPDynamics.sample_paths`; see the module header for the stored tensors.
    Calling it evaluates row ``b`` on path ``path_id[b]`` only, at a cost linear in the number
    of rows. Paths are fixed functions: the same path at the same input gives the same value.

    Args:
        input_scale: ``1 / (input_std * lengthscale)``, ``(D, E)``.
        input_shift: ``input_mean * input_scale``, ``(D, E)``.
        support: data or inducing inputs in normalised units, ``(D, S, E)``.
        update_weights: ``target_std * sigma_f^2 * v``, ``(D, P, S)``.
        frequencies: raw-input frequencies, ``(P, E, D * F)``, or ``(1, E, D * F)`` if shared.
        phases: ``(P, D * F)`` (or ``(1, D * F)``).
        prior_weights: ``target_std * sqrt(2 sigma_f^2 / F) * w``, ``(P, D * F)``.
        target_mean: ``(D,)``.
        action_dim: ``U``.
    """

    def __init__(
        self,
        *,
        input_scale: Tensor,
        input_shift: Tensor,
        support: Tensor,
        update_weights: Tensor,
        frequencies: Tensor,
        phases: Tensor,
        prior_weights: Tensor,
        target_mean: Tensor,
        action_dim: int,
    ):
        super().__init__()
        self.obs_dim = target_mean.shape[0]
        self.action_dim = action_dim
        self.num_paths = update_weights.shape[1]
        self.num_features = prior_weights.shape[-1] // self.obs_dim
        self.shared_basis = frequencies.shape[0] == 1 and self.num_paths > 1
        support_t = support.transpose(-1, -2)
        half_sq = 0.5 * support.pow(2).sum(-1).unsqueeze(-2)  # (D, 1, S)
        exponent_rows = [support_t, 0.5 - half_sq, torch.full_like(half_sq, -0.5)]
        for name, value in (
            ("input_scale", nn.functional.pad(input_scale, (0, 1)).unsqueeze(1)),
            ("input_offset", nn.functional.pad(-input_shift, (0, 1), value=1.0).unsqueeze(1)),
            ("support_t", support_t),
            ("support_aug", _LOG2E * torch.cat(exponent_rows, dim=-2)),
            ("update_weights", update_weights),
            ("basis", torch.cat([frequencies, phases.unsqueeze(-2)], dim=-2)),
            ("prior_weights", prior_weights.unflatten(-1, (self.obs_dim, -1))),
            ("target_mean", target_mean),
        ):
            self.register_buffer(name, value.contiguous())

    @property
    def dtype(self) -> torch.dtype:
        return self.support_aug.dtype

    def forward(self, observation: Tensor, action: Tensor, path_id: Tensor) -> Tensor:
        """Evaluates the sampled deltas.

        Args:
            observation: ``(B, D)``.
            action: ``(B, U)``.
            path_id: ``(B,)`` int64 in ``[0, P)``.

        Returns:
            ``delta``, ``(B, D)``; differentiable in ``observation`` and ``action``.

        Raises:
            ValueError: on a shape or dtype mismatch.
            IndexError: if a ``path_id`` is outside ``[0, P)``.
        """
        self._check_inputs(observation, action, path_id)
        z = torch.cat([observation, action], dim=-1)
        try:
            return _PathEvaluation.apply(z, path_id, self)
        except IndexError as err:
            raise IndexError(
                f"path_id must lie in [0, {self.num_paths}) for {self.num_paths} sampled paths; "
                "draw more paths with sample_paths(num_paths=...) or fix the ids."
            ) from err

    # -- the two terms of a path at z_aug = [z, 1], each with its Jacobian if asked --
    def _prior(self, z_aug: Tensor, path_id: Tensor, with_jacobian: bool):
        """``sum_f w cos(omega . z + b)``, ``(B, D)``, and minus its Jacobian ``(B, E, D)`` (or None)."""
        weights = self.prior_weights.index_select(0, path_id)  # (B, D, F)
        if self.shared_basis:
            basis = self.basis[0]  # (E + 1, D*F)
            arg = z_aug @ basis
        else:
            basis = self.basis.index_select(0, path_id)  # (B, E + 1, D*F)
            arg = torch.bmm(z_aug.unsqueeze(1), basis)
        prior = torch.cos(arg).view_as(weights).mul_(weights).sum(-1)  # products in place
        if not with_jacobian:
            return prior, None
        sin_w = arg.sin_().view_as(weights).mul_(weights)  # -d prior / d arg, (B, D, F)
        freq = basis[..., :-1, :].unflatten(-1, weights.shape[1:])  # ([B,] E, D, F)
        if self.shared_basis:  # one GEMM per output
            return prior, torch.bmm(sin_w.transpose(0, 1), freq.permute(1, 2, 0)).permute(1, 2, 0)
        return prior, freq.mul_(sin_w.unsqueeze(1)).sum(-1)  # in place on the gathered copy

    def _update(self, z_aug: Tensor, path_id: Tensor, with_jacobian: bool):
        """``sum_s k(a_d(z), X_ds) v_pds``, ``(D, B)``, and its Jacobian ``(D, B, E)`` (or None).

        ``[a, 1, |a|^2 + 1] @ support_aug`` is the kernel's exponent ``-|a - X_ds|^2 / 2`` in
        base 2, one GEMM.
        """
        a_one = torch.addcmul(self.input_offset, z_aug, self.input_scale)  # [a_d(z), 1]
        a_aug = torch.cat([a_one, torch.linalg.vecdot(a_one, a_one).unsqueeze(-1)], dim=-1)
        weighted = torch.bmm(a_aug, self.support_aug).exp2_()  # k(a, X), (D, B, S)
        weighted.mul_(self.update_weights.index_select(1, path_id))  # k(a, X) * v
        update = weighted.sum(-1)
        if not with_jacobian:
            return update, None
        # d update / d a = sum_s k v (X_s - a); (X^T (k v)^T)^T is the fast GEMM shape
        dim = self.support_t.shape[1]
        jac_a = torch.bmm(self.support_t, weighted.transpose(1, 2)).transpose(1, 2)
        jac_a.addcmul_(a_one[..., :dim], update.unsqueeze(-1), value=-1.0)
        return update, jac_a.mul_(self.input_scale[..., :dim])

    def _check_inputs(self, observation: Tensor, action: Tensor, path_id: Tensor) -> None:
        if observation.dim() != 2 or observation.shape[-1] != self.obs_dim:
            raise ValueError(
                f"observation must have shape (B, {self.obs_dim}), got {tuple(observation.shape)}."
            )
        rows = observation.shape[0]
        if action.shape != (rows, self.action_dim):
            raise ValueError(
                f"action must have shape ({rows}, {self.action_dim}) to match observation, "
                f"got {tuple(action.shape)}."
            )
        if path_id.shape != (rows,) or path_id.dtype != torch.int64:
            raise ValueError(
                f"path_id must be an int64 tensor of shape ({rows},), got dtype "
                f"{path_id.dtype} and shape {tuple(path_id.shape)}."
            )
        if observation.dtype != self.dtype or action.dtype != self.dtype:
            raise ValueError(
                f"observation and action must be {self.dtype} like the paths, got "
                f"{observation.dtype} and {action.dtype}; cast them or draw the paths with "
                "sample_paths(..., dtype=...)."
            )


def draw_paths(
    *,
    posterior: nn.Module,
    lengthscale: Tensor,
    input_mean: Tensor,
    input_std: Tensor,
    target_mean: Tensor,
    target_std: Tensor,
    num_paths: int,
    num_features: int,
    shared_basis: bool,
    action_dim: int,
    dtype: torch.dtype | None = None,
    generator: torch.Generator | None = None,
) -> GPSamplePaths:
    """Draws ``num_paths`` posterior function samples (Eq. 7).

    The random numbers are drawn and the update weights solved in the posterior's dtype; the
    prior at the support points (``P S F`` cosines per output, most of a draw's cost) is
    evaluated in the paths' ``dtype``. For the exact GP its rounding error ``delta`` reaches a
    path at the data as ``K (K + s^2 I)^{-1} delta``, a smoother of norm below 1, so float32
    draws stay at float32 accuracy (tested against float64 draws of the same random numbers).

    Args:
        posterior: an :class:`~.posterior.ExactPosterior` or :class:`~.posterior.SparsePosterior`.
        lengthscale: normalised length-scales, ``(D, E)``.
        input_mean: ``(E,)``.
        input_std: ``(E,)``.
        target_mean: ``(D,)``.
        target_std: ``(D,)``.
        num_paths: ``P``.
        num_features: random Fourier features per output and path, ``F``.
        shared_basis: one frequency basis for all paths instead of one per path.
        action_dim: ``U``.
        dtype: dtype of the returned paths (default: the posterior's).
        generator: optional random generator.

    Returns:
        The sampled paths.
    """
    support = posterior.support  # (D, S, E), already divided by the length-scales
    num_out, num_support, dim = support.shape
    factory = {"dtype": support.dtype, "device": support.device}
    num_bases = 1 if shared_basis else num_paths
    omega = orthogonal_gaussian(
        (num_bases, num_out, num_features), dim, generator=generator, **factory
    )
    phase = (
        2 * math.pi * torch.rand(num_bases, num_out, num_features, generator=generator, **factory)
    )
    weights = torch.randn(num_paths, num_out, num_features, generator=generator, **factory)
    amplitude = (2.0 * posterior.outputscale / num_features).sqrt()  # (D,)

    dtype = support.dtype if dtype is None else dtype
    features = (t.to(dtype) for t in (support, omega, phase, weights, amplitude))
    prior_at_support = _prior_at(*features).to(support.dtype)  # (D, S, P)
    noise = torch.randn(num_out, num_support, num_paths, generator=generator, **factory)
    v = posterior.update_weights(prior_at_support, noise)  # (D, S, P)

    input_scale = 1.0 / (input_std * lengthscale)  # (D, E)
    input_shift = input_mean * input_scale
    frequencies = omega * input_scale[None, :, None, :]  # (P, D, F, E) on raw inputs
    phase = phase - (omega * input_shift[None, :, None, :]).sum(-1)
    return GPSamplePaths(
        input_scale=input_scale,
        input_shift=input_shift,
        support=support,
        update_weights=v.permute(0, 2, 1) * (target_std * posterior.outputscale)[:, None, None],
        frequencies=frequencies.permute(0, 3, 1, 2).flatten(2),
        phases=phase.flatten(1),
        prior_weights=(weights * (target_std * amplitude)[:, None]).flatten(1),
        target_mean=target_mean,
        action_dim=action_dim,
    ).to(dtype)


def _prior_at(support: Tensor, omega: Tensor, phase: Tensor, weights: Tensor, amplitude: Tensor):
    """Prior paths at the support points, ``(D, S, P)``, without ``P x S x F`` in memory.

    The phases ride in the GEMM as a last row of ``[omega^T; b]`` against ``[X, 1]``.
    """
    support_one = nn.functional.pad(support, (0, 1), value=1.0)  # (D, S, E + 1)
    basis = torch.cat([omega.transpose(-1, -2), phase.unsqueeze(-2)], dim=-2)  # (., D, E + 1, F)
    if omega.shape[0] == 1:  # one basis: a single GEMM per output
        features = torch.bmm(support_one, basis[0]).cos_()
        return amplitude[:, None, None] * torch.bmm(features, weights.permute(1, 2, 0))
    num_paths, num_out, num_features, _ = omega.shape
    chunk = max(1, _CHUNK_ELEMENTS // (num_out * support.shape[1] * num_features))
    parts = []
    for start in range(0, num_paths, chunk):
        sl = slice(start, start + chunk)
        features = torch.matmul(support_one, basis[sl]).cos_()  # (p, D, S, F)
        parts.append(torch.matmul(features, weights[sl].unsqueeze(-1)).squeeze(-1))  # (p, D, S)
    return amplitude[:, None, None] * torch.cat(parts).permute(1, 2, 0)
