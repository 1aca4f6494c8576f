"""Greedy inducing inputs (pivoted Cholesky) against a direct Nystrom computation, and the
sparse GP that uses them against the exact GP."""

import pytest
import torch

from torchrl_safetraj.models import GPDynamics
from torchrl_safetraj.models._inducing import FAR, greedy_inducing
from torchrl_safetraj.models._kernel import correlation

from .conftest import toy_transitions


def _residual(x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """``diag(R_xx - R_xz R_zz^{-1} R_zx)`` on scaled inputs, computed directly."""
    if z.shape[0] == 0:
        return torch.ones(x.shape[0], dtype=x.dtype)
    r_zz = correlation(z, z)
    r_zx = correlation(z, x)
    return 1.0 - (r_zx * torch.linalg.solve(r_zz, r_zx)).sum(0)


def test_each_pick_is_the_input_of_largest_residual_variance():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(60, 3, generator=g, dtype=torch.float64)
    lengthscale = torch.tensor([[0.8, 1.5, 0.6], [2.0, 2.0, 2.0]], dtype=torch.float64)
    z = greedy_inducing(x, lengthscale, 8, tolerance=1e-9)
    for d in range(2):
        scaled = x / lengthscale[d]
        for j in range(8):
            expected = _residual(scaled, z[d, :j] / lengthscale[d]).argmax()
            assert torch.equal(z[d, j], x[expected]), (d, j)


def test_picks_stop_at_the_tolerance_and_the_rest_is_padding_far_apart():
    x = torch.tensor([[0.0], [1e-4], [0.0], [4.0], [4.0 + 1e-5]], dtype=torch.float64)
    z = greedy_inducing(x, torch.ones(1, 1, dtype=torch.float64), 4, tolerance=1e-6)
    picked = z[0, z[0, :, 0] < FAR / 2]
    assert torch.allclose(
        picked.flatten(), torch.tensor([0.0, 4.0], dtype=torch.float64), atol=1e-4
    )
    # the near-duplicates would explain < 1e-6 of the correlation
    padding = z[0, 2:]
    assert (padding >= FAR).all() and (padding.diff(dim=0) >= FAR).all()
    assert _residual(x, picked).max() <= 1e-6


def test_more_slots_than_inputs():
    x = torch.tensor([[0.0, 1.0], [2.0, -1.0]], dtype=torch.float64)
    z = greedy_inducing(x, torch.ones(3, 2, dtype=torch.float64), 5, tolerance=1e-9)
    assert z.shape == (3, 5, 2)
    assert sorted(z[0, :2, 0].tolist()) == [0.0, 2.0] and (z[:, 2:] >= FAR).all()


@pytest.fixture(scope="module")
def data():
    return toy_transitions(400, seed=3)


def test_greedy_sparse_gp_matches_the_exact_gp_to_a_fraction_of_the_noise(data):
    torch.manual_seed(0)
    exact = GPDynamics(2, 1, refine_iter=0, fit_subset_size=150).fit(data)
    torch.manual_seed(0)
    sparse = GPDynamics(
        2, 1, num_inducing=120, inducing="greedy", refine_iter=0, fit_subset_size=150
    ).fit(data)
    # the same hyper-parameters: the greedy GP fits them as the exact GP does
    assert torch.equal(sparse.lengthscale, exact.lengthscale)
    obs, act = data["observation"][:50], data["action"][:50]
    far_obs = torch.tensor([[3.0, -3.0]], dtype=torch.float64)
    far_act = torch.tensor([[2.0]], dtype=torch.float64)
    obs, act = torch.cat([obs, far_obs]), torch.cat([act, far_act])
    noise = exact.noise
    mean0, var0 = exact.predict(obs, act)
    mean, var = sparse.predict(obs, act)
    # at the data: the picks stop where a point would explain under 1 % of the noise variance
    assert ((var - var0)[:50].abs() / noise).max() < 0.01
    assert ((mean - mean0)[:50].abs() / noise.sqrt()).max() < 0.05
    # away from the data the Nystrom residual is not bounded by the picks: close, not exact
    assert torch.allclose(var[50:], var0[50:], rtol=0.02)
    assert ((mean - mean0)[50:].abs() / var0[50:].sqrt()).max() < 0.1
    # with fewer points than it picks, the check fails: it has power
    used = int((sparse.inducing_points[..., 0] < FAR / 2).sum(-1).min())
    small = GPDynamics(
        2, 1, num_inducing=used // 2, inducing="greedy", refine_iter=0, fit_subset_size=150
    ).fit(data)
    mean, var = small.predict(obs, act)
    assert ((var - var0)[:50].abs() / noise).max() > 0.01


def test_padding_changes_nothing_the_posterior_predicts(data):
    """(Its paths: tests/models/test_pathwise.py's Monte-Carlo test on ``greedy_gp``.)"""
    torch.manual_seed(0)
    gp = GPDynamics(2, 1, num_inducing=400, inducing="greedy", fit_subset_size=150).fit(data)
    used = (gp.inducing_points[..., 0] < FAR / 2).sum(-1)
    assert (used < 400).all()  # both outputs padded
    trimmed = GPDynamics(2, 1, num_inducing=int(used.max()), inducing="greedy")
    trimmed.load_state_dict(
        {**gp.state_dict(), "inducing_points": gp.inducing_points[:, : int(used.max())]}
    )
    obs, act = data["observation"][:20], data["action"][:20]
    for a, b in zip(gp.predict(obs, act), trimmed.predict(obs, act), strict=True):
        assert torch.allclose(a, b, rtol=1e-6, atol=1e-10)


def test_state_dict_round_trip_keeps_the_picks(data):
    gp = GPDynamics(2, 1, num_inducing=30, inducing="greedy").fit(data)
    fresh = GPDynamics(2, 1, num_inducing=30, inducing="greedy")
    fresh.load_state_dict(gp.state_dict())
    obs, act = data["observation"][:5], data["action"][:5]
    assert torch.equal(fresh.predict(obs, act)[0], gp.predict(obs, act)[0])
    assert "sparse, M=30 greedy" in repr(gp)


def test_bad_inducing_names_the_choices():
    with pytest.raises(ValueError, match=r"inducing must be one of \('learned', 'greedy'\)"):
        GPDynamics(2, 1, num_inducing=5, inducing="kmeans")
