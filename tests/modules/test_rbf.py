"""RBFPolicy (Eq. 9) and PILCO's saturation, against independent loop references."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_safetraj.models._kernel import rbf
from torchrl_safetraj.modules.rbf import RBFPolicy, saturate
from torchrl_safetraj.tasks import get_task

F64 = torch.float64


@torch.no_grad()
def reference(policy: RBFPolicy, obs: torch.Tensor) -> torch.Tensor:
    """Eq. 9 written out with loops (``omega_i = weights_i / sqrt(N_c)``), then g."""
    phi = obs if policy.features is None else policy.features(obs)
    out = torch.empty(obs.shape[0], policy.action_dim, dtype=obs.dtype)
    for b in range(obs.shape[0]):
        for u in range(policy.action_dim):
            z = 0.0
            for i in range(policy.num_centers):
                d = (phi[b] - policy.centers[u, i]) / policy.lengthscale[u]
                omega = policy.weights[u, i] / math.sqrt(policy.num_centers)
                z = z + omega * torch.exp(-0.5 * (d * d).sum())
            sat = (9 * math.sin(z) + math.sin(3 * z)) / 8
            out[b, u] = policy.action_loc[u] + policy.action_scale[u] * sat
    return out


def make_policy(**kwargs) -> RBFPolicy:
    torch.manual_seed(0)
    policy = RBFPolicy(3, 2, num_centers=5, low=[-2.0, 0.0], high=[2.0, 1.0], **kwargs).double()
    with torch.no_grad():
        policy.weights.normal_(0.0, 2.0)
        policy.raw_lengthscale.uniform_(-1.0, 1.0)
    return policy


def test_matches_loop_reference():
    policy = make_policy()
    obs = torch.randn(4, 3, dtype=F64)
    torch.testing.assert_close(policy(obs), reference(policy, obs))


def test_matches_loop_reference_with_features():
    policy = make_policy(features=lambda x: torch.cat([x, torch.sin(x[..., :1])], -1))
    assert policy.centers.shape == (2, 5, 4)
    obs = torch.randn(4, 3, dtype=F64)
    torch.testing.assert_close(policy(obs), reference(policy, obs))


@pytest.mark.parametrize(("dtype", "tol"), [(F64, 1e-12), (torch.float32, 1e-5)])
def test_the_two_gemm_kernels_match_the_reference_kernel(dtype, tol):
    """``RBFPolicy.kernels`` (the fused form) against ``models._kernel.rbf``, values and the
    gradients in the features, the centres and the length-scales."""
    policy = make_policy().to(dtype)
    phi = torch.randn(6, 3, dtype=dtype, requires_grad=True)
    lengthscale = policy.lengthscale.unsqueeze(-2)  # (U, 1, F)
    ours = policy.kernels(phi)  # (B, U, N_c)
    theirs = rbf(phi / lengthscale, policy.centers / lengthscale, 1.0).transpose(0, 1)
    torch.testing.assert_close(ours, theirs, rtol=tol, atol=tol)
    cotangent = torch.randn_like(ours)
    wrt = (phi, policy.centers, policy.raw_lengthscale)
    grads = torch.autograd.grad((ours * cotangent).sum(), wrt)
    for g, h in zip(grads, torch.autograd.grad((theirs * cotangent).sum(), wrt), strict=True):
        torch.testing.assert_close(g, h, rtol=10 * tol, atol=10 * tol)


def test_float32_actions_match_float64_over_a_swing_up_and_a_kernel_never_exceeds_one():
    """The exponent is expanded as phi . c - |phi|^2 / 2 - |c|^2 / 2 (in units of l), whose
    float32 rounding grows with |phi / l|^2: over the cart-pole's swing-up states (|x| <= 0.5,
    |x_dot| <= 3, |theta_dot| <= 15) at a length-scale of 0.3 the forces stay within 1e-4 N of
    float64 (2.8e-5 measured); at its centre a kernel is within 1e-4 of 1 (1.5e-5 measured at
    theta_dot = 15), never above (the clamp)."""
    torch.manual_seed(0)
    policy = RBFPolicy.for_task(get_task("cartpole"), init_lengthscale=0.3, init_weight_std=1.0)
    obs = (2 * torch.rand(2000, 4) - 1) * torch.tensor([0.5, 3.5, 3.0, 15.0])
    reference_policy = copy.deepcopy(policy).double()
    gap = (policy(obs).double() - reference_policy(obs.double())).abs().max()
    assert gap < 1e-4
    single = RBFPolicy(4, 1, num_centers=1, low=-10.0, high=10.0, init_lengthscale=0.3)
    peak = single.action_scale * saturate(torch.tensor(1.0))  # one centre, kernel 1
    with torch.no_grad():
        single.weights.fill_(1.0)
        for row in obs[:100]:
            single.centers.copy_(row.view(1, 1, 4))
            action = single(row[None])
            assert action.item() <= peak.item()
            torch.testing.assert_close(action, peak.view(1, 1), rtol=1e-4, atol=0.0)


def test_a_float64_state_promotes_a_float32_policy():
    policy = make_policy().float()
    obs = torch.randn(4, 3, dtype=F64)
    action = policy(obs)
    assert action.dtype == F64
    torch.testing.assert_close(action, copy.deepcopy(policy).double()(obs))


def test_batch_shapes_and_bounds():
    policy = make_policy()
    obs = 50 * torch.randn(6, 7, 3, dtype=F64)
    action = policy(obs)
    assert action.shape == (6, 7, 2) and action.dtype == F64
    assert (action[..., 0].abs() <= 2.0).all()
    assert ((action[..., 1] >= 0.0) & (action[..., 1] <= 1.0)).all()
    torch.testing.assert_close(action[2, 3], policy(obs[2, 3]))


def test_one_network_per_action_dimension():
    policy = make_policy()
    obs = torch.randn(4, 3, dtype=F64)
    before = policy(obs)
    with torch.no_grad():
        policy.weights[0].mul_(3.0)
        policy.centers[0].add_(1.0)
        policy.raw_lengthscale[0].add_(0.5)
    after = policy(obs)
    assert not torch.allclose(after[:, 0], before[:, 0])
    torch.testing.assert_close(after[:, 1], before[:, 1])


def test_saturation_is_pilcos():
    z = torch.linspace(-math.pi / 2, math.pi / 2, 2001, dtype=F64)
    s = saturate(z)
    torch.testing.assert_close(s[[0, -1]], torch.tensor([-1.0, 1.0], dtype=F64))
    assert (s.diff() > 0).all()  # monotone between the saturation points
    wide = torch.linspace(-20, 20, 40001, dtype=F64)
    assert saturate(wide).abs().max() <= 1.0 + 1e-12
    zz = torch.tensor([math.pi / 2], dtype=F64, requires_grad=True)
    (grad,) = torch.autograd.grad(saturate(zz).sum(), zz)
    assert abs(float(grad)) < 1e-12  # flat at the bound: a smooth saturation
    torch.testing.assert_close(
        saturate(torch.tensor(0.3, dtype=F64)),
        torch.tensor((9 * math.sin(0.3) + math.sin(0.9)) / 8, dtype=F64),
    )


def test_gradcheck_in_observation_and_parameters():
    policy = make_policy()
    names = [n for n, _ in policy.named_parameters()]
    params = tuple(p.detach().clone().requires_grad_() for p in policy.parameters())
    obs = torch.randn(3, 3, dtype=F64, requires_grad=True)

    def fn(obs, *params):
        return torch.func.functional_call(policy, dict(zip(names, params, strict=True)), (obs,))

    assert torch.autograd.gradcheck(fn, (obs, *params))


def test_lengthscale_is_positive():
    policy = make_policy()
    with torch.no_grad():
        policy.raw_lengthscale.fill_(-30.0)
    assert (policy.lengthscale > 0).all()


def test_for_task_uses_features_bounds_and_the_operating_region():
    task = get_task("cartpole")
    torch.manual_seed(1)
    policy = RBFPolicy.for_task(task, num_centers=4000, init_lengthscale=0.5)
    assert policy.centers.shape == (1, 4000, 5)  # [x, sin, cos, xdot, thetadot]
    torch.testing.assert_close(policy.action_loc, torch.zeros(1))
    torch.testing.assert_close(policy.action_scale, torch.full((1,), 10.0))
    torch.testing.assert_close(policy.lengthscale, torch.full((1, 5), 0.5))
    c = policy.centers.detach()[0]
    torch.testing.assert_close(c[:, 1] ** 2 + c[:, 2] ** 2, torch.ones(4000))  # features' image
    # N(0, diag(0.2, pi, 1, 3)^2): the std of 4000 draws is known to about 1.1%
    spread = c[:, [0, 3, 4]].std(0)
    torch.testing.assert_close(spread, torch.tensor([0.2, 1.0, 3.0]), rtol=0.05, atol=0.0)
    # theta ~ N(0, pi^2) wraps nearly uniformly: E cos = exp(-pi^2 / 2) = 0.007, E cos^2 = 1/2
    assert c[:, 2].mean().abs() < 0.05 and (c[:, 2] ** 2).mean() == pytest.approx(0.5, abs=0.03)
    assert policy(torch.zeros(2, 4)).shape == (2, 1)


def test_action_limits_clamp_the_action_and_pass_gradients_where_they_do_not_bind():
    def limits(obs):  # bounds that depend on the state: [-1, 1 - x_0]
        return -torch.ones_like(obs[..., :1]), 1.0 - obs[..., :1]

    torch.manual_seed(0)
    free = RBFPolicy(2, 1, num_centers=5, low=-1.0, high=1.0, init_weight_std=3.0).double()
    limited = RBFPolicy(
        2, 1, num_centers=5, low=-1.0, high=1.0, init_weight_std=3.0, action_limits=limits
    ).double()
    limited.load_state_dict(free.state_dict())  # the limits are a function, not state
    obs = torch.randn(500, 2, dtype=torch.float64)
    u, u_free = limited(obs), free(obs)
    torch.testing.assert_close(u, torch.minimum(u_free, 1.0 - obs[:, :1]))
    binding = u_free > 1.0 - obs[:, :1]
    assert 0 < int(binding.sum()) < 500  # both cases occur
    x = obs[~binding[:, 0]][:4].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(limited, (x,))


def test_for_task_clamps_into_the_tasks_action_limits_only_where_it_has_them():
    panda, cartpole = get_task("panda"), get_task("cartpole")
    assert RBFPolicy.for_task(cartpole).action_limits is None
    policy = RBFPolicy.for_task(panda, init_weight_std=30.0).double()
    q = panda.init_mean[:7].double().clone()
    q[6] = 2.8  # 0.097 rad short of the wrist's limit
    obs = torch.cat([q, torch.zeros(7, dtype=torch.float64)])[None]
    low, high = panda.action_limits(obs)
    u = policy(obs)
    assert bool((u >= low).all() and (u <= high).all()) and high[0, 6] < 0.1


def test_for_task_draws_from_p_x0_by_default():
    """A task without ``operating_std`` uses ``init_std``: PILCO's centres from ``p(x0)``."""
    task = get_task("panda")
    torch.testing.assert_close(task.operating_std, task.init_std)
    torch.manual_seed(0)
    c = RBFPolicy.for_task(task, num_centers=2000).centers.detach()  # (7, 2000, 14)
    torch.testing.assert_close(c.mean(1), task.init_mean.expand(7, 14), atol=5e-3, rtol=0.0)
    torch.testing.assert_close(c.std(1), task.init_std.expand(7, 14), rtol=0.08, atol=0.0)


