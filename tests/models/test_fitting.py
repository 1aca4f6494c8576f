"""The fitting objectives (Eq. 4, Titsias' bound) against gpytorch, the fit's stages, and fits on
ill-conditioned data (issue 17, item 5)."""

import copy
import math

import gpytorch
import pytest
import torch
from tensordict import TensorDict

import torchrl_safetraj.models._fit_strategy as fit_strategy
from torchrl_safetraj.models import GPDynamics
from torchrl_safetraj.models._fit_strategy import (
    Standardisation,
    default_hyperparameters,
    raw_hyperparameters,
    warm_start,
)
from torchrl_safetraj.models._fitting import exact_losses, exact_objective, sparse_objective
from torchrl_safetraj.models.base import column_statistics

from .conftest import toy_transitions


def _gpytorch_loss(raw, x, y, inducing=None):
    """gpytorch's loss for the same raw hyper-parameters: a batch [D] ExactGP, the summed
    per-datum negative ExactMarginalLogLikelihood (with InducingPointKernel if ``inducing``)."""
    num_out = y.shape[0]
    covar, likelihood = default_hyperparameters(
        num_out, x.shape[-1], min_lengthscale=0.1, noise_floor=1e-4
    )
    covar.base_kernel.raw_lengthscale.data = raw[:, None, :-2].clone()
    covar.raw_outputscale.data = raw[:, -2].clone()
    likelihood.noise_covar.raw_noise.data = raw[:, -1:].clone()
    kernel = covar
    if inducing is not None:
        kernel = gpytorch.kernels.InducingPointKernel(covar, inducing.clone(), likelihood)

    class Batch(gpytorch.models.ExactGP):
        def __init__(self, inputs, targets):
            super().__init__(inputs, targets, likelihood)
            self.covar_module = kernel  # a submodule, so its added loss term (the trace) counts

        def forward(self, z):
            mean = torch.zeros_like(z[..., 0])
            return gpytorch.distributions.MultivariateNormal(mean, self.covar_module(z))

    xb = x.expand(num_out, *x.shape)
    model = Batch(xb, y).train()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
    params = [covar.base_kernel.raw_lengthscale, covar.raw_outputscale]
    params.append(likelihood.noise_covar.raw_noise)
    with gpytorch.settings.max_cholesky_size(10**6):
        loss = -mll(model(xb), y).sum()
    grads = torch.autograd.grad(loss, params)
    grad = torch.cat([grads[0].squeeze(-2), grads[1].unsqueeze(-1), grads[2]], dim=-1)
    # gpytorch keeps log(2 pi) / 2 per datum and output; our objectives leave it out
    return loss.detach() - num_out * 0.5 * math.log(2 * math.pi), grad


def _problem(seed=0, n=40):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 3, generator=g, dtype=torch.float64)
    y = torch.stack([torch.sin(x[:, 0]) + 0.1 * x[:, 1], x[:, 2] * x[:, 0]])
    y = y + 0.05 * torch.randn(2, n, generator=g, dtype=torch.float64)
    raw = 0.5 * torch.randn(2, 5, generator=g, dtype=torch.float64)
    return x, y, raw


def test_exact_objective_and_gradient_match_gpytorch():
    x, y, raw = _problem()
    loss, grad = exact_objective(x, y, lengthscale_floor=0.1, noise_floor=1e-4)(raw)
    ref_loss, ref_grad = _gpytorch_loss(raw, x, y)
    torch.testing.assert_close(loss, ref_loss, rtol=1e-8, atol=0.0)  # distance roundoff
    torch.testing.assert_close(grad, ref_grad, rtol=1e-7, atol=1e-9)


