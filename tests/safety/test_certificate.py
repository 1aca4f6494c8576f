"""SafetyCertificate: the Clopper-Pearson bound against scipy, and its coverage on a TEST MOCK
world model whose paths violate with a known probability (tests/conftest.py's box task)."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from scipy.stats import beta
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_safetraj.safety import SafetyCertificate, clopper_pearson_upper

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
    ],
)
def test_bad_settings_are_refused(box_task, kwargs, match):
    model = _KnownRiskModel(0.1, torch.Generator())
    with pytest.raises(ValueError, match=f"SafetyCertificate: {match}"):
        SafetyCertificate(model, box_task, **kwargs)
