"""FusedRollout against TorchRL's ``env.rollout`` of the same stack: the same TensorDict and,
through PILCOLoss, the same loss and gradient, on real GPs of both tasks."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import Compose, StepCounter, TransformedEnv

from torchrl_safetraj import (
    FusedRollout,
    GPDynamics,
    GradientDecay,
    PathwiseModelEnv,
    PathwiseWorldModel,
    PILCOLoss,
    RBFPolicy,
    SafetyRejection,
)
from torchrl_safetraj.tasks import get_task

T, P = 12, 6


def fitted_gp(task, *, dtype=torch.float64, n=60, seed=0):
    """A GP on ``n`` random transitions around the task's start: real paths, real scores."""
    g = torch.Generator().manual_seed(seed)
    obs = task.init_mean + task.operating_std.clamp_max(1.0) * torch.randn(
        n, task.obs_dim, generator=g
    )
    low, high = task.action_low, task.action_high
    act = low + (high - low) * torch.rand(n, task.action_dim, generator=g)
    noise = 0.05 * torch.randn(n, task.obs_dim, generator=g)
    nxt = obs + 0.1 * torch.tanh(obs) + 0.05 * act.sum(-1, keepdim=True) + noise
    data = TensorDict(observation=obs, action=act, batch_size=[n])
    data["next", "observation"] = nxt
    gp = GPDynamics(
        task.obs_dim, task.action_dim, mean="linear" if task.name == "panda" else "zero"
    )
    return gp.fit(data.to(torch.float64)), dtype


def make_stack(task_name, *, decay=None, pool=None, dtype=torch.float64):
    task = get_task(task_name)
    gp, dtype = fitted_gp(task, dtype=dtype)
    base = PathwiseModelEnv(
        PathwiseWorldModel(gp, sample_kwargs={"num_features": 32}, dtype=dtype),
        task=task,
        num_paths=P,
        pool_size=pool,
        resample_on_reset=pool is None,
    )
    transforms = [SafetyRejection(task.violation), *([GradientDecay(decay)] if decay else [])]
    env = TransformedEnv(base, Compose(*transforms))
    torch.manual_seed(1)
    policy = RBFPolicy.for_task(task, num_centers=8, init_weight_std=1.0).to(dtype)
    return task, env, TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])


def both(env, actor, horizon, start):
    """The fused rollout and TorchRL's, from the same random state (and the same pool)."""
    env.reset()  # a pool is drawn at the first reset only
    torch.manual_seed(7)
    fused = FusedRollout(env, actor).rollout(horizon, start.clone())
    torch.manual_seed(7)
    reference = env.rollout(
        horizon,
        actor,
        auto_reset=False,
        tensordict=env.reset(start.clone()),
        break_when_any_done=False,
    )
    return fused, reference


@pytest.mark.parametrize(
    ("task_name", "decay", "pool"),
    [("cartpole", None, None), ("cartpole", 0.8, 10), ("panda", None, None), ("panda", 0.9, 10)],
)
def test_the_rollout_is_torchrls_key_for_key_and_value_for_value(task_name, decay, pool):
    task, env, actor = make_stack(task_name, decay=decay, pool=pool)
    start = TensorDict(
        observation=task.initial_distribution(dtype=torch.float64).sample((P,)), batch_size=[P]
    )
    fused, reference = both(env, actor, T, start)
    assert fused.batch_size == reference.batch_size == (P, T)
    keys = set(reference.keys(True, True))
    assert set(fused.keys(True, True)) == keys and ("next", "violated") in keys
    for key in keys:
        a, b = fused.get(key), reference.get(key)
        assert a.dtype == b.dtype and a.shape == b.shape, key
        if a.is_floating_point():
            # float64 round-off: the bound paths sum k v in another order (|v| up to about 100)
            torch.testing.assert_close(
                a, b, rtol=1e-10, atol=1e-12, msg=lambda m, key=key: f"{key}: {m}"
            )
        else:
            assert torch.equal(a, b), key


