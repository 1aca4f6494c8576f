"""GP dynamics model: ``D`` independent GPs on the state deltas (paper, Sec. III and V).

=====================================  ==========================================================
paper                                  here
=====================================  ==========================================================
Eq. 1  ``x_t = f(x_{t-1}, u_{t-1})``   inputs ``z = (x_{t-1}, u_{t-1})``, targets ``x_t - x_{t-1}``
prior mean ``m`` (Sec. III: ``m = 0``)  ``mean="zero"``; ``mean="linear"``: ``m(z) = W z + c``
Eq. 3  ARD RBF kernel                  ``ScaleKernel(RBFKernel(ard_num_dims=D+U))``, batch ``[D]``
Eq. 4  log marginal likelihood         maximised by L-BFGS (exact or Titsias' collapsed bound)
Eqs. 5-6  posterior mean / variance    :meth:`GPDynamics.predict`
Eq. 7  Matheron's rule                 :meth:`GPDynamics.sample_paths`
``sigma_eps^2 = 1e-4`` nugget          ``noise_floor`` (a lower bound on the learned noise)
=====================================  ==========================================================

Inputs and targets are standardised inside the model; every reported quantity is in the units
of the data. With ``mean="linear"`` the GP models the residuals ``x_t - x_{t-1} - m(z)`` of a
ridge regression fitted before the hyper-parameters, and its targets are standardised by the
residuals' scale.
"""

from __future__ import annotations

import gpytorch
import torch
from tensordict import TensorDictBase
from torch import Tensor, nn

from torchrl_safetraj.models._fit_strategy import (
    PreviousFit,
    StagedFit,
    Standardisation,
    default_hyperparameters,
)
from torchrl_safetraj.models._inducing import FAR, greedy_inducing
from torchrl_safetraj.models.base import column_statistics, model_inputs, transition_pairs
from torchrl_safetraj.models.pathwise import DEFAULT_MAX_MEMORY, GPSamplePaths, draw_paths
from torchrl_safetraj.models.posterior import ExactPosterior, SparsePosterior

MEAN_FUNCTIONS = ("zero", "linear")
INDUCING = ("learned", "greedy")


