"""Pathwise posterior samples (Eq. 7) against the exact posterior marginals (Eqs. 5-6)."""

import pytest
import torch

from torchrl_safetraj.models.pathwise import _EVAL_SCRATCH, orthogonal_gaussian, path_memory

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


@pytest.mark.parametrize("model", ["exact_gp", "sparse_gp", "greedy_gp"])
def test_monte_carlo_moments_match_posterior(model, test_inputs, request):
    gp = request.getfixturevalue(model)
    if model == "greedy_gp":  # its padding is part of what this checks
        assert ((gp.inducing_points[..., 0] >= 1e8).sum(-1) > 0).any()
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


@pytest.mark.parametrize("model", ["exact_gp", "sparse_gp", "linear_mean_gp"])
@pytest.mark.parametrize("shared_basis", [False, True])
@pytest.mark.parametrize("ids", [[0, 1, 2], [2, 0, 2, 1]])
def test_bound_paths_are_the_paths_of_their_rows(model, shared_basis, ids, request):
    gp = request.getfixturevalue(model)
    paths = gp.sample_paths(3, num_features=16, shared_basis=shared_basis)
    pid = torch.tensor(ids)
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(len(ids), 2, dtype=torch.float64, generator=g, requires_grad=True)
    act = torch.randn(len(ids), 1, dtype=torch.float64, generator=g, requires_grad=True)
    bound = paths.bind(pid)
    torch.testing.assert_close(bound(obs, act), paths(obs, act, pid), rtol=1e-12, atol=1e-12)
    assert torch.autograd.gradcheck(bound, (obs, act))
    with torch.no_grad():  # no Jacobian is formed, the values are the same
        torch.testing.assert_close(bound(obs, act), paths(obs, act, pid), rtol=1e-12, atol=1e-12)


