"""botorch as an independent oracle for the exact GP (Eqs. 5-7), and the external baselines.

The baselines live in ``benchmarks/_baselines.py`` (``benchmarks`` is not a package, so the
module is loaded from its path): botorch's pathwise sampler and TorchRL's moment-matching
``GPWorldModel``, both holding our posterior.
"""

import importlib.util
from pathlib import Path

import gpytorch
import pytest
import torch
from botorch.sampling.pathwise import draw_matheron_paths
from tensordict import TensorDict
from torchrl.modules.models import GPWorldModel

from torchrl_safetraj.models import GPDynamics

_SPEC = importlib.util.spec_from_file_location(
    "_baselines", Path(__file__).parents[2] / "benchmarks" / "_baselines.py"
)
baselines = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(baselines)

# Monte-Carlo estimates must agree within Z_TOL standard errors; the standard error of a sample
# variance is estimated from the fourth moment, so it holds for non-Gaussian random-feature
# marginals too. About 20 comparisons per test: a 4.5-sigma miss by chance has p < 1e-4.
Z_TOL = 4.5


@pytest.fixture(scope="module")
def scalar_data():
    """A 1-D system with a 1-D action: ``delta = 0.3 sin(2x) + 0.2 u + noise``, N = 30."""
    g = torch.Generator().manual_seed(4)
    obs = 2.0 * torch.rand(30, 1, generator=g, dtype=torch.float64) - 1.0
    act = 2.0 * torch.rand(30, 1, generator=g, dtype=torch.float64) - 1.0
    delta = 0.3 * torch.sin(2.0 * obs) + 0.2 * act
    delta = delta + 0.05 * torch.randn(30, 1, generator=g, dtype=torch.float64)
    return TensorDict(
        {"observation": obs, "action": act, ("next", "observation"): obs + delta}, [30]
    )


@pytest.fixture(scope="module")
def scalar_gp(scalar_data):
    torch.manual_seed(0)
    return GPDynamics(1, 1).fit(scalar_data)


@pytest.fixture(scope="module")
def scalar_inputs(scalar_data):
    """Three training inputs (near the data) and two far from it, ``(5, 1)`` and ``(5, 1)``."""
    far = torch.tensor([[1.8, -0.5], [-2.5, 2.0]], dtype=torch.float64)
    obs = torch.cat([scalar_data["observation"][:3], far[:, :1]])
    return obs, torch.cat([scalar_data["action"][:3], far[:, 1:]])


def _moments(samples):
    """Sample mean and variance over dim 0 with their squared standard errors."""
    num = samples.shape[0]
    centred = samples - samples.mean(0)
    var = centred.pow(2).sum(0) / (num - 1)
    return samples.mean(0), var, var / num, (centred.pow(4).mean(0) - var.pow(2)) / num


def _z_scores(first, second):
    """``|difference| / standard error`` of the means and of the variances of two estimates."""
    mean_a, var_a, se2_mean_a, se2_var_a = first
    mean_b, var_b, se2_mean_b, se2_var_b = second
    z_mean = (mean_a - mean_b).abs() / (se2_mean_a + se2_mean_b).sqrt()
    return z_mean, (var_a - var_b).abs() / (se2_var_a + se2_var_b).sqrt()


def _exact(mean, var):
    """An exact reference in the format of :func:`_moments` (no standard error)."""
    return mean, var, torch.zeros_like(mean), torch.zeros_like(var)


def _each_path_at(paths, obs, act):
    """Every path at every input, ``(P, n, D)``, through ``paths(observation, action, path_id)``."""
    num_paths, n = paths.num_paths, obs.shape[0]
    path_id = torch.arange(num_paths).repeat_interleave(n)
    return paths(obs.repeat(num_paths, 1), act.repeat(num_paths, 1), path_id).view(num_paths, n, -1)


# -- (a) the posterior -----------------------------------------------------------------


