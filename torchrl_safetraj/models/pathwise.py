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
``d``; normalisation, amplitudes and output scaling are folded into the stored tensors when the
paths are drawn, so evaluating a path is two small GEMMs, a ``cos``, an ``exp`` and two sums.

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

_CHUNK_ELEMENTS = 1 << 22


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
    """``delta = target_mean + prior(z) + update(z)`` with a hand-written backward.

    Only ``z`` receives a gradient. When it needs one, the forward keeps the two products the
    backward needs: ``w * sin(phase)`` ``(B, D F)`` and ``k(a, X) * v`` ``(D, B, S)``, one tensor
    each per step (autograd would keep the distances, the exponentials and the products).
    """

    @staticmethod
    def forward(ctx, z, path_id, paths):
        prior_w = paths.prior_weights.index_select(0, path_id)  # (B, D*F)
        update_w = paths.update_weights.index_select(1, path_id)  # (D, B, S)
        arg = paths._phase(z, path_id)
        prior = torch.cos(arg).mul_(prior_w)
        kernel = paths._kernel_row(z)
        update = kernel.mul_(update_w)
        ctx.paths = paths
        if ctx.needs_input_grad[0]:
            ctx.save_for_backward(z, path_id, arg.sin_().mul_(prior_w), update)
        out = prior.view(z.shape[0], paths.obs_dim, -1).sum(-1)
        return out.add_(update.sum(-1).T).add_(paths.target_mean)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        z, path_id, sin_w, update = ctx.saved_tensors
        paths = ctx.paths
        grad_arg = (sin_w.view(*grad_out.shape, -1) * grad_out.unsqueeze(-1)).flatten(1)
        grad_z = paths._phase_backward(grad_arg.neg_(), path_id)
        a = paths._normalised(z)
        weighted = update * grad_out.T.unsqueeze(-1)  # (D, B, S)
        grad_a = (paths.support_t @ weighted.transpose(1, 2)).transpose(1, 2)  # fast GEMM shape
        grad_a = grad_a - a * weighted.sum(-1, keepdim=True)
        return grad_z + torch.einsum("dbe,de->be", grad_a, paths.input_scale), None, None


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
        frequencies: raw-input frequencies, ``(E, P, D * F)``, or ``(E, 1, D * F)`` if shared.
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
        self.shared_basis = frequencies.shape[1] == 1 and self.num_paths > 1
        for name, value in (
            ("input_scale", input_scale),
            ("input_shift", input_shift),
            ("support_t", support.transpose(-1, -2).contiguous()),
            ("support_half_sq", -0.5 * support.pow(2).sum(-1).unsqueeze(-2)),
            ("update_weights", update_weights),
            ("frequencies", frequencies),
            ("phases", phases),
            ("prior_weights", prior_weights),
            ("target_mean", target_mean),
        ):
            self.register_buffer(name, value.contiguous())

    @property
    def dtype(self) -> torch.dtype:
        return self.support_t.dtype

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

    # -- pieces shared by the forward and the recomputing backward ------------------
    def _phase(self, z: Tensor, path_id: Tensor) -> Tensor:
        """``omega . z + b`` for each row's path, ``(B, D * F)``."""
        if self.shared_basis:
            return torch.addmm(self.phases, z, self.frequencies[:, 0])
        freq = self.frequencies.index_select(1, path_id)  # (E, B, D*F)
        arg = self.phases.index_select(0, path_id)
        for e in range(freq.shape[0]):
            arg.addcmul_(freq[e], z[:, e : e + 1])
        return arg

    def _phase_backward(self, grad_arg: Tensor, path_id: Tensor) -> Tensor:
        """Vector-Jacobian product of :meth:`_phase` with respect to ``z``, ``(B, E)``."""
        if self.shared_basis:
            return grad_arg @ self.frequencies[:, 0].T
        freq = self.frequencies.index_select(1, path_id)
        return (freq * grad_arg).sum(-1).T

    def _normalised(self, z: Tensor) -> Tensor:
        """Each output's normalised inputs ``a_d(z)``, ``(D, B, E)``."""
        return z.unsqueeze(0) * self.input_scale.unsqueeze(1) - self.input_shift.unsqueeze(1)

    def _kernel_row(self, z: Tensor) -> Tensor:
        """``exp(-||a_d(z) - X_d||^2 / 2)``, ``(D, B, S)``."""
        a = self._normalised(z)
        log_k = torch.baddbmm(self.support_half_sq, a, self.support_t)  # a.X - |X|^2 / 2
        log_k.sub_(0.5 * a.pow(2).sum(-1, keepdim=True)).clamp_max_(0.0)
        return log_k.exp_()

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
    generator: torch.Generator | None = None,
) -> GPSamplePaths:
    """Draws ``num_paths`` posterior function samples (Eq. 7) in the posterior's dtype.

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

    prior_at_support = _prior_at(support, omega, phase, weights, amplitude)  # (D, S, P)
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
        frequencies=frequencies.permute(3, 0, 1, 2).flatten(2),
        phases=phase.flatten(1),
        prior_weights=(weights * (target_std * amplitude)[:, None]).flatten(1),
        target_mean=target_mean,
        action_dim=action_dim,
    )


def _prior_at(support: Tensor, omega: Tensor, phase: Tensor, weights: Tensor, amplitude: Tensor):
    """Prior paths at the support points, ``(D, S, P)``, without ``P x S x F`` in memory."""
    if omega.shape[0] == 1:  # one basis: a single GEMM per output
        features = torch.cos(support @ omega[0].transpose(-1, -2) + phase[0].unsqueeze(-2))
        return amplitude[:, None, None] * (features @ weights.permute(1, 2, 0))
    num_paths, num_out, num_features, _ = omega.shape
    chunk = max(1, _CHUNK_ELEMENTS // (num_out * support.shape[1] * num_features))
    parts = []
    for start in range(0, num_paths, chunk):
        sl = slice(start, start + chunk)
        arg = torch.einsum("dse,pdfe->pdsf", support, omega[sl]) + phase[sl].unsqueeze(-2)
        parts.append(torch.einsum("pdsf,pdf->dsp", torch.cos(arg), weights[sl]))
    return amplitude[:, None, None] * torch.cat(parts, dim=-1)
