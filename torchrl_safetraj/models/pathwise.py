"""Function samples from the GP posterior by pathwise conditioning (Matheron's rule, Eq. 7).

============================================  ====================================================
paper (Eq. 7)                                 here, per output ``d`` and path ``p``
============================================  ====================================================
prior ``f(.)`` (random Fourier features)      ``sum_f w_pdf cos(omega_pdf . a_d(z) + b_pdf)``
update ``k(., X)(K + s^2 I)^{-1}(y-f(X)-e)``  ``sum_s k(a_d(z), X_ds) v_pds`` (``X``: data or
                                              inducing points, see :mod:`.posterior`)
prior mean ``m(z) = W z + c``                  ``z @ mean_weight_t + target_mean`` (``c`` folded
                                              into ``target_mean``; ``W = 0`` for a zero mean)
``Delta_t = x_t - x_{t-1}``                   ``m(z) + target_std * (prior + update)``
============================================  ====================================================

With a non-zero prior mean, Matheron's rule reads ``path(z) = m(z) + f(z) + k(z, X) v`` with
``v = (K + s^2 I)^{-1} (y - m(X) - f(X) - e)``: the model's posterior is built on the residuals
``y - m(X)``, so only the term ``m(z)`` is added here.

``a_d(z) = (z - input_mean) / (input_std * lengthscale_d)`` is the normalised input of output
``d``. Normalisation, amplitudes and output scaling are folded into the stored tensors when the
paths are drawn:

* ``basis`` ``(P, E + 1, D F)`` (``P = 1`` if shared): each path's frequencies on the raw input
  ``z``, with the phases as the last row, so the prior's phases are ``[z, 1] @ basis``;
* ``input_scale`` and ``input_offset`` ``(D, 1, E + 1)``: ``[z, 1] * input_scale + input_offset``
  is ``[a_d(z), 1]``;
* ``support_aug`` ``(D, E + 2, S)``: ``log2(e)`` times ``X_d^T`` over a row of
  ``(1 - |X_ds|^2) / 2`` and a row of ``-1/2``, so ``[a, 1, |a|^2 + 1] @ support_aug`` is the
  kernel's exponent ``-|a - X_ds|^2 / 2`` in base 2, for ``exp2``; ``support_t`` is ``X_d^T``;
* ``update_weights`` ``(D, P, S)`` and ``prior_weights`` ``(P, D, F)``: ``v`` and ``w``;
* ``mean_weight_t`` ``(E, D)``: ``W^T`` of the linear prior mean, in raw input units.

An evaluation gathers each path-indexed tensor for its rows (:class:`BoundPaths`; once per
rollout when the rows keep their ids, :meth:`GPSamplePaths.bind`), then runs two small GEMMs, a
``cos``, an ``exp2`` and two sums. With gradients, a ``sin`` and two contractions more give the
Jacobian in ``z``.

The prior has ``J = ceil(F_req / 2)`` frequencies per output and path for ``num_features =
F_req``, each with a cosine and a sine feature (Rahimi and Recht's paired form, whose kernel
estimate ``(1 / J) sum_j cos(omega_j . (a - a'))`` has a lower variance than ``F_req`` features
with random phases). With a basis per path, ``u cos(t) + v sin(t) = rho cos(t - psi)`` (``rho``
Rayleigh, ``psi`` uniform) stores a pair as one cosine, so ``F = J`` columns; a shared basis keeps
the ``F = 2 J`` columns ``cos`` and ``sin`` (phase ``-pi/2``) common to all paths. Frequencies are
orthogonal random features (each row marginally standard normal, rows of a block orthogonal,
by Gram-Schmidt), which keeps the kernel estimate unbiased at lower variance. With
``shared_basis=False`` (default) every path has its own frequencies, so the first two moments of
the samples are exact in expectation; with ``shared_basis=True`` one basis serves all paths (a
single GEMM per step, but the random-feature error becomes a bias shared by all paths).

Memory, in bytes, with ``b`` bytes per number of the paths' dtype, ``b_s`` of the model's
(:func:`path_memory`): the paths hold ``b (P D F (E + 2) + P D S)`` (plus ``O(D S E)``); a draw
peaks below that plus ``6 b_s D S P`` (the solve for ``v``) plus a fixed scratch of at most
``_DRAW_SCRATCH`` bytes (paths are drawn in chunks); an evaluation of ``B`` rows needs at most
``_EVAL_SCRATCH`` bytes of scratch (rows are evaluated in chunks) besides its ``B (E + 1) D``
outputs and Jacobian. :func:`draw_paths` refuses, before allocating, a draw whose peak exceeds
its ``max_memory``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

_DRAW_CHUNK = 1 << 21  # numbers per chunk of a draw: its scratch stays near 16 MiB
_DRAW_SCRATCH = 96 << 20  # bytes: a bound on that scratch, the solve excluded (see path_memory)
_EVAL_CHUNK = 1 << 23  # numbers per chunk of rows in an evaluation
_EVAL_SCRATCH = 8 * _EVAL_CHUNK  # bytes
_SOLVE_COPIES = 6  # (D, S, P) tensors alive in the solve for v: f(X), e, residual, solve, v, cast
DEFAULT_MAX_MEMORY = 4 << 30  # bytes: the default budget of a draw
_LOG2E = math.log2(math.e)  # exp(x) = exp2(x log2 e); torch's exp2 is the faster kernel


def orthogonal_gaussian(
    shape: tuple[int, ...], dim: int, *, generator: torch.Generator | None = None, **factory
) -> Tensor:
    """Orthogonal random features: rows marginally ``N(0, I)``, orthogonal within blocks.

    Each block of ``dim`` rows is a Haar-distributed orthogonal matrix (Gram-Schmidt on the rows
    of a standard normal matrix, twice for accuracy, vectorised over all blocks: a batched
    LAPACK QR of that many tiny matrices is far slower:
    docs/notes/2026-12-24-benchmark-history.md#where-the-time-went) with its rows scaled by
    the norms of that matrix's rows. Those norms are i.i.d. chi-distributed and independent of
    the rows' directions, which alone determine the orthogonal matrix, so each row is exactly
    ``N(0, I)``.

    Args:
        shape: leading shape, the last entry being the number of rows ``F``.
        dim: row dimension ``E``.
        generator: optional random generator.
        **factory: ``dtype`` / ``device``.

    Returns:
        ``(*shape, E)``.

    Examples:
        >>> omega = orthogonal_gaussian((3, 10), 4, dtype=torch.float64)
        >>> omega.shape
        torch.Size([3, 10, 4])
        >>> block = omega[0, :4] / omega[0, :4].norm(dim=-1, keepdim=True)
        >>> torch.allclose(block @ block.T, torch.eye(4, dtype=torch.float64))
        True
    """
    *lead, rows = shape
    blocks = -(-rows // dim)
    gaussian = torch.randn(*lead, blocks, dim, dim, generator=generator, **factory)
    norms = torch.linalg.vecdot(gaussian, gaussian).sqrt_().unsqueeze(-1)
    basis: list[Tensor] = []
    for row in (gaussian / norms).unbind(-2):
        for _ in range(2):  # "twice is enough" (Giraud et al.) for a rank-deficient-ish block
            for q in basis:
                row = row - torch.linalg.vecdot(row, q).unsqueeze(-1) * q
        basis.append(row * torch.linalg.vecdot(row, row).rsqrt().unsqueeze(-1))
    q = torch.stack(basis, dim=-2)
    return (q * norms).reshape(*lead, blocks * dim, dim)[..., :rows, :]


class _PathEvaluation(torch.autograd.Function):
    """``delta = m(z) + prior(z) + update(z)``, with its Jacobian formed in the forward.

    Only ``z`` receives a gradient. When it needs one, the forward also forms the transposed
    Jacobian ``(d delta / d z)^T`` ``(B, E, D)`` from the tensors it already holds and keeps
    only that, so the backward is one small batched product and a step saves ``B E D`` numbers
    (autograd would keep the distances, the exponentials and the products). Rows are evaluated
    in chunks of ``step`` rows, each by the :class:`BoundPaths` that ``bind(rows)`` gives for
    that slice, so the gathered tensors of one chunk at a time stay within ``_EVAL_SCRATCH``.
    """

    @staticmethod
    def forward(ctx, z, bind, step):
        with_jacobian = ctx.needs_input_grad[0]
        deltas, jacobians = [], []
        for start in range(0, max(z.shape[0], 1), step):
            rows = slice(start, start + step)
            delta, jacobian = bind(rows)._evaluate(z[rows], with_jacobian=with_jacobian)
            deltas.append(delta)
            jacobians.append(jacobian)
        if with_jacobian:
            ctx.save_for_backward(_cat(jacobians))
        return _cat(deltas)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        (jacobian_t,) = ctx.saved_tensors
        return torch.bmm(jacobian_t, grad_out.unsqueeze(-1)).squeeze(-1), None, None


class GPSamplePaths(nn.Module):
    """``P`` function samples of the state delta, evaluated row by row.

    Built by :meth:`GPDynamics.sample_paths`; see the module header for the stored tensors.
    Calling it evaluates row ``b`` on path ``path_id[b]`` only, at a cost linear in the number
    of rows. Paths are fixed functions: the same path at the same input gives the same value.

    Args:
        input_scale: ``1 / (input_std * lengthscale)``, ``(D, E)``.
        input_shift: ``input_mean * input_scale``, ``(D, E)``.
        support: data or inducing inputs in normalised units, ``(D, S, E)``.
        update_weights: ``target_std * sigma_f^2 * v``, ``(D, P, S)``.
        basis: raw-input frequencies over a row of phases, ``(P, E + 1, D * F)``, or
            ``(1, E + 1, D * F)`` if shared.
        prior_weights: ``target_std * amplitude * w``, ``(P, D, F)``.
        target_mean: the constant of the prior mean, ``(D,)``.
        action_dim: ``U``.
        mean_weight: ``W`` of a linear prior mean ``W z + target_mean``, ``(D, E)``; ``None``
            (default) for a constant prior mean.
    """

    def __init__(
        self,
        *,
        input_scale: Tensor,
        input_shift: Tensor,
        support: Tensor,
        update_weights: Tensor,
        basis: Tensor,
        prior_weights: Tensor,
        target_mean: Tensor,
        action_dim: int,
        mean_weight: Tensor | None = None,
    ):
        super().__init__()
        if mean_weight is None:
            mean_weight = target_mean.new_zeros(target_mean.shape[0], support.shape[-1])
        self.obs_dim = target_mean.shape[0]
        self.action_dim = action_dim
        self.num_paths = update_weights.shape[1]
        self.num_features = prior_weights.shape[-1]
        self.shared_basis = basis.shape[0] == 1 and self.num_paths > 1
        support_t = support.transpose(-1, -2)
        half_sq = 0.5 * support.pow(2).sum(-1).unsqueeze(-2)  # (D, 1, S)
        exponent_rows = [support_t, 0.5 - half_sq, torch.full_like(half_sq, -0.5)]
        for name, value in (
            ("input_scale", nn.functional.pad(input_scale, (0, 1)).unsqueeze(1)),
            ("input_offset", nn.functional.pad(-input_shift, (0, 1), value=1.0).unsqueeze(1)),
            ("support_t", support_t),
            ("support_aug", _LOG2E * torch.cat(exponent_rows, dim=-2)),
            ("update_weights", update_weights),
            ("basis", basis),
            ("prior_weights", prior_weights),
            ("target_mean", target_mean),
            ("mean_weight_t", mean_weight.T),
        ):
            self.register_buffer(name, value.contiguous())
        dim, num_support = support.shape[-1], support.shape[-2]
        per_row = self.obs_dim * (self.num_features * (dim + 4) + 2 * num_support)
        self.rows_per_chunk = max(1, _EVAL_CHUNK // per_row)

    @property
    def dtype(self) -> torch.dtype:
        return self.support_aug.dtype

    def forward(self, observation: Tensor, action: Tensor, path_id: Tensor) -> Tensor:
        """Evaluates the sampled deltas.

        Args:
            observation: ``(B, D)``.
            action: ``(B, U)``.
            path_id: ``(B,)`` int64 in ``[0, P)``.

        Returns:
            ``delta``, ``(B, D)``; differentiable in ``observation`` and ``action``.

        Raises:
            ValueError: on a shape or dtype mismatch.
            IndexError: if a ``path_id`` is outside ``[0, P)``.
        """
        self._check_inputs(observation, action, path_id)
        z = torch.cat([observation, action], dim=-1)
        try:
            return _PathEvaluation.apply(
                z, lambda rows: BoundPaths(self, path_id[rows], checked=True), self.rows_per_chunk
            )
        except IndexError as err:
            raise IndexError(
                f"path_id must lie in [0, {self.num_paths}) for {self.num_paths} sampled paths; "
                "draw more paths with sample_paths(num_paths=...) or fix the ids."
            ) from err

    def bind(self, path_id: Tensor) -> BoundPaths:
        """These paths for rows ``path_id`` ``(B,)``, fixed for a whole rollout: the rows'
        tensors are gathered once here instead of at every evaluation (:class:`BoundPaths`).

        Raises:
            ValueError: if ``path_id`` is not int64 of shape ``(B,)``.
            IndexError: if an id is outside ``[0, P)``.
        """
        return BoundPaths(self, path_id)

    def _check_inputs(self, observation: Tensor, action: Tensor, path_id: Tensor) -> None:
        if observation.dim() != 2 or observation.shape[-1] != self.obs_dim:
            raise ValueError(
                f"observation must have shape (B, {self.obs_dim}), got {tuple(observation.shape)}."
            )
        rows = observation.shape[0]
        if action.shape != (rows, self.action_dim):
            raise ValueError(
                f"action must have shape ({rows}, {self.action_dim}) to match observation, "
                f"got {tuple(action.shape)}."
            )
        if path_id.shape != (rows,) or path_id.dtype != torch.int64:
            raise ValueError(
                f"path_id must be an int64 tensor of shape ({rows},), got dtype "
                f"{path_id.dtype} and shape {tuple(path_id.shape)}."
            )
        if observation.dtype != self.dtype or action.dtype != self.dtype:
            raise ValueError(
                f"observation and action must be {self.dtype} like the paths, got "
                f"{observation.dtype} and {action.dtype}; cast them or draw the paths with "
                "sample_paths(..., dtype=...)."
            )


class BoundPaths:
    """:class:`GPSamplePaths` bound to the path ids of ``B`` rows: a rollout's dynamics.

    Built by :meth:`GPSamplePaths.bind`. Row ``b`` follows path ``path_id[b]`` at every call,
    so each row's prior weights, frequencies and update weights are gathered once (not at all
    when ``path_id`` is ``0 .. P - 1``) instead of at every step. The values are those of
    :meth:`GPSamplePaths.forward` on the same rows (tested).

    Calling it on ``observation`` ``(B, D)`` and ``action`` ``(B, U)`` returns the deltas
    ``(B, D)``, differentiable in both.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_safetraj.models import GPDynamics
        >>> _ = torch.manual_seed(0)
        >>> obs, act = torch.randn(30, 2, dtype=torch.float64), torch.randn(30, 1, dtype=torch.float64)
        >>> data = TensorDict(observation=obs, action=act, batch_size=[30])
        >>> data["next", "observation"] = obs + 0.1 * torch.sin(obs) + 0.1 * act
        >>> paths = GPDynamics(2, 1).fit(data).sample_paths(4)
        >>> ids = torch.tensor([3, 1, 1])
        >>> bound = paths.bind(ids)
        >>> torch.allclose(bound(obs[:3], act[:3]), paths(obs[:3], act[:3], ids))
        True
    """

    def __init__(self, paths: GPSamplePaths, path_id: Tensor, *, checked: bool = False) -> None:
        rows = path_id.shape[0] if path_id.dim() == 1 else -1
        if path_id.dtype != torch.int64 or rows < 0:
            raise ValueError(
                f"bind: path_id must be an int64 tensor of shape (B,), got dtype {path_id.dtype} "
                f"and shape {tuple(path_id.shape)}."
            )
        # ``checked``: the rows of one evaluation (GPSamplePaths.forward), gathered without a
        # look at the values; an id out of range raises IndexError in the gather
        if not checked and rows and not bool(((path_id >= 0) & (path_id < paths.num_paths)).all()):
            raise IndexError(
                f"path_id must lie in [0, {paths.num_paths}) for {paths.num_paths} sampled paths; "
                "draw more paths with sample_paths(num_paths=...) or fix the ids."
            )
        identity = (
            not checked
            and rows == paths.num_paths
            and torch.equal(path_id, torch.arange(rows, device=path_id.device))
        )

        def rows_of(tensor: Tensor, dim: int) -> Tensor:
            return tensor if identity else tensor.index_select(dim, path_id)

        self.paths = paths
        self.path_id = path_id
        self.num_rows = rows
        D, F = paths.obs_dim, paths.num_features
        dim = paths.support_t.shape[1]
        self.prior_weights = rows_of(paths.prior_weights, 0)  # (B, D, F)
        basis = paths.basis if paths.shared_basis else rows_of(paths.basis, 0)
        self.basis = basis  # (B or 1, E + 1, D F)
        if paths.shared_basis:  # (1, D, E, F): one GEMM per output
            self.freq = basis[:, :dim].unflatten(-1, (D, F)).transpose(1, 2).contiguous()
        else:  # (B, E, D, F), a view
            self.freq = basis[:, :dim].unflatten(-1, (D, F))
        self.update_weights = rows_of(paths.update_weights, 1)  # (D, B, S)

    def __call__(self, observation: Tensor, action: Tensor) -> Tensor:
        if observation.shape[0] != self.num_rows:
            raise ValueError(
                f"BoundPaths: bound to {self.num_rows} rows, got observation of shape "
                f"{tuple(observation.shape)}; bind the paths to these rows' path ids."
            )
        self.paths._check_inputs(observation, action, self.path_id)
        z = torch.cat([observation, action], dim=-1)
        return _PathEvaluation.apply(z, lambda rows: self, max(self.num_rows, 1))

    def _evaluate(self, z: Tensor, *, with_jacobian: bool) -> tuple[Tensor, Tensor | None]:
        """``delta`` ``(B, D)`` and, if asked, ``(d delta / d z)^T`` ``(B, E, D)``."""
        paths = self.paths
        rows, dim = z.shape
        weights = self.prior_weights  # (B, D, F)
        z_aug = nn.functional.pad(z, (0, 1), value=1.0)  # [z, 1]
        if paths.shared_basis:
            arg = (z_aug @ self.basis[0]).view_as(weights)
        else:
            arg = torch.bmm(z_aug.unsqueeze(1), self.basis).view_as(weights)
        delta = torch.cos(arg).mul_(weights).sum(-1)  # the prior, (B, D)
        a_one = torch.addcmul(paths.input_offset, z_aug, paths.input_scale)  # [a_d(z), 1]
        a_aug = torch.cat([a_one, torch.linalg.vecdot(a_one, a_one).unsqueeze(-1)], dim=-1)
        weighted = torch.bmm(a_aug, paths.support_aug).exp2_().mul_(self.update_weights)
        update = weighted.sum(-1)  # (D, B)
        delta.add_(update.t()).add_(torch.addmm(paths.target_mean, z, paths.mean_weight_t))
        if not with_jacobian:
            return delta, None
        sin_w = arg.sin_().mul_(weights)  # -d prior / d arg, (B, D, F)
        if paths.shared_basis:  # (D, B, F) @ (D, F, E), one GEMM per output
            minus_prior = torch.bmm(sin_w.transpose(0, 1), self.freq[0].transpose(1, 2))
            minus_prior = minus_prior.permute(1, 2, 0)
        else:
            minus_prior = (self.freq * sin_w.unsqueeze(1)).sum(-1)
        # d update / d a = sum_s k v (X_s - a); (X^T (k v)^T)^T is the fast GEMM shape
        jac_a = torch.bmm(paths.support_t, weighted.transpose(1, 2)).transpose(1, 2)
        jac_a.addcmul_(a_one[..., :dim], update.unsqueeze(-1), value=-1.0)
        jac_a = jac_a.mul_(paths.input_scale[..., :dim]).permute(1, 2, 0)  # (B, E, D)
        return delta, jac_a.sub_(minus_prior).add_(paths.mean_weight_t)


def path_memory(
    *,
    num_paths: int,
    num_features: int,
    num_outputs: int,
    num_inputs: int,
    num_support: int,
    shared_basis: bool,
    dtype: torch.dtype,
    solve_dtype: torch.dtype,
) -> tuple[int, int]:
    """Bytes held by drawn paths and the peak bytes of drawing them (an upper bound).

    With ``P`` paths, ``J = ceil(num_features / 2)``, ``D`` outputs, ``E`` inputs, ``S``
    support points, ``b`` bytes per number of ``dtype`` and ``b_s`` of ``solve_dtype``:

    * held: ``b (P D J (E + 2) + P D S)`` with a basis per path, ``b (2 D J (E + 1) + 2 P D J +
      P D S)`` with a shared one, plus ``b D (S (2 E + 2) + 3 E + 3)`` for the support and the
      prior mean;
    * peak of the draw: held ``+ 6 b_s D S P`` (the solve for the update weights)
      ``+ _DRAW_SCRATCH`` (96 MiB, the fixed scratch of the chunked draw).

    Args:
        num_paths: ``P``.
        num_features: ``num_features`` as passed to :func:`draw_paths`.
        num_outputs: ``D``.
        num_inputs: ``E``.
        num_support: ``S`` (data or inducing points).
        shared_basis: one frequency basis for all paths.
        dtype: the paths' dtype.
        solve_dtype: the posterior's dtype.

    Returns:
        ``(held, peak)`` in bytes.

    Examples:
        >>> held, peak = path_memory(num_paths=1000, num_features=4096, num_outputs=4,
        ...     num_inputs=5, num_support=150, shared_basis=False, dtype=torch.float32,
        ...     solve_dtype=torch.float64)
        >>> round(held / 2**20), round(peak / 2**20)
        (221, 345)
    """
    p, d, e, s = num_paths, num_outputs, num_inputs, num_support
    j = -(-num_features // 2)
    b, b_s = dtype.itemsize, solve_dtype.itemsize
    if shared_basis:
        numbers = 2 * d * j * (e + 1) + 2 * p * d * j
    else:
        numbers = p * d * j * (e + 2)
    held = b * (numbers + p * d * s + d * s * (2 * e + 2) + d * (3 * e + 3))
    return held, held + _SOLVE_COPIES * b_s * d * s * p + _DRAW_SCRATCH


def draw_paths(
    *,
    posterior: nn.Module,
    lengthscale: Tensor,
    input_mean: Tensor,
    input_std: Tensor,
    target_mean: Tensor,
    target_std: Tensor,
    mean_weight: Tensor | None = None,
    num_paths: int,
    num_features: int,
    shared_basis: bool,
    action_dim: int,
    dtype: torch.dtype | None = None,
    generator: torch.Generator | None = None,
    max_memory: int = DEFAULT_MAX_MEMORY,
) -> GPSamplePaths:
    """Draws ``num_paths`` posterior function samples (Eq. 7).

    The random features' numbers are drawn in float32 (``torch.randn`` is several times slower
    in float64 on CPU, and their rounding has no statistical effect:
    docs/notes/2026-12-24-benchmark-history.md#where-the-time-went) and used in the posterior's
    dtype, as are the observation-noise draws and the solve for the update weights; the prior at
    the support points (``P S J`` cosines per output, most of a draw's cost) is evaluated in the
    paths' ``dtype``, in chunks of paths. For the exact GP its rounding error ``delta`` reaches
    a path at the data as ``K (K + s^2 I)^{-1} delta``, a smoother of norm below 1, so float32
    draws stay at float32 accuracy (tested against float64 draws of the same random numbers).
    The chunks depend on the sizes only, so a draw with a given ``generator`` state is the same
    whatever the dtype.

    Args:
        posterior: an :class:`~.posterior.ExactPosterior` or :class:`~.posterior.SparsePosterior`.
        lengthscale: normalised length-scales, ``(D, E)``.
        input_mean: ``(E,)``.
        input_std: ``(E,)``.
        target_mean: ``(D,)``.
        target_std: ``(D,)``.
        mean_weight: ``W`` of a linear prior mean ``W z + target_mean``, ``(D, E)``, in raw
            input units; ``None`` for a constant one.
        num_paths: ``P``.
        num_features: random Fourier features per output and path (rounded up to an even
            number: ``J = ceil(num_features / 2)`` frequencies, each a cosine and a sine).
        shared_basis: one frequency basis for all paths instead of one per path.
        action_dim: ``U``.
        dtype: dtype of the returned paths (default: the posterior's).
        generator: optional random generator.
        max_memory: budget in bytes for the draw's peak (:func:`path_memory`).

    Returns:
        The sampled paths.

    Raises:
        ValueError: if the draw's peak would exceed ``max_memory``, before allocating.
    """
    support = posterior.support  # (D, S, E), already divided by the length-scales
    num_out, num_support, dim = support.shape
    solve_dtype = support.dtype
    dtype = solve_dtype if dtype is None else dtype
    held, peak = path_memory(
        num_paths=num_paths,
        num_features=num_features,
        num_outputs=num_out,
        num_inputs=dim,
        num_support=num_support,
        shared_basis=shared_basis,
        dtype=dtype,
        solve_dtype=solve_dtype,
    )
    if peak > max_memory:
        raise ValueError(
            f"sample_paths(num_paths={num_paths}, num_features={num_features}) would need "
            f"{peak / 2**20:.0f} MiB ({held / 2**20:.0f} MiB held by the paths; D={num_out} "
            f"outputs, E={dim} inputs, S={num_support} support points, {dtype}), over "
            f"max_memory={max_memory / 2**20:.0f} MiB. Lower num_paths or num_features, draw "
            "float32 paths (dtype=torch.float32) or a shared basis (shared_basis=True), or raise "
            "max_memory."
        )
    factory = {"dtype": solve_dtype, "device": support.device}
    draws = {"dtype": torch.float32, "device": support.device}  # randn: float64 is slower
    num_freq = -(-num_features // 2)
    amplitude = (posterior.outputscale / num_freq).sqrt()  # (D,)
    input_scale = 1.0 / (input_std * lengthscale)  # (D, E)
    input_shift = input_mean * input_scale
    support_one = nn.functional.pad(support, (0, 1), value=1.0).to(dtype)  # (D, S, E + 1)
    support_t = support_one.transpose(-1, -2)  # (D, E + 1, S)
    prior_at_support = support.new_empty(num_paths, num_out, num_support)

    def raw_basis(omega: Tensor, phase: Tensor) -> Tensor:
        """``[omega^T; b]`` on the raw inputs ``[z, 1]``, ``(p, E + 1, D * F)`` in ``dtype``."""
        freq = (omega * input_scale[None, :, None, :]).permute(0, 3, 1, 2)  # (p, E, D, F)
        shift = phase - (omega * input_shift[None, :, None, :]).sum(-1)  # (p, D, F)
        return torch.cat([freq, shift.unsqueeze(1)], dim=1).flatten(2).to(dtype)

    if shared_basis:  # cosines and sines of J frequencies, common to all paths
        omega = orthogonal_gaussian((1, num_out, num_freq), dim, generator=generator, **draws)
        omega = omega.to(solve_dtype)
        omega = omega.repeat(1, 1, 2, 1)  # (1, D, 2 J, E)
        phase = torch.zeros(1, num_out, 2 * num_freq, **factory)
        phase[..., num_freq:] = -math.pi / 2  # cos(t - pi / 2) = sin(t)
        basis = raw_basis(omega, phase)
        normalised = torch.cat([omega.transpose(-1, -2), phase.unsqueeze(-2)], dim=-2)[0]
        features = torch.bmm(support_one, normalised.to(dtype)).cos_()  # (D, S, 2 J)
        prior_weights = torch.empty(num_paths, num_out, 2 * num_freq, dtype=dtype)
        chunk = max(1, _DRAW_CHUNK // (num_out * (2 * num_freq + num_support)))
        for sl in _slices(num_paths, chunk):
            size = (sl.stop - sl.start, num_out, 2 * num_freq)
            w = torch.randn(size, generator=generator, **draws).to(solve_dtype)
            at = torch.bmm(features, w.to(dtype).permute(1, 2, 0))  # (D, S, p)
            prior_at_support[sl] = amplitude[:, None] * at.permute(2, 0, 1)
            prior_weights[sl] = w * (target_std * amplitude)[:, None]
    else:  # per path: one cosine of Rayleigh amplitude and uniform phase per frequency
        basis = torch.empty(num_paths, dim + 1, num_out * num_freq, dtype=dtype)
        prior_weights = torch.empty(num_paths, num_out, num_freq, dtype=dtype)
        outer = max(1, _DRAW_CHUNK // (num_out * num_freq * 4 * dim))  # Gram-Schmidt's scratch
        inner = max(1, _DRAW_CHUNK // (num_out * num_freq * num_support))  # the features'
        for sl in _slices(num_paths, outer):
            size = (sl.stop - sl.start, num_out, num_freq)
            omega = orthogonal_gaussian(size, dim, generator=generator, **draws).to(solve_dtype)
            cos_sin = torch.randn(2, *size, generator=generator, **draws).to(solve_dtype)
            rho = torch.hypot(cos_sin[0], cos_sin[1])
            phase = torch.atan2(-cos_sin[1], cos_sin[0])
            basis[sl] = raw_basis(omega, phase)
            prior_weights[sl] = rho * (target_std * amplitude)[:, None]
            normalised = torch.cat([omega.transpose(-1, -2), phase.unsqueeze(-2)], dim=-2)
            normalised, rho = normalised.to(dtype), rho.to(dtype).unsqueeze(-1)
            for part in _slices(size[0], inner):
                # (p, D, J, S) features (the support last) and a row-vector product: faster
                # than the (p, D, S, J) layout with 2 threads
                # (docs/notes/2026-12-24-benchmark-history.md#on-the-idle-machine-2026-12-20)
                features = torch.matmul(normalised[part].transpose(-1, -2), support_t).cos_()
                at = torch.matmul(rho[part].transpose(-1, -2), features).squeeze(-2)  # (p, D, S)
                prior_at_support[sl][part] = amplitude[:, None] * at
    noise = torch.randn(num_out, num_support, num_paths, generator=generator, **factory)
    v = posterior.update_weights(prior_at_support.permute(1, 2, 0), noise)  # (D, S, P)
    del prior_at_support, noise
    update_weights = v.permute(0, 2, 1) * (target_std * posterior.outputscale)[:, None, None]
    del v
    return GPSamplePaths(
        input_scale=input_scale.to(dtype),
        input_shift=input_shift.to(dtype),
        support=support.to(dtype),
        update_weights=update_weights.to(dtype),
        basis=basis,
        prior_weights=prior_weights,
        target_mean=target_mean.to(dtype),
        action_dim=action_dim,
        mean_weight=None if mean_weight is None else mean_weight.to(dtype),
    )


def _slices(total: int, step: int) -> list[slice]:
    return [slice(start, min(start + step, total)) for start in range(0, total, step)]


def _cat(parts: list[Tensor]) -> Tensor:
    return parts[0] if len(parts) == 1 else torch.cat(parts)
