"""The two external baselines of ``benchmarks/pathwise.py``, both carrying our fitted posterior.

* :func:`botorch_matheron_sampler`: botorch's ``draw_matheron_paths`` (Matheron's rule, paper
  Eq. 7) on a botorch ``SingleTaskGP`` that holds exactly the data and hyper-parameters of a
  fitted :class:`~torchrl_safetraj.models.GPDynamics`, in its standardised units.
* :func:`torchrl_moment_matching`: TorchRL's moment-matching PILCO model
  ``torchrl.modules.models.GPWorldModel``, with its variance-scaling fault corrected, stepping a
  Gaussian state belief (the moment-matching alternative to the paper's sampled rollouts).

=========================================  ======================================================
paper / PILCO                              here
=========================================  ======================================================
Eq. 3  ARD RBF kernel, one GP per output   ``SingleTaskGP`` batch ``[D]`` (botorch) or ``D``
                                           single-output GPs (TorchRL)
Eq. 7  ``f + k(., X)(K + s^2 I)^{-1}``     botorch ``MatheronPath``: ``prior_paths`` (random
       ``(y - f(X) - e)``                  Fourier features) + ``update_paths`` (kernel rows)
PILCO Eqs. 10-23 (moment matching)         ``GPWorldModel.uncertain_forward``
=========================================  ======================================================
"""

from __future__ import annotations

import ctypes
import time
from functools import partial

import torch
from botorch.models import ModelListGP, SingleTaskGP
from botorch.sampling.pathwise import draw_kernel_feature_paths, draw_matheron_paths
from gpytorch.constraints import Positive
from gpytorch.kernels import RBFKernel, ScaleKernel
from gpytorch.likelihoods import GaussianLikelihood
from gpytorch.means import ConstantMean
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn
from torchrl.modules.models import GPWorldModel

from torchrl_safetraj.models import GPDynamics


def _single_task_gp(
    inputs: Tensor,
    targets: Tensor,
    *,
    lengthscale: Tensor,
    outputscale: Tensor,
    noise: Tensor,
    mean: Tensor,
) -> SingleTaskGP:
    """A frozen botorch ``SingleTaskGP`` with the given hyper-parameters and no transforms.

    Args:
        inputs: ``(N, E)``.
        targets: ``(N, m)``; ``m > 1`` outputs become a gpytorch batch ``[m]``, as botorch does.
        lengthscale: ``(m, E)``.
        outputscale: ``(m,)``.
        noise: noise variances, ``(m,)``.
        mean: constant prior means, ``(m,)``.

    Returns:
        The model in eval mode, its hyper-parameters without gradients.
    """
    num_out, dim = targets.shape[-1], inputs.shape[-1]
    batch = torch.Size([num_out]) if num_out > 1 else torch.Size()
    # Built in the data's dtype *before* the values are set: setting float64 values on a
    # float32 module rounds them (e.g. a length-scale of 1e4 moved by 1e-3 relative).
    covar = ScaleKernel(RBFKernel(ard_num_dims=dim, batch_shape=batch), batch_shape=batch)
    likelihood = GaussianLikelihood(batch_shape=batch, noise_constraint=Positive())
    mean_module = ConstantMean(batch_shape=batch)
    for module in (covar, likelihood, mean_module):
        module.to(inputs.dtype)
    with torch.no_grad():
        covar.base_kernel.lengthscale = lengthscale.reshape(*batch, 1, dim)
        covar.outputscale = outputscale.reshape(batch)
        likelihood.noise = noise.reshape(*batch, 1)
        mean_module.constant = mean.reshape(batch)
    model = SingleTaskGP(
        inputs,
        targets,
        likelihood=likelihood,
        covar_module=covar,
        mean_module=mean_module,
        outcome_transform=None,
    )
    return model.requires_grad_(False).eval()


def botorch_model(gp: GPDynamics) -> SingleTaskGP:
    """``gp``'s posterior as one botorch ``SingleTaskGP``, in ``gp``'s standardised units.

    Inputs ``(z - input_mean) / input_std``, targets ``(delta - target_mean) / target_std``, the
    normalised length-scales, signal and noise variances, and a zero prior mean: the model
    ``gp`` itself conditions on. ``D > 1`` outputs are a gpytorch batch ``[D]`` (botorch's
    batched multi-output form; its exact-GP pathwise sampler evaluates it correctly).

    Args:
        gp: a fitted (exact) :class:`GPDynamics`.

    Returns:
        The botorch model, in eval mode; its predictions must be unstandardised by the caller.
    """
    scale = gp.target_std**2
    return _single_task_gp(
        (gp.train_inputs - gp.input_mean) / gp.input_std,
        (gp.train_targets - gp.target_mean) / gp.target_std,
        lengthscale=gp.lengthscale / gp.input_std,
        outputscale=gp.outputscale / scale,
        noise=gp.noise / scale,
        mean=torch.zeros_like(gp.target_mean),
    )