class GPDynamics(nn.Module):
    """``D`` independent GPs with ARD RBF kernels modelling the state deltas.

    Args:
        obs_dim: state dimension ``D``.
        action_dim: action dimension ``U``.
        num_inducing: ``M`` inducing inputs for a sparse variational GP (Titsias); ``None``
            (default) uses the exact GP.
        inducing: how the sparse GP's inducing inputs are found. ``"learned"`` (default):
            fitted with the hyper-parameters by Titsias' collapsed bound. ``"greedy"``: the
            hyper-parameters are fitted as for the exact GP, then each output picks ``M`` of
            the training inputs by pivoted Cholesky (:mod:`._inducing`), at ``O(N M^2)``
            without a gradient; with ``refine_iter=0`` a refit then costs nothing of order
            ``N^3``, and the paths' data term is over ``M`` points whatever ``N``.
        noise_floor: lower bound on each output's noise variance in standardised units (the
            paper's ``1e-4`` nugget).
        min_lengthscale: lower bound on the length-scales in standardised input units. Without
            it, targets that look like noise (few points in many dimensions) drive length-scales
            to zero, and the paths' gradients overflow.
        center_targets: if ``False`` (default) the prior mean of the deltas is zero, as in the
            paper (Sec. III, ``m = 0``): far from the data a path predicts no change of state.
            ``True`` centres the targets on their data mean instead (a constant prior mean),
            which makes every imagined state drift at the data's average rate far from the data.
            The linear mean has its own intercept, so this has no effect with ``mean="linear"``.
        mean: prior mean function of the deltas. ``"zero"`` (default, the paper's). ``"linear"``:
            ``m(z) = W z + c``, a ridge regression of the deltas on the inputs fitted before the
            hyper-parameters; the GPs then model the residuals, and far from the data a path
            extrapolates linearly. For systems whose deltas are nearly linear in ``(x, u)``
            (the Panda's position-controlled joints), where a zero-mean GP on little data
            explains the linear trend with short length-scales and its paths turn chaotic
            (docs/panda_model.md). ``W`` and ``c`` are buffers (:attr:`mean_weight`,
            :attr:`mean_bias`), used by :meth:`predict` and the paths alike.
        mean_ridge: ridge penalty of the linear mean, as a fraction of the standardised inputs'
            unit variance (``W`` minimises ``|Y - X W^T|^2 + mean_ridge N |W|^2`` on standardised
            data); it keeps the fit well posed with fewer transitions than inputs.
        max_iter: L-BFGS iterations (per output) on at most ``fit_subset_size`` transitions:
            all of them when there are no more, else a random subset of that many (an
            evaluation ``(N / fit_subset_size)^3`` times cheaper) as the first stage of a fit
            from scratch.
        refine_iter: L-BFGS iterations (per output) on all ``N > fit_subset_size``
            transitions: after the subset stage of a fit from scratch, or alone in a
            warm-started refit (which thus costs about ``refine_iter`` evaluations of the full
            likelihood). ``0`` (with ``restart``): no stage on all the data; beyond
            ``fit_subset_size`` transitions a refit keeps the warm start as it is, fits from
            the default start on the subset, and all the data only pick each output's better
            one. A refit then costs ``max_iter`` evaluations of ``O(fit_subset_size^3)``
            whatever ``N``.
        fit_subset_size: see ``max_iter`` (for the sparse GP at least ``2 num_inducing``).
        fit_tolerance: an output's L-BFGS stops when its loss per datum changes by less than
            this.
        restart: a refit also starts from the default hyper-parameters (see :meth:`fit`);
            ``False``: only if the warm start diverges, at half the cost.
        dtype: dtype of the model's state; fitting in ``torch.float64`` is recommended, paths
            can be cast for fast rollouts with ``sample_paths(..., dtype=torch.float32)``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> obs, act = torch.randn(40, 2, dtype=torch.float64), torch.randn(40, 1, dtype=torch.float64)
        >>> data = TensorDict({"observation": obs, "action": act,
        ...                    ("next", "observation"): obs + 0.1 * torch.sin(obs) + 0.05 * act}, [40])
        >>> gp = GPDynamics(2, 1).fit(data)
        >>> mean, var = gp.predict(obs[:3], act[:3])
        >>> mean.shape, var.shape
        (torch.Size([3, 2]), torch.Size([3, 2]))
        >>> paths = gp.sample_paths(8)
        >>> paths(obs[:5], act[:5], torch.tensor([0, 1, 2, 3, 7])).shape
        torch.Size([5, 2])
        >>> linear = GPDynamics(2, 1, mean="linear").fit(data)  # GPs on the linear fit's residuals
        >>> linear.mean_weight.shape, linear.prior_mean(obs[:3], act[:3]).shape
        (torch.Size([2, 3]), torch.Size([3, 2]))
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        num_inducing: int | None = None,
        inducing: str = "learned",
        noise_floor: float = 1e-4,
        min_lengthscale: float = 0.1,
        center_targets: bool = False,
        mean: str = "zero",
        mean_ridge: float = 1e-3,
        max_iter: int = 100,
        refine_iter: int = 10,
        fit_subset_size: int = 300,
        fit_tolerance: float = 1e-6,
        restart: bool = True,
        dtype: torch.dtype = torch.float64,
    ):
        super().__init__()
        if obs_dim < 1 or action_dim < 0:
            raise ValueError(
                f"obs_dim must be >= 1 and action_dim >= 0, got {obs_dim}, {action_dim}."
            )
        if num_inducing is not None and num_inducing < 1:
            raise ValueError(
                f"num_inducing must be a positive integer or None, got {num_inducing}."
            )
        if inducing not in INDUCING:
            raise ValueError(
                f"inducing must be one of {INDUCING}, got {inducing!r}: 'learned' fits the "
                "inducing inputs by Titsias' bound, 'greedy' picks them from the data."
            )
        if mean not in MEAN_FUNCTIONS:
            raise ValueError(
                f"mean must be one of {MEAN_FUNCTIONS}, got {mean!r}: 'zero' is the paper's prior "
                "mean, 'linear' a ridge regression of the deltas on (observation, action)."
            )
        if not mean_ridge > 0:
            raise ValueError(f"mean_ridge must be > 0, got {mean_ridge}.")
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.mean = mean
        self.mean_ridge = mean_ridge
        self.num_inducing = num_inducing
        self.inducing = inducing
        if fit_subset_size < 2 or refine_iter < 0 or fit_tolerance < 0:
            raise ValueError(
                f"fit_subset_size must be >= 2, refine_iter >= 0 and fit_tolerance >= 0, got "
                f"{fit_subset_size}, {refine_iter} and {fit_tolerance}."
            )
        if refine_iter == 0 and not restart:
            raise ValueError(
                "refine_iter=0 keeps a refit's warm start as it is, so it needs restart=True "
                "(the fit from the default start on the subset); or set refine_iter >= 1."
            )
        self.max_iter = max_iter
        self.refine_iter = refine_iter
        self.fit_subset_size = fit_subset_size
        self.fit_tolerance = fit_tolerance
        self.restart = restart
        self.noise_floor = noise_floor
        self.min_lengthscale = min_lengthscale
        self.center_targets = center_targets
        in_dim = obs_dim + action_dim
        self.covar_module, self.likelihood = default_hyperparameters(
            obs_dim, in_dim, min_lengthscale=min_lengthscale, noise_floor=noise_floor
        )
        if num_inducing is not None:
            self.inducing_points = nn.Parameter(torch.zeros(obs_dim, num_inducing, in_dim))
        for name, size in (
            ("train_inputs", (0, in_dim)),
            ("train_targets", (0, obs_dim)),
            ("input_mean", (in_dim,)),
            ("input_std", (in_dim,)),
            ("target_mean", (obs_dim,)),
            ("target_std", (obs_dim,)),
            ("mean_weight", (obs_dim, in_dim)),
            ("mean_bias", (obs_dim,)),
        ):
            self.register_buffer(name, torch.zeros(size))
        self.posterior: ExactPosterior | SparsePosterior | None = None
        self._register_load_state_dict_pre_hook(self._resize_data_buffers)
        self.register_load_state_dict_post_hook(lambda module, _: module._build_posterior())
        self.to(dtype)

    # -- public API ----------------------------------------------------------------
    @property
    def dtype(self) -> torch.dtype:
        return self.train_inputs.dtype

    @property
    def num_data(self) -> int:
        return self.train_inputs.shape[0]

    @property
    def lengthscale(self) -> Tensor:
        """ARD length-scales in the units of the inputs ``(x, u)``, ``(D, D + U)``."""
        return self._normalised_lengthscale() * self.input_std

    @property
    def outputscale(self) -> Tensor:
        """Signal variances ``sigma_f^2`` in the units of the deltas, ``(D,)``."""
        return self.covar_module.outputscale.detach() * self.target_std**2

    def prior_mean(self, observation: Tensor, action: Tensor) -> Tensor:
        """The GP's prior mean of the delta, ``m(z) + target_mean`` (zero for the paper's GP).

        Args:
            observation: ``(*batch, D)``.
            action: ``(*batch, U)``.

        Returns:
            ``(*batch, D)``, in the units of the deltas; differentiable in the inputs.
        """
        return self._prior_mean(self._inputs(observation, action))

    @property
    def noise(self) -> Tensor:
        """Noise variances in the units of the deltas, ``(D,)``."""
        return self.likelihood.noise.detach().squeeze(-1) * self.target_std**2

    def fit(self, data: TensorDictBase) -> GPDynamics:
        """Fits the hyper-parameters by maximum marginal likelihood (Eq. 4).

        Each of the ``D`` outputs is fitted by its own L-BFGS run, with the analytic gradient of
        the exact likelihood (or autograd through Titsias' collapsed bound for the sparse GP; see
        :mod:`._fitting`). From scratch, L-BFGS runs ``max_iter`` iterations on a random subset of
        ``fit_subset_size`` transitions, then ``refine_iter`` on all of them (``max_iter`` on
        all of them if there are no more than ``fit_subset_size``). A refit warm-starts from the
        previous hyper-parameters (mapped to the new data's standardisation) and, beyond
        ``fit_subset_size`` transitions, runs the ``refine_iter`` iterations alone. A refit
        also fits from the default start (with ``restart``; else only if the warm start
        diverges), and each output keeps the hyper-parameters of
        whichever start reached its lower loss on all the data: a warm start from a fit on
        few transitions can stay where an output is all noise (on the cart-pole it kept the
        cart's acceleration as noise, and its paths left out the pole's pull on the cart:
        docs/notes/2026-12-22-gp-restart.md). With ``mean="linear"`` the linear
        mean is fitted first, in closed form, and the GPs on its residuals. With
        ``inducing="greedy"`` the inducing inputs are picked from the data last.

        Args:
            data: transitions with ``"observation"`` ``(*batch, D)``, ``"action"``
                ``(*batch, U)`` and ``("next", "observation")`` ``(*batch, D)``, e.g. a replay
                buffer's content ``buffer[:]``. At least two transitions.

        Returns:
            ``self``.

        Raises:
            ValueError: on a missing key, a wrong shape, non-finite values or fewer than two
                transitions. The model is left unchanged.
            RuntimeError: if the optimisation diverges; the model is left unchanged.
        """
        inputs, targets = self._training_pairs(data)
        linear = self._fit_mean(inputs, targets)
        residuals = targets - _linear(inputs, *linear)
        standardisation = Standardisation(
            *column_statistics(inputs), *column_statistics(residuals, center=self.center_targets)
        )
        raw, inducing = self._staged_fit().fit(
            inputs, residuals, standardisation, previous=self._previous_fit()
        )
        if self._picks_inducing:
            inducing = self._pick_inducing(inputs, standardisation, raw)
        with torch.no_grad():
            self.covar_module.base_kernel.raw_lengthscale.copy_(raw[:, None, :-2])
            self.covar_module.raw_outputscale.copy_(raw[:, -2])
            self.likelihood.noise_covar.raw_noise.copy_(raw[:, -1:])
            if self._picks_inducing:  # as many slots as an output picked: fewer at small N
                self.inducing_points = nn.Parameter(inducing, requires_grad=False)
            elif inducing is not None:
                self.inducing_points.copy_(inducing)
            self._set_data(inputs, targets, standardisation)
            self.mean_weight, self.mean_bias = (t.detach().clone() for t in linear)
        self._build_posterior()
        return self

    def predict(self, observation: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """Posterior marginals of the latent delta function (Eqs. 5-6).

        Args:
            observation: ``(*batch, D)``.
            action: ``(*batch, U)``.

        Returns:
            ``(mean, var)`` of ``x_t - x_{t-1}``, each ``(*batch, D)``, without observation noise;
            differentiable in ``observation`` and ``action``. The prior mean (:meth:`prior_mean`)
            is a point estimate: it adds nothing to ``var``.
        """
        z = self._inputs(observation, action)
        batch = z.shape[:-1]
        z = z.reshape(-1, z.shape[-1])
        mean, var = self.posterior.predict_latent(self.scaled_inputs(z))
        mean = self._prior_mean(z) + self.target_std * mean.T
        var = self.target_std**2 * var.T
        return mean.reshape(*batch, self.obs_dim), var.reshape(*batch, self.obs_dim)

    @torch.no_grad()
    def sample_paths(
        self,
        num_paths: int,
        *,
        num_features: int = 256,
        shared_basis: bool = False,
        dtype: torch.dtype | None = None,
        generator: torch.Generator | None = None,
        max_memory: int = DEFAULT_MAX_MEMORY,
    ) -> GPSamplePaths:
        """Draws ``num_paths`` function samples from the posterior by Matheron's rule (Eq. 7).

        Memory is linear in ``P F D`` (:func:`~.pathwise.path_memory` gives it exactly): with
        ``J = ceil(F / 2)`` frequencies, ``E = D + U`` inputs, ``S`` data (or inducing) points
        and ``b`` bytes per number of ``dtype``, the paths hold ``b P D (J (E + 2) + S)`` bytes
        (a shared basis: ``b (2 P D J + P D S)``); the draw peaks below that plus ``6 x 8 D S P``
        bytes for the solve plus a fixed 96 MiB of scratch; evaluating them adds at most 64 MiB
        whatever the number of rows. At ``P = 1000, F = 4096, D = 4, E = 5, N = 150`` and
        float32: 221 MiB held, 345 MiB at the peak.

        Args:
            num_paths: ``P``.
            num_features: random Fourier features per output and path, ``F`` (rounded up to
                an even number: ``F / 2`` frequencies, each with a cosine and a sine).
            shared_basis: one frequency basis for all paths (faster, but the random-feature
                error becomes a bias shared by all paths); default: one basis per path.
            dtype: dtype of the returned paths (default: the model's); the random features
                at the data are evaluated in it, the solve stays in the model's dtype.
            generator: optional random generator, for reproducible draws.
            max_memory: budget in bytes for the draw's peak (default 4 GiB).

        Returns:
            :class:`GPSamplePaths`, called as ``paths(observation, action, path_id)``.

        Raises:
            ValueError: if ``num_paths`` or ``num_features`` is not positive, or the draw would
                need more than ``max_memory`` (raised before allocating; the message gives the
                sizes and what to lower).
        """
        self._check_fitted()
        if num_paths < 1 or num_features < 1:
            raise ValueError(
                f"num_paths and num_features must be positive, got {num_paths} and {num_features}."
            )
        paths = draw_paths(
            posterior=self.posterior,
            lengthscale=self._normalised_lengthscale(),
            input_mean=self.input_mean,
            input_std=self.input_std,
            target_mean=self.target_mean + self.mean_bias,
            target_std=self.target_std,
            mean_weight=self.mean_weight,
            num_paths=num_paths,
            num_features=num_features,
            shared_basis=shared_basis,
            action_dim=self.action_dim,
            dtype=dtype,
            generator=generator,
            max_memory=max_memory,
        )
        return paths

    def scaled_inputs(self, z: Tensor) -> Tensor:
        """Standardised inputs divided by each output's length-scales.

        Args:
            z: ``(B, D + U)`` concatenated ``(observation, action)``.

        Returns:
            ``(D, B, D + U)``, in the units of :attr:`posterior`'s ``support``.
        """
        a = (z - self.input_mean) / self.input_std
        return a.unsqueeze(0) / self._normalised_lengthscale().unsqueeze(1)

    # -- internals -----------------------------------------------------------------
    def _prior_mean(self, z: Tensor) -> Tensor:
        return _linear(z, self.mean_weight, self.mean_bias) + self.target_mean

    def _fit_mean(self, inputs: Tensor, targets: Tensor) -> tuple[Tensor, Tensor]:
        """``(W (D, E), c (D,))`` of the prior mean in data units: zeros for ``mean="zero"``."""
        if self.mean == "zero":
            return inputs.new_zeros(self.obs_dim, inputs.shape[-1]), inputs.new_zeros(self.obs_dim)
        # ridge on standardised inputs and targets: the penalty means the same for every input;
        # centred inputs decouple the (unpenalised) intercept
        x_mean, x_std = column_statistics(inputs)
        y_mean, y_std = column_statistics(targets)
        x, y = (inputs - x_mean) / x_std, (targets - y_mean) / y_std
        gram = x.T @ x
        gram.diagonal().add_(self.mean_ridge * x.shape[0])
        coef = torch.linalg.solve(gram, x.T @ y)  # (E, D)
        weight = (coef * y_std / x_std.unsqueeze(-1)).T
        return weight, y_mean - weight @ x_mean

    def _normalised_lengthscale(self) -> Tensor:
        return self.covar_module.base_kernel.lengthscale.detach().squeeze(-2)  # (D, E)

    def _check_fitted(self) -> None:
        if self.posterior is None:
            raise RuntimeError("GPDynamics is not fitted yet: call fit(data) first.")

    def _inputs(self, observation: Tensor, action: Tensor) -> Tensor:
        self._check_fitted()
        return model_inputs(
            observation,
            action,
            obs_dim=self.obs_dim,
            action_dim=self.action_dim,
            dtype=self.dtype,
            owner="GPDynamics",
        )

    def _training_pairs(self, data: TensorDictBase) -> tuple[Tensor, Tensor]:
        """Validated ``(inputs (N, D+U), targets (N, D))`` in the model's dtype."""
        return transition_pairs(
            data,
            obs_dim=self.obs_dim,
            action_dim=self.action_dim,
            dtype=self.dtype,
            owner="GPDynamics",
        )

    def _staged_fit(self) -> StagedFit:
        """The fitting strategy with the model's current settings."""
        return StagedFit(
            max_iter=self.max_iter,
            refine_iter=self.refine_iter,
            subset_size=self.fit_subset_size,
            tolerance=self.fit_tolerance,
            restart=self.restart,
            noise_floor=self.noise_floor,
            min_lengthscale=self.min_lengthscale,
            num_inducing=None if self._picks_inducing else self.num_inducing,
        )

    def _previous_fit(self) -> PreviousFit | None:
        """The fitted state a refit warm-starts from; ``None`` before the first fit."""
        if self.num_data == 0:
            return None
        inducing = None
        if self.num_inducing is not None and not self._picks_inducing:
            inducing = self.inducing_points.detach()
        standardisation = Standardisation(
            self.input_mean, self.input_std, self.target_mean, self.target_std
        )
        return PreviousFit(self.covar_module, self.likelihood, inducing, standardisation)

    def _pick_inducing(self, inputs: Tensor, standardisation: Standardisation, raw: Tensor):
        """The greedy inducing inputs ``(D, M', E)`` of the fitted raw hyper-parameters: picked
        until a point would explain less than 1 % of the noise variance (``s r < 0.01 noise``
        for its residual correlation ``r`` and the signal variance ``s``); ``M' <= M`` is the
        most any output picked (at most ``N``), the others padded."""
        kernel, noise = self.covar_module, self.likelihood.noise_covar
        lengthscale = kernel.base_kernel.raw_lengthscale_constraint.transform(raw[:, :-2])
        outputscale = kernel.raw_outputscale_constraint.transform(raw[:, -2])
        tolerance = 0.01 * noise.raw_noise_constraint.transform(raw[:, -1]) / outputscale
        x = (inputs - standardisation.input_mean) / standardisation.input_std
        picks = greedy_inducing(x, lengthscale, self.num_inducing, tolerance=tolerance)
        return picks[:, : int((picks[..., 0] < FAR / 2).sum(-1).max())]

    @property
    def _picks_inducing(self) -> bool:
        """Whether the inducing inputs are picked from the data after the fit (``"greedy"``)."""
        return self.num_inducing is not None and self.inducing == "greedy"

    def _set_data(self, inputs, targets, standardisation: Standardisation) -> None:
        names = ("train_inputs", "train_targets", *Standardisation._fields)
        for name, value in zip(names, (inputs, targets, *standardisation), strict=True):
            setattr(self, name, value.detach().clone())

    def _build_posterior(self) -> None:
        if self.num_data == 0:
            self.posterior = None
            return
        with torch.no_grad():
            lengthscale = self._normalised_lengthscale().unsqueeze(1)  # (D, 1, E)
            x = ((self.train_inputs - self.input_mean) / self.input_std) / lengthscale
            residuals = self.train_targets - _linear(
                self.train_inputs, self.mean_weight, self.mean_bias
            )
            y = ((residuals - self.target_mean) / self.target_std).T
            outputscale = self.covar_module.outputscale.detach()
            noise = self.likelihood.noise.detach().squeeze(-1)
            if self.num_inducing is None:
                self.posterior = ExactPosterior(x, y, outputscale, noise)
            else:
                jitter = gpytorch.settings.cholesky_jitter.value(self.dtype)
                z = self.inducing_points.detach() / lengthscale
                self.posterior = SparsePosterior(x, y, z, outputscale, noise, jitter)

    def _resize_data_buffers(self, state_dict, prefix, *args) -> None:
        for name in ("train_inputs", "train_targets"):
            key = prefix + name
            if key in state_dict:
                setattr(self, name, torch.empty_like(state_dict[key], dtype=self.dtype))
        key = prefix + "inducing_points"
        if self._picks_inducing and key in state_dict:
            empty = torch.empty_like(state_dict[key], dtype=self.dtype)
            self.inducing_points = nn.Parameter(empty, requires_grad=False)

    def extra_repr(self) -> str:
        kind = "exact" if self.num_inducing is None else f"sparse, M={self.num_inducing}"
        kind += f" {self.inducing}" if self.num_inducing is not None else ""
        return (
            f"obs_dim={self.obs_dim}, action_dim={self.action_dim}, {kind}, mean={self.mean}, "
            f"N={self.num_data}"
        )


def _linear(z: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """``z W^T + c``: ``(*batch, E)``, ``(D, E)``, ``(D,)`` -> ``(*batch, D)``."""
    return nn.functional.linear(z, weight, bias)
