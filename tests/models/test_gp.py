"""GPDynamics: fitting (Eq. 4), prediction (Eqs. 5-6), state and input validation."""

import copy

import pytest
import torch
from tensordict import TensorDict

from torchrl_safetraj.models import GPDynamics
from torchrl_safetraj.models._fit_strategy import raw_hyperparameters

from .conftest import toy_transitions


def test_predict_interpolates_training_targets(exact_gp, toy_data):
    mean, var = exact_gp.predict(toy_data["observation"], toy_data["action"])
    delta = toy_data["next", "observation"] - toy_data["observation"]
    residual = (mean - delta).pow(2).mean(0).sqrt()
    # the data carry noise of std 0.05; a good fit leaves residuals of about that size
    assert (residual < 0.08).all() and (residual > 0.02).all(), residual
    assert (exact_gp.noise.sqrt() - 0.05).abs().max() < 0.025, exact_gp.noise.sqrt()
    assert mean.shape == var.shape == (60, 2) and (var > 0).all()


def test_predict_batch_shape_and_gradient(exact_gp):
    obs = torch.randn(3, 4, 2, dtype=torch.float64, requires_grad=True)
    act = torch.randn(3, 4, 1, dtype=torch.float64)
    mean, var = exact_gp.predict(obs, act)
    assert mean.shape == var.shape == (3, 4, 2)
    mean.sum().backward()
    assert torch.isfinite(obs.grad).all() and obs.grad.abs().sum() > 0


def test_fit_recovers_known_lengthscales():
    """Data drawn from a GP with length-scales (0.6, 2.5): the fit must find them."""
    torch.manual_seed(0)
    n, true_ls = 300, torch.tensor([0.6, 2.5], dtype=torch.float64)
    z = 6.0 * torch.rand(n, 2, dtype=torch.float64) - 3.0
    a = z / true_ls
    gram = torch.exp(-0.5 * torch.cdist(a, a).pow(2)) + 1e-8 * torch.eye(n, dtype=torch.float64)
    f = torch.linalg.cholesky(gram) @ torch.randn(n, dtype=torch.float64)
    y = f + 0.01 * torch.randn(n, dtype=torch.float64)
    obs, act = z[:, :1], z[:, 1:]
    data = TensorDict(
        {"observation": obs, "action": act, ("next", "observation"): obs + y[:, None]}, [n]
    )
    fitted = GPDynamics(1, 1).fit(data).lengthscale[0]
    assert ((fitted - true_ls).abs() / true_ls).max() < 0.2, fitted


def test_refit_warm_starts_and_matches_a_cold_fit():
    data = toy_transitions(80, seed=3)
    torch.manual_seed(0)
    warm = GPDynamics(2, 1).fit(data[:40]).fit(data)
    cold = GPDynamics(2, 1).fit(data)
    obs, act = data["observation"][:10], data["action"][:10]
    assert torch.allclose(warm.predict(obs, act)[0], cold.predict(obs, act)[0], atol=5e-3)
    assert warm.num_data == 80


def test_sparse_gp_approaches_exact_gp_with_enough_inducing_points():
    data = toy_transitions(100, seed=2)
    torch.manual_seed(0)
    exact = GPDynamics(2, 1).fit(data)
    sparse = GPDynamics(2, 1, num_inducing=40).fit(data)
    obs, act = data["observation"], data["action"]
    exact_mean, exact_var = exact.predict(obs, act)
    sparse_mean, sparse_var = sparse.predict(obs, act)
    assert (sparse_mean - exact_mean).abs().max() < 0.02
    assert sparse.inducing_points.shape == (2, 40, 3)


@pytest.mark.parametrize("num_inducing", [None, 10])
def test_state_dict_round_trip_into_a_fresh_model(num_inducing, toy_data):
    torch.manual_seed(0)
    gp = GPDynamics(2, 1, num_inducing=num_inducing).fit(toy_data)
    fresh = GPDynamics(2, 1, num_inducing=num_inducing)
    fresh.load_state_dict(gp.state_dict())
    obs, act = toy_data["observation"][:5], toy_data["action"][:5]
    for a, b in zip(gp.predict(obs, act), fresh.predict(obs, act), strict=True):
        assert torch.equal(a, b)
    gen = lambda: torch.Generator().manual_seed(7)  # noqa: E731
    pid = torch.arange(5)
    assert torch.equal(
        gp.sample_paths(5, generator=gen())(obs, act, pid),
        fresh.sample_paths(5, generator=gen())(obs, act, pid),
    )


def _bad(data, key, value):
    data = data.clone()
    data.set(key, value)
    return data


