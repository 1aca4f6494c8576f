"""Small fitted GP dynamics models shared by the model tests (float64)."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_safetraj.models import GPDynamics


def toy_transitions(n: int, *, noise_std: float = 0.05, seed: int = 0) -> TensorDict:
    """Transitions of a smooth 2-D system with a 1-D action, with observation noise."""
    g = torch.Generator().manual_seed(seed)
    obs = 2.0 * torch.rand(n, 2, generator=g, dtype=torch.float64) - 1.0
    act = 2.0 * torch.rand(n, 1, generator=g, dtype=torch.float64) - 1.0
    delta = torch.stack(
        [
            0.3 * torch.sin(2.0 * obs[:, 1]) + 0.2 * act[:, 0],
            -0.4 * torch.sin(obs[:, 0]) * obs[:, 1],
        ],
        dim=-1,
    )
    delta = delta + noise_std * torch.randn(n, 2, generator=g, dtype=torch.float64)
    return TensorDict(
        {"observation": obs, "action": act, ("next", "observation"): obs + delta}, batch_size=[n]
    )


@pytest.fixture(scope="session")
def toy_data():
    return toy_transitions(60)


def fit_exact_gp() -> GPDynamics:
    """The ``exact_gp`` fixture's model (also built in the memory tests' fresh processes)."""
    torch.manual_seed(0)
    return GPDynamics(2, 1).fit(toy_transitions(60))


@pytest.fixture(scope="session")
def exact_gp():
    return fit_exact_gp()


@pytest.fixture(scope="session")
def linear_mean_gp():
    torch.manual_seed(0)
    return GPDynamics(2, 1, mean="linear").fit(toy_transitions(60))


@pytest.fixture(scope="session")
def sparse_gp():
    torch.manual_seed(0)
    return GPDynamics(2, 1, num_inducing=15).fit(toy_transitions(150, seed=1))


@pytest.fixture(scope="session")
def greedy_gp():
    """A greedy sparse GP whose outputs picked different numbers of inputs: one is padded."""
    torch.manual_seed(0)
    return GPDynamics(2, 1, num_inducing=120, inducing="greedy").fit(toy_transitions(150, seed=1))


@pytest.fixture(scope="session")
def test_inputs(toy_data):
    """Three training inputs (near the data) and three far from it, ``(6, 2)`` and ``(6, 1)``."""
    near_obs, near_act = toy_data["observation"][:3], toy_data["action"][:3]
    far_obs = torch.tensor([[2.0, 2.0], [-2.5, 1.5], [3.0, -3.0]], dtype=torch.float64)
    far_act = torch.tensor([[1.5], [-2.0], [0.0]], dtype=torch.float64)
    return torch.cat([near_obs, far_obs]), torch.cat([near_act, far_act])