def test_in_a_tensordict_module_and_state_dict():
    policy = make_policy()
    actor = TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])
    td = actor(TensorDict(observation=torch.randn(4, 3, dtype=F64), batch_size=[4]))
    assert td["action"].shape == (4, 2)
    clone = RBFPolicy(3, 2, num_centers=5, low=[-2.0, 0.0], high=[2.0, 1.0]).double()
    clone.load_state_dict(policy.state_dict())
    torch.testing.assert_close(clone(td["observation"]), td["action"])


def test_errors():
    with pytest.raises(ValueError, match="num_centers must be a positive int, got 0"):
        RBFPolicy(3, 1, num_centers=0, low=-1.0, high=1.0)
    with pytest.raises(ValueError, match=r"need high > low .* low=\[1.0\], high=\[1.0\]"):
        RBFPolicy(3, 1, num_centers=2, low=1.0, high=1.0)
    with pytest.raises(
        ValueError, match=r"observation must have shape \(\*batch, 3\), got \(2, 4\)"
    ):
        RBFPolicy(3, 1, num_centers=2, low=-1.0, high=1.0)(torch.zeros(2, 4))


@pytest.mark.parametrize("bad", [-0.1, math.inf, math.nan, "0.1"])
def test_init_weight_std_is_checked(bad):
    with pytest.raises(ValueError, match="init_weight_std must be a finite number >= 0"):
        RBFPolicy(3, 1, num_centers=4, low=-1.0, high=1.0, init_weight_std=bad)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.inf, "1"])