@pytest.mark.parametrize(
    "make_bad, error, match",
    [
        (lambda d: d.exclude("action"), ValueError, "missing the key 'action'"),
        (
            lambda d: d.exclude(("next", "observation")),
            ValueError,
            r"missing the key \('next', 'observation'\)",
        ),
        (
            lambda d: _bad(d, "observation", torch.full_like(d["observation"], float("nan"))),
            ValueError,
            "'observation' contains NaN or inf",
        ),
        (
            lambda d: _bad(
                d, ("next", "observation"), torch.full_like(d["observation"], float("inf"))
            ),
            ValueError,
            r"\('next', 'observation'\) contains NaN or inf",
        ),
        (
            lambda d: TensorDict({**d.to_dict(), "action": torch.zeros(60, 2)}, [60]),
            ValueError,
            r"'action' must have shape \(\*batch, 1\)",
        ),
        (lambda d: d[:1], ValueError, "at least 2 transitions, got 1"),
        (lambda d: d["observation"], ValueError, "expects a TensorDict"),
    ],
)
def test_bad_fit_data_raises_and_leaves_the_model_unchanged(
    exact_gp, toy_data, make_bad, error, match
):
    gp = copy.deepcopy(exact_gp)
    before = {k: v.clone() for k, v in gp.state_dict().items()}
    with pytest.raises(error, match=match):
        gp.fit(make_bad(toy_data))
    after = gp.state_dict()
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_unfitted_model_and_bad_arguments():
    with pytest.raises(RuntimeError, match="not fitted yet: call fit"):
        GPDynamics(2, 1).sample_paths(3)
    with pytest.raises(ValueError, match="num_inducing must be a positive integer"):
        GPDynamics(2, 1, num_inducing=0)


def test_predict_rejects_mismatched_inputs(exact_gp):
    with pytest.raises(ValueError, match=r"observation must be \(\*batch, 2\)"):
        exact_gp.predict(torch.zeros(3, 3), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="batch shapes differ"):
        exact_gp.predict(torch.zeros(3, 2), torch.zeros(4, 1))


def test_fit_is_robust_on_noise_free_data():
    """Noise-free deltas drive the noise to its floor; the line search must not fail there.

    Before infeasible trial points scored +inf, 4 of these 10 seeds raised a NanError.
    """
    for seed in range(10):
        torch.manual_seed(seed)
        obs = torch.randn(40, 2, dtype=torch.float64)
        act = torch.randn(40, 1, dtype=torch.float64)
        nxt = obs + 0.1 * torch.sin(obs) + 0.05 * act
        data = TensorDict({"observation": obs, "action": act, ("next", "observation"): nxt}, [40])
        gp = GPDynamics(2, 1).fit(data)
        mean, _ = gp.predict(obs, act)
        assert (mean - (nxt - obs)).abs().max() < 1e-3, seed


def _drifting_data(n: int = 40) -> TensorDict:
    """Deltas of ``0.5 + 0.1 sin(x)`` for x in [-1, 1]: a constant drift plus a small function."""
    obs = torch.linspace(-1.0, 1.0, n, dtype=torch.float64)[:, None]
    act = torch.zeros_like(obs)
    nxt = obs + 0.5 + 0.1 * torch.sin(obs)
    return TensorDict({"observation": obs, "action": act, ("next", "observation"): nxt}, [n])


@pytest.mark.parametrize("center_targets, far_mean", [(False, 0.0), (True, 0.5)])
def test_prior_mean_far_from_the_data(center_targets, far_mean):
    """The paper's m = 0 reverts to "no change" far away; centring reverts to the data mean."""
    torch.manual_seed(0)
    gp = GPDynamics(1, 1, center_targets=center_targets).fit(_drifting_data())
    near, _ = gp.predict(torch.tensor([[0.0]], dtype=torch.float64), torch.zeros(1, 1).double())
    far, _ = gp.predict(torch.tensor([[40.0]], dtype=torch.float64), torch.zeros(1, 1).double())
    assert abs(near.item() - 0.5) < 1e-3
    assert abs(far.item() - far_mean) < 1e-3


def _noise_transitions(n: int) -> TensorDict:
    """Deltas of pure noise on 8-D states and 2-D actions (seeded)."""
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(n, 8, dtype=torch.float64, generator=g)
    act = torch.randn(n, 2, dtype=torch.float64, generator=g)
    nxt = obs + torch.randn(n, 8, dtype=torch.float64, generator=g)
    return TensorDict({"observation": obs, "action": act, ("next", "observation"): nxt}, [n])


