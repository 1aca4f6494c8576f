"""Pathwise posterior samples (Eq. 7) against the exact posterior marginals (Eqs. 5-6)."""

import pytest
import torch

NUM_PATHS = 2000
# Each Monte-Carlo estimate must fall within Z_TOL standard errors of the exact value. The standard
# error of the sample variance is estimated from the samples' fourth moment, so it holds for the
# (non-Gaussian) random-feature marginals too. 12 comparisons per model: a 4.5-sigma miss by
# chance has probability < 1e-4.
Z_TOL = 4.5


def _samples_at(paths, obs, act):
    """Samples of every path at every test input, ``(P, n, D)``."""
    num_paths, n = paths.num_paths, obs.shape[0]
    path_id = torch.arange(num_paths).repeat_interleave(n)
    out = paths(obs.repeat(num_paths, 1), act.repeat(num_paths, 1), path_id)
    return out.view(num_paths, n, -1)


def _z_scores(samples, mean, var):
    num = samples.shape[0]
    centred = samples - samples.mean(0)
    sample_var = centred.pow(2).mean(0) * num / (num - 1)
    se_mean = (var / num).sqrt()
    se_var = ((centred.pow(4).mean(0) - sample_var.pow(2)) / num).sqrt()
    return (samples.mean(0) - mean).abs() / se_mean, (sample_var - var).abs() / se_var


@pytest.mark.parametrize("model", ["exact_gp", "sparse_gp"])
def test_monte_carlo_moments_match_posterior(model, test_inputs, request):
    gp = request.getfixturevalue(model)
    obs, act = test_inputs
    torch.manual_seed(1)
    samples = _samples_at(gp.sample_paths(NUM_PATHS), obs, act)
    mean, var = gp.predict(obs, act)
    z_mean, z_var = _z_scores(samples, mean, var)
    assert z_mean.max() < Z_TOL, z_mean
    assert z_var.max() < Z_TOL, z_var
    # the check has power: near the data the posterior variance is far below the prior's
    assert (var[:3] < 0.5 * gp.outputscale).all()


def test_monte_carlo_catches_a_missing_noise_term(exact_gp, test_inputs):
    """Dropping the e term of Eq. 7 shrinks the variance near the data: the test must see it."""
    obs, act = test_inputs
    torch.manual_seed(1)
    post = exact_gp.posterior
    noise_std = post.noise_std.clone()
    post.noise_std.zero_()
    try:
        samples = _samples_at(exact_gp.sample_paths(NUM_PATHS), obs[:3], act[:3])
    finally:
        post.noise_std.copy_(noise_std)
    _, z_var = _z_scores(samples, *exact_gp.predict(obs[:3], act[:3]))
    assert z_var.max() > Z_TOL


def test_shared_basis_error_shrinks_with_more_features(exact_gp, test_inputs):
    obs, act = test_inputs
    mean, var = exact_gp.predict(obs, act)

    def relative_variance_error(num_features):
        errors = []
        for seed in range(3):
            gen = torch.Generator().manual_seed(seed)
            paths = exact_gp.sample_paths(
                4000, num_features=num_features, shared_basis=True, generator=gen
            )
            samples = _samples_at(paths, obs, act)
            errors.append(((samples.var(0) - var).abs() / var).mean())
        return torch.stack(errors).mean()

    coarse, fine = relative_variance_error(8), relative_variance_error(1024)
    assert fine < 0.5 * coarse, (coarse, fine)
    assert fine < 0.1


def test_same_path_same_input_same_value(exact_gp, test_inputs):
    obs, act = test_inputs
    paths = exact_gp.sample_paths(4)
    pid = torch.full((obs.shape[0],), 2)
    first, second = paths(obs, act, pid), paths(obs, act, pid)
    assert torch.equal(first, second)
    other = paths(obs, act, torch.full_like(pid, 3))
    assert (other - first).abs().min() > 0


@pytest.mark.parametrize("shared_basis", [False, True])
def test_rows_bind_to_path_id_not_position(exact_gp, test_inputs, shared_basis):
    obs, act = test_inputs
    paths = exact_gp.sample_paths(5, shared_basis=shared_basis)
    pid = torch.tensor([4, 0, 3, 1, 2, 4])
    full = paths(obs, act, pid)
    perm = torch.tensor([5, 2, 0, 4, 1, 3])
    assert torch.allclose(paths(obs[perm], act[perm], pid[perm]), full[perm], rtol=0, atol=1e-12)
    sub = torch.tensor([3, 1])  # a sub-batch of rows keeps each row's path
    assert torch.allclose(paths(obs[sub], act[sub], pid[sub]), full[sub], rtol=0, atol=1e-12)


