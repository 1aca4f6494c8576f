"""The helpers every dynamics model shares: input checks and column statistics."""

import re

import pytest
import torch

from torchrl_safetraj.models.base import MIN_SCALE, column_statistics, model_inputs


def _inputs(observation, action, dtype=torch.float64):
    return model_inputs(
        observation, action, obs_dim=2, action_dim=1, dtype=dtype, owner="SomeModel"
    )


def test_model_inputs_concatenates_and_casts():
    obs, act = torch.randn(4, 3, 2), torch.randn(4, 3, 1)
    z = _inputs(obs, act)
    assert z.dtype == torch.float64 and z.shape == (4, 3, 3)
    assert torch.equal(z, torch.cat([obs, act], -1).double())


@pytest.mark.parametrize(
    "obs_shape, act_shape",
    [((4, 3), (4, 1)), ((4, 2), (4, 2)), ((4, 2), (4,))],
    ids=["observation", "action", "no action dimension"],
)
def test_model_inputs_rejects_a_wrong_last_dimension(obs_shape, act_shape):
    message = (
        "SomeModel: observation must be (*batch, 2) and action (*batch, 1), got "
        f"{obs_shape} and {act_shape}."
    )
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        _inputs(torch.zeros(obs_shape), torch.zeros(act_shape))


def test_model_inputs_rejects_batch_shapes_that_differ():
    with pytest.raises(
        ValueError,
        match=r"^SomeModel: observation and action batch shapes differ: \(4,\) vs \(5,\)",
    ):
        _inputs(torch.zeros(4, 2), torch.zeros(5, 1))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_column_statistics_are_the_mean_and_the_unbiased_std(dtype):
    g = torch.Generator().manual_seed(0)
    values = 3.0 * torch.randn(50, 4, generator=g, dtype=dtype) + torch.arange(4, dtype=dtype)
    shift, scale = column_statistics(values)
    assert shift.dtype == scale.dtype == dtype and shift.shape == scale.shape == (4,)
    torch.testing.assert_close(shift, values.mean(0))
    torch.testing.assert_close(scale, values.std(0, unbiased=True))
    assert not torch.allclose(scale, values.std(0, unbiased=False))


def test_column_statistics_without_centring_are_zero_and_the_root_mean_square():
    g = torch.Generator().manual_seed(1)
    values = torch.randn(30, 3, generator=g, dtype=torch.float64) + 2.0
    shift, scale = column_statistics(values, center=False)
    assert torch.equal(shift, torch.zeros(3, dtype=torch.float64))
    torch.testing.assert_close(scale, values.pow(2).mean(0).sqrt())
    assert (scale > values.std(0)).all()  # the offset counts: not the std


@pytest.mark.parametrize("center", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_a_constant_column_is_centred_not_scaled(center, dtype):
    values = torch.randn(20, 3, generator=torch.Generator().manual_seed(2), dtype=dtype)
    values[:, 1] = 0.0 if not center else -1.25  # the RMS of zeros, the std of a constant
    values[:, 2] = values[:, 2] * 0.5 * MIN_SCALE / values[:, 2].pow(2).mean().sqrt()  # below it
    shift, scale = column_statistics(values, center=center)
    assert scale[1] == 1.0 and scale[2] == 1.0
    assert scale[0] != 1.0
    if center:
        torch.testing.assert_close(shift[1], torch.tensor(-1.25, dtype=dtype))