def test_lengthscales_stay_above_the_floor_on_noise_targets():
    """30 points of pure noise in 10 dimensions: without a floor the length-scales collapse."""
    torch.manual_seed(0)
    gp = GPDynamics(8, 2, min_lengthscale=0.1).fit(_noise_transitions(30))
    assert (gp._normalised_lengthscale() >= 0.1).all()
    paths = gp.sample_paths(4, dtype=torch.float32)
    x = torch.randn(4, 8, requires_grad=True)
    paths(x, torch.randn(4, 2), torch.arange(4)).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_refit_with_lengthscales_at_their_floor():
    """A warm start from length-scales sitting on the floor must stay inside the constraint."""
    torch.manual_seed(0)
    data = _noise_transitions(60)
    gp = GPDynamics(8, 2).fit(data[:30])
    with torch.no_grad():  # put every length-scale on the floor
        gp.covar_module.base_kernel.raw_lengthscale.fill_(-100.0)
    assert torch.allclose(gp._normalised_lengthscale(), torch.tensor(0.1).double())
    gp.fit(data)  # raised "out of bounds of its current constraints" before
    assert (gp._normalised_lengthscale() >= 0.1).all()


def _sine_or_noise_transitions(n: int, seed: int, *, pure_noise: bool) -> TensorDict:
    """Output 0 is linear in the action; output 1 is ``0.3 sin(2 x_0)``, or noise of the
    same size; observation noise std 0.01 on both."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(n, 2, generator=g, dtype=torch.float64) * 6 - 3
    act = torch.rand(n, 1, generator=g, dtype=torch.float64) * 2 - 1
    if pure_noise:
        second = 0.3 * torch.randn(n, generator=g, dtype=torch.float64)
    else:
        second = 0.3 * torch.sin(2 * obs[:, 0])
    delta = torch.stack([0.1 * act[:, 0], second], -1)
    delta = delta + 0.01 * torch.randn(n, 2, generator=g, dtype=torch.float64)
    return TensorDict(
        {"observation": obs, "action": act, ("next", "observation"): obs + delta}, [n]
    )


@pytest.mark.parametrize("num_inducing", [None, 60])
def test_refit_leaves_a_local_optimum_of_the_warm_start(num_inducing):
    """Warm-started from a fit on noise, L-BFGS stays in a local optimum for output 1 (the
    exact GP: short length-scales on every input; the sparse GP: all noise); the restart
    finds the sine and its noise."""
    torch.manual_seed(0)
    noise, clean = (
        _sine_or_noise_transitions(100, 1, pure_noise=True),
        _sine_or_noise_transitions(200, 2, pure_noise=False),
    )
    fits = {}
    for restart in (False, True):
        gp = GPDynamics(2, 1, restart=restart, num_inducing=num_inducing)
        fits[restart] = gp.fit(noise).fit(clean)
    test = _sine_or_noise_transitions(200, 3, pure_noise=False)
    obs, act = test["observation"], test["action"]
    true = test["next", "observation"] - obs
    error = {r: (gp.predict(obs, act)[0] - true).pow(2).mean(0).sqrt() for r, gp in fits.items()}
    restarted = fits[True]
    assert restarted.lengthscale[1, 1:].min() > 10.0  # only x_0 matters to the sine
    assert error[True][1] < 0.015 < 2 * 0.015 < error[False][1], error
    assert error[True][0] < 0.015, error
    assert 0.5e-4 < restarted.noise[1] < 2e-4, restarted.noise  # the true variance is 1e-4


def test_refit_keeps_the_better_start_of_every_output():
    """Each output's loss after a restarted refit is the lower of the two starts' losses."""
    torch.manual_seed(0)
    noise = _sine_or_noise_transitions(100, 1, pure_noise=True)
    clean = _sine_or_noise_transitions(200, 2, pure_noise=False)
    losses = {}
    for name, gp in {
        "warm": GPDynamics(2, 1, restart=False).fit(noise),
        "both": GPDynamics(2, 1).fit(noise),
        "cold": GPDynamics(2, 1),
    }.items():
        gp.fit(clean)
        x = (gp.train_inputs - gp.input_mean) / gp.input_std
        y = ((gp.train_targets - gp.target_mean) / gp.target_std).T
        raw = raw_hyperparameters(gp.covar_module, gp.likelihood)
        losses[name] = gp._staged_fit().output_losses(x, y, raw, None)
    best = torch.minimum(losses["warm"], losses["cold"])
    assert torch.allclose(losses["both"], best, atol=1e-6), losses
    assert (losses["warm"] - losses["cold"]).abs().max() > 0.1  # the starts differ