def test_single_output_posterior_matches_botorch(scalar_gp, scalar_inputs):
    obs, act = scalar_inputs
    (model,) = baselines.botorch_output_models(scalar_gp)  # data units, our hyper-parameters
    # botorch turns on gpytorch's fast_pred_var (LOVE) by default; we want its exact posterior
    with torch.no_grad(), gpytorch.settings.fast_pred_var(False):
        posterior = model.posterior(torch.cat([obs, act], dim=-1))
    mean, var = scalar_gp.predict(obs, act)
    torch.testing.assert_close(mean, posterior.mean, rtol=1e-8, atol=0.0)
    torch.testing.assert_close(var, posterior.variance, rtol=1e-8, atol=0.0)
    assert (var[:3] < 0.1 * scalar_gp.outputscale).all()  # near the data, far below the prior


def test_batched_standardised_model_matches_our_posterior(exact_gp, test_inputs):
    """The model the botorch sampler draws from: a batch [D] SingleTaskGP in standardised units."""
    obs, act = test_inputs
    model = baselines.botorch_model(exact_gp)
    x = (torch.cat([obs, act], dim=-1) - exact_gp.input_mean) / exact_gp.input_std
    with torch.no_grad(), gpytorch.settings.fast_pred_var(False):
        posterior = model.posterior(x)
    mean, var = exact_gp.predict(obs, act)
    std = exact_gp.target_std
    torch.testing.assert_close(
        mean, exact_gp.target_mean + std * posterior.mean, rtol=1e-8, atol=0.0
    )
    torch.testing.assert_close(var, std**2 * posterior.variance, rtol=1e-8, atol=0.0)


# -- (b) our paths against botorch's draw_matheron_paths -------------------------------


def test_path_moments_match_botorch_matheron_paths(scalar_gp, scalar_inputs):
    obs, act = scalar_inputs
    torch.manual_seed(2)
    ours = _each_path_at(scalar_gp.sample_paths(2000), obs, act).squeeze(-1)  # (P, n)
    (model,) = baselines.botorch_output_models(scalar_gp)
    with torch.no_grad():
        theirs = draw_matheron_paths(model, torch.Size([2000]))(torch.cat([obs, act], dim=-1))
    z_mean, z_var = _z_scores(_moments(ours), _moments(theirs))
    assert z_mean.max() < Z_TOL, z_mean
    assert z_var.max() < Z_TOL, z_var
    # the comparison has power: a 50% variance error in our paths is seen at every input
    centre = ours.mean(0)
    _, z_wrong = _z_scores(_moments(centre + (ours - centre) * 1.5**0.5), _moments(theirs))
    assert z_wrong.min() > Z_TOL, z_wrong


# -- (c) the botorch baseline sampler ---------------------------------------------------


@pytest.fixture(scope="module")
def botorch_paths(exact_gp):
    torch.manual_seed(3)
    return baselines.botorch_matheron_sampler(exact_gp, 1000)


def test_botorch_sampler_shape_and_row_binding(botorch_paths, exact_gp, test_inputs):
    obs, act = test_inputs
    path_id = torch.tensor([7, 0, 999, 7, 3, 512])
    out = botorch_paths(obs, act, path_id)
    assert out.shape == (6, 2)
    # botorch's own evaluation of every path at every input, (P, D, n), unstandardised
    x = (torch.cat([obs, act], dim=-1) - exact_gp.input_mean) / exact_gp.input_std
    with torch.no_grad():
        full = botorch_paths.paths(x)
    full = exact_gp.target_mean[:, None] + exact_gp.target_std[:, None] * full
    torch.testing.assert_close(out, full[path_id, :, torch.arange(6)], rtol=0.0, atol=1e-12)
    step = botorch_paths(obs[:4], act[:4], torch.arange(4))  # the benchmark's call: P rows
    torch.testing.assert_close(step, botorch_paths(obs[:4], act[:4], torch.arange(4)))