def botorch_output_models(gp: GPDynamics) -> list[SingleTaskGP]:
    """``gp``'s posterior as ``D`` single-output botorch GPs in the units of the data.

    Each holds the raw inputs ``(x, u)`` and the raw deltas of one output, with
    ``gp.lengthscale[d]``, ``gp.outputscale[d]``, ``gp.noise[d]`` and the constant prior mean
    ``gp.target_mean[d]``; no transforms, so ``model.posterior`` is in the units of the data.

    Args:
        gp: a fitted (exact) :class:`GPDynamics`.

    Returns:
        ``D`` models in eval mode.
    """
    return [
        _single_task_gp(
            gp.train_inputs,
            gp.train_targets[:, d : d + 1],
            lengthscale=gp.lengthscale[d],
            outputscale=gp.outputscale[d],
            noise=gp.noise[d],
            mean=gp.target_mean[d],
        )
        for d in range(gp.obs_dim)
    ]


def _check_exact(gp: GPDynamics, caller: str) -> None:
    if gp.num_inducing is not None or gp.num_data == 0:
        raise ValueError(
            f"{caller} needs a fitted exact GPDynamics (num_inducing=None, fit(data) called), "
            f"got num_inducing={gp.num_inducing} and {gp.num_data} training points."
        )


class BotorchPaths(nn.Module):
    """botorch Matheron paths behind our ``paths(observation, action, path_id)`` interface.

    botorch evaluates every path at every input (``paths(x)`` is ``(P, D, B)``). To evaluate
    row ``b`` on path ``path_id[b]`` only, the paths' weight buffers (prior feature weights
    ``(P, D, F)`` and update weights ``(P, D, N)``) are gathered by ``path_id`` and botorch's
    own ``MatheronPath.forward`` runs on them with the rows as a batch dimension
    (``torch.func.functional_call``): a cost of ``B D (F + N)``, linear in ``B``, with botorch's
    feature maps and kernels unchanged.

    Args:
        paths: a botorch ``MatheronPath`` drawn from :func:`botorch_model`.
        gp: the model it was drawn for (its standardisation).
        num_paths: ``P``.
    """

    def __init__(self, paths: nn.Module, gp: GPDynamics, num_paths: int):
        super().__init__()
        self.paths = paths
        self.num_paths = num_paths
        self.obs_dim = gp.obs_dim
        self.action_dim = gp.action_dim
        self.batch_dims = 1 if gp.obs_dim > 1 else 0
        for name in ("input_mean", "input_std", "target_mean", "target_std"):
            self.register_buffer(name, getattr(gp, name).clone())

    def forward(self, observation: Tensor, action: Tensor, path_id: Tensor) -> Tensor:
        """Evaluates row ``b`` on path ``path_id[b]``.

        Args:
            observation: ``(B, D)``.
            action: ``(B, U)``.
            path_id: ``(B,)`` int64 in ``[0, P)``.

        Returns:
            ``delta``, ``(B, D)``, differentiable in ``observation`` and ``action``.
        """
        x = (torch.cat([observation, action], dim=-1) - self.input_mean) / self.input_std
        rows = x.shape[0]
        x = x.view(rows, *(1,) * self.batch_dims, 1, x.shape[-1])  # (B, [1,] 1, E)
        buffers = {
            f"paths.{name}.weight": self.paths.paths[name].weight.index_select(0, path_id)
            for name in ("prior_paths", "update_paths")
        }
        standardised = torch.func.functional_call(self.paths, buffers, (x,))
        return self.target_mean + self.target_std * standardised.reshape(rows, self.obs_dim)


