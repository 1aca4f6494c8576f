"""Reference samplers of the GP dynamics: the slow exact one and the wrong fast one.

Both are called like :class:`~.pathwise.GPSamplePaths` (``sampler(observation, action, path_id)``)
but each call is one *time step*:

* :class:`SequentialConditioningSampler` draws ``f(z_t)`` from the exact posterior conditioned on
  the data **and on the values this path drew at ``z_1 .. z_{t-1}``** (exact GP, the data
  Cholesky reused). Rolled out, it samples trajectories from the true joint distribution that
  Matheron's rule (Eq. 7) approximates; it is the test oracle and the benchmark baseline.
* :class:`MarginalSampler` draws every step independently from the marginal (Eqs. 5-6). It
  loses the time correlations the paper is about (Sec. III-A), and is here to show that.

Conditioning step, per output, with ``k_post`` the posterior kernel and ``L_t`` the Cholesky
factor of ``k_post(Z_{<t}, Z_{<t})`` (``Z`` the path's past inputs):
``g = L_t^{-1} k_post(Z_{<t}, z_t)``, ``f_t = mu(z_t) + g^T e_{<t} + sqrt(k_post(z_t, z_t) - g^T g) e_t``.
The whitened draws ``e`` are standard normal, so the factor grows one row per step. ``f`` is the
standardised GP on the residuals of the prior mean; a step returns
``gp.prior_mean(x, u) + target_std * f_t`` in the units of the deltas, as the paths do.
"""

from __future__ import annotations

import gpytorch
import torch
from torch import Tensor, nn

from torchrl_safetraj.models._kernel import rbf
from torchrl_safetraj.models.gp import GPDynamics
from torchrl_safetraj.models.posterior import ExactPosterior


class MarginalSampler(nn.Module):
    """Independent per-step draws from the posterior marginals (no time correlation).

    Args:
        gp: a fitted :class:`GPDynamics`.
        generator: optional random generator.
    """

    def __init__(self, gp: GPDynamics, *, generator: torch.Generator | None = None):
        super().__init__()
        self.gp = gp
        self.generator = generator

    def forward(self, observation: Tensor, action: Tensor, path_id: Tensor) -> Tensor:
        """``mean + std * e`` with fresh ``e ~ N(0, I)`` on every call, ``(B, D)``."""
        mean, var = self.gp.predict(observation, action)
        noise = torch.randn(mean.shape, generator=self.generator, dtype=mean.dtype)
        return mean + var.sqrt() * noise


class SequentialConditioningSampler(nn.Module):
    """Exact trajectory sampling by conditioning each step on the path's earlier draws.

    Each call advances every path by one step; ``path_id`` must hold each of the ``P`` paths
    exactly once (in any order). :meth:`reset` starts new paths. Differentiable in the inputs.

    Args:
        gp: a fitted exact :class:`GPDynamics` (``num_inducing=None``).
        num_paths: ``P``.
        generator: optional random generator.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_safetraj.models import GPDynamics
        >>> obs = torch.linspace(-1.0, 1.0, 20, dtype=torch.float64)[:, None]
        >>> data = TensorDict({"observation": obs, "action": torch.zeros_like(obs),
        ...                    ("next", "observation"): 0.9 * obs}, [20])
        >>> gp = GPDynamics(1, 1, mean="linear").fit(data)  # deltas -0.1 x: the prior mean
        >>> sampler = SequentialConditioningSampler(gp, 3)
        >>> x, u = torch.ones(3, 1, dtype=torch.float64), torch.zeros(3, 1, dtype=torch.float64)
        >>> delta = sampler(x, u, torch.tensor([2, 0, 1]))  # one step of each path
        >>> delta.shape, bool((delta + 0.1).abs().max() < 1e-3)
        (torch.Size([3, 1]), True)
        >>> sampler.reset()  # the next call starts 3 new paths
    """

    def __init__(self, gp: GPDynamics, num_paths: int, *, generator: torch.Generator | None = None):
        super().__init__()
        if not isinstance(gp.posterior, ExactPosterior):
            raise TypeError("SequentialConditioningSampler needs a fitted exact GPDynamics.")
        self.gp = gp
        self.num_paths = num_paths
        self.generator = generator
        self.reset()

    def reset(self) -> None:
        """Forgets the history: the next call starts ``P`` new function samples."""
        self._inputs: Tensor | None = None  # (D, P, t, E) past scaled inputs
        self._whitened: list[Tensor] = []  # per past step, (D, P, N): L_X^{-1} k(X, z_s)
        self._chol: Tensor | None = None  # (D, P, t, t) Cholesky of k_post(Z_<t, Z_<t)
        self._draws: Tensor | None = None  # (D, P, t) whitened draws e_<t

    def forward(self, observation: Tensor, action: Tensor, path_id: Tensor) -> Tensor:
        """Draws the next delta of each row's path, ``(B, D)`` with ``B == P``."""
        if path_id.shape != (self.num_paths,):
            raise ValueError(
                f"path_id must list each of the {self.num_paths} paths once, "
                f"got shape {tuple(path_id.shape)}."
            )
        gp, post = self.gp, self.gp.posterior
        order = torch.argsort(path_id)  # row of each path
        z = gp._inputs(observation, action)[order]
        a = gp.scaled_inputs(z)  # (D, P, E)
        scale = post.outputscale[:, None, None]
        cross = rbf(a, post.support, scale)  # (D, P, N)
        whitened = torch.linalg.solve_triangular(post.chol, cross.transpose(-1, -2), upper=False)
        mean = (cross @ post.mean_weights.unsqueeze(-1)).squeeze(-1)
        var = post.outputscale[:, None] - whitened.pow(2).sum(-2)  # (D, P)
        jitter = gpytorch.settings.cholesky_jitter.value(a.dtype)
        whitened = whitened.transpose(-1, -2)  # (D, P, N)
        if self._inputs is None:
            row = a.new_zeros(*var.shape, 0)
            self._inputs, self._draws = a.unsqueeze(2), row
        else:
            k_past = rbf(a.unsqueeze(2), self._inputs, scale.unsqueeze(-1)).squeeze(2)  # (D,P,t)
            # one product per past step: autograd then keeps each step's factor once, not a
            # growing concatenation per step (which costs O(T^2 P N) memory)
            k_data = torch.stack([(whitened * w).sum(-1) for w in self._whitened], dim=-1)
            k_post = k_past - k_data
            row = torch.linalg.solve_triangular(
                self._chol, k_post.unsqueeze(-1), upper=False
            ).squeeze(-1)  # (D, P, t)
            mean = mean + (row * self._draws).sum(-1)
            var = var - row.pow(2).sum(-1)
            self._inputs = torch.cat([self._inputs, a.unsqueeze(2)], dim=2)
        self._whitened.append(whitened)
        std = var.clamp_min(jitter).sqrt()
        draw = torch.randn(var.shape, generator=self.generator, dtype=var.dtype)
        self._chol = self._grow(row, std)
        self._draws = torch.cat([self._draws, draw.unsqueeze(-1)], dim=-1)
        residual = gp.target_std * (mean + std * draw).transpose(0, 1)
        return gp.prior_mean(observation, action) + residual[path_id]  # path order -> row order

    def _grow(self, row: Tensor, std: Tensor) -> Tensor:
        """Appends ``[row, std]`` as the factor's new last row."""
        new_row = torch.cat([row, std.unsqueeze(-1)], dim=-1).unsqueeze(-2)
        if self._chol is None:
            return new_row
        top = torch.nn.functional.pad(self._chol, (0, 1))
        return torch.cat([top, new_row], dim=-2)