def test_botorch_sampler_moments_match_predict(botorch_paths, exact_gp, test_inputs):
    obs, act = test_inputs
    with torch.no_grad():
        samples = _each_path_at(botorch_paths, obs, act)
    z_mean, z_var = _z_scores(_moments(samples), _exact(*exact_gp.predict(obs, act)))
    assert z_mean.max() < Z_TOL, z_mean
    assert z_var.max() < Z_TOL, z_var


def test_botorch_sampler_gradcheck(exact_gp):
    torch.manual_seed(0)
    paths = baselines.botorch_matheron_sampler(exact_gp, 3, num_features=16)
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(4, 2, dtype=torch.float64, generator=g, requires_grad=True)
    act = torch.randn(4, 1, dtype=torch.float64, generator=g, requires_grad=True)
    path_id = torch.tensor([2, 0, 1, 2])
    assert torch.autograd.gradcheck(lambda o, a: paths(o, a, path_id), (obs, act))


def test_baselines_reject_a_sparse_model(sparse_gp):
    with pytest.raises(ValueError, match=r"botorch_matheron_sampler needs a fitted exact"):
        baselines.botorch_matheron_sampler(sparse_gp, 4)
    with pytest.raises(ValueError, match=r"torchrl_moment_matching needs a fitted exact"):
        baselines.torchrl_moment_matching(sparse_gp, None)


# -- the TorchRL moment-matching baseline -----------------------------------------------


@pytest.fixture(scope="module")
def moment_matching(exact_gp, toy_data):
    return baselines.torchrl_moment_matching(
        exact_gp, toy_data, initial_var=0.05, action_mean=0.3, action_var=0.1
    )


def test_torchrl_fit_scales_variances_by_the_target_variance(toy_data):
    """The upstream fault the baseline corrects (if TorchRL fixes it, drop the correction).

    ``GPWorldModel.fit`` caches signal and noise variances in botorch's standardised units, so
    at zero input covariance (far from the data, where the posterior is the prior)
    ``uncertain_forward`` returns botorch's own predictive variance divided by ``Var[delta]``.
    """
    torch.manual_seed(0)
    world = GPWorldModel(2, 1).to(torch.float64)
    world.fit(toy_data)
    obs = torch.tensor([[4.0, -4.0], [-5.0, 3.0]], dtype=torch.float64)
    act = torch.tensor([[3.0], [-3.0]], dtype=torch.float64)
    zeros = torch.zeros
    td = TensorDict(
        {
            ("observation", "mean"): obs,
            ("observation", "var"): zeros(2, 2, 2, dtype=torch.float64),
            ("action", "mean"): act,
            ("action", "var"): zeros(2, 1, 1, dtype=torch.float64),
            ("action", "cross_covariance"): zeros(2, 2, 1, dtype=torch.float64),
        },
        [2],
    )
    with torch.no_grad():
        cached = world.uncertain_forward(td)["next", "observation", "var"].diagonal(0, -2, -1)
        botorch_var = torch.stack(
            [
                m.posterior(torch.cat([obs, act], -1), observation_noise=True).variance.squeeze(-1)
                for m in world.model_list.models
            ],
            dim=-1,
        )
    delta = toy_data["next", "observation"] - toy_data["observation"]
    torch.testing.assert_close(
        cached / botorch_var, 1.0 / delta.var(0).expand(2, -1), rtol=1e-3, atol=0.0
    )


def test_corrected_world_model_steps_like_predict_without_input_variance(
    exact_gp, toy_data, test_inputs
):
    rollout = baselines.torchrl_moment_matching(
        exact_gp, toy_data, initial_var=0.0, action_mean=0.3, action_var=0.0
    )
    obs = test_inputs[0]
    act = torch.full((6, 1), 0.3, dtype=torch.float64)
    with torch.no_grad():
        next_mean, next_var = rollout.step(obs, torch.zeros(6, 2, 2, dtype=torch.float64))
    mean, var = exact_gp.predict(obs, act)
    prior = exact_gp.outputscale + exact_gp.noise
    # PILCO propagates noisy states; TorchRL adds a fixed 1e-8 * I to every covariance
    torch.testing.assert_close(
        next_mean - obs, mean, rtol=0.0, atol=1e-7 * prior.sqrt().min().item()
    )
    torch.testing.assert_close(
        next_var.diagonal(dim1=-2, dim2=-1) - 1e-8,
        var + exact_gp.noise,
        rtol=0.0,
        atol=1e-7 * prior.min().item(),
    )