def botorch_matheron_sampler(
    gp: GPDynamics, num_paths: int, *, num_features: int = 1024
) -> BotorchPaths:
    """Draws ``num_paths`` posterior paths of ``gp`` with botorch's ``draw_matheron_paths``.

    botorch's defaults are kept: one random-Fourier basis of ``num_features`` (sine, cosine)
    features per output shared by all paths, scrambled-Sobol frequencies and prior weights, and
    the exact Gaussian update. The model is :func:`botorch_model`, so the posterior is ``gp``'s.

    Costs are botorch's: drawing evaluates the prior paths at the data by a broadcast matmul
    that materialises ``P x D x N x F`` features (``8 P D N F`` bytes in float64: 3.3 GB at
    ``P = 100``, ``N = 1000``, ``D = 4``, ``F = 1024``; 16 GB at ``P = 500``). Evaluation is
    linear in the rows, see :class:`BotorchPaths`.

    Args:
        gp: a fitted (exact) :class:`GPDynamics`.
        num_paths: ``P``.
        num_features: random Fourier features per output (even; botorch's default 1024).

    Returns:
        :class:`BotorchPaths`, called as ``step(observation (P, D), action (P, U), path_id (P,))``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_safetraj.models import GPDynamics
        >>> obs, act = torch.randn(30, 2, dtype=torch.float64), torch.randn(30, 1, dtype=torch.float64)
        >>> data = TensorDict({"observation": obs, "action": act,
        ...                    ("next", "observation"): obs + 0.1 * torch.sin(obs)}, [30])
        >>> step = botorch_matheron_sampler(GPDynamics(2, 1).fit(data), 4, num_features=64)
        >>> step(obs[:4], act[:4], torch.arange(4)).shape
        torch.Size([4, 2])
    """
    _check_exact(gp, "botorch_matheron_sampler")
    prior_sampler = partial(draw_kernel_feature_paths, num_features=num_features)
    with torch.no_grad():
        paths = draw_matheron_paths(
            botorch_model(gp), torch.Size([num_paths]), prior_sampler=prior_sampler
        )
    return BotorchPaths(paths, gp, num_paths)


class MomentMatchingRollout:
    """A Gaussian state belief stepped through TorchRL's ``GPWorldModel.uncertain_forward``.

    The action belief is fixed (no policy): mean ``action_mean``, covariance
    ``action_var * I`` and zero state-action cross-covariance. The action mean is a leaf with
    ``requires_grad``, standing in for a policy parameter in the timed backward pass.

    Args:
        world_model: a corrected ``GPWorldModel`` from :func:`torchrl_moment_matching`.
        target_mean: the constant prior mean of the deltas, ``(D,)``; TorchRL's moment matching
            assumes a zero-mean GP, so it is conditioned on centred targets and this is added
            back to each predicted mean (it shifts no variance or covariance).
        initial_mean: ``(D,)``.
        initial_var: ``(D, D)``.
        action_mean: ``(U,)``.
        action_var: ``(U, U)``.
    """

    def __init__(
        self,
        world_model: GPWorldModel,
        target_mean: Tensor,
        initial_mean: Tensor,
        initial_var: Tensor,
        action_mean: Tensor,
        action_var: Tensor,
    ):
        self.world_model = world_model
        self.target_mean = target_mean
        self.initial_mean = initial_mean
        self.initial_var = initial_var
        self.action_mean = action_mean.clone().requires_grad_(True)
        self.action_var = action_var
        self.cross_covariance = initial_mean.new_zeros(
            initial_mean.shape[-1], action_mean.shape[-1]
        )

    def step(self, mean: Tensor, var: Tensor) -> tuple[Tensor, Tensor]:
        """One moment-matching step of the belief ``N(mean, var)``.

        Args:
            mean: ``(B, D)``.
            var: ``(B, D, D)``.

        Returns:
            The next belief's mean ``(B, D)`` and covariance ``(B, D, D)`` (observation noise
            included, as PILCO propagates it).
        """
        rows = mean.shape[0]
        td = TensorDict(
            {
                ("observation", "mean"): mean,
                ("observation", "var"): var,
                ("action", "mean"): self.action_mean.expand(rows, -1),
                ("action", "var"): self.action_var.expand(rows, -1, -1),
                ("action", "cross_covariance"): self.cross_covariance.expand(rows, -1, -1),
            },
            batch_size=[rows],
        )
        td = self.world_model.uncertain_forward(td)
        return td["next", "observation", "mean"] + self.target_mean, td[
            "next", "observation", "var"
        ]

    def rollout(self, num_steps: int) -> tuple[Tensor, Tensor]:
        """``num_steps`` steps from the initial belief; returns the last ``(1, D)``, ``(1, D, D)``."""
        mean, var = self.initial_mean.unsqueeze(0), self.initial_var.unsqueeze(0)
        for _ in range(num_steps):
            mean, var = self.step(mean, var)
        return mean, var

    def step_time_and_peak_memory(self, num_steps: int, *, backward: bool = False) -> dict:
        """Times a ``num_steps`` rollout and measures its peak resident memory.

        Memory is the process's peak resident set size (``VmHWM`` in ``/proc/self/status``)
        during the rollout minus the resident size before it. First glibc's ``malloc_trim(0)``
        hands the heap's free pages back to the OS (otherwise memory freed by earlier work is
        reused without raising the RSS and the peak is under-counted) and writing ``5`` to
        ``/proc/self/clear_refs`` resets the peak; so it counts the rollout's own tensors,
        autograd graph included, whatever ran earlier in the process. Linux (glibc) only.

        Args:
            num_steps: rollout length; per-step figures are totals divided by it.
            backward: also backpropagate ``mean.sum() + var.diagonal().sum()`` of the last belief
                to the action mean (the autograd graph of every step is then kept, which is
                what makes PILCO's memory grow with ``N^2`` per step).

        Returns:
            ``{"seconds_per_step": float, "peak_memory_bytes": int}``.
        """
        ctypes.CDLL("libc.so.6").malloc_trim(0)
        with open("/proc/self/clear_refs", "w") as refs:
            refs.write("5")
        before = _status_bytes("VmRSS")
        start = time.perf_counter()
        with torch.set_grad_enabled(backward):
            mean, var = self.rollout(num_steps)
            if backward:
                (mean.sum() + var.diagonal(dim1=-2, dim2=-1).sum()).backward()
        seconds = time.perf_counter() - start
        peak = _status_bytes("VmHWM")
        return {"seconds_per_step": seconds / num_steps, "peak_memory_bytes": peak - before}


