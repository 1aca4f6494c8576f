"""A probabilistic ensemble of MLPs over the state delta: PETS (Chua et al. 2018, ref. [15]).

=====================  ========================================================
symbol (PETS)          here
=====================  ========================================================
:math:`B`              ``num_members``, written ``M`` in the shapes below
:math:`\\tilde f_b`     member ``b``: an MLP ``(x, u) -> (mu_b, log sigma_b^2)`` of the
                       standardised delta; all members run as one batched
                       computation (stacked weights, ``torch.baddbmm``)
Gaussian NLL           ``sum_d (mu_b - y)^2 / sigma_b^2 + log sigma_b^2``, each member
                       on its own bootstrap of the training split
log-variance bounds    ``lv = max - softplus(max - lv)``, ``lv = min + softplus(lv - min)``
                       with learned ``max``/``min`` and the penalty
                       ``0.01 (sum max - sum min)`` (as in PETS's code)
TS-infinity            path ``i``: member ``b(i)`` and noise ``eps_i ~ N(0, I)`` fixed for
                       the rollout: ``f_i(z) = mu_b(z) + sigma_b(z) eps_i``
moment matching        ``predict``: ``mean = avg_b mu_b``, ``var = avg_b sigma_b^2 +
                       var_b mu_b`` (the mixture's first two moments)
=====================  ========================================================

A path's noise is one draw per path, not one per step: the path is then a fixed function
of ``(x, u)`` (the same input gives the same output, as a GP path does), which
:class:`~torchrl_safetraj.transforms.safety.SafetyRejection` and the pathwise gradient
need; PETS's per-step draws would make a path depend on the step index. ``noise_scale=0``
in :meth:`EnsembleDynamics.sample_paths` gives the members' means alone (epistemic spread
only, like the GP's latent paths).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import Tensor, nn

from torchrl_safetraj.models.base import column_statistics, model_inputs, transition_pairs


def _members_forward(
    weights: Sequence[Tensor],
    biases: Sequence[Tensor],
    max_log_var: Tensor,
    min_log_var: Tensor,
    x: Tensor,
) -> tuple[Tensor, Tensor]:
    """All members at once: ``x`` ``(M, B, E)`` standardised inputs to the standardised
    delta's ``mean`` and bounded ``log_var``, each ``(M, B, D)``."""
    h = x
    last = len(weights) - 1
    for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
        h = torch.baddbmm(b.unsqueeze(1), h, w)
        if i < last:
            h = F.silu(h)
    mean, log_var = h.chunk(2, dim=-1)
    log_var = max_log_var - F.softplus(max_log_var - log_var)
    log_var = min_log_var + F.softplus(log_var - min_log_var)
    return mean, log_var