@pytest.mark.parametrize("model", ["exact_gp", "sparse_gp"])
@pytest.mark.parametrize("shared_basis", [False, True])
def test_gradcheck(model, shared_basis, request):
    gp = request.getfixturevalue(model)
    paths = gp.sample_paths(3, num_features=16, shared_basis=shared_basis)
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(4, 2, dtype=torch.float64, generator=g, requires_grad=True)
    act = torch.randn(4, 1, dtype=torch.float64, generator=g, requires_grad=True)
    pid = torch.tensor([2, 0, 1, 2])
    assert torch.autograd.gradcheck(lambda o, a: paths(o, a, pid), (obs, act))


def test_float32_paths_match_float64(exact_gp, test_inputs):
    obs, act = test_inputs
    gen = torch.Generator().manual_seed(3)
    paths64 = exact_gp.sample_paths(16, generator=gen)
    pid = torch.arange(6) % 16
    out64 = paths64(obs, act, pid)
    paths32 = paths64.to(torch.float32)  # nn.Module.to casts in place
    out32 = paths32(obs.float(), act.float(), pid)
    assert out32.dtype == torch.float32
    scale = exact_gp.outputscale.sqrt()
    assert ((out32.double() - out64).abs() / scale).max() < 1e-4


@pytest.mark.parametrize("model", ["exact_gp", "sparse_gp"])
@pytest.mark.parametrize("shared_basis", [False, True])
def test_float32_draw_is_as_accurate_as_a_cast_float64_draw(model, shared_basis, request):
    """A float32 draw evaluates its features at the data in float32, at no loss of accuracy."""
    gp = request.getfixturevalue(model)
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(200, 2, dtype=torch.float64, generator=g)
    act = torch.randn(200, 1, dtype=torch.float64, generator=g)
    pid = torch.arange(200) % 16

    def draw(dtype):
        gen = torch.Generator().manual_seed(5)
        return gp.sample_paths(16, shared_basis=shared_basis, dtype=dtype, generator=gen)

    out64 = draw(torch.float64)(obs, act, pid)
    scale = gp.outputscale.sqrt()

    def error(paths):
        assert paths.update_weights.dtype == torch.float32
        return ((paths(obs.float(), act.float(), pid).double() - out64).abs() / scale).max()

    cast_error = error(draw(torch.float64).to(torch.float32))
    assert error(draw(torch.float32)) < min(1e-4, 3 * cast_error)


def test_state_dict_round_trip(exact_gp, test_inputs):
    obs, act = test_inputs
    pid = torch.arange(6) % 4
    source = exact_gp.sample_paths(4, generator=torch.Generator().manual_seed(0))
    target = exact_gp.sample_paths(4, generator=torch.Generator().manual_seed(1))
    target.load_state_dict(source.state_dict())
    assert torch.equal(target(obs, act, pid), source(obs, act, pid))


def test_bad_inputs_name_the_problem(exact_gp, test_inputs):
    obs, act = test_inputs
    paths = exact_gp.sample_paths(3)
    pid = torch.zeros(6, dtype=torch.int64)
    with pytest.raises(IndexError, match=r"path_id must lie in \[0, 3\)"):
        paths(obs, act, torch.tensor([0, 1, 2, 3, 0, 0]))
    with pytest.raises(IndexError, match="path_id"):
        paths(obs, act, torch.tensor([0, -1, 2, 0, 0, 0]))
    with pytest.raises(ValueError, match=r"observation must have shape \(B, 2\)"):
        paths(obs[:, :1], act, pid)
    with pytest.raises(ValueError, match=r"action must have shape \(6, 1\)"):
        paths(obs, act[:4], pid)
    with pytest.raises(ValueError, match="path_id must be an int64"):
        paths(obs, act, pid.int())
    with pytest.raises(ValueError, match="torch.float64 like the paths"):
        paths(obs.float(), act.float(), pid)


@pytest.mark.parametrize("shared_basis", [False, True])
def test_gradient_pass_leaves_paths_unchanged(exact_gp, test_inputs, shared_basis):
    """The Jacobian is formed in place on gathered copies: the stored tensors must not move."""
    obs, act = test_inputs
    paths = exact_gp.sample_paths(3, shared_basis=shared_basis)
    pid = torch.arange(6) % 3
    before = {name: value.clone() for name, value in paths.state_dict().items()}
    with torch.no_grad():
        plain = paths(obs, act, pid)
    obs = obs.clone().requires_grad_()
    with_grad = paths(obs, act, pid)
    with_grad.sum().backward()
    assert torch.equal(with_grad.detach(), plain)
    after = paths.state_dict()
    assert all(torch.equal(after[name], value) for name, value in before.items())
    assert torch.equal(paths(obs.detach(), act, pid), plain)
