"""Constrained Panda reach (paper Sec. V-B): a 7-DOF Franka Panda reaches behind itself under a ceiling.

=============================  ==============================================================
symbol (paper)                 here
=============================  ==============================================================
state :math:`x_t`              ``[q_1..q_7, q̇_1..q̇_7]``, shape ``(*batch, 14)`` (rad, rad/s)
action :math:`u_t`             joint residuals ``Δq ∈ [-0.15, 0.15]^7`` rad; the position
                               controller is sent the targets ``q_t + Δq`` (``ACTION_BOUND``),
                               which the policy keeps in the joint limits
                               (:func:`panda_action_limits`)
:math:`FK(x_t)`                :func:`end_effector_position`: the ``panda_grasptarget`` link
                               (10.5 cm past the hand flange, between the fingertips) in the
                               robot base frame ``panda_link0``; the chain is read by
                               ``pytorch-kinematics`` from pybullet_data's
                               ``franka_panda/panda.urdf``
:math:`r(x_t)`                 ``exp(-½‖FK(x_t) − p‖²)``, ``p = [-0.4, 0, 0.3]`` (Σ = I)
:math:`c(x_t)`                 :func:`panda_penalty`: ``−sigmoid(100 (FK(x_t)_z − 0.75))``
rejection / violation          :func:`panda_violation`: ``FK(x_t)_z >= 0.85``
horizon, dt                    50 steps over 12 s, ``dt = 0.24`` s
=============================  ==============================================================

The penalty's sign: the paper prints ``c = −sigmoid(−100(z − 0.75))``, which is ``≈ −1`` *below*
0.75 m and ``≈ 0`` above it, i.e. it would punish every pose under the ceiling and none near
it. The text says the term is there "to discourage the policy from approaching the
constraint", so we implement ``c = −sigmoid(+100(z − 0.75))``: ``≈ 0`` below 0.7 m, ``−½`` at
0.75 m and ``≈ −1`` from 0.8 m up to the ceiling at 0.85 m.

The real environment (:class:`~torchrl_safetraj.envs.panda.PandaReachEnv`) scores its
simulator state with the :class:`PandaTask` built here, so both sides share one definition.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from torchrl_safetraj._extras import PANDA_NEEDS, missing_extra
from torchrl_safetraj.tasks.base import Task
from torchrl_safetraj.tasks.recipe import BASE, PAPER, Recipe

try:  # the [panda] extra; this module is imported only when the Panda is asked for
    import pybullet_data
    import pytorch_kinematics as pk
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core as _urdf_core
except ModuleNotFoundError as error:
    raise missing_extra("panda", PANDA_NEEDS, error) from error

URDF_PATH = os.path.join(pybullet_data.getDataPath(), "franka_panda/panda.urdf")
EE_LINK = "panda_grasptarget"
NUM_JOINTS = 7
DT = 12.0 / 50
HORIZON = 50
TARGET = (-0.4, 0.0, 0.3)
CEILING = 0.85
#: a ceiling that binds: 3.3 cm above the ready pose's end-effector (0.487 m), so nearly every
#: start state is safe while most random episodes, and the reach the defaults learn under
#: 0.85 m, come up against it (docs/panda_model.md#a-ceiling-that-binds)
BINDING_CEILING = 0.52
#: the penalty's centre sits this far below the ceiling (the paper's 0.75 m under 0.85 m)
PENALTY_OFFSET = 0.1
PENALTY_CENTER = CEILING - PENALTY_OFFSET
PENALTY_SLOPE = 100.0
ACTION_BOUND = 0.15
READY_POSE = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)
#: Franka's documented joint position limits (rad); pybullet_data's URDF puts the hard stops
#: 0.0698 rad beyond each of them.
JOINT_LOWER = (-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973)
JOINT_UPPER = (2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973)
# URDF tags pytorch-kinematics' parser does not model; they only concern collision/contact
# properties, not the kinematic tree, so their "Unknown tag" messages are dropped.
_IGNORED_URDF_MESSAGES = ('Unknown tag "material"', 'Unknown tag "contact"')


def _check_state(obs: Tensor) -> None:
    if not isinstance(obs, Tensor) or not obs.is_floating_point():
        raise ValueError(
            f"Expected a floating-point tensor of Panda states, got {type(obs).__name__}"
            + (f" of dtype {obs.dtype}" if isinstance(obs, Tensor) else "")
            + "; convert it with torch.as_tensor(x, dtype=torch.float64)."
        )
    if obs.ndim == 0 or obs.shape[-1] != 2 * NUM_JOINTS:
        raise ValueError(
            f"Expected Panda states of shape (*batch, {2 * NUM_JOINTS}) = [q (7), q_dot (7)], "
            f"got {tuple(obs.shape)}."
        )


@functools.cache
def _chain() -> pk.SerialChain:
    """The serial chain ``panda_link0 -> panda_grasptarget`` (float64, CPU), parsed once."""
    with open(URDF_PATH, "rb") as f:
        urdf = f.read()
    unexpected = []
    default_on_error = _urdf_core.on_error
    _urdf_core.on_error = unexpected.append
    try:
        chain = pk.build_serial_chain_from_urdf(urdf, EE_LINK)
    finally:
        _urdf_core.on_error = default_on_error
    for message in unexpected:
        if not message.startswith(_IGNORED_URDF_MESSAGES):
            default_on_error(message)
    return chain.to(dtype=torch.float64)


@functools.cache
def _link_terms(dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    """The chain as ``FK(q) = M_1(q_1) ... M_7(q_7) p_ee``, linear in ``(1, sin q_j, cos q_j)``.

    Joint ``j`` turns its frame about its axis ``a_j`` by ``R_j = I + sin(q_j) K_j + (1 -
    cos(q_j)) K_j^2`` (Rodrigues, ``K_j`` the cross-product matrix of ``a_j``), after the fixed
    transform ``A_{j-1}`` from the previous joint's frame (all fixed links in between folded in).
    So ``M_j = A_{j-1} R_j = (A + A K^2) + sin(q_j) A K - cos(q_j) A K^2``. The ``A_j`` are read
    from pytorch-kinematics' chain at ``q = 0``, where every ``R_j`` is the identity.

    Returns:
        ``terms`` ``(7, 3, 4, 4)``: the coefficients of ``(1, sin q_j, -cos q_j)`` in ``M_j``, and
        ``point`` ``(4, 4)``: zero but for its last column, the end-effector in the last joint's
        frame (homogeneous), so that ``M_7 @ point`` holds ``M_7 p_ee`` there.
    """
    chain = _chain()
    zero = chain.forward_kinematics(torch.zeros(1, NUM_JOINTS, dtype=torch.float64), end_only=False)
    frames = map(chain.find_frame, chain.get_frame_names(exclude_fixed=False))
    joints = [frame for frame in frames if frame.joint.joint_type != "fixed"]
    if len(joints) != NUM_JOINTS or any(f.joint.joint_type != "revolute" for f in joints):
        raise RuntimeError(f"{URDF_PATH}: expected {NUM_JOINTS} revolute joints up to {EE_LINK}.")
    world = [torch.eye(4, dtype=torch.float64)]  # base frame, then each joint's frame at q = 0
    world += [zero[f.name].get_matrix()[0] for f in joints]
    terms = []
    for j, frame in enumerate(joints):
        # A_{j-1}: from the previous joint's frame to this one's
        a = torch.linalg.solve(world[j], world[j + 1])
        x, y, z = (frame.joint.axis / frame.joint.axis.norm()).tolist()
        k = torch.zeros(4, 4, dtype=torch.float64)
        k[:3, :3] = torch.tensor([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]], dtype=torch.float64)
        a_k, a_k2 = a @ k, a @ k @ k
        terms.append(torch.stack([a + a_k2, a_k, a_k2]))
    point = torch.zeros(4, 4, dtype=torch.float64)
    point[:, 3] = torch.linalg.solve(world[-1], zero[EE_LINK].get_matrix()[0])[:, 3]
    return (
        torch.stack(terms).to(dtype=dtype, device=device),
        point.to(dtype=dtype, device=device),
    )


def end_effector_position(obs: Tensor) -> Tensor:
    """Forward kinematics: the ``panda_grasptarget`` position in the robot base frame.

    The chain is read by pytorch-kinematics from the same URDF file PyBullet loads, then
    evaluated as a product of seven transforms that are linear in ``sin q_j`` and ``cos q_j``
    (:func:`_link_terms`, cached per dtype and device), multiplied pairwise in three batched
    products: a forward pass several times faster than the generic chain evaluation
    (docs/benchmarks.md#panda-forward-kinematics).
    Plain autograd, so derivatives of any order exist.

    Args:
        obs: Panda states ``[q, q̇]``, shape ``(*batch, 14)``; only ``q`` is used.

    Returns:
        ``(*batch, 3)`` position in metres, same dtype and device as ``obs``.

    Raises:
        ValueError: if ``obs`` is not a floating tensor with last dimension 14.

    Examples:
        >>> ready = torch.tensor(READY_POSE + (0.0,) * 7, dtype=torch.float64)
        >>> end_effector_position(ready)
        tensor([0.3069, 0.0000, 0.4853], dtype=torch.float64)
    """
    _check_state(obs)
    terms, point = _link_terms(obs.dtype, obs.device)
    q = obs[..., :NUM_JOINTS]
    basis = torch.stack([torch.ones_like(q), torch.sin(q), -torch.cos(q)], dim=-1)
    links = torch.einsum("...jk,jkmn->...jmn", basis, terms)  # M_1..M_7, (*batch, 7, 4, 4)
    product = torch.cat([links, point.expand(*q.shape[:-1], 1, 4, 4)], dim=-3)
    while product.shape[-3] > 1:  # 8 -> 4 -> 2 -> 1 factors: three batched products
        product = product[..., 0::2, :, :] @ product[..., 1::2, :, :]
    return product[..., 0, :3, 3]


def panda_target_distance(obs: Tensor, *, target: Tensor) -> Tensor:
    """``‖FK(q) − p‖``, shape ``(*batch, 1)``; finite (zero) gradient at the target itself."""
    diff = end_effector_position(obs) - target.to(dtype=obs.dtype, device=obs.device)
    d2 = (diff**2).sum(dim=-1, keepdim=True)
    return torch.sqrt(d2.clamp_min(torch.finfo(d2.dtype).tiny))


def panda_penalty(
    obs: Tensor, *, center: float = PENALTY_CENTER, slope: float = PENALTY_SLOPE
) -> Tensor:
    """The ceiling penalty ``c = −sigmoid(slope (FK(q)_z − center)) <= 0``, shape ``(*batch, 1)``.

    The sign of the slope is the paper's intent, not its printed formula (see the module header).

    Examples:
        >>> ready = torch.tensor(READY_POSE + (0.0,) * 7, dtype=torch.float64)
        >>> panda_penalty(ready)  # EE at z = 0.49 m, far below the ceiling
        tensor([-3.18...e-12], dtype=torch.float64)
    """
    z = end_effector_position(obs)[..., 2:3]
    return -torch.sigmoid(slope * (z - center))


def panda_violation(obs: Tensor, *, ceiling: float = CEILING) -> Tensor:
    """Whether the end-effector is at or above the ceiling, bool of shape ``(*batch, 1)``."""
    return end_effector_position(obs)[..., 2:3] >= ceiling


def panda_margin(obs: Tensor, *, ceiling: float = CEILING) -> Tensor:
    """The end-effector's distance below the ceiling (m), shape ``(*batch, 1)``."""
    return ceiling - end_effector_position(obs)[..., 2:3]


def panda_action_limits(
    obs: Tensor,
    *,
    action_bound: float = ACTION_BOUND,
    lower: Sequence[float] = JOINT_LOWER,
    upper: Sequence[float] = JOINT_UPPER,
) -> tuple[Tensor, Tensor]:
    """Residual bounds that keep the position target ``q + u`` inside ``[lower, upper]``.

    ``low = clip(lower - q, -b, b)`` and ``high = clip(upper - q, -b, b)``, so inside the limits
    they contain 0, and beyond one they leave only moves back. Why: the joint the reward cannot
    see (the wrist, ``q_7``, turns the grasp target about its own axis) drifts into its stop,
    and a GP fitted on transitions pinned at a stop has chaotic paths everywhere, even along
    reaches far from the stops (docs/panda_model.md#joint-stops).

    Args:
        obs: Panda states ``[q, q̇]``, ``(*batch, 14)``.

    Returns:
        ``(low, high)``, each ``(*batch, 7)``, in ``[-action_bound, action_bound]``.

    Examples:
        >>> q = torch.tensor(JOINT_UPPER) - torch.tensor([0.2, 0.1, 0, 0, 0, 0, -0.1])
        >>> low, high = panda_action_limits(torch.cat([q, torch.zeros(7)]))
        >>> high  # 0.1 rad left to joint 2's limit, none to 3-6, joint 7 beyond it
        tensor([ 0.1500,  0.1000,  0.0000,  0.0000,  0.0000,  0.0000, -0.1000])
    """
    _check_state(obs)
    q = obs[..., :NUM_JOINTS]
    lower_t = torch.as_tensor(lower, dtype=obs.dtype, device=obs.device)
    upper_t = torch.as_tensor(upper, dtype=obs.dtype, device=obs.device)
    return (
        (lower_t - q).clamp(-action_bound, action_bound),
        (upper_t - q).clamp(-action_bound, action_bound),
    )


@dataclass(frozen=True, eq=False)
class PandaTask(Task):
    """:class:`Task` with the Panda's forward kinematics and the scene geometry.

    Args:
        target: the reach target ``p`` in the base frame, shape ``(3,)``.
        ceiling: the ceiling height in metres above the robot base.
    """

    target: Tensor = field(default_factory=lambda: torch.tensor(TARGET))
    ceiling: float = CEILING

    def end_effector_position(self, obs: Tensor) -> Tensor:
        """See :func:`end_effector_position`: ``(*batch, 14) -> (*batch, 3)``."""
        return end_effector_position(obs)


#: ``"default"``: the reach from the first updates, refined over 25 episodes
#: (docs/train.md#measured-runs);
#: ``"paper"``: :data:`~torchrl_safetraj.tasks.recipe.PAPER` over the paper's 25 episodes.
RECIPES: dict[str, Recipe] = {
    "default": BASE.derive(
        "default",
        description="the Panda as tuned here: reaches from episode 1-2 and holds for 25",
        episodes=25,
        num_paths=20,
        policy_steps=60,
        path_pool=100,
        gp_mean="linear",
        gp_min_lengthscale=0.5,
        explosion_factor=1000.0,
        num_centers=30,
        num_inducing=400,
        gp_inducing="greedy",
        gp_max_iter=50,
        gp_refine_iter=0,
        notes={
            "num_inducing": "the paths' data term over at most 400 of the transitions, picked "
            "by pivoted Cholesky, predicts the next episode as the exact GP and cuts a policy "
            "step 1.3x at N = 1300 (docs/notes/2026-12-24-panda-fast-fit.md)",
            "gp_inducing": "see num_inducing",
            "gp_refine_iter": "a refit that keeps the warm start and fits from scratch on a "
            "subset of 300 for 50 iterations, the better per output, predicts the next episode "
            "as well as one refined on all N and costs a fraction at N = 1250 "
            "(docs/notes/2026-12-24-panda-fast-fit.md)",
            "gp_max_iter": "see gp_refine_iter",
            "policy_steps": "the reach is found in the first updates and then only refined: "
            "60 steps keep a run of 25 episodes under 30 minutes",
            "path_pool": "100 functions drawn once per update, 20 per step, halve a policy "
            "step and the arm learns as fast (docs/notes/2026-12-18-path-pool.md)",
            "gp_mean": "the arm's deltas are nearly linear: a linear prior mean and smooth "
            "residual GPs turn 50-step path Jacobians of 1e53 into about 2 "
            "(docs/panda_model.md)",
            "gp_min_lengthscale": "see gp_mean",
            "gp_restart": "a refit warm-started for 10 iterations drifted to worse "
            "hyper-parameters, whose paths exploded: keep the better of both per output "
            "(docs/panda_model.md)",
            "explosion_factor": "an update whose gradients exploded walked a reaching policy "
            "off its target: fall back to the last policy that succeeded (docs/panda_model.md)",
            "init_weight_std": "zero residuals hold the arm far below the ceiling: a start safe "
            "by construction (random weights of std 0.3 hit it on 4 of seeds 0-50, "
            "docs/panda_model.md)",
        },
    ),
    "paper": BASE.derive(
        "paper", description="the algorithm as the paper publishes it", **PAPER, episodes=25
    ),
}


def make_panda_task(
    *,
    target: Sequence[float] = TARGET,
    ceiling: float = CEILING,
    penalty_center: float | None = None,
    penalty_slope: float = PENALTY_SLOPE,
    action_bound: float = ACTION_BOUND,
    init_q_std: float = 0.02,
    init_qd_std: float = 1e-3,
) -> PandaTask:
    """The constrained Panda reach as a :class:`PandaTask`.

    Args:
        target: reach target ``p`` in the base frame (m).
        ceiling: violation when the end-effector's height is ``>= ceiling`` (m).
        penalty_center: height where the penalty is ``−½`` (m); default ``ceiling - 0.1``
            (``PENALTY_OFFSET``), the paper's 0.75 m under its 0.85 m ceiling, so a lower
            ceiling brings its penalty down with it.
        penalty_slope: steepness of the penalty sigmoid (1/m).
        action_bound: the residuals are bounded to ``[-action_bound, action_bound]`` rad.
        init_q_std: initial joint-position noise around :data:`READY_POSE` (rad).
        init_qd_std: initial joint-velocity noise around zero (rad/s).

    Raises:
        ValueError: if ``target`` does not have 3 entries or a scale is not positive.

    Examples:
        >>> task = make_panda_task()
        >>> x0 = task.initial_distribution(dtype=torch.float64).sample((5,))
        >>> task.reward(x0).shape, task.violation(x0).any().item()
        (torch.Size([5, 1]), False)
        >>> task.end_effector_position(x0).shape
        torch.Size([5, 3])
    """
    target_t = torch.as_tensor(target, dtype=torch.get_default_dtype())
    if target_t.shape != (3,):
        raise ValueError(f"target must have 3 entries [x, y, z], got {tuple(target_t.shape)}.")
    for name, value in (
        ("penalty_slope", penalty_slope),
        ("action_bound", action_bound),
        ("init_q_std", init_q_std),
        ("init_qd_std", init_qd_std),
    ):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}.")

    if penalty_center is None:
        penalty_center = ceiling - PENALTY_OFFSET
    bound = torch.full((NUM_JOINTS,), float(action_bound))
    return PandaTask(
        name="panda",
        obs_dim=2 * NUM_JOINTS,
        action_dim=NUM_JOINTS,
        action_low=-bound,
        action_high=bound,
        dt=DT,
        horizon=HORIZON,
        init_mean=torch.tensor(READY_POSE + (0.0,) * NUM_JOINTS),
        init_std=torch.tensor((init_q_std,) * NUM_JOINTS + (init_qd_std,) * NUM_JOINTS),
        target_distance=functools.partial(panda_target_distance, target=target_t),
        reward_width=1.0,
        penalty_fn=functools.partial(panda_penalty, center=penalty_center, slope=penalty_slope),
        violation_fn=functools.partial(panda_violation, ceiling=ceiling),
        margin_fn=functools.partial(panda_margin, ceiling=ceiling),
        success_tolerance=0.05,
        success_steps=1,
        target=target_t,
        ceiling=float(ceiling),
        action_limits_fn=functools.partial(panda_action_limits, action_bound=float(action_bound)),
        env_id="SafePandaReach-v0",
        recipes=RECIPES,
    )


