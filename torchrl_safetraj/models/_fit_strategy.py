"""The staged fit of :class:`~torchrl_safetraj.models.gp.GPDynamics`'s hyper-parameters.

:class:`StagedFit` runs L-BFGS (:func:`._fitting.minimise` on the objectives of :mod:`._fitting`)
from one or two starting points, one run per output at every stage:

* stages: from the default start, ``max_iter`` iterations on a random subset of
  ``subset_size`` transitions, then ``refine_iter`` on all of them (``max_iter`` on all of
  them when there are no more than ``subset_size``);
* warm start: a refit starts from the previous fit's hyper-parameters (and inducing inputs),
  mapped to the new data's standardisation, and runs the stage on all the data alone;
* subset only (``refine_iter = 0``, with ``restart``): beyond ``subset_size`` transitions a
  refit keeps the warm start as it is and fits from the default start on the subset alone, so
  it costs no likelihood evaluation on all the data but the comparison below;
* restart: a refit also starts from the default hyper-parameters (with ``restart``; otherwise
  only if the warm start diverges);
* per output: the outputs are independent, so each keeps the hyper-parameters of whichever
  start reached its lower loss on all the data.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from dataclasses import dataclass
from typing import NamedTuple

import gpytorch
import torch
from torch import Tensor

from torchrl_safetraj.models._fitting import (
    exact_losses,
    exact_objective,
    minimise,
    sparse_objective,
)


class Standardisation(NamedTuple):
    """Per-column shift and scale of the inputs ``(E,)`` and the targets ``(D,)``, named as
    :class:`~torchrl_safetraj.models.gp.GPDynamics`'s buffers."""

    input_mean: Tensor
    input_std: Tensor
    target_mean: Tensor
    target_std: Tensor


class PreviousFit(NamedTuple):
    """A fitted GP's state that a refit warm-starts from; the modules are copied, not changed."""

    covar: gpytorch.kernels.ScaleKernel
    likelihood: gpytorch.likelihoods.GaussianLikelihood
    inducing: Tensor | None  # (D, M, E) in `standardisation`'s units; None for the exact GP
    standardisation: Standardisation


def default_hyperparameters(
    num_outputs: int, num_inputs: int, *, min_lengthscale: float, noise_floor: float
) -> tuple[gpytorch.kernels.ScaleKernel, gpytorch.likelihoods.GaussianLikelihood]:
    """Fresh kernel and likelihood modules (batch ``[D]``, ARD over ``E`` inputs, in the
    default dtype) at the default starting point: unit length-scales and signal variances."""
    batch = torch.Size([num_outputs])
    covar = gpytorch.kernels.ScaleKernel(
        gpytorch.kernels.RBFKernel(
            ard_num_dims=num_inputs,
            batch_shape=batch,
            lengthscale_constraint=gpytorch.constraints.GreaterThan(min_lengthscale),
        ),
        batch_shape=batch,
    )
    likelihood = gpytorch.likelihoods.GaussianLikelihood(
        batch_shape=batch, noise_constraint=gpytorch.constraints.GreaterThan(noise_floor)
    )
    covar.base_kernel.lengthscale = 1.0
    covar.outputscale = 1.0
    likelihood.noise = max(1e-2, 2 * noise_floor)
    return covar, likelihood


def raw_hyperparameters(
    covar: gpytorch.kernels.ScaleKernel, likelihood: gpytorch.likelihoods.GaussianLikelihood
) -> Tensor:
    """The raw hyper-parameters as one ``(D, E + 2)`` tensor (see :mod:`._fitting`)."""
    return torch.cat(
        [
            covar.base_kernel.raw_lengthscale.detach().squeeze(-2),
            covar.raw_outputscale.detach().unsqueeze(-1),
            likelihood.noise_covar.raw_noise.detach(),
        ],
        dim=-1,
    )


def warm_start(previous: PreviousFit, new: Standardisation) -> tuple[Tensor, Tensor | None]:
    """``previous``'s raw hyper-parameters ``(D, E + 2)`` and inducing inputs ``(D, M, E)``
    (``None`` for the exact GP), re-expressed in the standardisation ``new``."""
    covar = copy.deepcopy(previous.covar)
    likelihood = copy.deepcopy(previous.likelihood)
    old = previous.standardisation
    target_ratio = (old.target_std / new.target_std) ** 2
    with torch.no_grad():
        kernel = covar.base_kernel
        lengthscale = kernel.lengthscale * old.input_std / new.input_std
        kernel.lengthscale = _inside(lengthscale, kernel.raw_lengthscale_constraint)
        covar.outputscale = covar.outputscale * target_ratio
        noise = likelihood.noise * target_ratio.unsqueeze(-1)
        likelihood.noise = _inside(noise, likelihood.noise_covar.raw_noise_constraint)
    inducing = None
    if previous.inducing is not None:
        inducing = previous.inducing * old.input_std + old.input_mean
        inducing = (inducing - new.input_mean) / new.input_std
    return raw_hyperparameters(covar, likelihood), inducing


