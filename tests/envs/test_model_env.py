"""PathwiseModelEnv against the linear TEST MOCK GP of tests/conftest.py (known dynamics)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_safetraj.envs.model_env import PathwiseModelEnv
from torchrl_safetraj.models.world_model import PathwiseWorldModel
from torchrl_safetraj.transforms.safety import SafetyRejection

P = 3
OFFSETS = [
    torch.tensor([[0.0, 0.0], [0.01, 0.0], [-0.02, 0.0]], dtype=torch.float64),
    torch.tensor([[0.1, 0.0], [0.1, 0.0], [0.1, 0.0]], dtype=torch.float64),
]


@pytest.fixture
def env(make_linear_gp, box_task):
    return PathwiseModelEnv(PathwiseWorldModel(make_linear_gp(OFFSETS)), task=box_task, num_paths=P)


def constant_policy(value: float, env: PathwiseModelEnv) -> TensorDictModule:
    def act(obs):
        return torch.full((*obs.shape[:-1], 1), value, dtype=obs.dtype)

    return TensorDictModule(act, in_keys=["observation"], out_keys=["action"])


def test_check_env_specs(env):
    check_env_specs(env)


def test_check_env_specs_transformed(env, box_task):
    check_env_specs(TransformedEnv(env, SafetyRejection(box_task.violation)))


def test_specs_follow_task_and_world_model_dtype(env, box_task):
    assert env.batch_size == (P,)
    assert env.observation_spec["observation"].shape == (P, 2)
    assert env.observation_spec["observation"].dtype == torch.float64
    assert env.action_spec.dtype == torch.float64
    torch.testing.assert_close(env.action_spec.space.low, torch.full((P, 1), -1.0).double())
    assert set(env.state_spec.keys()) == {"observation", "path_id"}
    assert env.state_spec["path_id"].dtype == torch.int64


def test_step_matches_closed_form_and_rewards_next_state(env, box_task):
    x0 = torch.tensor([[0.1, 1.0], [0.0, -1.0], [0.2, 0.5]], dtype=torch.float64)
    start = env.reset(TensorDict(observation=x0, batch_size=[P]))
    start["action"] = torch.tensor([[1.0], [0.0], [-1.0]], dtype=torch.float64)
    out = env.step(start)["next"]
    # the first reset made the first draw: offsets OFFSETS[0]
    x1 = x0[:, :1] + 0.1 * x0[:, 1:] + OFFSETS[0][:, :1]
    v1 = x0[:, 1:] + 0.1 * start["action"]
    expected = torch.cat([x1, v1], -1)
    torch.testing.assert_close(out["observation"], expected)
    torch.testing.assert_close(out["reward"], box_task.total_reward(expected))
    assert torch.equal(out["path_id"], torch.arange(P))


def test_task_reward_and_penalty_are_written_apart_and_reward_follows_include_penalty(
    make_linear_gp, box_task
):
    x0 = torch.tensor([[0.45, 0.0]] * P, dtype=torch.float64)  # inside the penalty bump
    rollouts = {}
    for include in (False, True):
        env = PathwiseModelEnv(
            PathwiseWorldModel(make_linear_gp(OFFSETS)),
            task=box_task,
            num_paths=P,
            include_penalty=include,
        )
        start = env.reset(TensorDict(observation=x0, batch_size=[P]))
        torch.testing.assert_close(start["task_reward"], box_task.reward(x0))
        torch.testing.assert_close(start["penalty"], box_task.penalty(x0))
        rollouts[include] = env.rollout(
            2, constant_policy(0.0, env), auto_reset=False, tensordict=start
        )
    plain, penalised = rollouts[False], rollouts[True]
    nxt = plain["next", "observation"]
    for traj in (plain, penalised):
        torch.testing.assert_close(traj["next", "task_reward"], box_task.reward(nxt))
        torch.testing.assert_close(traj["next", "penalty"], box_task.penalty(nxt))
    torch.testing.assert_close(plain["next", "reward"], box_task.reward(nxt))
    torch.testing.assert_close(penalised["next", "reward"], box_task.total_reward(nxt))
    assert bool((penalised["next", "reward"] < plain["next", "reward"] - 0.1).all())


def test_widened_reward_scores_with_the_given_width_and_restores(env, box_task):
    x0 = torch.tensor([[0.0, 0.0]] * P, dtype=torch.float64)  # 0.3 from the target
    start = env.reset(TensorDict(observation=x0, batch_size=[P]))
    policy = constant_policy(0.0, env)
    with env.widened(1.0):
        wide = env.rollout(2, policy, auto_reset=False, tensordict=start.clone())
    assert env.reward_width is None
    nxt = wide["next", "observation"]
    torch.testing.assert_close(wide["next", "reward"], box_task.total_reward(nxt, width=1.0))
    exact = env.rollout(2, policy, auto_reset=False, tensordict=start.clone())
    torch.testing.assert_close(exact["next", "reward"], box_task.total_reward(nxt))
    # off the target a wider reward is higher: 0.98 against 0.73 at 0.2 from it
    assert bool((wide["next", "reward"] > exact["next", "reward"] + 0.05).all())


@pytest.mark.parametrize("width", [0.0, -1.0, float("inf"), "wide"])
def test_bad_reward_width_raises(env, width):
    with pytest.raises(ValueError, match=r"reward_width must be a positive number or None"):
        env.reward_width = width
    assert env.reward_width is None


def test_reset_draws_initial_states_and_fresh_paths(env, make_linear_gp, box_task):
    gp = env.world_model.model
    draws = gp.draws
    td = env.reset()
    assert gp.draws == draws + 1
    assert td["observation"].shape == (P, 2)
    assert td["observation"].dtype == torch.float64
    assert bool((td["observation"].abs() < 0.1).all())  # p(x0) = N(0, 0.01^2)
    assert torch.equal(td["path_id"], torch.arange(P))


def test_transformed_reset_keeps_callers_start_states(env, box_task):
    tenv = TransformedEnv(env, SafetyRejection(box_task.violation))
    x0 = torch.tensor([[0.1, 0.2], [0.3, 0.4], [0.6, 0.0]], dtype=torch.float64)
    td = tenv.reset(TensorDict(observation=x0, batch_size=[P]))
    torch.testing.assert_close(td["observation"], x0)
    assert td["violated"].squeeze(-1).tolist() == [False, False, True]


def test_fixed_paths_when_not_resampling(make_linear_gp, box_task):
    gp = make_linear_gp(OFFSETS)
    env = PathwiseModelEnv(
        PathwiseWorldModel(gp), task=box_task, num_paths=P, resample_on_reset=False
    )
    assert gp.draws == 0  # lazily: nothing is drawn in the constructor
    env.reset()
    env.reset()
    assert gp.draws == 1  # drawn once, at the first reset
    env.resample()
    env.reset()
    assert gp.draws == 2


def test_paths_are_drawn_at_the_first_reset_once(make_linear_gp, box_task):
    gp = make_linear_gp(OFFSETS)
    env = PathwiseModelEnv(PathwiseWorldModel(gp), task=box_task, num_paths=P)
    assert gp.draws == 0 and env.world_model.paths is None
    env.reset()
    assert gp.draws == 1  # the lazy draw and resample_on_reset are one draw
    env.reset()
    assert gp.draws == 2


def test_a_step_before_any_reset_draws_the_paths(make_linear_gp, box_task):
    gp = make_linear_gp(OFFSETS)
    env = PathwiseModelEnv(PathwiseWorldModel(gp), task=box_task, num_paths=P)
    td = TensorDict(
        observation=torch.zeros(P, 2, dtype=torch.float64),
        path_id=torch.arange(P),
        action=torch.zeros(P, 1, dtype=torch.float64),
        batch_size=[P],
    )
    nxt = env.step(td)["next", "observation"]
    assert gp.draws == 1
    torch.testing.assert_close(nxt, OFFSETS[0])  # draw 0: x = 0, u = 0 moves by the offset


def test_built_around_an_unfitted_model(box_task):
    from torchrl_safetraj.models.gp import GPDynamics

    gp = GPDynamics(2, 1)  # not fitted: the constructor must not draw
    env = PathwiseModelEnv(PathwiseWorldModel(gp, dtype=torch.float32), task=box_task, num_paths=P)
    assert env.dtype == torch.float32 and env.world_model.paths is None
    with pytest.raises(RuntimeError, match=r"GPDynamics is not fitted yet"):
        env.reset()  # the first draw, at the first reset


def test_pool_resets_pick_distinct_functions_without_redrawing(make_linear_gp, box_task):
    Q = 8
    offsets = torch.zeros(Q, 2, dtype=torch.float64)
    offsets[:, 0] = 0.01 * torch.arange(Q, dtype=torch.float64)  # path q drifts x by q/100
    gp = make_linear_gp([offsets], dynamics=False)
    env = PathwiseModelEnv(
        PathwiseWorldModel(gp), task=box_task, num_paths=P, pool_size=Q, resample_on_reset=False
    )
    assert gp.draws == 0 and env.state_spec["path_id"].space.n == Q
    seen = set()
    for _ in range(20):
        start = env.reset(
            TensorDict(observation=torch.zeros(P, 2, dtype=torch.float64), batch_size=[P])
        )
        ids = start["path_id"]
        assert len(set(ids.tolist())) == P and bool(((ids >= 0) & (ids < Q)).all())
        seen.update(ids.tolist())
        traj = env.rollout(4, auto_reset=False, tensordict=start)
        # each row follows the function of its id: x moves by id/100 per step
        torch.testing.assert_close(traj["next", "observation"][:, -1, 0], 0.04 * ids.double())
    assert gp.draws == 1 and seen == set(range(Q))


def test_pool_smaller_than_batch_raises(make_linear_gp, box_task):
    with pytest.raises(ValueError, match=r"pool_size must be an int >= num_paths \(3\), got 2"):
        PathwiseModelEnv(
            PathwiseWorldModel(make_linear_gp(OFFSETS)), task=box_task, num_paths=P, pool_size=2
        )


def test_partial_reset_keeps_paths(env):
    td = env.reset()
    draws = env.world_model.model.draws
    td["_reset"] = torch.tensor([[True], [False], [False]])
    env.reset(td)
    assert env.world_model.model.draws == draws


def test_bad_start_shape_raises(env):
    bad = TensorDict(observation=torch.zeros(P, 5, dtype=torch.float64), batch_size=[P])
    with pytest.raises(
        ValueError, match=r"'observation' must have shape .* \(3, 2\), got \(3, 5\)"
    ):
        env.reset(bad)


def test_model_of_another_task_raises_at_the_first_reset(box_task):
    from tests.conftest import LinearGP

    # a TEST MOCK fitted on a 4-D task: its paths cannot take the box task's 2-D states
    gp = LinearGP(torch.eye(4).double(), torch.ones(4, 1).double(), [torch.zeros(P, 4).double()])
    env = PathwiseModelEnv(PathwiseWorldModel(gp), task=box_task, num_paths=P)
    with pytest.raises(
        ValueError,
        match=r"failed on one row of the task's shapes \('observation' \(1, 2\), 'action' "
        r"\(1, 1\), 'path_id' \(1,\)\): RuntimeError: .*task 'box' \(obs_dim=2, action_dim=1\)",
    ):
        env.reset()


class _Writes(TensorDictModuleBase):
    """TEST MOCK world model writing a fixed next observation (shape and dtype chosen)."""

    def __init__(self, value: torch.Tensor, in_keys=("observation",), out_keys=None):
        super().__init__()
        self.in_keys = list(in_keys)
        self.out_keys = [("next", "observation")] if out_keys is None else out_keys
        self.register_buffer("value", value)

    def forward(self, td):
        td.set(self.out_keys[0], self.value.expand(*td.batch_size, *self.value.shape[1:]))
        return td


@pytest.mark.parametrize(
    ("value", "dtype", "message"),
    [
        (torch.zeros(1, 3, dtype=torch.float64), None, r"shape \(1, 3\) and dtype torch.float64"),
        (
            torch.zeros(1, 2, dtype=torch.float64),
            torch.float32,
            r"shape \(1, 2\) and dtype torch.float64 .* in the env's dtype torch.float32",
        ),
    ],
)
def test_wrong_output_shape_or_dtype_raises_at_the_first_reset(box_task, value, dtype, message):
    env = PathwiseModelEnv(_Writes(value), task=box_task, num_paths=P, dtype=dtype)
    with pytest.raises(ValueError, match=r"wrote \('next', 'observation'\) of " + message):
        env.reset()


def test_world_model_keys_and_dtype_are_checked_at_construction(box_task):
    value = torch.zeros(1, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"reads \['obs_var'\], which the env does not provide"):
        PathwiseModelEnv(
            _Writes(value, in_keys=["observation", "obs_var"]), task=box_task, num_paths=P
        )
    with pytest.raises(ValueError, match=r"must write \('next', 'observation'\); its out_keys"):
        PathwiseModelEnv(_Writes(value, out_keys=["next_obs"]), task=box_task, num_paths=P)
    with pytest.raises(ValueError, match=r"must be a TensorDictModuleBase"):
        PathwiseModelEnv(torch.nn.Linear(2, 2), task=box_task, num_paths=P)
    stateless = TensorDictModule(
        lambda o: o, in_keys=["observation"], out_keys=[("next", "observation")]
    )
    with pytest.raises(ValueError, match=r"cannot tell the dtype .* pass dtype="):
        PathwiseModelEnv(stateless, task=box_task, num_paths=P)
    with pytest.raises(
        ValueError, match=r"dtype must be a floating-point torch.dtype, got torch.int64"
    ):
        PathwiseModelEnv(stateless, task=box_task, num_paths=P, dtype=torch.int64)
    env = PathwiseModelEnv(stateless, task=box_task, num_paths=P, dtype=torch.float64)
    check_env_specs(env)  # no resample(): the env draws nothing, the module is a function


def test_bad_num_paths_raises(make_linear_gp, box_task):
    with pytest.raises(ValueError, match="num_paths must be a positive int, got 0"):
        PathwiseModelEnv(PathwiseWorldModel(make_linear_gp(OFFSETS)), task=box_task, num_paths=0)


# -- against the real GP ------------------------------------------------------------
@pytest.fixture(scope="module")
def real_gp():
    """GPDynamics fitted on noisy double-integrator transitions (the box task's dynamics)."""
    from torchrl_safetraj.models.gp import GPDynamics

    g = torch.Generator().manual_seed(0)
    obs = torch.rand(60, 2, generator=g, dtype=torch.float64) - 0.5
    act = 2 * torch.rand(60, 1, generator=g, dtype=torch.float64) - 1
    nxt = obs + torch.cat([0.1 * obs[:, 1:], 0.1 * act], -1)
    nxt = nxt + 0.005 * torch.randn(60, 2, generator=g, dtype=torch.float64)
    data = TensorDict(observation=obs, action=act, batch_size=[60])
    data["next", "observation"] = nxt
    torch.manual_seed(0)
    return GPDynamics(2, 1).fit(data)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_real_gp_specs_and_dtype(real_gp, box_task, dtype):
    env = PathwiseModelEnv(PathwiseWorldModel(real_gp, dtype=dtype), task=box_task, num_paths=5)
    tenv = TransformedEnv(env, SafetyRejection(box_task.violation))
    check_env_specs(env)
    check_env_specs(tenv)
    traj = tenv.rollout(4)
    for key in ["observation", ("next", "observation"), ("next", "reward"), ("next", "cost")]:
        assert traj[key].dtype == dtype, key


def test_real_gp_rows_follow_their_path_for_the_whole_rollout(real_gp, box_task):
    env = PathwiseModelEnv(PathwiseWorldModel(real_gp), task=box_task, num_paths=6)
    traj = env.rollout(15)  # random actions
    torch.testing.assert_close(traj["next", "observation"][:, :-1], traj["observation"][:, 1:])
    # re-evaluating each recorded step on path path_id reproduces the next state exactly
    paths = env.world_model.paths
    obs, act, pid = (
        traj[k].reshape(-1, *traj[k].shape[2:]) for k in ("observation", "action", "path_id")
    )
    torch.testing.assert_close(
        (obs + paths(obs, act, pid)).reshape(6, 15, 2), traj["next", "observation"]
    )


def test_real_gp_paths_differ_from_the_same_start(real_gp, box_task):
    env = PathwiseModelEnv(PathwiseWorldModel(real_gp), task=box_task, num_paths=6)
    x0 = torch.tensor([[0.1, 0.2]], dtype=torch.float64).expand(6, 2).clone()
    start = env.reset(TensorDict(observation=x0, batch_size=[6]))
    traj = env.rollout(10, constant_policy(0.5, env), auto_reset=False, tensordict=start)
    final = traj["next", "observation"][:, -1]
    assert final.std(0).min() > 1e-4  # same start, same actions: only the function differs
    # the posterior is tight near the data: all paths stay near the true double integrator
    x, v = 0.1, 0.2
    for _ in range(10):
        x, v = x + 0.1 * v, v + 0.05
    torch.testing.assert_close(
        final.mean(0), torch.tensor([x, v], dtype=torch.float64), atol=0.05, rtol=0
    )


# -- the world-model contract (docs/components.md) -------------------------------------
def docs_drift_model() -> type:
    """The ``DriftModel`` class of docs/components.md, executed from the page itself: a
    world model written only from the docs (no attribute or base class of ours)."""
    import re
    from pathlib import Path

    page = (Path(__file__).resolve().parents[2] / "docs" / "components.md").read_text()
    (block,) = [b for b in re.findall(r"```python\n(.*?)```", page, re.S) if "DriftModel" in b]
    namespace: dict = {}
    exec(compile(block, "docs/components.md", "exec"), namespace)
    return namespace["DriftModel"]


def gentle_actor() -> TensorDictModule:
    """An RBF policy with |u| <= 0.01: it moves x by at most 0.002 per step."""
    from torchrl_safetraj.modules.rbf import RBFPolicy

    torch.manual_seed(0)
    policy = RBFPolicy(2, 1, num_centers=4, low=-0.01, high=0.01).double()
    return TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])


