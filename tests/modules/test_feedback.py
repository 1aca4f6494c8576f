"""GoalFeedback, linearise and lqr_gain: closed forms, a fitted GP, gradcheck, errors."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from tests.conftest import LinearGP
from torchrl_safetraj.models import GPDynamics
from torchrl_safetraj.modules import RBFPolicy
from torchrl_safetraj.modules.feedback import GoalFeedback, linearise, lqr_gain
from torchrl_safetraj.modules.rbf import saturate
from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.tasks.cartpole import CartPoleParams, cartpole_step

D64 = torch.float64


def _feedback() -> GoalFeedback:
    goal = torch.tensor([0.0, math.pi, 0.0, 0.0], dtype=D64)
    width = torch.tensor([math.inf, 0.4, math.inf, 3.0], dtype=D64)
    fb = GoalFeedback(goal, width, 1, periodic=(1,))
    with torch.no_grad():
        fb.gain.copy_(torch.tensor([[-4.0, 30.0, -4.5, 5.0]], dtype=D64))
    return fb


def test_feedback_is_the_gated_linear_law_with_wrapped_angles():
    fb = _feedback()
    x = torch.tensor(
        [[0.1, math.pi + 0.2, 0.3, -1.0], [0.1, -math.pi + 0.2, 0.3, -1.0], [0.2, 0.0, 0.0, 0.0]],
        dtype=D64,
    )
    e = torch.tensor([0.1, 0.2, 0.3, -1.0], dtype=D64)
    gate = math.exp(-0.5 * ((0.2 / 0.4) ** 2 + (1.0 / 3.0) ** 2))
    expected = -gate * float(fb.gain.detach()[0] @ e)
    out = fb(x)
    assert out.shape == (3, 1)
    torch.testing.assert_close(fb.gate(x)[0, 0], torch.tensor(gate, dtype=D64))
    torch.testing.assert_close(
        out[:2, 0], torch.full((2,), expected, dtype=D64)
    )  # pi + 0.2 = -pi + 0.2
    assert abs(out[2, 0].item()) < 1e-10 * abs(expected)  # hanging: gate exp(-31)


def test_feedback_gradients_match_finite_differences():
    fb = _feedback()
    x = torch.tensor([[0.1, math.pi - 0.3, 0.2, 1.5]], dtype=D64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, g: GoalFeedback.forward(_with_gain(fb, g), x),
                                    (x, fb.gain.detach().clone().requires_grad_()))  # fmt: skip


def _with_gain(fb: GoalFeedback, gain: torch.Tensor) -> GoalFeedback:
    clone = GoalFeedback(fb.goal, 1.0 / fb.inv_gate_width, 1, periodic=(1,))
    del clone.gain
    clone.gain = gain
    return clone


def test_policy_near_the_goal_acts_as_the_feedback_through_the_saturation():
    task = get_task("cartpole")
    policy = RBFPolicy.for_task(task).double()  # zero weights: the network's sum is 0
    with torch.no_grad():
        policy.feedback.gain.copy_(torch.tensor([[-4.0, 30.0, -4.5, 5.0]]))
    x = torch.tensor([[0.0, math.pi + 0.05, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]], dtype=D64)
    u_fb = policy.feedback(x)
    torch.testing.assert_close(policy(x), 10.0 * saturate(u_fb / 15.0))
    assert policy(x)[0].abs().item() > 1.0 and policy(x)[1].abs().item() < 1e-9
    # small forces pass nearly unchanged (the saturation's slope at 0 is folded in)
    torch.testing.assert_close(policy(x)[0], u_fb[0], rtol=0.01, atol=0)


def test_state_dict_round_trips_the_gain_and_a_plain_policy_refuses_it():
    task = get_task("cartpole")
    policy = RBFPolicy.for_task(task)
    with torch.no_grad():
        policy.feedback.gain.fill_(2.0)
    copy = RBFPolicy.for_task(task)
    copy.load_state_dict(policy.state_dict())
    assert bool((copy.feedback.gain == 2.0).all())
    with pytest.raises(RuntimeError, match="feedback.gain"):
        RBFPolicy.for_task(task, goal_feedback=False).load_state_dict(policy.state_dict())


def test_lqr_gain_of_a_scalar_system_solves_the_riccati_equation():
    a, b, q, r = 1.2, 0.5, 2.0, 0.3  # unstable open loop
    K = lqr_gain(*(torch.tensor([[v]], dtype=D64) for v in (a, b, q, r)), horizon=500)
    # stationary P: P = q + a^2 P - a^2 b^2 P^2 / (r + b^2 P)  =>  b^2 P^2 + (r - a^2 r - q b^2) P - q r = 0
    c1, c0 = r - a * a * r - q * b * b, -q * r
    P = (-c1 + math.sqrt(c1 * c1 - 4 * b * b * c0)) / (2 * b * b)
    torch.testing.assert_close(K, torch.tensor([[a * b * P / (r + b * b * P)]], dtype=D64))
    one = lqr_gain(*(torch.tensor([[v]], dtype=D64) for v in (a, b, q, r)), horizon=1)
    torch.testing.assert_close(one, torch.tensor([[a * b * q / (r + b * b * q)]], dtype=D64))


def test_lqr_gain_without_control_authority_is_zero():
    A = torch.tensor([[1.1, 0.1], [0.0, 1.1]], dtype=D64)
    K = lqr_gain(A, torch.zeros(2, 1, dtype=D64), torch.eye(2, dtype=D64),
                 torch.eye(1, dtype=D64), horizon=50)  # fmt: skip
    assert bool((K == 0).all())


def test_linearise_returns_the_mean_map_of_a_linear_model():
    """On the TEST MOCK linear model (mean delta ``A x + B u``) the Jacobians are exact."""
    A = torch.tensor([[0.0, 0.1], [-0.2, 0.05]], dtype=D64)
    B = torch.tensor([[0.0], [0.3]], dtype=D64)
    lin_A, lin_B = linearise(LinearGP(A, B, []), torch.tensor([0.3, -1.0], dtype=D64),
                             torch.tensor([0.5], dtype=D64))  # fmt: skip
    torch.testing.assert_close(lin_A, torch.eye(2, dtype=D64) + A)
    torch.testing.assert_close(lin_B, B)


def test_gp_fitted_at_the_upright_gives_the_true_lqr_gain():
    """A GP fitted on transitions of the true cart-pole around the upright: its LQR gain is
    that of the true dynamics' linearisation, within 10 %."""
    params = CartPoleParams()
    gen = torch.Generator().manual_seed(0)
    goal = torch.tensor([0.0, math.pi, 0.0, 0.0], dtype=D64)
    obs = goal + torch.tensor([0.1, 0.15, 0.3, 0.6], dtype=D64) * torch.randn(
        150, 4, generator=gen, dtype=D64
    )
    act = 3.0 * torch.randn(150, 1, generator=gen, dtype=D64)
    nxt = cartpole_step(obs, act, params)
    data = TensorDict(observation=obs, action=act, batch_size=[150])
    data["next", "observation"] = nxt
    gp = GPDynamics(4, 1).fit(data)
    task = get_task("cartpole")
    Q, R = torch.diag(task.goal_state_cost).double(), torch.diag(task.goal_action_cost).double()
    zero = torch.zeros(1, dtype=D64)
    true = torch.autograd.functional.jacobian(
        lambda x, u: cartpole_step(x, u, params), (goal, zero)
    )
    K_true = lqr_gain(*true, Q, R, horizon=50)
    K_gp = lqr_gain(*linearise(gp, goal, zero), Q, R, horizon=50)
    torch.testing.assert_close(K_gp, K_true, rtol=0.1, atol=0.0)


@pytest.mark.parametrize(
    ("args", "kwargs", "match"),
    [
        (
            (torch.zeros(4), torch.ones(3), 1),
            {},
            r"goal and gate_width must both have shape \(D,\)",
        ),
        ((torch.zeros(2), torch.tensor([1.0, 0.0]), 1), {}, r"every gate width must be > 0"),
        (
            (torch.zeros(2), torch.ones(2), 1),
            {"periodic": (2,)},
            r"periodic indices must be in \[0, 2\)",
        ),
    ],
)
def test_bad_feedback_arguments_are_named(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        GoalFeedback(*args, **kwargs)


@pytest.mark.parametrize("horizon", [0, 1.5, True])
def test_lqr_horizon_below_one_is_refused(horizon):
    eye = torch.eye(1, dtype=D64)
    with pytest.raises(ValueError, match=r"lqr_gain: horizon must be an int >= 1"):
        lqr_gain(eye, eye, eye, eye, horizon=horizon)


def test_a_task_without_a_goal_is_refused():
    with pytest.raises(ValueError, match="task 'panda' has no goal_state"):
        GoalFeedback.for_task(get_task("panda"))
