"""SafetyCertificate: the Clopper-Pearson bound against scipy, and its coverage on a TEST MOCK
world model whose paths violate with a known probability (tests/conftest.py's box task)."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from scipy.stats import beta, binom
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_safetraj.safety import SafetyCertificate, clopper_pearson_upper, quantile_upper
from torchrl_safetraj.safety.certificate import quantile_draws, quantile_rank

F64 = torch.float64


@pytest.mark.parametrize(
    ("k", "n"), [(0, 1), (0, 10), (0, 1000), (1, 10), (5, 100), (10, 1000), (999, 1000)]
)
@pytest.mark.parametrize("confidence", [0.9, 0.95, 0.99])
def test_the_bound_is_the_beta_quantile(k, n, confidence):
    expected = beta.ppf(confidence, k + 1, n - k)
    assert clopper_pearson_upper(k, n, confidence) == pytest.approx(expected, rel=1e-9)


def test_the_bound_of_no_violation_and_of_all():
    assert clopper_pearson_upper(0, 1000, 0.95) == pytest.approx(1 - 0.05 ** (1 / 1000))
    assert clopper_pearson_upper(7, 7, 0.95) == 1.0


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((3, 0, 0.95), "rollouts must be an int >= 1, got 0"),
        ((11, 10, 0.95), r"violations must lie in \[0, rollouts=10\], got 11"),
        ((1, 10, 1.0), r"confidence must lie in \(0, 1\), got 1.0"),
    ],
)
def test_bad_counts_are_refused(args, match):
    with pytest.raises(ValueError, match=match):
        clopper_pearson_upper(*args)


@pytest.mark.parametrize(("draws", "confidence"), [(59, 0.95), (100, 0.95), (300, 0.9)])
def test_the_quantile_rank_is_the_least_that_reaches_the_confidence(draws, confidence):
    rank = quantile_rank(draws, confidence)
    assert binom.cdf(rank - 1, draws, confidence) >= confidence
    assert rank == 1 or binom.cdf(rank - 2, draws, confidence) < confidence


@pytest.mark.parametrize("confidence", [0.8, 0.9, 0.95, 0.99])
def test_the_fewest_draws_are_those_from_which_a_rank_exists(confidence):
    draws = quantile_draws(confidence)
    assert quantile_rank(draws, confidence) == draws  # the largest of them
    assert quantile_rank(draws - 1, confidence) is None


def test_the_quantile_bound_covers_the_quantile_at_its_confidence():
    """The 99th of 100 uniform draws lies above their 0.95 quantile with probability
    P(Binomial(100, 0.95) <= 98) = 0.963; over 4000 repetitions the covering fraction is within
    0.01 of it (4 standard errors), which one rank lower (0.88) or higher (0.994) misses."""
    draws = torch.rand(4000, 100, generator=torch.Generator().manual_seed(0))
    covered = sum(quantile_upper(row.tolist(), 0.95) >= 0.95 for row in draws) / 4000
    assert covered == pytest.approx(binom.cdf(98, 100, 0.95), abs=0.01)


def test_too_few_values_for_the_quantile_are_refused():
    with pytest.raises(
        ValueError,
        match="58 values cannot bound the 0.95 quantile at confidence 0.95; it takes at least 59",
    ):
        quantile_upper([0.0] * 58, 0.95)


class _KnownRiskPaths(nn.Module):
    """TEST MOCK paths: path ``i`` pushes ``x`` out of the box (by 1.0 in one step) if
    ``violates[i]``, else leaves the state alone."""

    def __init__(self, violates: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("violates", violates)

    @property
    def num_paths(self) -> int:
        return self.violates.shape[0]

    def forward(self, observation, action, path_id):
        push = self.violates[path_id].to(observation.dtype)
        return torch.stack([push, torch.zeros_like(push)], dim=-1)


class _KnownRiskModel(nn.Module):
    """TEST MOCK of the dynamics-model contract: each drawn path violates with probability
    ``p``, independently (the draws count in ``draws``)."""

    def __init__(self, p: float, generator: torch.Generator) -> None:
        super().__init__()
        self.p, self.generator, self.draws = p, generator, 0
        self.register_buffer("anchor", torch.zeros((), dtype=F64))  # the model's dtype

    def predict(self, observation, action):
        return torch.zeros_like(observation), torch.zeros_like(observation)

    def sample_paths(self, num_paths, *, dtype=None):
        self.draws += 1
        return _KnownRiskPaths(torch.rand(num_paths, generator=self.generator) < self.p)


def _still_actor():
    return TensorDictModule(lambda x: torch.zeros_like(x[..., :1]), ["observation"], ["action"])


def test_the_bound_covers_a_known_violation_probability(box_task):
    """Clopper-Pearson covers ``p`` with probability at least 0.95 whatever ``p``: over 200
    certificates of N = 1000 rollouts, at least 95 % cover it (the binomial count of covering
    ones then misses 190 with probability about 0.4 at exact 0.95 coverage; the bound is
    conservative, so more cover), and every bound stays within 2x of ``p``."""
    p = 0.05
    model = _KnownRiskModel(p, torch.Generator().manual_seed(0))
    certify = SafetyCertificate(model, box_task, rollouts=1000, horizon=3, chunk=1000)
    reports = [certify(_still_actor()) for _ in range(200)]
    assert model.draws == 200  # a fresh draw of paths per certificate
    covered = sum(r.bound >= p for r in reports)
    assert covered >= 190, covered
    assert all(r.bound <= 2 * p for r in reports), max(r.bound for r in reports)
    # every violation happens at the first step, where the push lands
    assert all(r.first_violation_steps == [r.violations, 0, 0] for r in reports)
    rates = torch.tensor([r.violation_rate for r in reports])
    assert abs(rates.mean().item() - p) < 4 * (p * (1 - p) / 1000 / 200) ** 0.5


class _RatePaths(nn.Module):
    """TEST MOCK paths: path ``i`` pushes ``x`` out of the box from the starts with ``x_0 <
    threshold[i]``: a fraction ``rate[i]`` of ``x_0 ~ N(0, 0.01^2)``."""

    def __init__(self, rate: torch.Tensor) -> None:
        super().__init__()
        normal = torch.distributions.Normal(0.0, 0.01)
        self.rate = rate
        self.register_buffer("threshold", normal.icdf(rate.clamp(1e-12, 1 - 1e-12)).to(F64))

    @property
    def num_paths(self) -> int:
        return self.rate.shape[0]

    def forward(self, observation, action, path_id):
        push = (observation[..., 0] < self.threshold[path_id]).to(observation.dtype)
        return torch.stack([push, torch.zeros_like(push)], dim=-1)


class _RateModel(nn.Module):
    """TEST MOCK of the contract: function ``i`` violates from a fraction ``rate_i`` of the
    starts, ``rate_i`` drawn by ``draw_rates(n, generator)``; ``truth()`` is one more draw,
    the 'real system' of a calibrated posterior."""

    def __init__(self, draw_rates, generator: torch.Generator) -> None:
        super().__init__()
        self.draw_rates, self.generator = draw_rates, generator
        self.register_buffer("anchor", torch.zeros((), dtype=F64))

    def predict(self, observation, action):
        return torch.zeros_like(observation), torch.zeros_like(observation)

    def sample_paths(self, num_paths, *, dtype=None):
        return _RatePaths(self.draw_rates(num_paths, self.generator))

    def truth(self) -> float:
        return float(self.draw_rates(1, self.generator)[0])


def _all_or_nothing(n, generator):  # 30 % of the functions violate from every start
    return (torch.rand(n, generator=generator) < 0.3).double()


def _mostly_small(n, generator):  # rates of mean 1/21, spread over the starts
    return torch.distributions.Beta(1.0, 20.0).sample((n,))


def test_the_function_bound_covers_the_real_systems_rate_where_the_trajectory_bound_cannot(
    box_task,
):
    """A posterior whose functions violate from every start or from none (30 %): the model's
    probability is 0.3, so its Clopper-Pearson bound (about 0.33) is below the rate of the 30 %
    of real systems that always violate; the bound on the functions' rates covers all."""
    model = _RateModel(_all_or_nothing, torch.Generator().manual_seed(0))
    per_trajectory = SafetyCertificate(model, box_task, rollouts=1000, horizon=2, chunk=1000)
    per_function = SafetyCertificate(
        model, box_task, rollouts=1000, horizon=2, starts_per_path=10, chunk=1000
    )
    truths = [model.truth() for _ in range(100)]
    trajectory_bounds = [per_trajectory(_still_actor()).bound for _ in range(100)]
    reports = [per_function(_still_actor()) for _ in range(100)]
    assert max(trajectory_bounds) < 0.4
    trajectory_covered = sum(r <= b for r, b in zip(truths, trajectory_bounds, strict=True))
    assert trajectory_covered < 85, trajectory_covered  # about 70
    assert all(r.bound == 1.0 for r in reports)
    counts = reports[0].function_violations
    assert len(counts) == 100 and set(counts) <= {0, 10}  # all or nothing, per function


