"""The linear prior mean of GPDynamics (``mean="linear"``): fit, predict, paths, state."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_safetraj.models import GPDynamics

from .conftest import toy_transitions
from .test_pathwise import NUM_PATHS, Z_TOL, _samples_at, _z_scores


def _linear_system(n: int, *, seed: int = 0):
    """Transitions whose deltas are exactly ``A z + c`` (3 states, 2 actions), and ``(A, c)``."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 3, generator=g, dtype=torch.float64)
    act = torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5
    a = 0.3 * torch.randn(3, 5, generator=g, dtype=torch.float64)
    c = torch.tensor([0.1, -0.2, 0.05], dtype=torch.float64)
    delta = torch.cat([obs, act], -1) @ a.T + c
    data = TensorDict(
        {"observation": obs, "action": act, ("next", "observation"): obs + delta}, batch_size=[n]
    )
    return data, a, c


@pytest.fixture(scope="module")
def linear_gp():
    torch.manual_seed(0)
    return GPDynamics(2, 1, mean="linear").fit(toy_transitions(60))


@pytest.fixture(scope="module")
def far_inputs():
    """Inputs two to four data widths away, where the prior mean dominates, ``(4, 2), (4, 1)``."""
    obs = torch.tensor([[3.0, 3.0], [-4.0, 2.0], [3.5, -3.0], [0.0, 4.0]], dtype=torch.float64)
    return obs, torch.tensor([[2.0], [-3.0], [0.5], [-2.5]], dtype=torch.float64)


def test_linear_mean_recovers_a_linear_system():
    data, a, c = _linear_system(40)
    torch.manual_seed(0)
    gp = GPDynamics(3, 2, mean="linear", mean_ridge=1e-12).fit(data)
    torch.testing.assert_close(gp.mean_weight, a, rtol=0, atol=1e-8)
    torch.testing.assert_close(gp.mean_bias, c, rtol=0, atol=1e-8)
    # near the data and far from it (where a zero-mean GP would fall back to no change)
    g = torch.Generator().manual_seed(1)
    obs = torch.cat([data["observation"][:5], 5.0 * torch.randn(5, 3, generator=g).double()])
    act = torch.cat([data["action"][:5], 3.0 * torch.randn(5, 2, generator=g).double()])
    mean, var = gp.predict(obs, act)
    exact = torch.cat([obs, act], -1) @ a.T + c
    torch.testing.assert_close(mean, exact, rtol=0, atol=1e-6)
    # the residual GP models (almost) nothing; residuals below sqrt(eps) (here about 1e-12)
    # count as constant: centred, not scaled (base.column_statistics)
    assert torch.equal(gp.target_std, torch.ones(3, dtype=torch.float64))
    assert var.max() < 1e-12


def test_default_ridge_still_fits_with_fewer_transitions_than_inputs():
    data, a, _ = _linear_system(4)  # 4 transitions, 5 inputs: least squares alone is singular
    gp = GPDynamics(3, 2, mean="linear").fit(data)
    assert torch.isfinite(gp.mean_weight).all()
    mean, _ = gp.predict(data["observation"], data["action"])
    target = data["next", "observation"] - data["observation"]
    assert (mean - target).abs().max() < 1e-2 * target.abs().max()


def test_zero_mean_is_the_default_and_holds_zero_weights(exact_gp):
    assert exact_gp.mean == "zero"
    assert not exact_gp.mean_weight.any() and not exact_gp.mean_bias.any()


def test_monte_carlo_moments_match_predict(linear_gp, test_inputs, far_inputs):
    obs = torch.cat([test_inputs[0], far_inputs[0]])
    act = torch.cat([test_inputs[1], far_inputs[1]])
    torch.manual_seed(1)
    samples = _samples_at(linear_gp.sample_paths(NUM_PATHS), obs, act)
    mean, var = linear_gp.predict(obs, act)
    z_mean, z_var = _z_scores(samples, mean, var)
    assert z_mean.max() < Z_TOL, z_mean
    assert z_var.max() < Z_TOL, z_var
    # power: paths without the linear term W z would miss the mean by many standard errors
    linear = torch.cat(far_inputs, -1) @ linear_gp.mean_weight.T
    assert (linear.abs() / (var[-4:] / NUM_PATHS).sqrt()).max() > 10 * Z_TOL


@pytest.mark.parametrize("shared_basis", [False, True])
def test_gradcheck_includes_the_linear_term(linear_gp, shared_basis):
    paths = linear_gp.sample_paths(3, num_features=16, shared_basis=shared_basis)
    g = torch.Generator().manual_seed(0)
    obs = 3.0 * torch.randn(4, 2, dtype=torch.float64, generator=g)
    act = torch.randn(4, 1, dtype=torch.float64, generator=g)
    pid = torch.tensor([2, 0, 1, 2])
    inputs = (obs.requires_grad_(True), act.requires_grad_(True))
    assert torch.autograd.gradcheck(lambda o, a: paths(o, a, pid), inputs)


def test_state_dict_round_trip(linear_gp, test_inputs):
    obs, act = test_inputs
    state = linear_gp.state_dict()
    assert {"mean_weight", "mean_bias"} <= set(state)
    target = GPDynamics(2, 1, mean="linear")
    target.load_state_dict(state)
    for got, want in zip(target.predict(obs, act), linear_gp.predict(obs, act), strict=True):
        assert torch.equal(got, want)
    draws = [
        gp.sample_paths(4, generator=torch.Generator().manual_seed(3)) for gp in (linear_gp, target)
    ]
    pid = torch.arange(obs.shape[0]) % 4
    assert torch.equal(draws[0](obs, act, pid), draws[1](obs, act, pid))
    moved = GPDynamics(2, 1, mean="linear", dtype=torch.float32)
    moved.load_state_dict(state)
    assert moved.mean_weight.dtype == torch.float32
    torch.testing.assert_close(
        moved.predict(obs.float(), act.float())[0], linear_gp.predict(obs, act)[0].float()
    )


def test_states_without_the_mean_buffers_are_refused(exact_gp):
    """States of another version (no prior-mean buffers) raise, not load as zero mean."""
    state = {k: v for k, v in exact_gp.state_dict().items() if not k.startswith("mean_")}
    with pytest.raises(RuntimeError, match=r"Missing key\(s\).*mean_weight"):
        GPDynamics(2, 1).load_state_dict(state)
    paths = exact_gp.sample_paths(2)
    old = {k: v for k, v in paths.state_dict().items() if k != "mean_weight_t"}
    with pytest.raises(RuntimeError, match=r"Missing key\(s\).*mean_weight_t"):
        paths.load_state_dict(old)


def test_bad_option_values_are_refused():
    with pytest.raises(ValueError, match=r"mean must be one of \('zero', 'linear'\), got 'affine'"):
        GPDynamics(2, 1, mean="affine")
    with pytest.raises(ValueError, match="mean_ridge must be > 0, got 0"):
        GPDynamics(2, 1, mean="linear", mean_ridge=0.0)