def test_docs_model_through_env_rejection_and_loss(box_task):
    from torchrl_safetraj.objectives.pilco import PILCOLoss

    model = docs_drift_model()(2)
    base = PathwiseModelEnv(model, task=box_task, num_paths=4, resample_on_reset=False)
    env = TransformedEnv(base, SafetyRejection(box_task.violation))
    check_env_specs(env)
    assert env.dtype == torch.float64  # from the model's buffer
    assert model.drift.shape == (4, 2)  # the env called resample(pool_size)
    # rows 1 and 3 drift out of the box (x = +-0.15 t: violated from t = 4), 0 and 2 stay in
    model.drift = torch.tensor([[0.0, 0.0], [0.15, 0.0], [0.0, 0.0], [-0.15, 0.0]]).double()
    actor = gentle_actor()
    loss = PILCOLoss(actor, env, horizon=10, mode="rejection")
    rollouts = []
    rollout = loss._rollout
    loss._rollout = lambda start: rollouts.append(rollout(start)) or rollouts[-1]
    out = loss(TensorDict(observation=torch.zeros(4, 2, dtype=torch.float64), batch_size=[4]))
    (traj,) = rollouts
    violated = traj["next", "violated"][:, -1, 0]
    assert violated.tolist() == [False, True, False, True]
    assert not traj["next", "violated"][:, 2].any() and traj["next", "violated"][[1, 3], 3].all()
    # the estimate is the mean return of exactly the two kept rows, recomputed from their states
    kept_returns = box_task.total_reward(traj["next", "observation"][[0, 2]]).sum((-2, -1))
    torch.testing.assert_close(out["expected_return"], kept_returns.mean())
    assert float(out["num_kept"]) == 2.0 and float(out["frac_rejected"]) == 0.5
    out["loss_objective"].backward()
    grads = torch.cat([p.grad.flatten() for p in actor.parameters()])
    assert grads.abs().max() > 1e-6  # the policy learns through the user's model


