"""The paper's central claim (Sec. III-A, IV-A): sampled paths keep the time correlations.

Rollouts through pathwise samples must match exact sequential conditioning (each step conditioned
on the path's earlier draws), and both must differ from independent per-step marginal sampling.
"""

import gpytorch
import pytest
import torch
from tensordict import TensorDict

from torchrl_safetraj.models import GPDynamics
from torchrl_safetraj.models.reference import MarginalSampler, SequentialConditioningSampler

NUM_PATHS, HORIZON = 1000, 15


@pytest.fixture(scope="module")
def gap_gp():
    """1-D drift ``0.1 sin(x)`` observed away from x = 0, so the start x0 = 0 is uncertain."""
    g = torch.Generator().manual_seed(0)
    x = torch.cat([torch.linspace(-2.0, -0.8, 15), torch.linspace(0.8, 2.0, 15)]).double()[:, None]
    delta = 0.1 * torch.sin(x) + 0.005 * torch.randn(x.shape, generator=g, dtype=torch.float64)
    data = TensorDict(
        {"observation": x, "action": torch.zeros_like(x), ("next", "observation"): x + delta}, [30]
    )
    torch.manual_seed(0)
    return GPDynamics(1, 1).fit(data)


def _linear_drift(x):
    """Nearly linear deltas with the fixed point x = 1.5: the prior mean carries the motion."""
    return 0.3 - 0.2 * x + 0.02 * torch.sin(3.0 * x)


@pytest.fixture(scope="module")
def linear_mean_gp():
    """``mean="linear"`` on ``_linear_drift`` observed away from x = 0 (as ``gap_gp``)."""
    g = torch.Generator().manual_seed(0)
    x = torch.cat([torch.linspace(-1.0, -0.4, 8), torch.linspace(0.4, 2.5, 22)]).double()[:, None]
    delta = _linear_drift(x) + 0.002 * torch.randn(x.shape, generator=g, dtype=torch.float64)
    data = TensorDict(
        {"observation": x, "action": torch.zeros_like(x), ("next", "observation"): x + delta}, [30]
    )
    torch.manual_seed(0)
    return GPDynamics(1, 1, mean="linear").fit(data)


def _rollout(step, num_paths=NUM_PATHS, horizon=HORIZON):
    x = torch.zeros(num_paths, 1, dtype=torch.float64)
    u = torch.zeros_like(x)
    pid = torch.randperm(num_paths)  # rows are not bound to their position
    states, deltas = [x], []
    for _ in range(horizon):
        deltas.append(step(x, u, pid))
        x = x + deltas[-1]
        states.append(x)
    return torch.cat(states, -1), torch.cat(deltas, -1)


def _var_and_se(x):
    centred = x - x.mean()
    var = centred.pow(2).mean()
    return var, ((centred.pow(4).mean() - var**2) / x.numel()).sqrt()


def _assert_same_moments(path_states, seq_states):
    """Mean and variance of the states agree within 4 standard errors at steps 1, 5 and T."""
    for t in (1, 5, HORIZON):
        var_p, se_p = _var_and_se(path_states[:, t])
        var_s, se_s = _var_and_se(seq_states[:, t])
        assert (var_p - var_s).abs() < 4 * (se_p**2 + se_s**2).sqrt(), (t, var_p, var_s)
        mean_gap = (path_states[:, t].mean() - seq_states[:, t].mean()).abs()
        assert mean_gap < 4 * ((var_p + var_s) / NUM_PATHS).sqrt(), (t, mean_gap)


def _three_rollouts(gp):
    """``(states, deltas)`` of the pathwise, the exact sequential and the marginal sampler,
    after checking that the first two agree in their moments."""
    torch.manual_seed(1)
    path = _rollout(gp.sample_paths(NUM_PATHS))
    seq = _rollout(SequentialConditioningSampler(gp, NUM_PATHS))
    marg = _rollout(MarginalSampler(gp))
    _assert_same_moments(path[0], seq[0])
    return path, seq, marg


def test_pathwise_trajectories_match_exact_sequential_conditioning(gap_gp):
    (_, path_deltas), (seq_states, seq_deltas), (marg_states, marg_deltas) = _three_rollouts(gap_gp)

    # Consistent functions add nearly the same delta every step: the spread grows like t, not sqrt(t)
    var_s, _ = _var_and_se(seq_states[:, -1])
    var_m, _ = _var_and_se(marg_states[:, -1])
    assert var_m < 0.25 * var_s, (var_m, var_s)
    lag_corr = lambda d: torch.corrcoef(d[:, 1:3].T)[0, 1]  # noqa: E731
    assert lag_corr(path_deltas) > 0.9 and lag_corr(seq_deltas) > 0.9
    assert lag_corr(marg_deltas).abs() < 0.2


def test_samplers_add_the_linear_prior_mean(linear_mean_gp):
    _, (seq_states, _), (marg_states, _) = _three_rollouts(linear_mean_gp)
    # the prior mean moves x from 0 to 1.39 in T steps; a sampler that drops it stays near 0
    true_final = torch.zeros(1, dtype=torch.float64)
    for _ in range(HORIZON):
        true_final = true_final + _linear_drift(true_final)
    assert (seq_states[:, -1].mean() - true_final).abs() < 0.02, true_final
    assert (marg_states[:, -1].mean() - seq_states[:, -1].mean()).abs() < 0.01


def test_sequential_sampler_is_consistent_and_matches_marginals(gap_gp):
    sampler = SequentialConditioningSampler(gap_gp, 4000)
    x = torch.full((4000, 1), 0.3, dtype=torch.float64)
    u = torch.zeros_like(x)
    pid = torch.arange(4000)
    first = sampler(x, u, pid)
    mean, var = gap_gp.predict(x[:1], u[:1])
    assert (first.mean() - mean).abs() < 4 * (var / 4000).sqrt()
    assert (first.var() / var - 1).abs() < 4 * (2 / 4000) ** 0.5
    again = sampler(x, u, pid)  # the same function at the same input: only the jitter is left
    jitter_std = gpytorch.settings.cholesky_jitter.value(torch.float64) ** 0.5 * gap_gp.target_std
    assert (again - first).abs().max() < 5 * jitter_std
    assert 5 * jitter_std < 0.02 * var.sqrt()  # ... which is small against the marginal spread


def test_sequential_sampler_rejects_partial_batches(gap_gp):
    sampler = SequentialConditioningSampler(gap_gp, 4)
    with pytest.raises(ValueError, match="each of the 4 paths once"):
        sampler(torch.zeros(3, 1).double(), torch.zeros(3, 1).double(), torch.arange(3))