def test_init_lengthscale_is_checked(bad):
    with pytest.raises(ValueError, match="init_lengthscale must be a finite number > 0"):
        RBFPolicy(3, 1, num_centers=4, low=-1.0, high=1.0, init_lengthscale=bad)


def test_initial_action_spread_does_not_grow_with_the_number_of_centres():
    """Fan-in scaling: where every kernel is 1 the sum is ``N(0, init_weight_std^2)``."""
    torch.manual_seed(0)
    expected = saturate(0.3 * torch.randn(200_000, dtype=F64)).std().item()
    for num_centers in (5, 50, 500):
        actions = []
        for _ in range(400):  # 400 random initial policies: the std is known to about 4%
            policy = RBFPolicy(2, 1, num_centers=num_centers, low=-1.0, high=1.0).double()
            with torch.no_grad():
                policy.centers.zero_()
            actions.append(policy(torch.zeros(1, 2, dtype=F64)).item())
        assert torch.tensor(actions).std().item() == pytest.approx(expected, rel=0.15)


def test_init_weight_std_scales_the_initial_weights():
    torch.manual_seed(0)
    wide = RBFPolicy(3, 2, num_centers=4000, low=-1.0, high=1.0, init_weight_std=0.5)
    assert wide.weights.std().item() == pytest.approx(0.5, rel=0.05)
    still = RBFPolicy(3, 2, num_centers=8, low=-1.0, high=3.0, init_weight_std=0.0)
    torch.testing.assert_close(still(torch.randn(5, 3)), torch.ones(5, 2))  # the middle