def test_torchrl_sequential_mlp_with_joined_inputs_trains_a_policy(box_task):
    from tensordict.nn import TensorDictSequential

    from torchrl_safetraj.objectives.pilco import PILCOLoss

    torch.manual_seed(0)
    join = TensorDictModule(
        lambda o, a: torch.cat([o, a], -1), ["observation", "action"], ["obs_action"]
    )
    mlp = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2))
    wm = TensorDictSequential(
        join, TensorDictModule(mlp.double(), ["obs_action"], [("next", "observation")])
    )
    env = TransformedEnv(
        PathwiseModelEnv(wm, task=box_task, num_paths=3), SafetyRejection(box_task.violation)
    )
    check_env_specs(env)
    actor = gentle_actor()
    out = PILCOLoss(actor, env, horizon=5, mode="penalty")()
    out["loss_objective"].backward()
    assert all(p.grad is not None and p.grad.abs().max() > 0 for p in actor.parameters())


def test_torchrls_moment_matching_gp_world_model_is_refused_naming_its_keys(box_task):
    pytest.importorskip("botorch")
    from torchrl.modules.models import GPWorldModel as TorchRLGPWorldModel

    with pytest.raises(ValueError, match=r"reads \[\('action', 'mean'\), .*which the env does"):
        PathwiseModelEnv(TorchRLGPWorldModel(obs_dim=2, action_dim=1), task=box_task, num_paths=P)
