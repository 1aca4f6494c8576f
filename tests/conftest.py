"""Shared TEST MOCKS for the component tests (never used by the package).

``LinearGP`` stands in for :class:`~torchrl_safetraj.models.gp.GPDynamics` with known
outputs: every "function sample" is the linear map ``delta = A x + B u + offset[path]``,
so imagined trajectories are known in closed form. ``box_task`` is a small 2-D task
(a double integrator with the constraint ``|x| < 0.5``) built from the real
:class:`~torchrl_safetraj.tasks.base.Task`.
"""

from __future__ import annotations

import pytest
import torch
from torch import Tensor, nn

from torchrl_safetraj.tasks.base import Task

DT = 0.1


class LinearPaths(nn.Module):
    """TEST MOCK of the object ``GPDynamics.sample_paths`` returns: linear paths."""

    def __init__(self, A: Tensor, B: Tensor, offsets: Tensor) -> None:
        super().__init__()
        self.register_buffer("A", A)
        self.register_buffer("B", B)
        self.register_buffer("offsets", offsets)

    @property
    def num_paths(self) -> int:
        return self.offsets.shape[0]

    def forward(self, observation: Tensor, action: Tensor, path_id: Tensor) -> Tensor:
        return observation @ self.A.T + action @ self.B.T + self.offsets[path_id]


class LinearGP(nn.Module):
    """TEST MOCK of ``GPDynamics``: mean ``A x + B u``; draw ``k`` has path offsets
    ``offsets[k]`` (the last one repeats), each ``(P, D)``; ``draws`` counts the draws."""

    def __init__(self, A: Tensor, B: Tensor, offsets: list[Tensor]) -> None:
        super().__init__()
        self.A, self.B, self.offsets = A, B, offsets
        self.obs_dim, self.action_dim = B.shape
        self.draws = 0

    @property
    def dtype(self) -> torch.dtype:
        return self.A.dtype

    def predict(self, obs: Tensor, act: Tensor) -> tuple[Tensor, Tensor]:
        return obs @ self.A.T + act @ self.B.T, torch.ones_like(obs)

    def sample_paths(self, num_paths: int, **kwargs) -> LinearPaths:
        offsets = self.offsets[min(self.draws, len(self.offsets) - 1)]
        assert offsets.shape[0] == num_paths, "test mock: offsets sized for another P"
        self.draws += 1
        return LinearPaths(self.A, self.B, offsets)


def double_integrator(dtype: torch.dtype = torch.float64) -> tuple[Tensor, Tensor]:
    """``x' = x + dt v``, ``v' = v + dt u`` as delta maps ``A``, ``B``."""
    A = torch.tensor([[0.0, DT], [0.0, 0.0]], dtype=dtype)
    B = torch.tensor([[0.0], [DT]], dtype=dtype)
    return A, B


@pytest.fixture
def make_linear_gp():
    """Factory ``make_linear_gp(offsets, *, dynamics=True)``: offsets as a list of ``(P, 2)``
    tensors (one per draw); ``dynamics=False`` zeroes ``A`` and ``B`` (pure drifts)."""

    def make(offsets: list[Tensor], *, dynamics: bool = True) -> LinearGP:
        A, B = double_integrator(offsets[0].dtype)
        if not dynamics:
            A, B = torch.zeros_like(A), torch.zeros_like(B)
        return LinearGP(A, B, offsets)

    return make


@pytest.fixture
def box_task() -> Task:
    """TEST MOCK task: state ``[x, v]``, force ``u in [-1, 1]``, target ``x = 0.3``,
    violation ``|x| >= 0.5``, Gaussian penalty bumps at ``x = +-0.5``."""

    def target_distance(obs: Tensor) -> Tensor:
        return obs[..., :1] - 0.3

    def penalty(obs: Tensor) -> Tensor:
        x = obs[..., :1]
        return -(torch.exp(-0.5 * (x - 0.5) ** 2 / 0.01) + torch.exp(-0.5 * (x + 0.5) ** 2 / 0.01))

    def violation(obs: Tensor) -> Tensor:
        return obs[..., :1].abs() >= 0.5

    return Task(
        name="box",
        obs_dim=2,
        action_dim=1,
        action_low=torch.tensor([-1.0]),
        action_high=torch.tensor([1.0]),
        dt=DT,
        horizon=20,
        init_mean=torch.zeros(2),
        init_std=torch.full((2,), 0.01),
        target_distance=target_distance,
        reward_width=0.25,
        penalty_fn=penalty,
        violation_fn=violation,
        success_tolerance=0.05,
    )