def test_a_start_that_violates_stays_violated(box_task, make_linear_gp):
    gp = make_linear_gp([torch.zeros(2, 2, dtype=torch.float64)])
    env = TransformedEnv(
        PathwiseModelEnv(PathwiseWorldModel(gp), task=box_task, num_paths=2),
        SafetyRejection(box_task.violation),
    )
    actor = TensorDictModule(
        RBFPolicy(2, 1, num_centers=3, low=-0.1, high=0.1).double(), ["observation"], ["action"]
    )
    x0 = torch.tensor([[0.7, 0.0], [0.0, 0.0]], dtype=torch.float64)  # row 0 starts outside
    fused, reference = both(env, actor, 5, TensorDict(observation=x0, batch_size=[2]))
    assert (
        fused["next", "violated"][:, :, 0].tolist()
        == reference["next", "violated"][:, :, 0].tolist()
    )
    assert fused["next", "violated"][0].all() and fused["violated"][0].all()


@pytest.mark.parametrize("mode", ["rejection", "penalty", "none"])
@pytest.mark.parametrize("task_name", ["cartpole", "panda"])
def test_the_loss_and_its_gradient_are_the_torchrl_rollouts(task_name, mode):
    task, env, actor = make_stack(task_name, decay=0.9)
    start = TensorDict(
        observation=task.initial_distribution(dtype=torch.float64).sample((P,)), batch_size=[P]
    )
    results = []
    for rollout in ("fused", "env"):
        loss = PILCOLoss(actor, env, horizon=T, mode=mode, rollout=rollout)
        assert loss.rollout == rollout
        actor.zero_grad()
        torch.manual_seed(3)
        out = loss(start.clone())
        out["loss_objective"].backward()
        grads = torch.cat([p.grad.flatten() for p in actor.parameters() if p.grad is not None])
        results.append((out, grads))
    (fused, fused_grad), (reference, reference_grad) = results
    for key in reference.keys():
        torch.testing.assert_close(fused[key], reference[key], rtol=1e-10, atol=1e-12)
    assert reference_grad.abs().max() > 0
    torch.testing.assert_close(fused_grad, reference_grad, rtol=1e-8, atol=1e-12)


def test_the_redraws_of_rejection_are_the_torchrl_rollouts(box_task, make_linear_gp):
    # draw 0 violates on every path, draw 1 on none: the loss must redraw once either way
    far, still = (
        torch.full((3, 2), 0.2, dtype=torch.float64),
        torch.zeros(3, 2, dtype=torch.float64),
    )
    counts = []
    for rollout in ("fused", "env"):
        gp = make_linear_gp([far, still])
        env = TransformedEnv(
            PathwiseModelEnv(PathwiseWorldModel(gp), task=box_task, num_paths=3),
            SafetyRejection(box_task.violation),
        )
        torch.manual_seed(0)
        actor = TensorDictModule(
            RBFPolicy(2, 1, num_centers=3, low=-0.1, high=0.1).double(), ["observation"], ["action"]
        )
        out = PILCOLoss(actor, env, horizon=8, rollout=rollout)()
        counts.append((float(out["resample_attempts"]), float(out["num_kept"]), gp.draws))
    assert counts[0] == counts[1] == (1.0, 3.0, 2)


def test_an_actor_reading_the_path_id_is_called_on_a_tensordict(box_task, make_linear_gp):
    gp = make_linear_gp([torch.zeros(3, 2, dtype=torch.float64)])
    env = TransformedEnv(
        PathwiseModelEnv(PathwiseWorldModel(gp), task=box_task, num_paths=3),
        SafetyRejection(box_task.violation),
    )
    actor = TensorDictModule(
        lambda obs, path_id: 0.01 * path_id.to(obs.dtype).unsqueeze(-1).expand(-1, 1),
        in_keys=["observation", "path_id"],
        out_keys=["action"],
    )
    x0 = TensorDict(observation=torch.zeros(3, 2, dtype=torch.float64), batch_size=[3])
    fused, reference = both(env, actor, 4, x0)
    assert torch.equal(fused["action"], reference["action"])
    assert fused["action"][:, 0, 0].tolist() == [0.0, 0.01, 0.02]