#: the warm-up's random actions under the binding ceiling span this fraction of the range: a
#: uniform random episode there ends at its first violation within a few steps, too few data
#: for the first fit (docs/panda_model.md#a-ceiling-that-binds)
BINDING_RANDOM_ACTION_SCALE = 0.2


def make_low_ceiling_panda_task(*, ceiling: float = BINDING_CEILING, **options) -> PandaTask:
    """The Panda under the ceiling that binds (:data:`BINDING_CEILING`, task ``"panda-low-ceiling"``):
    :func:`make_panda_task` with that ceiling, whose default recipe's random warm-up moves at
    :data:`BINDING_RANDOM_ACTION_SCALE` of the action range (the paper recipe keeps the whole).

    Args:
        ceiling: the ceiling's height (m).
        **options: the other keywords of :func:`make_panda_task`.

    Examples:
        >>> task = make_low_ceiling_panda_task()
        >>> task.ceiling, task.recipe()["random_action_scale"], task.recipe("paper")["random_action_scale"]
        (0.52, 0.2, 1.0)
    """
    task = make_panda_task(ceiling=ceiling, **options)
    default = task.recipe().derive(
        "default",
        description="the Panda as tuned here, with a slower random warm-up under a low ceiling",
        random_action_scale=BINDING_RANDOM_ACTION_SCALE,
        num_inducing=0,
        gp_max_iter=100,
        gp_refine_iter=10,
        notes={"random_action_scale": "a uniform random episode ends at its first violation "
               "within a few steps: too few data for the first fit (docs/panda_model.md)",
               "num_inducing": "the exact GP refined on all data, as in the measured grid: the "
               "subset-only fit's predictive densities were 0.5-2.3 nats per datum lower on "
               "the Panda's data, unmeasured where the ceiling binds "
               "(docs/notes/2026-12-24-panda-fast-fit.md)",
               "gp_max_iter": "see num_inducing", "gp_refine_iter": "see num_inducing"},
    )  # fmt: skip
    return dataclasses.replace(
        task, name="panda-low-ceiling", recipes={**task.recipes, "default": default}
    )


__all__ = [
    "ACTION_BOUND",
    "CEILING",
    "DT",
    "EE_LINK",
    "HORIZON",
    "JOINT_LOWER",
    "JOINT_UPPER",
    "READY_POSE",
    "TARGET",
    "URDF_PATH",
    "PandaTask",
    "end_effector_position",
    "make_low_ceiling_panda_task",
    "make_panda_task",
    "panda_action_limits",
    "panda_margin",
    "panda_penalty",
    "panda_target_distance",
    "panda_violation",
]
