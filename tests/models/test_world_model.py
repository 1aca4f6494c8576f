"""PathwiseWorldModel on the real fitted GP (``exact_gp`` of tests/models/conftest.py)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_safetraj.models.world_model import PathwiseWorldModel

F64 = torch.float64


def batch(shape, *, seed: int = 0, path_ids=None) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(*shape, 2, generator=g, dtype=F64) - 0.5
    act = torch.rand(*shape, 1, generator=g, dtype=F64) - 0.5
    path_id = torch.arange(4).expand(*shape).clone() if path_ids is None else path_ids
    return TensorDict(observation=obs, action=act, path_id=path_id, batch_size=shape)


def test_sample_mode_adds_each_rows_path_delta(exact_gp):
    wm = PathwiseWorldModel(exact_gp, num_paths=4)
    td = batch((3, 4))  # any batch shape; rows (i, j) follow path j
    out = wm(td.clone())["next", "observation"]
    delta = wm.paths(
        td["observation"].reshape(-1, 2), td["action"].reshape(-1, 1), td["path_id"].reshape(-1)
    ).reshape(3, 4, 2)
    torch.testing.assert_close(out, td["observation"] + delta)
    assert out.dtype == F64


def test_a_sample_is_bound_to_its_id_not_the_row(exact_gp):
    wm = PathwiseWorldModel(exact_gp, num_paths=4)
    td = batch((4,))
    out = wm(td.clone())["next", "observation"]
    perm = torch.tensor([2, 0, 3, 1])
    permuted = wm(td[perm].clone())["next", "observation"]
    torch.testing.assert_close(permuted, out[perm], rtol=1e-12, atol=1e-12)
    # different paths at the same input give different deltas
    same_input = batch((4,))
    same_input["observation"] = same_input["observation"][:1].expand(4, 2).clone()
    same_input["action"] = same_input["action"][:1].expand(4, 1).clone()
    nxt = wm(same_input)["next", "observation"]
    assert (nxt[1:] - nxt[:1]).abs().min() > 1e-6


def test_resample_draws_new_functions(exact_gp):
    wm = PathwiseWorldModel(exact_gp)
    assert wm.num_paths is None
    wm.resample(4)
    first = wm(batch((4,)))["next", "observation"]
    again = wm(batch((4,)))["next", "observation"]
    assert torch.equal(first, again)
    wm.resample(4)
    assert not torch.allclose(wm(batch((4,)))["next", "observation"], first)
    wm.resample(6)
    assert wm.num_paths == 6


def test_mean_mode_is_the_posterior_mean(exact_gp):
    wm = PathwiseWorldModel(exact_gp, mode="mean")
    td = batch((2, 4))
    mean, _ = exact_gp.predict(td["observation"], td["action"])
    torch.testing.assert_close(wm(td.clone())["next", "observation"], td["observation"] + mean)


@pytest.mark.parametrize("mode", ["sample", "mean"])
def test_pipeline_dtype(mode, exact_gp):
    wm = PathwiseWorldModel(exact_gp, num_paths=4, mode=mode, dtype=torch.float32)
    td = batch((4,)).apply(lambda x: x.float() if x.is_floating_point() else x)
    assert wm.dtype == torch.float32
    assert wm(td)["next", "observation"].dtype == torch.float32


@pytest.mark.parametrize("mode", ["sample", "mean"])
def test_differentiable_in_observation_and_action(mode, exact_gp):
    wm = PathwiseWorldModel(exact_gp, num_paths=4, mode=mode)
    td = batch((4,))

    def step(obs, act):
        return wm(TensorDict(observation=obs, action=act, path_id=td["path_id"], batch_size=[4]))[
            "next", "observation"
        ]

    obs = td["observation"].requires_grad_()
    act = td["action"].requires_grad_()
    assert torch.autograd.gradcheck(step, (obs, act))


def test_custom_keys(exact_gp):
    wm = PathwiseWorldModel(
        exact_gp, num_paths=4, in_keys=["x", "u", "i"], out_keys=[("next", "x")]
    )
    td = batch((4,))
    td = TensorDict(x=td["observation"], u=td["action"], i=td["path_id"], batch_size=[4])
    assert wm(td)["next", "x"].shape == (4, 2)


def test_state_dict_holds_the_draw(exact_gp):
    wm = PathwiseWorldModel(exact_gp, num_paths=4)
    other = PathwiseWorldModel(exact_gp, num_paths=4)
    other.load_state_dict(wm.state_dict())
    torch.testing.assert_close(
        other(batch((4,)))["next", "observation"], wm(batch((4,)))["next", "observation"]
    )


def test_errors(exact_gp):
    with pytest.raises(ValueError, match=r"mode must be one of \('sample', 'mean'\), got 'avg'"):
        PathwiseWorldModel(exact_gp, mode="avg")
    with pytest.raises(ValueError, match="num_paths must be a positive int, got 0"):
        PathwiseWorldModel(exact_gp, num_paths=0)
    with pytest.raises(ValueError, match=r"in_keys must be \[observation, action, path_id\]"):
        PathwiseWorldModel(exact_gp, in_keys=["observation", "action"])
    with pytest.raises(RuntimeError, match=r"call resample\(num_paths\)"):
        PathwiseWorldModel(exact_gp)(batch((4,)))


# -- PathwiseWorldModel: any DynamicsModel ------------------------------------------------
class _Recorder(torch.nn.Module):
    """TEST MOCK dynamics model: records sample_paths' arguments; paths add ``path_id``."""

    def __init__(self):
        super().__init__()
        self.register_buffer("scale", torch.ones((), dtype=F64))
        self.calls = []

    def predict(self, obs, act):
        return 2 * obs, torch.ones_like(obs)

    def sample_paths(self, num_paths, **kwargs):
        self.calls.append((num_paths, kwargs))

        class Paths(torch.nn.Module):
            num_paths = 0

            def forward(self, obs, act, path_id):
                return path_id[:, None].to(obs.dtype).expand_as(obs)

        paths = Paths()
        paths.num_paths = num_paths
        return paths


def test_pathwise_world_model_wraps_any_dynamics_model():
    model = _Recorder()
    wm = PathwiseWorldModel(model, num_paths=4, sample_kwargs={"num_features": 8})
    assert wm.dtype == F64  # from the model's buffer
    assert model.calls == [(4, {"dtype": F64, "num_features": 8})]
    td = batch((4,))
    out = wm(td.clone())["next", "observation"]
    torch.testing.assert_close(out, td["observation"] + torch.arange(4, dtype=F64)[:, None])
    wm.mode = "mean"
    torch.testing.assert_close(wm(td.clone())["next", "observation"], 3 * td["observation"])


def test_sample_kwargs_reach_the_gps_sampler(exact_gp):
    wm = PathwiseWorldModel(exact_gp, sample_kwargs={"num_features": 16, "shared_basis": True})
    assert wm.model is exact_gp and wm.sample_kwargs == {"num_features": 16, "shared_basis": True}
    paths = wm.resample(3)
    assert paths.num_paths == 3 and paths.shared_basis and paths.num_features == 16


def test_pathwise_world_model_refuses_a_model_without_the_interface():
    with pytest.raises(
        ValueError, match=r"the DynamicsModel protocol\); Linear has no predict, sample_paths"
    ):
        PathwiseWorldModel(torch.nn.Linear(2, 2))
    with pytest.raises(
        ValueError, match=r"PathwiseWorldModel.resample: num_paths must be a positive int, got True"
    ):
        PathwiseWorldModel(_Recorder()).resample(True)