class EnsembleDynamics(nn.Module):
    """PETS's probabilistic ensemble: ``M`` MLPs, each a Gaussian over the state delta.

    Args:
        obs_dim: state dimension ``D``.
        action_dim: action dimension ``U``.

    Keyword Args:
        num_members: ``M``, members of the ensemble (PETS: 5).
        hidden_sizes: widths of the hidden layers of every member (SiLU, i.e. swish).
        lr: Adam learning rate.
        weight_decay: L2 weight decay on the weight matrices (not the biases).
        batch_size: minibatch size per member.
        max_epochs: at most this many passes over each member's bootstrap per :meth:`fit`.
        holdout_fraction: fraction of the data held out for early stopping (``0``: no
            early stop, ``max_epochs`` epochs).
        patience: stop after this many epochs in which no member improved its held-out
            mean squared error by more than 1 %; each member keeps its best epoch's weights.
        log_var_penalty: weight of the penalty on the learned log-variance bounds.
        dtype: dtype of the weights (paths can be drawn in another one).

    Inputs and targets are standardised with the training split's statistics, recomputed at
    every :meth:`fit`; a refit continues from the current weights (as PETS does between
    episodes). Methods follow :class:`~torchrl_safetraj.models.base.DynamicsModel`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> _ = torch.manual_seed(0)
        >>> obs, act = torch.randn(200, 2), torch.randn(200, 1)
        >>> data = TensorDict(observation=obs, action=act, batch_size=[200])
        >>> data["next", "observation"] = obs + 0.1 * torch.sin(obs) + 0.1 * act
        >>> model = EnsembleDynamics(2, 1, hidden_sizes=(32, 32), max_epochs=20).fit(data)
        >>> mean, var = model.predict(obs[:3], act[:3])
        >>> mean.shape, var.shape
        (torch.Size([3, 2]), torch.Size([3, 2]))
        >>> paths = model.sample_paths(10)  # two paths per member
        >>> paths(obs[:4], act[:4], torch.tensor([0, 1, 2, 9])).shape
        torch.Size([4, 2])
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        num_members: int = 5,
        hidden_sizes: Sequence[int] = (200, 200, 200),
        lr: float = 1e-3,
        weight_decay: float = 5e-5,
        batch_size: int = 64,
        max_epochs: int = 200,
        holdout_fraction: float = 0.2,
        patience: int = 10,
        log_var_penalty: float = 0.01,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        _positive_ints(
            obs_dim=obs_dim,
            num_members=num_members,
            batch_size=batch_size,
            max_epochs=max_epochs,
            patience=patience,
        )
        if isinstance(action_dim, bool) or not isinstance(action_dim, int) or action_dim < 0:
            raise ValueError(
                f"EnsembleDynamics: action_dim must be an int >= 0, got {action_dim!r}."
            )
        hidden_sizes = tuple(hidden_sizes)
        if not hidden_sizes or not all(isinstance(h, int) and h >= 1 for h in hidden_sizes):
            raise ValueError(
                "EnsembleDynamics: hidden_sizes must be a non-empty sequence of positive ints, "
                f"got {hidden_sizes!r}."
            )
        if not 0.0 <= holdout_fraction < 1.0:
            raise ValueError(
                f"EnsembleDynamics: holdout_fraction must be in [0, 1), got {holdout_fraction!r}."
            )
        if not (lr > 0 and weight_decay >= 0 and log_var_penalty >= 0):
            raise ValueError(
                "EnsembleDynamics: lr must be > 0, weight_decay and log_var_penalty >= 0, got "
                f"{lr!r}, {weight_decay!r}, {log_var_penalty!r}."
            )
        self.obs_dim, self.action_dim, self.num_members = obs_dim, action_dim, num_members
        self.hidden_sizes = hidden_sizes
        self.lr, self.weight_decay, self.batch_size = lr, weight_decay, batch_size
        self.max_epochs, self.holdout_fraction, self.patience = (
            max_epochs,
            holdout_fraction,
            patience,
        )
        self.log_var_penalty = log_var_penalty
        sizes = (obs_dim + action_dim, *hidden_sizes, 2 * obs_dim)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's initialisation, per member
            self.weights.append(nn.Parameter(torch.empty(num_members, fan_in, fan_out)))
            self.biases.append(nn.Parameter(torch.empty(num_members, fan_out)))
            nn.init.uniform_(self.weights[-1], -bound, bound)
            nn.init.uniform_(self.biases[-1], -bound, bound)
        self.max_log_var = nn.Parameter(torch.full((obs_dim,), 0.5))
        self.min_log_var = nn.Parameter(torch.full((obs_dim,), -10.0))
        in_dim = obs_dim + action_dim
        for name, size in (
            ("input_mean", in_dim),
            ("input_std", in_dim),
            ("target_mean", obs_dim),
            ("target_std", obs_dim),
        ):
            self.register_buffer(name, torch.zeros(size))
        self.history: dict[str, list[float]] = {}
        self._fitted = False
        self.register_load_state_dict_post_hook(_loaded)
        self.to(dtype)

    @property
    def dtype(self) -> torch.dtype:
        return self.max_log_var.dtype

    @property
    def fitted(self) -> bool:
        """Whether :meth:`fit` has run (or a fitted state was loaded)."""
        return self._fitted

    # -- DynamicsModel -----------------------------------------------------------------
    def fit(self, data: TensorDictBase) -> EnsembleDynamics:
        """Trains every member on its bootstrap of the data by minibatch Adam on the NLL.

        Args:
            data: transitions with ``"observation"`` ``(*batch, D)``, ``"action"``
                ``(*batch, U)`` and ``("next", "observation")`` ``(*batch, D)``, e.g. a replay
                buffer's content ``buffer[:]``; at least two (plus the held-out ones).

        Returns:
            ``self``. :attr:`history` holds the per-epoch ``"train_nll"`` (mean over members,
            standardised units, penalty excluded), ``"holdout_mse"`` and ``"holdout_nll"``
            (means over members; empty without a held-out split).

        Raises:
            ValueError: on a missing key, a wrong shape, non-finite values, or too few
                transitions; the model is left unchanged.
            RuntimeError: if the loss becomes non-finite; the model is left unchanged.
        """
        inputs, targets = transition_pairs(
            data,
            obs_dim=self.obs_dim,
            action_dim=self.action_dim,
            dtype=self.dtype,
            owner="EnsembleDynamics",
        )
        device = self.input_mean.device
        inputs, targets = inputs.to(device), targets.to(device)
        n = inputs.shape[0]
        n_hold = math.ceil(self.holdout_fraction * n) if self.holdout_fraction > 0 else 0
        if n - n_hold < 2:
            raise ValueError(
                f"EnsembleDynamics.fit needs at least 2 training transitions besides the "
                f"{n_hold} held out (holdout_fraction={self.holdout_fraction}), got {n} in all."
            )
        order = torch.randperm(n, device=device)
        train, hold = order[n_hold:], order[:n_hold]
        backup = copy.deepcopy(self.state_dict())
        try:
            self._set_statistics(inputs[train], targets[train])
            x, y = self._standardise(inputs, targets)
            self._train(x[train], y[train], x[hold], y[hold])
        except RuntimeError:
            self.load_state_dict(backup)
            raise
        self._fitted = True
        return self

    def member_moments(self, observation: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """Every member's Gaussian over the delta.

        Args:
            observation: ``(*batch, D)``.
            action: ``(*batch, U)``.

        Returns:
            ``(mean, var)``, each ``(M, *batch, D)`` in the units of the deltas and the
            model's dtype; differentiable in the inputs.
        """
        z = self._inputs(observation, action)
        batch = z.shape[:-1]
        x = ((z - self.input_mean) / self.input_std).reshape(1, -1, z.shape[-1])
        mean, log_var = _members_forward(
            self.weights, self.biases, self.max_log_var, self.min_log_var,
            x.expand(self.num_members, -1, -1),
        )  # fmt: skip
        mean = self.target_mean + self.target_std * mean
        var = self.target_std**2 * log_var.exp()
        shape = (self.num_members, *batch, self.obs_dim)
        return mean.reshape(shape), var.reshape(shape)

    def predict(self, observation: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """The ensemble's moment-matched Gaussian over the delta.

        Args:
            observation: ``(*batch, D)``.
            action: ``(*batch, U)``.

        Returns:
            ``(mean, var)``, each ``(*batch, D)``: the mixture's mean and variance (the
            members' mean variance, aleatoric, plus the variance of their means, epistemic);
            differentiable in the inputs.
        """
        mean, var = self.member_moments(observation, action)
        return mean.mean(0), var.mean(0) + mean.var(0, unbiased=False)

    @torch.no_grad()
    def sample_paths(
        self,
        num_paths: int,
        *,
        dtype: torch.dtype | None = None,
        noise_scale: float = 1.0,
        generator: torch.Generator | None = None,
    ) -> EnsembleSamplePaths:
        """Draws ``num_paths`` TS-infinity paths: a member and a noise vector per path.

        Members are dealt out evenly (each holds ``floor(P / M)`` or ``ceil(P / M)`` paths)
        in a random order; the paths hold a copy of the weights, so a later :meth:`fit`
        does not change them.

        Args:
            num_paths: ``P``.
            dtype: dtype of the returned paths (default: the model's).
            noise_scale: multiplies the fixed noise ``eps_i``; ``0`` gives member means.
            generator: optional CPU random generator, for reproducible draws (the draw is
                made on the CPU and moved to the model's device).

        Returns:
            :class:`EnsembleSamplePaths`, called as ``paths(observation, action, path_id)``.

        Raises:
            ValueError: if ``num_paths`` is not a positive int or ``noise_scale`` is negative.
            RuntimeError: before the first :meth:`fit`.
        """
        if isinstance(num_paths, bool) or not isinstance(num_paths, int) or num_paths < 1:
            raise ValueError(
                f"EnsembleDynamics.sample_paths: num_paths must be a positive int, got "
                f"{num_paths!r}."
            )
        if not noise_scale >= 0:
            raise ValueError(
                f"EnsembleDynamics.sample_paths: noise_scale must be >= 0, got {noise_scale!r}."
            )
        self._check_fitted()
        dtype = self.dtype if dtype is None else dtype
        device = self.input_mean.device
        member = torch.arange(num_paths, device=device) % self.num_members
        member = member[torch.randperm(num_paths, generator=generator).to(device)]
        noise = torch.randn(num_paths, self.obs_dim, generator=generator, dtype=dtype)
        return EnsembleSamplePaths(
            self, member=member, noise=noise_scale * noise.to(device), dtype=dtype
        )

    # -- internals -------------------------------------------------------------------
    def _check_fitted(self) -> None:
        if not self.fitted:
            raise RuntimeError("EnsembleDynamics is not fitted yet: call fit(data) first.")

    def _inputs(self, observation: Tensor, action: Tensor) -> Tensor:
        self._check_fitted()
        return model_inputs(
            observation,
            action,
            obs_dim=self.obs_dim,
            action_dim=self.action_dim,
            dtype=self.dtype,
            owner="EnsembleDynamics",
        )

    def _set_statistics(self, inputs: Tensor, targets: Tensor) -> None:
        for prefix, values in (("input", inputs), ("target", targets)):
            shift, scale = column_statistics(values)
            getattr(self, f"{prefix}_mean").copy_(shift)
            getattr(self, f"{prefix}_std").copy_(scale)

    def _standardise(self, inputs: Tensor, targets: Tensor) -> tuple[Tensor, Tensor]:
        return (
            (inputs - self.input_mean) / self.input_std,
            (targets - self.target_mean) / self.target_std,
        )

    def _forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        return _members_forward(self.weights, self.biases, self.max_log_var, self.min_log_var, x)

    def _train(self, x: Tensor, y: Tensor, x_hold: Tensor, y_hold: Tensor) -> None:
        """Minibatch Adam on each member's bootstrap, early-stopped on the held-out MSE."""
        M, n = self.num_members, x.shape[0]
        optimizer = torch.optim.Adam(
            [
                {"params": list(self.weights), "weight_decay": self.weight_decay},
                {"params": [*self.biases, self.max_log_var, self.min_log_var]},
            ],
            lr=self.lr,
            foreach=True,  # one fused update of all parameters, also on CPU
        )
        bootstrap = torch.randint(n, (M, n), device=x.device)
        best = torch.full((M,), math.inf, dtype=self.dtype, device=x.device)
        best_weights = [t.detach().clone() for t in (*self.weights, *self.biases)]
        history = {"train_nll": [], "holdout_mse": [], "holdout_nll": []}
        stale = 0
        for _ in range(self.max_epochs):
            shuffled = bootstrap.gather(1, torch.argsort(torch.rand(M, n, device=x.device), dim=1))
            total = torch.zeros((), dtype=self.dtype, device=x.device)
            for batch in shuffled.split(self.batch_size, dim=1):
                mean, log_var = self._forward(x[batch])
                nll = (((mean - y[batch]) ** 2) * (-log_var).exp() + log_var).mean()
                loss = nll + self.log_var_penalty * (self.max_log_var - self.min_log_var).sum()
                if not torch.isfinite(loss):
                    raise RuntimeError(
                        "EnsembleDynamics.fit: the loss became non-finite; the model was left "
                        "unchanged. Lower lr or check the data for outliers."
                    )
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                total += nll.detach() * batch.shape[1]
            history["train_nll"].append(float(total) / n)
            if x_hold.shape[0] == 0:
                continue
            with torch.no_grad():
                mean, log_var = self._forward(x_hold.expand(M, -1, -1))
                mse = ((mean - y_hold) ** 2).mean((1, 2))
                nll = (((mean - y_hold) ** 2) * (-log_var).exp() + log_var).mean()
                history["holdout_mse"].append(float(mse.mean()))
                history["holdout_nll"].append(float(nll))
                improved = mse < 0.99 * best
                best = torch.where(improved, mse, best)
                for saved, current in zip(best_weights, (*self.weights, *self.biases), strict=True):
                    saved[improved] = current[improved]
            stale = 0 if bool(improved.any()) else stale + 1
            if stale >= self.patience:
                break
        if x_hold.shape[0] > 0:
            with torch.no_grad():
                for saved, current in zip(best_weights, (*self.weights, *self.biases), strict=True):
                    current.copy_(saved)
        self.history = history

    def extra_repr(self) -> str:
        return (
            f"obs_dim={self.obs_dim}, action_dim={self.action_dim}, "
            f"num_members={self.num_members}, hidden_sizes={self.hidden_sizes}"
        )


class EnsembleSamplePaths(nn.Module):
    """``P`` TS-infinity paths of an :class:`EnsembleDynamics`: path ``i`` is member
    ``member[i]`` with the fixed noise ``noise[i]``, a fixed function of ``(x, u)``.

    Built by :meth:`EnsembleDynamics.sample_paths`. Holds a detached copy of the weights,
    the standardisation and the draw in ``dtype``, as buffers (``.to()`` and ``state_dict``).

    Calling it on ``B`` rows evaluates every member on every row and keeps each row's
    member: ``M`` times the arithmetic of one member, as one batched computation.
    """

    def __init__(
        self, model: EnsembleDynamics, *, member: Tensor, noise: Tensor, dtype: torch.dtype
    ) -> None:
        super().__init__()
        self.num_layers = len(model.weights)
        self.obs_dim, self.action_dim = model.obs_dim, model.action_dim
        tensors = {f"weight{i}": w for i, w in enumerate(model.weights)}
        tensors |= {f"bias{i}": b for i, b in enumerate(model.biases)}
        for name in (
            "max_log_var",
            "min_log_var",
            "input_mean",
            "input_std",
            "target_mean",
            "target_std",
        ):
            tensors[name] = getattr(model, name)
        for name, tensor in tensors.items():
            self.register_buffer(name, tensor.detach().to(dtype).clone())
        self.register_buffer("member", member.clone())
        self.register_buffer("noise", noise.to(dtype))

    @property
    def num_paths(self) -> int:
        return self.member.shape[0]

    @property
    def dtype(self) -> torch.dtype:
        return self.noise.dtype

    def forward(self, observation: Tensor, action: Tensor, path_id: Tensor) -> Tensor:
        """Deltas ``(B, D)`` of rows ``observation`` ``(B, D)``, ``action`` ``(B, U)`` on
        paths ``path_id`` ``(B,)`` int64; differentiable in the observation and action."""
        if observation.shape[-1] != self.obs_dim or action.shape[-1] != self.action_dim:
            raise ValueError(
                f"EnsembleSamplePaths: observation must be (B, {self.obs_dim}) and action "
                f"(B, {self.action_dim}), got {tuple(observation.shape)} and "
                f"{tuple(action.shape)}."
            )
        z = torch.cat([observation, action], dim=-1)
        x = (z - self.input_mean) / self.input_std
        weights = [getattr(self, f"weight{i}") for i in range(self.num_layers)]
        biases = [getattr(self, f"bias{i}") for i in range(self.num_layers)]
        mean, log_var = _members_forward(
            weights, biases, self.max_log_var, self.min_log_var,
            x.unsqueeze(0).expand(len(weights[0]), -1, -1),
        )  # fmt: skip
        rows = torch.arange(z.shape[0], device=z.device)
        member = self.member[path_id]
        mean, log_var = mean[member, rows], log_var[member, rows]
        standardised = mean + (0.5 * log_var).exp() * self.noise[path_id]
        return self.target_mean + self.target_std * standardised


def _loaded(module: EnsembleDynamics, _incompatible) -> None:
    """After ``load_state_dict``: fitted iff the loaded standardisation is set."""
    module._fitted = bool((module.input_std > 0).all())


def _positive_ints(**values: int) -> None:
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"EnsembleDynamics: {name} must be a positive int, got {value!r}.")


__all__ = ["EnsembleDynamics", "EnsembleSamplePaths"]