def _status_bytes(field: str) -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"/proc/self/status has no {field} line; memory is measured on Linux only.")


def torchrl_moment_matching(
    gp: GPDynamics,
    data: TensorDictBase,
    *,
    initial_var: float = 1e-2,
    action_mean: float = 0.0,
    action_var: float = 1e-2,
    check_points: int = 5,
) -> MomentMatchingRollout:
    """TorchRL's ``GPWorldModel`` (moment matching) holding ``gp``'s posterior, corrected.

    The fault: ``GPWorldModel.fit`` fits botorch ``SingleTaskGP`` s, whose default ``Standardize``
    outcome transform puts the learned signal and noise variances in standardised units, yet
    caches ``(K + s^2 I)^{-1}`` and ``beta`` with those variances against the *raw* targets. Its
    means survive (they are invariant to a common scale of signal and noise), but every variance
    it propagates is too small or too large by ``1 / target_std^2`` per output, while
    ``deterministic_forward`` (botorch's own posterior) is right.

    The correction: no TorchRL fit. Every buffer ``uncertain_forward`` reads is written from
    ``gp`` in the units of the data: ``X_tilde_train`` (raw inputs of ``data``), ``ell``
    (``gp.lengthscale``), ``alpha_sq`` (``gp.outputscale``), ``sigma_sq_eps`` (``gp.noise``),
    ``_cached_inv_K_noisy`` and ``_cached_beta`` (centred targets, computed here without
    TorchRL's extra ``1e-6`` jitter, which at small delta scales rivals the noise itself);
    ``model_list`` (used by ``deterministic_forward``) becomes :func:`botorch_output_models`.
    :class:`MomentMatchingRollout` adds ``gp.target_mean`` back to each mean. The result is then
    checked: at ``check_points`` training inputs and as many midpoints between them, with zero
    input covariance, ``uncertain_forward`` must return ``gp.predict``'s mean and its variance
    plus ``gp.noise`` (PILCO propagates noisy states), less TorchRL's fixed ``1e-8`` jitter, to
    ``1e-6`` of the prior standard deviation and variance, else this raises ``RuntimeError``.
    (The scale is the prior's because TorchRL forms ``(K + s^2 I)^{-1}`` explicitly: near-noise-
    free data leave it an error of about ``1e-8`` of the prior variance, which at the training
    inputs is up to ``1e-3`` of the posterior variance.)

    Args:
        gp: a fitted (exact) :class:`GPDynamics`.
        data: the transitions ``gp`` was fitted on (``"observation"``, ``"action"``,
            ``("next", "observation")``, batch ``[N]``).
        initial_var: initial state covariance ``initial_var * I``; the initial mean is the mean
            observation of ``data``.
        action_mean: the fixed action mean (every entry).
        action_var: fixed action covariance ``action_var * I``.
        check_points: training inputs (and midpoints) used for the correction check.

    Returns:
        :class:`MomentMatchingRollout`.

    Raises:
        ValueError: if ``gp`` is sparse or ``data`` is not the data ``gp`` was fitted on.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_safetraj.models import GPDynamics
        >>> obs, act = torch.randn(20, 2, dtype=torch.float64), torch.randn(20, 1, dtype=torch.float64)
        >>> data = TensorDict({"observation": obs, "action": act,
        ...                    ("next", "observation"): obs + 0.1 * torch.sin(obs)}, [20])
        >>> rollout = torchrl_moment_matching(GPDynamics(2, 1).fit(data), data)
        >>> [t.shape for t in rollout.rollout(2)]
        [torch.Size([1, 2]), torch.Size([1, 2, 2])]
    """
    _check_exact(gp, "torchrl_moment_matching")
    obs, act = data["observation"].to(gp.dtype), data["action"].to(gp.dtype)
    inputs = torch.cat([obs, act], dim=-1)
    targets = data["next", "observation"].to(gp.dtype) - obs
    if inputs.shape != gp.train_inputs.shape or not torch.equal(inputs, gp.train_inputs):
        raise ValueError(
            f"data ({inputs.shape[0]} transitions) is not the data gp was fitted on "
            f"({gp.num_data} transitions); pass the same TensorDict as gp.fit(data)."
        )
    world = GPWorldModel(gp.obs_dim, gp.action_dim).to(gp.dtype)
    _load_posterior(world, gp, inputs, targets)
    midpoints = (inputs[:check_points] + inputs[1 : check_points + 1]) / 2
    _check_against(world, gp, torch.cat([inputs[:check_points], midpoints]))
    dtype = gp.dtype
    return MomentMatchingRollout(
        world,
        gp.target_mean,
        initial_mean=obs.mean(0),
        initial_var=initial_var * torch.eye(gp.obs_dim, dtype=dtype),
        action_mean=torch.full((gp.action_dim,), action_mean, dtype=dtype),
        action_var=action_var * torch.eye(gp.action_dim, dtype=dtype),
    )