def test_bad_bindings_and_rows_name_the_problem(exact_gp):
    paths = exact_gp.sample_paths(3, num_features=16)
    with pytest.raises(IndexError, match=r"path_id must lie in \[0, 3\)"):
        paths.bind(torch.tensor([0, 3]))
    with pytest.raises(ValueError, match="int64 tensor of shape \\(B,\\)"):
        paths.bind(torch.tensor([[0, 1]]))
    bound = paths.bind(torch.tensor([0, 1]))
    obs, act = torch.zeros(2, 2, dtype=torch.float64), torch.zeros(2, 1, dtype=torch.float64)
    with pytest.raises(ValueError, match="bound to 2 rows"):
        bound(obs[:1], act[:1])
    with pytest.raises(ValueError, match=r"action must have shape \(2, 1\)"):
        bound(obs, torch.zeros(2, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="must be torch.float64 like the paths"):
        bound(obs.float(), act.float())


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
    # both errors are float32 round-off on sums over the features, 0.4-1.0e-4 of the prior std
    assert error(draw(torch.float32)) < min(2e-4, 3 * cast_error)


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


# -- memory: the formula, the budget, chunked draws and evaluations ------------------------


def _status_bytes(field: str) -> int:
    with open("/proc/self/status") as status:
        line = next(line for line in status if line.startswith(field + ":"))
    return int(line.split()[1]) * 1024


def _peak_growth(fn) -> int:
    """Peak growth of the resident set while ``fn`` runs (Linux: resets the high-water mark)."""
    import ctypes
    import gc

    gc.collect()
    ctypes.CDLL("libc.so.6").malloc_trim(0)
    with open("/proc/self/clear_refs", "w") as refs:
        refs.write("5")
    before = _status_bytes("VmRSS")
    out = fn()
    return _status_bytes("VmHWM") - before, out


_FRESH_PROCESS = """
import sys, torch
sys.path[:0] = [{here!r}]
from conftest import fit_exact_gp
from test_pathwise import _peak_growth
exact_gp = fit_exact_gp()
{setup}
print(_peak_growth(lambda: {measured})[0])
"""


def _peak_growth_in_fresh_process(setup: str, measured: str) -> int:
    """:func:`_peak_growth` of the expression ``measured`` in a new process, after ``setup``,
    with the GP of the ``exact_gp`` fixture as ``exact_gp``.

    Fresh, and with malloc's mmap threshold fixed (every block of 128 KiB or more mapped on its
    own and unmapped when freed), the resident set counts the live tensors, not what earlier
    tests left in the allocator: a draw's growth was 1.36x what its paths hold in every process
    measured, where in the test process it ranged over 0.85-1.15x the formula's bound.
    """
    import os
    import subprocess
    import sys

    code = _FRESH_PROCESS.format(
        here=os.path.dirname(os.path.abspath(__file__)), setup=setup, measured=measured
    )
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": str(128 << 10)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return int(out.stdout.split()[-1])


@pytest.mark.parametrize("shared_basis", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_path_memory_counts_the_stored_tensors_exactly(exact_gp, shared_basis, dtype):
    paths = exact_gp.sample_paths(7, num_features=33, shared_basis=shared_basis, dtype=dtype)
    held, peak = path_memory(
        num_paths=7,
        num_features=33,
        num_outputs=2,
        num_inputs=3,
        num_support=exact_gp.num_data,
        shared_basis=shared_basis,
        dtype=dtype,
        solve_dtype=torch.float64,
    )
    assert sum(b.nbytes for b in paths.buffers()) == held
    assert paths.num_features == (34 if shared_basis else 17)  # 17 frequencies, cos and sin
    assert peak > held


def test_draw_peak_memory_stays_within_the_formula(exact_gp):
    """A 2000-path draw of 2048 features (82 MB of float32 basis): the resident set grows by at
    least what the paths hold and at most the formula's peak (the old draw peaked at 5x)."""
    growth = _peak_growth_in_fresh_process(
        "kwargs = {'num_features': 2048, 'dtype': torch.float32}\n"
        "exact_gp.sample_paths(2, **kwargs)  # first touch of the draw's code and small buffers",
        "exact_gp.sample_paths(2000, **kwargs)",
    )
    held, peak = path_memory(
        num_paths=2000,
        num_features=2048,
        num_outputs=2,
        num_inputs=3,
        num_support=exact_gp.num_data,
        shared_basis=False,
        dtype=torch.float32,
        solve_dtype=torch.float64,
    )
    assert held < growth < peak, (held / 2**20, growth / 2**20, peak / 2**20)


def test_evaluating_many_rows_needs_bounded_scratch():
    """All 2000 paths at once with gradients: the scratch stays within _EVAL_SCRATCH, where
    gathering every row's basis would take 2000 x 4 x 2 x 1024 x 4 bytes = 66 MB more."""
    setup = (
        "paths = exact_gp.sample_paths(2000, num_features=2048, dtype=torch.float32)\n"
        "obs = torch.randn(2000, 2, requires_grad=True)\n"
        "act, pid = torch.randn(2000, 1), torch.arange(2000)\n"
        "assert paths.rows_per_chunk < 2000  # the evaluation is chunked at this size\n"
        "paths(obs, act, pid).sum().backward()  # one-time costs (autograd, first touch) first"
    )
    growth = _peak_growth_in_fresh_process(setup, "paths(obs, act, pid).sum().backward()")
    assert growth < _EVAL_SCRATCH, growth / 2**20


@pytest.mark.parametrize("shared_basis", [False, True])
def test_chunked_evaluation_matches_one_chunk(exact_gp, test_inputs, shared_basis):
    obs, act = test_inputs
    paths = exact_gp.sample_paths(5, shared_basis=shared_basis)
    pid = torch.tensor([4, 0, 3, 1, 2, 4])

    def value_and_grad():
        o = obs.clone().requires_grad_()
        out = paths(o, act, pid)
        out.pow(2).sum().backward()
        return out.detach(), o.grad

    whole = value_and_grad()
    paths.rows_per_chunk = 4  # two chunks of 4 and 2 rows
    chunked = value_and_grad()
    for a, b in zip(whole, chunked, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_a_draw_over_budget_is_refused_before_allocating(exact_gp):
    with pytest.raises(ValueError, match=r"num_paths=4000, num_features=4096\) would need \d+ MiB"):
        exact_gp.sample_paths(4000, num_features=4096, max_memory=2**28)
    with pytest.raises(ValueError, match="Lower num_paths or num_features"):
        exact_gp.sample_paths(4000, num_features=4096, max_memory=2**28)
    growth, _ = _peak_growth(
        lambda: pytest.raises(ValueError, exact_gp.sample_paths, 10**6, num_features=4096)
    )
    assert growth < 2**20  # a draw of 10^6 paths (164 GB in float64) allocates nothing


def test_orthogonal_frequencies_are_standard_normal_rows():
    """Rows orthogonal within a block; over blocks, mean 0, covariance I, E|w|^2 = dim."""
    omega = orthogonal_gaussian((20000, 3), 3, dtype=torch.float64, generator=_gen(0))
    gram = omega @ omega.transpose(-1, -2)
    off_diagonal = gram - torch.diag_embed(gram.diagonal(dim1=-2, dim2=-1))
    assert off_diagonal.abs().max() < 1e-12
    rows = omega.reshape(-1, 3)
    se = (1 / rows.shape[0]) ** 0.5  # standard error of a mean of unit-variance numbers
    assert rows.mean(0).abs().max() < 4.5 * se
    cov = rows.T @ rows / rows.shape[0]
    assert (cov - torch.eye(3, dtype=torch.float64)).abs().max() < 4.5 * 2**0.5 * se
    sq_norms = rows.pow(2).sum(-1)  # chi-squared with 3 degrees of freedom: mean 3, var 6
    assert (sq_norms.mean() - 3).abs() < 4.5 * (6 / rows.shape[0]) ** 0.5


def _gen(seed):
    return torch.Generator().manual_seed(seed)