def test_correction_check_sees_a_wrong_noise(exact_gp, toy_data):
    world = GPWorldModel(2, 1).to(torch.float64)
    inputs = torch.cat([toy_data["observation"], toy_data["action"]], dim=-1)
    targets = toy_data["next", "observation"] - toy_data["observation"]
    baselines._load_posterior(world, exact_gp, inputs, targets)
    baselines._check_against(world, exact_gp, inputs[:4])  # passes as loaded
    world.sigma_sq_eps = 2.0 * world.sigma_sq_eps
    with pytest.raises(RuntimeError, match="disagrees with gp.predict"):
        baselines._check_against(world, exact_gp, inputs[:4])


def test_corrected_moment_matching_matches_monte_carlo(moment_matching, exact_gp):
    """PILCO's moment matching is exact in the first two moments: compare with Monte Carlo.

    For ``x ~ N(mu, S)``, ``u ~ N(a, s_u^2)``, the next state ``x + delta`` has mean
    ``E[x + m(x, u)]`` and variance ``Var[x + m(x, u)] + E[v(x, u)] + noise`` per output, with
    ``m, v`` our ``gp.predict`` (the uncorrected model is off by ``1 / Var[delta]``, see above).
    """
    rollout = moment_matching
    with torch.no_grad():
        mm_mean, mm_var = rollout.step(rollout.initial_mean[None], rollout.initial_var[None])
    g = torch.Generator().manual_seed(5)
    num = 100_000
    x = rollout.initial_mean + torch.randn(num, 2, dtype=torch.float64, generator=g) * 0.05**0.5
    u = 0.3 + torch.randn(num, 1, dtype=torch.float64, generator=g) * 0.1**0.5
    mean, var = exact_gp.predict(x, u)
    state = x + mean
    mc_mean, mc_var, se2_mean, se2_var = _moments(state)
    extra = var.mean(0) + exact_gp.noise + 1e-8  # 1e-8: TorchRL's fixed jitter on Sigma_t
    mc = (mc_mean, mc_var + extra, se2_mean, se2_var + var.var(0) / num)
    z_mean, z_var = _z_scores(mc, _exact(mm_mean[0], mm_var[0].diagonal()))
    assert z_mean.max() < Z_TOL, z_mean
    assert z_var.max() < Z_TOL, z_var
    # the cross-covariance of the two outputs (TorchRL's cov[x, delta] terms included)
    product = (state[:, 0] - mc_mean[0]) * (state[:, 1] - mc_mean[1])
    z_cov = (product.mean() - mm_var[0, 0, 1]).abs() / (product.var() / num).sqrt()
    assert z_cov < Z_TOL, z_cov


def test_moment_matching_rejects_other_data(exact_gp, toy_data):
    with pytest.raises(ValueError, match=r"not the data gp was fitted on"):
        baselines.torchrl_moment_matching(exact_gp, toy_data[:40])


def test_step_time_and_peak_memory_counts_the_kept_graph(moment_matching):
    # 32 steps keep about 54 MB of graph against 2-5 MB for one step (the resident-size
    # reading varies by a few MB); without the graph the 32-step peak stays near 3 MB. With
    # 8 steps the margin was too thin: one CI run read 13.6 MB against 3 x 4.9 MB.
    short = moment_matching.step_time_and_peak_memory(1, backward=True)
    long = moment_matching.step_time_and_peak_memory(32, backward=True)
    assert short["seconds_per_step"] > 0
    assert long["peak_memory_bytes"] > 3 * short["peak_memory_bytes"] > 0
    assert moment_matching.action_mean.grad is not None