def test_a_stack_it_cannot_run_is_named_and_auto_falls_back(box_task, make_linear_gp):
    gp = make_linear_gp([torch.zeros(3, 2, dtype=torch.float64)])
    env = TransformedEnv(
        PathwiseModelEnv(PathwiseWorldModel(gp), task=box_task, num_paths=3),
        Compose(SafetyRejection(box_task.violation), StepCounter()),
    )
    actor = TensorDictModule(
        RBFPolicy(2, 1, num_centers=3, low=-0.1, high=0.1).double(), ["observation"], ["action"]
    )
    with pytest.raises(ValueError, match="the transform StepCounter; roll it out with env.rollout"):
        FusedRollout(env, actor)
    with pytest.raises(ValueError, match="rollout='fused' cannot run this stack: the transform"):
        PILCOLoss(actor, env, horizon=4, rollout="fused")
    assert PILCOLoss(actor, env, horizon=4).rollout == "env"
    terminating = TransformedEnv(env.base_env, SafetyRejection(box_task.violation, terminate=True))
    assert "terminate=True" in FusedRollout.unsupported(terminating, actor)
    reader = TensorDictModule(lambda v: v, in_keys=["violated"], out_keys=["action"])
    assert "may read only" in FusedRollout.unsupported(env.base_env, reader)
    with pytest.raises(ValueError, match="rollout must be one of"):
        PILCOLoss(actor, env, horizon=4, rollout="compiled")


def test_a_policy_that_fails_to_compile_runs_eagerly_with_one_warning(monkeypatch):
    import torchrl_safetraj.envs.fused_rollout as fused_rollout

    def broken_compile(module, **kwargs):  # TEST MOCK of a compiler that cannot build
        def call(*args):
            raise RuntimeError("no C++ compiler\nsecond line")

        return call

    monkeypatch.setattr(fused_rollout.torch, "compile", broken_compile)
    task, env, actor = make_stack("cartpole")
    start = TensorDict(
        observation=task.initial_distribution(dtype=torch.float64).sample((P,)), batch_size=[P]
    )
    loss = PILCOLoss(actor, env, horizon=T, compile_policy=True)
    with pytest.warns(
        RuntimeWarning,
        match=r"compile of RBFPolicy failed \(RuntimeError: no C\+\+ compiler\); it runs eagerly",
    ):
        torch.manual_seed(3)
        out = loss(start.clone())
    reference = PILCOLoss(actor, env, horizon=T, rollout="env")
    torch.manual_seed(3)
    assert torch.equal(out["loss_objective"], reference(start.clone())["loss_objective"])
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once: later calls are eager and silent
        loss(start.clone())


def test_the_compiled_policy_gives_the_loss_and_gradient_to_float32_round_off():
    task, env, actor = make_stack("cartpole", dtype=torch.float32)
    start = TensorDict(
        observation=task.initial_distribution(dtype=torch.float32).sample((P,)), batch_size=[P]
    )
    results = []
    for kwargs in ({"compile_policy": True}, {"rollout": "env"}):
        loss = PILCOLoss(actor, env, horizon=T, mode="penalty", **kwargs)
        actor.zero_grad()
        torch.manual_seed(3)
        out = loss(start.clone())
        out["loss_objective"].backward()
        results.append(
            (out["loss_objective"], torch.cat([p.grad.flatten() for p in actor.parameters()]))
        )
    (compiled, compiled_grad), (reference, reference_grad) = results
    torch.testing.assert_close(compiled, reference, rtol=1e-5, atol=1e-6)
    assert reference_grad.abs().max() > 1e-3
    torch.testing.assert_close(
        compiled_grad, reference_grad, rtol=1e-4, atol=1e-5 * reference_grad.abs().max().item()
    )
