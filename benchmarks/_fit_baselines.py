"""The two fits ``benchmarks/fit.py`` times against ours, and the held-out score of all three.

* :func:`previous_fit`: the GP fit of this library before issue 17 (gpytorch's batched
  ``ExactGP`` with ``ExactMarginalLogLikelihood`` and ``InducingPointKernel``, ``torch.optim.LBFGS``
  for ``max_iter`` iterations on all the data from the default start), loaded into a
  :class:`~torchrl_safetraj.models.GPDynamics` so it predicts through the same code.
* :func:`botorch_fit`: botorch's ``fit_gpytorch_mll`` on a ``ModelListGP`` of one
  ``SingleTaskGP`` per output (botorch's defaults: its length-scale priors, outcome
  standardisation, scipy's L-BFGS-B).
"""

from __future__ import annotations

import math

import gpytorch
import torch
from botorch.fit import fit_gpytorch_mll
from botorch.models import ModelListGP, SingleTaskGP
from gpytorch.mlls import SumMarginalLogLikelihood
from linear_operator.utils.errors import NanError, NotPSDError
from tensordict import TensorDictBase
from torch import Tensor

from torchrl_safetraj.models import GPDynamics
from torchrl_safetraj.models._fit_strategy import (
    Standardisation,
    default_hyperparameters,
    initial_inducing,
)
from torchrl_safetraj.models.base import column_statistics


def transitions(data: TensorDictBase) -> tuple[Tensor, Tensor]:
    """``(inputs (N, D + U), deltas (N, D))`` of a transition tensordict."""
    obs = data["observation"]
    return torch.cat([obs, data["action"]], dim=-1), data["next", "observation"] - obs


def gaussian_log_density(mean: Tensor, var: Tensor, target: Tensor) -> float:
    """Mean log density of ``target`` under independent normals, per transition and output."""
    return (-0.5 * ((target - mean) ** 2 / var + var.log() + math.log(2 * math.pi))).mean().item()


def held_out_log_likelihood(gp: GPDynamics, test: TensorDictBase) -> float:
    """Predictive log density (noise included) of held-out deltas, per transition and output."""
    mean, var = gp.predict(test["observation"], test["action"])
    return gaussian_log_density(mean, var + gp.noise, transitions(test)[1])


class _BatchGP(gpytorch.models.ExactGP):
    def __init__(self, inputs, targets, likelihood, covar_module):
        super().__init__(inputs, targets, likelihood)
        self.mean_module = gpytorch.means.ZeroMean(batch_shape=targets.shape[:1])
        self.covar_module = covar_module

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def previous_fit(data: TensorDictBase, obs_dim: int, action_dim: int, **kwargs) -> GPDynamics:
    """The fit as it was before issue 17, from the default start (see the module docstring).

    Args:
        data: training transitions.
        obs_dim: ``D``.
        action_dim: ``U``.
        **kwargs: :class:`GPDynamics` keyword arguments (``num_inducing``, ``max_iter``, ...).

    Returns:
        A :class:`GPDynamics` holding the data and the hyper-parameters that fit found.
    """
    gp = GPDynamics(obs_dim, action_dim, **kwargs)
    inputs, targets = gp._training_pairs(data)
    stats = Standardisation(
        *column_statistics(inputs), *column_statistics(targets, center=gp.center_targets)
    )
    x = ((inputs - stats[0]) / stats[1]).expand(obs_dim, *inputs.shape)
    y = ((targets - stats[2]) / stats[3]).T.contiguous()
    defaults = default_hyperparameters(
        obs_dim,
        obs_dim + action_dim,
        min_lengthscale=gp.min_lengthscale,
        noise_floor=gp.noise_floor,
    )
    covar, likelihood = (m.to(gp.dtype) for m in defaults)
    kernel = covar
    if gp.num_inducing is not None:
        inducing = initial_inducing((inputs - stats[0]) / stats[1], obs_dim, gp.num_inducing)
        kernel = gpytorch.kernels.InducingPointKernel(covar, inducing, likelihood)
    model = _BatchGP(x, y, likelihood, kernel)
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
    model.train()
    params = [p for p in mll.parameters() if p.requires_grad]
    optimiser = torch.optim.LBFGS(
        params, lr=1.0, max_iter=gp.max_iter, history_size=20, line_search_fn="strong_wolfe"
    )

    def closure():
        optimiser.zero_grad()
        try:
            loss = -mll(model(x), y).sum()
        except (NanError, NotPSDError):
            return torch.tensor(float("inf"), dtype=x.dtype)
        loss.backward()
        return loss

    with (
        gpytorch.settings.max_cholesky_size(x.shape[-2] + 1),
        gpytorch.settings.skip_posterior_variances(),
    ):
        optimiser.step(closure)
    with torch.no_grad():
        if gp.num_inducing is not None:
            gp.inducing_points.copy_(kernel.inducing_points)
        gp.covar_module.load_state_dict(covar.state_dict())
        gp.likelihood.load_state_dict(likelihood.state_dict())
        gp._set_data(inputs, targets, stats)
    gp._build_posterior()
    return gp


def botorch_fit(data: TensorDictBase) -> ModelListGP:
    """botorch's ``fit_gpytorch_mll`` on one ``SingleTaskGP`` per output, all defaults."""
    inputs, deltas = transitions(data)
    model = ModelListGP(
        *(SingleTaskGP(inputs, deltas[:, d : d + 1]) for d in range(deltas.shape[1]))
    )
    fit_gpytorch_mll(SumMarginalLogLikelihood(model.likelihood, model))
    return model


def botorch_held_out_log_likelihood(model: ModelListGP, test: TensorDictBase) -> float:
    """As :func:`held_out_log_likelihood`, for :func:`botorch_fit`'s model (noise included)."""
    inputs, deltas = transitions(test)
    with torch.no_grad(), gpytorch.settings.fast_pred_var(False):
        posterior = model.posterior(inputs, observation_noise=True)
    return gaussian_log_density(posterior.mean, posterior.variance, deltas)