@torch.no_grad()
def _load_posterior(world: GPWorldModel, gp: GPDynamics, inputs: Tensor, targets: Tensor) -> None:
    """Writes ``gp``'s posterior (data units, centred targets) into TorchRL's caches."""
    lengthscale, outputscale, noise = gp.lengthscale, gp.outputscale, gp.noise
    scaled = inputs.unsqueeze(0) / lengthscale.unsqueeze(1)  # (D, N, E)
    gram = outputscale[:, None, None] * torch.exp(-0.5 * torch.cdist(scaled, scaled).pow(2))
    gram = gram + noise[:, None, None] * torch.eye(inputs.shape[0], dtype=inputs.dtype)
    chol = torch.linalg.cholesky(gram)
    centred = (targets - gp.target_mean).T.unsqueeze(-1)  # (D, N, 1)
    world.X_tilde_train = inputs.clone()
    world.ell = lengthscale.clone()
    world.alpha_sq = outputscale.unsqueeze(-1).clone()
    world.sigma_sq_eps = noise.clone()
    world._cached_inv_K_noisy = torch.cholesky_inverse(chol)
    world._cached_beta = torch.cholesky_solve(centred, chol).squeeze(-1)
    world.model_list = ModelListGP(*botorch_output_models(gp))


def _check_against(world: GPWorldModel, gp: GPDynamics, inputs: Tensor) -> None:
    """Raises unless ``uncertain_forward`` at zero input covariance reproduces ``gp.predict``."""
    obs, act = inputs[:, : gp.obs_dim], inputs[:, gp.obs_dim :]
    rows, dim, udim = obs.shape[0], gp.obs_dim, gp.action_dim
    zeros = inputs.new_zeros
    td = TensorDict(
        {
            ("observation", "mean"): obs,
            ("observation", "var"): zeros(rows, dim, dim),
            ("action", "mean"): act,
            ("action", "var"): zeros(rows, udim, udim),
            ("action", "cross_covariance"): zeros(rows, dim, udim),
        },
        batch_size=[rows],
    )
    with torch.no_grad():
        td = world.uncertain_forward(td)
        mean, var = gp.predict(obs, act)
    got_mean = td["next", "observation", "mean"] - obs + gp.target_mean
    # uncertain_forward adds a fixed 1e-8 * I to every covariance it returns.
    got_var = td["next", "observation", "var"].diagonal(dim1=-2, dim2=-1) - 1e-8
    prior_var = gp.outputscale + gp.noise
    mean_err = ((got_mean - mean).abs() / prior_var.sqrt()).max()
    var_err = ((got_var - var - gp.noise).abs() / prior_var).max()
    if mean_err > 1e-6 or var_err > 1e-6:
        raise RuntimeError(
            "the corrected TorchRL GPWorldModel disagrees with gp.predict (relative mean error "
            f"{mean_err:.2e}, variance error {var_err:.2e}); TorchRL's uncertain_forward may have "
            "changed."
        )