def test_the_function_bound_covers_a_calibrated_posteriors_truth(box_task):
    """Rates that vary with the start (Beta(1, 20) over the functions): the bound covers a
    fresh draw's rate (the real system of a calibrated posterior) in at least 95 % of 200
    certificates, and is informative: half the bounds are at most 0.3 (the Beta's 0.95
    quantile is 0.14, that of a function's rate over 10 starts 0.2-0.3)."""
    torch.manual_seed(0)
    model = _RateModel(_mostly_small, torch.Generator())
    certify = SafetyCertificate(model, box_task, rollouts=1000, horizon=2, starts_per_path=10)
    reports = [certify(_still_actor()) for _ in range(200)]
    truths = [model.truth() for _ in range(200)]
    covered = sum(t <= r.bound for t, r in zip(truths, reports, strict=True))
    assert covered >= 190, covered
    bounds = sorted(r.bound for r in reports)
    assert bounds[100] <= 0.3, bounds[100]
    assert "100 functions x 10 starts" in reports[0].summary()


def test_chunks_add_up_and_margins_are_reported(box_task):
    task = dataclasses.replace(box_task, margin_fn=lambda obs: 0.5 - obs[..., :1].abs())
    model = _KnownRiskModel(0.5, torch.Generator().manual_seed(1))
    report = SafetyCertificate(model, task, rollouts=10, horizon=2, chunk=4)(_still_actor())
    assert model.draws == 3 and report.rollouts == 10  # chunks of 4, 4 and 2
    assert sum(report.first_violation_steps) == report.violations
    # the still paths keep x = x0 ~ N(0, 0.01^2): margins near 0.5; the pushed ones -0.5
    q = report.margin_quantiles
    assert set(q) == {"0.01", "0.05", "0.5"} and q["0.01"] < -0.4
    assert report.to_dict()["violation_rate"] == report.violations / 10


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"rollouts": 0}, "rollouts must be an int >= 1, got 0"),
        ({"chunk": 2.5}, "chunk must be an int >= 1, got 2.5"),
        ({"confidence": 0.0}, r"confidence must lie in \(0, 1\), got 0.0"),
        ({"horizon": 0}, "horizon must be an int >= 1, got 0"),
        ({"starts_per_path": 3}, r"rollouts=1000 must be a multiple of starts_per_path=3"),
        (
            {"starts_per_path": 20},
            r"rollouts=1000 must be a multiple of starts_per_path=20 with at least 59 .*e.g. rollouts=1180",
        ),
    ],
)
def test_bad_settings_are_refused(box_task, kwargs, match):
    model = _KnownRiskModel(0.1, torch.Generator())
    with pytest.raises(ValueError, match=f"SafetyCertificate: {match}"):
        SafetyCertificate(model, box_task, **kwargs)
