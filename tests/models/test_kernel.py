"""The one squared-exponential kernel (models/_kernel.py) and the fused forms tested against it.

The reference :func:`rbf` is checked against gpytorch's kernel and the difference form
``exp(-|a - b|^2 / 2)``; the pathwise evaluation's fused exponent (one GEMM, base 2) against
:func:`rbf`, values and Jacobian. The RBF policy's two-GEMM form is checked against :func:`rbf`
in tests/modules/test_rbf.py.
"""

from __future__ import annotations

import gpytorch
import pytest
import torch

from torchrl_safetraj.models._kernel import correlation, rbf, squared_distance
from torchrl_safetraj.models.pathwise import GPSamplePaths

F64 = torch.float64


def difference_form(a, b, outputscale):
    """``sigma_f^2 exp(-|a - b|^2 / 2)`` from the differences, no expansion."""
    return outputscale * torch.exp(-0.5 * (a.unsqueeze(-2) - b.unsqueeze(-3)).pow(2).sum(-1))


def test_rbf_matches_gpytorch_and_the_difference_form():
    torch.manual_seed(0)
    x, y = torch.randn(3, 7, 4, dtype=F64), torch.randn(3, 5, 4, dtype=F64)
    lengthscale = torch.rand(3, 1, 4, dtype=F64) + 0.5
    outputscale = torch.rand(3, dtype=F64) + 0.5
    kernel = gpytorch.kernels.ScaleKernel(
        gpytorch.kernels.RBFKernel(ard_num_dims=4, batch_shape=torch.Size([3])),
        batch_shape=torch.Size([3]),
    ).to(F64)
    kernel.base_kernel.lengthscale = lengthscale
    kernel.outputscale = outputscale
    ours = rbf(x / lengthscale, y / lengthscale, outputscale[:, None, None])
    torch.testing.assert_close(ours, kernel(x, y).to_dense(), rtol=1e-12, atol=1e-14)
    a, b = x / lengthscale, y / lengthscale
    scale = outputscale[:, None, None]
    torch.testing.assert_close(ours, difference_form(a, b, scale), rtol=1e-12, atol=1e-14)


def test_rbf_gradients_match_the_difference_form():
    torch.manual_seed(1)
    a = torch.randn(2, 6, 3, dtype=F64, requires_grad=True)
    b = torch.randn(2, 4, 3, dtype=F64, requires_grad=True)
    weights = torch.randn(2, 6, 4, dtype=F64)
    ours = torch.autograd.grad((rbf(a, b, 1.5) * weights).sum(), (a, b))
    theirs = torch.autograd.grad((difference_form(a, b, 1.5) * weights).sum(), (a, b))
    for g, h in zip(ours, theirs, strict=True):
        torch.testing.assert_close(g, h, rtol=1e-10, atol=1e-12)


def test_squared_distance_is_never_negative_and_the_exponent_floor_holds():
    a = 1e4 * torch.randn(50, 3, dtype=F64)
    assert (squared_distance(a, a) >= 0).all()
    assert (squared_distance(a, a).diagonal() <= 1e-6 * a.pow(2).sum(-1)).all()
    far = correlation(a[:1], a[:1] + 100.0, min_exponent=-600.0)
    assert far.item() == torch.tensor(-600.0, dtype=F64).exp().item()
    assert correlation(a[:1], a[:1] + 100.0).item() == 0.0  # exp(-15000) underflows


def update_only_paths(dtype, *, num_paths=3, num_support=9, obs_dim=2, action_dim=1):
    """Paths with no prior and no mean: ``delta_d = sum_s k(a_d(z), X_ds) w_dps``."""
    gen = torch.Generator().manual_seed(2)
    dim = obs_dim + action_dim
    options = {"dtype": dtype}
    input_scale = torch.rand(obs_dim, dim, generator=gen, **options) + 0.5
    input_shift = torch.randn(obs_dim, dim, generator=gen, **options)
    support = torch.randn(obs_dim, num_support, dim, generator=gen, **options)
    weights = torch.randn(obs_dim, num_paths, num_support, generator=gen, **options)
    paths = GPSamplePaths(
        input_scale=input_scale,
        input_shift=input_shift,
        support=support,
        update_weights=weights,
        basis=torch.zeros(num_paths, dim + 1, obs_dim * 4, **options),
        prior_weights=torch.zeros(num_paths, obs_dim, 4, **options),
        target_mean=torch.zeros(obs_dim, **options),
        action_dim=action_dim,
    )

    def reference(z, path_id):
        a = z.unsqueeze(0) * input_scale.unsqueeze(1) - input_shift.unsqueeze(1)  # (D, B, E)
        k = rbf(a.unsqueeze(2), support.unsqueeze(1), 1.0).squeeze(2)  # (D, B, S)
        return (k * weights[:, path_id]).sum(-1).T  # (B, D)

    return paths, reference


@pytest.mark.parametrize(("dtype", "tol"), [(F64, 1e-12), (torch.float32, 2e-5)])
def test_pathwise_fused_kernel_matches_rbf_values_and_jacobian(dtype, tol):
    paths, reference = update_only_paths(dtype)
    gen = torch.Generator().manual_seed(3)
    z = torch.randn(8, 3, generator=gen, dtype=dtype)
    path_id = torch.tensor([0, 1, 2, 2, 1, 0, 0, 1])
    obs, act = z[:, :2].clone().requires_grad_(), z[:, 2:].clone().requires_grad_()
    ours = paths(obs, act, path_id)
    z_ref = z.clone().requires_grad_()
    theirs = reference(z_ref, path_id)
    torch.testing.assert_close(ours, theirs, rtol=tol, atol=tol)
    torch.testing.assert_close(paths.bind(path_id)(obs, act), theirs, rtol=tol, atol=tol)
    cotangent = torch.randn(8, 2, generator=gen, dtype=dtype)
    grad_ours = torch.cat(torch.autograd.grad((ours * cotangent).sum(), (obs, act)), dim=-1)
    (grad_theirs,) = torch.autograd.grad((theirs * cotangent).sum(), z_ref)
    torch.testing.assert_close(grad_ours, grad_theirs, rtol=tol, atol=tol)