@pytest.mark.parametrize("task_name", ["cartpole", "panda"])
def test_a_bound_policy_over_a_rollout_has_the_values_and_gradients_of_its_calls(task_name):
    """bind() forms the parameter-only products once; T calls of it give what T calls of the
    policy give, values and the gradients that add up in the shared products (float64)."""
    task = get_task(task_name)
    torch.manual_seed(0)
    policy = RBFPolicy.for_task(task, num_centers=7, init_weight_std=1.0).double()
    if policy.feedback is not None:
        with torch.no_grad():
            policy.feedback.gain.normal_()
        policy.feedback.gain.requires_grad_(True)
    states = task.initial_distribution(dtype=F64).sample((6,)) + torch.randn(
        6, task.obs_dim, dtype=F64
    )

    def rollout(act):
        x, total = states.clone().requires_grad_(True), 0.0
        for _ in range(5):  # the next state depends on the action, as in a rollout
            u = act(x)
            x = x + 0.1 * u.sum(-1, keepdim=True)
            total = total + (x * x).sum()
        grads = torch.autograd.grad(total, [*policy.parameters()], allow_unused=True)
        return total, grads

    called, called_grads = rollout(policy)
    bound, bound_grads = rollout(policy.bind())
    torch.testing.assert_close(bound, called, rtol=1e-12, atol=0)
    for got, want in zip(bound_grads, called_grads, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)
