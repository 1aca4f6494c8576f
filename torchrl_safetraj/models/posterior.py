"""Posterior caches of the GP dynamics model, one independent GP per output.

Everything lives in the model's normalised units, with inputs already divided by each output's
length-scales, so a batch of ``D`` outputs is one batched linear-algebra call.

==============================================  =================================================
paper                                           here
==============================================  =================================================
Eq. 5  ``mu_* = k_*^T (K + s^2 I)^{-1} y``      ``k(a, support) @ mean_weights``
Eq. 6  ``Sigma_* = k_** - k_*^T (K+s^2I)^{-1}k_*``  :meth:`predict_latent` (exact)
Eq. 7  update ``k(., X)(K + s^2 I)^{-1}(y - f(X) - e)``  ``k(., support) @ update_weights(f(X))``
sparse (Titsias [21])                            ``k(., Z) K_zz^{-1} (u - f(Z))``, ``u ~ q(u)``
==============================================  =================================================

Both classes expose the same three things the pathwise sampler needs: ``support`` (the points
``X`` or ``Z``), ``mean_weights`` and :meth:`update_weights`, so sampling dispatches on the type
of posterior and never on tensor values.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from torchrl_safetraj.models._kernel import rbf


def _solve_lower(chol: Tensor, rhs: Tensor) -> Tensor:
    return torch.linalg.solve_triangular(chol, rhs, upper=False)


def _solve_upper_t(chol: Tensor, rhs: Tensor) -> Tensor:
    """Solves ``chol^T x = rhs`` for lower-triangular ``chol``."""
    return torch.linalg.solve_triangular(chol.transpose(-1, -2), rhs, upper=True)


class _Posterior(nn.Module):
    """What both posteriors share: ``support``, ``mean_weights``, ``outputscale`` buffers."""

    def _register(self, **buffers: Tensor) -> None:
        for name, value in buffers.items():
            self.register_buffer(name, value, persistent=False)

    def predict_latent(self, inputs: Tensor) -> tuple[Tensor, Tensor]:
        """Posterior mean and variance of the latent function.

        Args:
            inputs: ``(D, B, E)``, scaled like ``support``.

        Returns:
            mean and variance, each ``(D, B)``.
        """
        cross = rbf(inputs, self.support, self.outputscale[:, None, None])
        mean = (cross @ self.mean_weights.unsqueeze(-1)).squeeze(-1)
        var = self.outputscale[:, None] - self._explained_variance(cross.transpose(-1, -2))
        return mean, var.clamp_min(0.0)

    def _explained_variance(self, cross_t: Tensor) -> Tensor:
        """The variance the data remove at each input, ``(D, B)``, from ``k(support, x)``."""
        raise NotImplementedError


class ExactPosterior(_Posterior):
    """Exact GP posterior for ``D`` independent outputs.

    Args:
        inputs: training inputs divided by each output's length-scales, ``(D, N, E)``.
        targets: normalised training targets, ``(D, N)``.
        outputscale: signal variances ``sigma_f^2``, ``(D,)``.
        noise: noise variances ``sigma_eps^2``, ``(D,)``.
    """

    def __init__(self, inputs: Tensor, targets: Tensor, outputscale: Tensor, noise: Tensor):
        super().__init__()
        num_data = inputs.shape[-2]
        eye = torch.eye(num_data, dtype=inputs.dtype, device=inputs.device)
        gram = rbf(inputs, inputs, outputscale[:, None, None]) + noise[:, None, None] * eye
        chol = torch.linalg.cholesky(gram)
        mean_weights = torch.cholesky_solve(targets.unsqueeze(-1), chol).squeeze(-1)
        self._register(
            support=inputs,
            outputscale=outputscale,
            noise_std=noise.sqrt(),
            chol=chol,
            mean_weights=mean_weights,
        )

    def _explained_variance(self, cross_t: Tensor) -> Tensor:
        """``k_*^T (K + s^2 I)^{-1} k_*`` of Eq. 6."""
        return _solve_lower(self.chol, cross_t).pow(2).sum(-2)

    def update_weights(self, prior_at_support: Tensor, noise: Tensor) -> Tensor:
        """Weights ``v`` of the Matheron update ``k(., X) v`` (Eq. 7).

        Args:
            prior_at_support: prior sample paths at ``support``, ``(D, N, P)``.
            noise: standard normal draws, ``(D, N, P)``.

        Returns:
            ``(K + s^2 I)^{-1} (y - f(X) - e)``, ``(D, N, P)``.
        """
        residual = prior_at_support + self.noise_std[:, None, None] * noise
        return self.mean_weights.unsqueeze(-1) - torch.cholesky_solve(residual, self.chol)


class SparsePosterior(_Posterior):
    """Titsias' optimal variational posterior ``q(u) = N(m, S)`` at inducing points.

    With ``A = L_zz^{-1} K_zx / s`` and ``B = I + A A^T`` (both per output),
    ``m = L_zz L_B^{-T} c`` and ``S = L_zz B^{-1} L_zz^T`` where ``c = L_B^{-1} A y / s``.

    Args:
        inputs: training inputs divided by each output's length-scales, ``(D, N, E)``.
        targets: normalised training targets, ``(D, N)``.
        inducing: inducing inputs, scaled like ``inputs``, ``(D, M, E)``.
        outputscale: signal variances, ``(D,)``.
        noise: noise variances, ``(D,)``.
        jitter: diagonal added to ``K_zz`` before its Cholesky factorisation.
    """

    def __init__(
        self,
        inputs: Tensor,
        targets: Tensor,
        inducing: Tensor,
        outputscale: Tensor,
        noise: Tensor,
        jitter: float,
    ):
        super().__init__()
        scale = outputscale[:, None, None]
        num_inducing = inducing.shape[-2]
        eye = torch.eye(num_inducing, dtype=inputs.dtype, device=inputs.device)
        chol_zz = torch.linalg.cholesky(rbf(inducing, inducing, scale) + jitter * eye)
        noise_std = noise.sqrt()[:, None, None]
        a = _solve_lower(chol_zz, rbf(inducing, inputs, scale)) / noise_std
        chol_b = torch.linalg.cholesky(eye + a @ a.transpose(-1, -2))
        c = _solve_lower(chol_b, a @ targets.unsqueeze(-1)) / noise_std
        mean_weights = _solve_upper_t(chol_zz, _solve_upper_t(chol_b, c)).squeeze(-1)
        self._register(
            support=inducing,
            outputscale=outputscale,
            chol_zz=chol_zz,
            chol_b=chol_b,
            mean_weights=mean_weights,
        )

    def _explained_variance(self, cross_t: Tensor) -> Tensor:
        """``k_*z (K_zz^{-1} - Sigma) k_z*``: the Nystrom term less the spread of ``q(u)``."""
        w1 = _solve_lower(self.chol_zz, cross_t)
        return w1.pow(2).sum(-2) - _solve_lower(self.chol_b, w1).pow(2).sum(-2)

    def update_weights(self, prior_at_support: Tensor, noise: Tensor) -> Tensor:
        """Weights ``v = K_zz^{-1} (u - f(Z))`` with ``u ~ q(u)``.

        Args:
            prior_at_support: prior sample paths at the inducing points, ``(D, M, P)``.
            noise: standard normal draws, ``(D, M, P)``.

        Returns:
            ``(D, M, P)``.
        """
        spread = _solve_upper_t(self.chol_zz, _solve_upper_t(self.chol_b, noise))
        prior_term = torch.cholesky_solve(prior_at_support, self.chol_zz)
        return self.mean_weights.unsqueeze(-1) + spread - prior_term