def test_sparse_objective_matches_gpytorch_inducing_point_kernel():
    x, y, raw = _problem(1, n=50)
    inducing = x[:12].expand(2, 12, 3) + 0.01
    jitter = gpytorch.settings.cholesky_jitter.value(torch.float64)
    objective = sparse_objective(x, y, lengthscale_floor=0.1, noise_floor=1e-4, jitter=jitter)
    loss, grad, grad_inducing = objective(raw, inducing)
    ref_loss, ref_grad = _gpytorch_loss(raw, x, y, inducing)
    # gpytorch adds its own (larger) jitter to K_zz: agreement to about 1e-6
    torch.testing.assert_close(loss, ref_loss, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(grad, ref_grad, rtol=1e-4, atol=1e-6)
    assert grad_inducing.shape == inducing.shape and grad_inducing.abs().sum() > 0


def test_exact_objective_is_infinite_where_the_kernel_is_not_positive_definite():
    x, y, raw = _problem()
    raw = raw.clone()
    raw[:, -1] = -1e3  # noise at the floor 0 ...
    x = torch.cat([x, x])  # ... with duplicated rows: K singular
    y = torch.cat([y, y], dim=1)
    loss, grad = exact_objective(x, y, lengthscale_floor=0.1, noise_floor=0.0)(raw)
    assert loss == float("inf") and (grad == 0).all()


def _stage_sizes(monkeypatch):
    """Records the number of data points of each L-BFGS stage (a spy on the real minimise)."""
    sizes = []
    real = fit_strategy.minimise

    def spy(objective, params, **kwargs):
        spy.num_data = dict(
            zip(objective.__code__.co_freevars, objective.__closure__, strict=True)
        )["num_data"].cell_contents
        sizes.append((spy.num_data, kwargs["max_iter"]))
        return real(objective, params, **kwargs)

    monkeypatch.setattr(fit_strategy, "minimise", spy)
    return sizes


def test_a_fit_from_scratch_uses_a_subset_then_all_data_and_a_warm_refit_only_all(monkeypatch):
    data = toy_transitions(120, seed=5)
    sizes = _stage_sizes(monkeypatch)
    torch.manual_seed(0)
    gp = GPDynamics(2, 1, fit_subset_size=50, max_iter=30, refine_iter=4).fit(data[:100])
    per_output = lambda *stages: [s for s in stages for _ in range(2)]  # noqa: E731
    assert sizes == per_output((50, 30), (100, 4))
    sizes.clear()
    gp.fit(data)
    # the warm start, then the default start
    assert sizes == per_output((120, 4), (50, 30), (120, 4))
    sizes.clear()
    gp.restart = False
    gp.fit(data)
    assert sizes == per_output((120, 4))


def test_with_refine_iter_0_a_refit_fits_the_default_start_on_the_subset_alone(monkeypatch):
    data = toy_transitions(120, seed=5)
    sizes = _stage_sizes(monkeypatch)
    torch.manual_seed(0)
    gp = GPDynamics(2, 1, fit_subset_size=50, max_iter=30, refine_iter=0).fit(data[:100])
    assert sizes == [(50, 30)] * 2
    sizes.clear()
    previous = copy.deepcopy(gp._previous_fit())  # its modules are the model's own
    gp.fit(data)
    assert sizes == [(50, 30)] * 2  # the warm start is kept as it is, not optimised
    # each output keeps the better, on all the data, of the warm start and the subset's fit
    new = Standardisation(gp.input_mean, gp.input_std, gp.target_mean, gp.target_std)
    kept, _ = warm_start(gp._previous_fit(), new)
    warm, _ = warm_start(previous, new)
    x = (gp.train_inputs - gp.input_mean) / gp.input_std
    y = ((gp.train_targets - gp.target_mean) / gp.target_std).T.contiguous()
    losses = gp._staged_fit().output_losses
    assert (losses(x, y, kept, None) <= losses(x, y, warm, None) + 1e-12).all()
    assert not torch.allclose(kept, warm)  # the subset's fit won somewhere
    gp_small = GPDynamics(2, 1, fit_subset_size=50, max_iter=30, refine_iter=0)
    sizes.clear()
    gp_small.fit(data[:40])  # no more transitions than the subset: all of them
    assert sizes == [(40, 30)] * 2


def test_refine_iter_must_not_be_negative_and_0_needs_the_restart():
    with pytest.raises(ValueError, match="refine_iter >= 0 .* got 300, -1 and"):
        GPDynamics(2, 1, refine_iter=-1)
    with pytest.raises(ValueError, match="refine_iter=0 keeps a refit's warm start .* restart"):
        GPDynamics(2, 1, refine_iter=0, restart=False)


def test_exact_losses_are_the_objectives_terms_per_output():
    data = toy_transitions(80, seed=2)
    gp = GPDynamics(2, 1).fit(data)
    inputs, targets = gp._training_pairs(data)
    x = (inputs - gp.input_mean) / gp.input_std
    y = ((targets - gp.target_mean) / gp.target_std).T.contiguous()
    raw = raw_hyperparameters(gp.covar_module, gp.likelihood)
    floors = dict(lengthscale_floor=0.1, noise_floor=1e-4)
    losses = exact_losses(x, y, raw, **floors)
    for d in range(2):
        loss, _ = exact_objective(x, y[d : d + 1], **floors)(raw[d : d + 1])
        assert torch.allclose(losses[d], loss, rtol=1e-12), (losses, loss)
    broken = raw.clone()
    broken[1, -1] = -1e3  # no noise: the duplicated inputs below make K singular
    duplicated = torch.cat([x, x])
    losses = exact_losses(
        duplicated, torch.cat([y, y], -1), broken, lengthscale_floor=0.1, noise_floor=0.0
    )
    assert torch.isfinite(losses[0]) and losses[1] == float("inf")


@pytest.mark.parametrize("num_inducing", [None, 10])
def test_each_output_is_fitted_on_its_own(num_inducing):
    """An output's hyper-parameters do not depend on the other outputs' targets (one L-BFGS
    per output: a run on the summed loss would share its line search between them)."""
    data = toy_transitions(120, seed=7)
    noisy = data.clone()
    g = torch.Generator().manual_seed(1)
    noisy["next", "observation"][:, 1] += torch.randn(120, generator=g, dtype=torch.float64)
    fits = []
    for d in (data, noisy):
        torch.manual_seed(0)
        gp = GPDynamics(2, 1, num_inducing=num_inducing, fit_subset_size=50, max_iter=30)
        fits.append(raw_hyperparameters(gp.fit(d).covar_module, gp.likelihood))
    assert torch.equal(fits[0][0], fits[1][0])
    assert not torch.allclose(fits[0][1], fits[1][1])


def test_refine_iter_improves_the_subset_fit():
    """The full-data stage must raise the full-data likelihood over the subset's optimum."""
    data = toy_transitions(200, seed=6)
    torch.manual_seed(0)
    gp = GPDynamics(2, 1, fit_subset_size=40)
    inputs, targets = gp._training_pairs(data)
    torch.manual_seed(0)
    refined = GPDynamics(2, 1, fit_subset_size=40).fit(data)
    torch.manual_seed(0)
    subset_only = GPDynamics(2, 1, fit_subset_size=40, refine_iter=1, fit_tolerance=1e9).fit(data)
    x_mean, x_std = column_statistics(inputs)
    y_shift, y_scale = column_statistics(targets, center=False)
    x = (inputs - x_mean) / x_std
    y = ((targets - y_shift) / y_scale).T
    objective = exact_objective(x, y, lengthscale_floor=0.1, noise_floor=1e-4)
    full = objective(raw_hyperparameters(refined.covar_module, refined.likelihood))[0]
    sub = objective(raw_hyperparameters(subset_only.covar_module, subset_only.likelihood))[0]
    assert full < sub - 1e-3, (full, sub)


# -- item 5: ill-conditioned data sets ---------------------------------------------------------

_FAULTS = ("duplicated rows", "constant columns", "scale spread 1e6", "near-zero noise")


def ill_conditioned(seed: int) -> tuple[TensorDict, int, int, tuple[str, ...]]:
    """A random data set with a random non-empty set of the faults in ``_FAULTS``."""
    g = torch.Generator().manual_seed(seed)
    pick = lambda high: int(torch.randint(1, high + 1, (), generator=g))  # noqa: E731
    obs_dim, action_dim, n = pick(3), pick(2), 5 + pick(55)
    faults = tuple(f for f in _FAULTS if torch.rand((), generator=g) < 0.5) or _FAULTS[:1]
    obs = torch.randn(n, obs_dim, generator=g, dtype=torch.float64)
    act = torch.randn(n, action_dim, generator=g, dtype=torch.float64)
    delta = torch.sin(obs.sum(-1, keepdim=True) + act[:, :1]) * torch.ones(obs_dim)
    noise = 1e-9 if "near-zero noise" in faults else 0.05
    delta = delta + noise * torch.randn(n, obs_dim, generator=g, dtype=torch.float64)
    if "duplicated rows" in faults:
        rows = torch.randint(0, n, (n,), generator=g)  # about 63% of the rows, many repeated
        obs, act, delta = obs[rows], act[rows], delta[rows]
    if "constant columns" in faults:
        obs[:, 0] = 3.7
        act[:, -1] = -1.25
        delta[:, -1] = 0.0  # a state that never moves
    if "scale spread 1e6" in faults:
        obs = obs * torch.logspace(-3, 3, obs_dim, dtype=torch.float64)
        act = act * 1e6
        delta = delta * torch.logspace(3, -3, obs_dim, dtype=torch.float64)
    data = TensorDict(
        {"observation": obs, "action": act, ("next", "observation"): obs + delta}, [n]
    )
    return data, obs_dim, action_dim, faults


def _check_ill_conditioned(seeds) -> dict[str, int]:
    counts = {"fits": 0, "sparse fits": 0, **{f: 0 for f in _FAULTS}}
    for seed in seeds:
        data, obs_dim, action_dim, faults = ill_conditioned(seed)
        sparse = seed % 4 == 3
        torch.manual_seed(seed)
        gp = GPDynamics(obs_dim, action_dim, num_inducing=8 if sparse else None).fit(data)
        mean, var = gp.predict(data["observation"], data["action"])
        paths = gp.sample_paths(3, num_features=16)
        path_id = torch.arange(data.shape[0]) % 3
        sampled = paths(data["observation"], data["action"], path_id)
        for name, value in (("mean", mean), ("var", var), ("paths", sampled)):
            assert torch.isfinite(value).all(), (seed, faults, name)
        assert (var >= 0).all(), (seed, faults)
        counts["sparse fits" if sparse else "fits"] += 1
        for fault in faults:
            counts[fault] += 1
    return counts


def test_fits_on_ill_conditioned_data_sets():
    counts = _check_ill_conditioned(range(40))
    assert sum(counts[f] for f in _FAULTS) >= 40 and all(counts[f] > 0 for f in _FAULTS)


@pytest.mark.slow
def test_fits_on_a_thousand_ill_conditioned_data_sets():
    counts = _check_ill_conditioned(range(1000))
    print(counts)
    assert counts["fits"] + counts["sparse fits"] == 1000