@dataclass(frozen=True)
class StagedFit:
    """The settings of a staged fit (see the module docstring and
    :class:`~torchrl_safetraj.models.gp.GPDynamics`'s arguments of the same names).

    Args:
        max_iter: L-BFGS iterations per output on at most ``subset_size`` transitions.
        refine_iter: L-BFGS iterations per output on all ``N > subset_size`` transitions.
        subset_size: the first stage's transitions (for the sparse GP at least
            ``2 num_inducing``).
        tolerance: an output's L-BFGS stops when its loss per datum changes by less.
        restart: a refit also starts from the default hyper-parameters.
        noise_floor: lower bound of the standardised noise variances.
        min_lengthscale: lower bound of the standardised length-scales.
        num_inducing: ``M`` inducing inputs of the sparse GP; ``None`` for the exact GP.
    """

    max_iter: int
    refine_iter: int
    subset_size: int
    tolerance: float
    restart: bool
    noise_floor: float
    min_lengthscale: float
    num_inducing: int | None

    def fit(
        self,
        inputs: Tensor,
        targets: Tensor,
        standardisation: Standardisation,
        previous: PreviousFit | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """Fits the hyper-parameters of the ``D`` GPs on ``(inputs, targets)``.

        Args:
            inputs: ``(N, E)`` in the units of the data.
            targets: ``(N, D)`` in the units of the data.
            standardisation: the data's standardisation, in whose units the result is.
            previous: the state of an earlier fit to warm-start from; ``None``: the default
                start alone.

        Returns:
            The raw hyper-parameters ``(D, E + 2)`` and the standardised inducing inputs
            ``(D, M, E)`` (``None`` for the exact GP).

        Raises:
            RuntimeError: if the optimisation diverges from every starting point.
        """
        x = (inputs - standardisation.input_mean) / standardisation.input_std
        y = ((targets - standardisation.target_mean) / standardisation.target_std).T.contiguous()
        candidates = []
        for raw, inducing, warm in self._starts(x, y.shape[0], standardisation, previous):
            raw, inducing, loss = self._optimise(x, y, raw, inducing, warm)
            if loss is None or torch.isfinite(loss):
                candidates.append((raw, inducing))
                if not self.restart:
                    break
        if not candidates:
            raise RuntimeError(
                f"GP hyper-parameter optimisation diverged (loss {loss.item()}) from every "
                "starting point; the model was left unchanged. Check the data for outliers."
            )
        return self._best_per_output(x, y, candidates)

    def output_losses(self, x: Tensor, y: Tensor, raw: Tensor, inducing: Tensor | None) -> Tensor:
        """The loss of every output on standardised ``x (N, E)``, ``y (D, N)``, ``(D,)``
        (``+inf`` where it fails)."""
        if inducing is None:
            return exact_losses(x, y, raw, **self._floors())
        losses = []  # the sparse bound, one output at a time
        for d in range(y.shape[0]):
            objective = self._objective(x, y[d : d + 1], sparse=True)
            loss, *_ = objective(raw[d : d + 1], inducing[d : d + 1])
            losses.append(loss)
        return torch.stack(losses)

    def _starts(
        self, x: Tensor, num_outputs: int, new: Standardisation, previous: PreviousFit | None
    ) -> Iterator[tuple[Tensor, Tensor | None, bool]]:
        """``(raw, inducing, warm)`` of the warm start (after a first fit), then of the default
        start; lazily, so that a default start left untried draws no random numbers."""
        if previous is not None:
            yield *warm_start(previous, new), True
        covar, likelihood = default_hyperparameters(
            num_outputs,
            x.shape[-1],
            min_lengthscale=self.min_lengthscale,
            noise_floor=self.noise_floor,
        )
        covar, likelihood = covar.to(x.dtype), likelihood.to(x.dtype)
        inducing = None
        if self.num_inducing is not None:
            inducing = initial_inducing(x, num_outputs, self.num_inducing)
        yield raw_hyperparameters(covar, likelihood), inducing, False

    def _optimise(self, x, y, raw, inducing, warm):
        """L-BFGS from ``raw`` (and ``inducing``): a subset stage unless ``warm``, then all data
        (with ``refine_iter = 0``: the subset stage alone, and no stage from a warm start; its
        loss is then ``None``).

        Every stage runs one L-BFGS per output (see :meth:`_minimise_output`).
        """
        num_data = x.shape[0]
        subset = self.subset_size
        if inducing is not None:
            subset = max(subset, 2 * self.num_inducing)
        if num_data <= subset:
            stages = [(num_data, self.max_iter)]
        elif not self.refine_iter:  # the subset alone: a warm start is kept as it is
            stages = [] if warm else [(subset, self.max_iter)]
        elif warm:
            stages = [(num_data, self.refine_iter)]
        else:
            stages = [(subset, self.max_iter), (num_data, self.refine_iter)]
        loss = None  # no stage: nothing optimised, nothing to diverge
        generator = torch.Generator().manual_seed(0)
        for size, max_iter in stages:
            rows = torch.randperm(num_data, generator=generator)[:size].sort().values
            x_s, y_s = (x, y) if size == num_data else (x[rows], y[:, rows])
            fitted = [
                self._minimise_output(
                    x_s,
                    y_s[d : d + 1],
                    raw[d : d + 1],
                    None if inducing is None else inducing[d : d + 1],
                    max_iter,
                )
                for d in range(y.shape[0])
            ]
            raw = torch.cat([out[0] for out in fitted])
            if inducing is not None:
                inducing = torch.cat([out[1] for out in fitted])
            loss = torch.stack([out[2] for out in fitted]).sum()
            if not torch.isfinite(loss):
                break
        return raw, inducing, loss

    def _minimise_output(self, x, y, raw, inducing, max_iter):
        """L-BFGS on one output: ``y (1, n)``, ``raw (1, E + 2)``, ``inducing (1, M, E)``.

        The outputs are independent, but one L-BFGS on their summed loss shares its line search
        and curvature history between outputs of different scales: with the same iterations it
        ends at a worse held-out likelihood, and takes longer
        (docs/notes/2026-12-24-benchmark-history.md#one-l-bfgs-run-per-output-2026-12-22).
        """
        params = [raw] if inducing is None else [raw, inducing]
        objective = self._objective(x, y, sparse=inducing is not None)
        params, loss, _ = minimise(objective, params, max_iter=max_iter, tolerance=self.tolerance)
        return params[0], params[1] if inducing is not None else None, loss

    def _objective(self, x, y, *, sparse: bool):
        """The exact or the sparse fitting objective on ``(x, y)``, with the floors."""
        if not sparse:
            return exact_objective(x, y, **self._floors())
        jitter = gpytorch.settings.cholesky_jitter.value(x.dtype)
        return sparse_objective(x, y, jitter=jitter, **self._floors())

    def _floors(self) -> dict[str, float]:
        return {"lengthscale_floor": self.min_lengthscale, "noise_floor": self.noise_floor}

    def _best_per_output(self, x, y, candidates):
        """``(raw, inducing)`` taking each output's hyper-parameters (and inducing inputs)
        from the candidate with the lowest loss on that output (the outputs are independent)."""
        raw, inducing = candidates[0]
        if len(candidates) == 1:
            return raw, inducing
        losses = torch.stack([self.output_losses(x, y, *c) for c in candidates])  # (C, D)
        best, outputs = losses.argmin(0), torch.arange(losses.shape[1])
        raw = torch.stack([c[0] for c in candidates])[best, outputs]
        if inducing is not None:
            inducing = torch.stack([c[1] for c in candidates])[best, outputs]
        return raw, inducing


def initial_inducing(x: Tensor, num_outputs: int, num_inducing: int) -> Tensor:
    """Inducing inputs drawn from the standardised training inputs ``x``, ``(D, M, E)``."""
    n = x.shape[0]
    idx = torch.stack(
        [torch.randperm(max(n, num_inducing))[:num_inducing] % n for _ in range(num_outputs)]
    )
    jitter = 1e-3 * torch.randn(idx.shape + x.shape[-1:], dtype=x.dtype)
    return x[idx] + jitter * (idx >= n).unsqueeze(-1)


def _inside(value: Tensor, constraint: gpytorch.constraints.GreaterThan) -> Tensor:
    """``value`` moved just above the constraint's lower bound (kept in its own dtype)."""
    return value.clamp_min(float(constraint.lower_bound) * (1 + 1e-6) + 1e-12)
