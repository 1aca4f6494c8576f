"""One policy step: the PILCO loss, its gradient, clipped, and Adam, on TorchRL's stepper API.

:class:`PolicyStepper` is an :class:`~torchrl.trainers.OptimizationStepper`: the Trainer calls
its public :meth:`~torchrl.trainers.OptimizationStepper.step` once per policy step, between
the ``process_optim_batch`` and ``post_optim`` hooks.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.trainers import OptimizationStepper, Trainer

from torchrl_safetraj.trainers.metrics import UpdateStats


class PolicyStepper(OptimizationStepper):
    """TorchRL's default step (loss, backward, clip, Adam), recording the loss outputs.

    The step is the one of :class:`~torchrl.trainers.DefaultOptimizationStepper`: backward of
    the sum of ``loss_components``, the gradient norm clipped to the Trainer's ``clip_norm``
    (``clip_grad_norm=True``; else the norm is measured and the values clipped), one step of
    the Trainer's optimizer, gradients zeroed. A step whose gradient norm is not finite (a
    50-step pathwise gradient can overflow) drops the gradient instead of letting
    ``clip_grad_norm_`` turn every parameter into NaN: the optimizer then skips the step. Such
    steps are counted in ``nonfinite_grads``. So does a step whose finite norm ``accept``
    refuses (:meth:`~.search_rules.ExplosionGuard.accept`). What to do about a step whose
    rollout kept no trajectory is :class:`~.search_rules.UpdateGuard`'s business.

    Args:
        stats: where each step's outputs go (:class:`~.metrics.UpdateStats`).
        on_step: called with each step's detached outputs (progress display).

    Keyword Args:
        accept: called with each finite gradient norm (before clipping); ``False`` drops
            that step's gradient. ``None``: every finite gradient is used.
        loss_components: the loss outputs whose sum is minimised.

    Examples:
        >>> from types import SimpleNamespace
        >>> from tensordict import TensorDict
        >>> param = torch.nn.Parameter(torch.tensor([3.0, 4.0]))
        >>> def compute_loss(td):  # what PILCOLoss gives, and the stats record
        ...     zero = torch.tensor(0.0)
        ...     return TensorDict(loss_objective=(param**2).sum() / 2, num_kept=zero + 1,
        ...                       frac_rejected=zero, expected_return=zero, resample_attempts=zero)
        >>> trainer = SimpleNamespace(  # the Trainer attributes a step reads
        ...     compute_loss=compute_loss, optimizer=torch.optim.SGD([param], lr=0.1),
        ...     clip_grad_norm=True, clip_norm=1.0)
        >>> out = PolicyStepper(UpdateStats()).step(trainer, TensorDict())
        >>> out["grad_norm"].item(), param.data.tolist()  # the gradient (3, 4), clipped to 1
        (5.0, [2.94..., 3.92...])
    """

    def __init__(
        self,
        stats: UpdateStats,
        on_step: Callable[[TensorDictBase], None] | None = None,
        *,
        accept: Callable[[float], bool] | None = None,
        loss_components: Sequence[str] = ("loss_objective",),
    ) -> None:
        if not loss_components:
            raise ValueError(
                "PolicyStepper: loss_components must name at least one loss output, got "
                f"{loss_components!r}."
            )
        self.stats = stats
        self.on_step = on_step
        self.accept = accept
        self.loss_components = set(loss_components)

    def step(self, trainer: Trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        optimizer = trainer.optimizer
        if optimizer is None:
            raise RuntimeError(
                "PolicyStepper: the Trainer has no optimizer; pass optimizer= to the Trainer."
            )
        out = trainer.compute_loss(sub_batch)
        loss = sum([item for key, item in out.items() if key in self.loss_components])
        loss.backward()
        params = [param for group in optimizer.param_groups for param in group["params"]]
        norm = self.clip(params, clip_grad_norm=trainer.clip_grad_norm, clip_norm=trainer.clip_norm)
        if not math.isfinite(norm) or (self.accept is not None and not self.accept(norm)):
            for param in params:
                param.grad = None  # the optimizer skips the step
        # in float64: a finite float64 norm above 3e38 (panda, 50 steps) would be inf in float32
        out["grad_norm"] = torch.tensor(norm, dtype=torch.float64)
        optimizer.step()
        optimizer.zero_grad()
        out = out.detach()
        self.stats.add(out)
        if self.on_step is not None:
            self.on_step(out)
        return out

    @staticmethod
    def clip(params: list[torch.Tensor], *, clip_grad_norm: bool, clip_norm: float | None) -> float:
        """The gradient norm of ``params`` before clipping, as TorchRL's default step clips it
        (the norm to ``clip_norm`` if ``clip_grad_norm``, else each value to ``clip_norm``)."""
        if clip_grad_norm and clip_norm is not None:
            return float(nn.utils.clip_grad_norm_(params, clip_norm))
        norm = sum([p.grad.pow(2).sum() for p in params if p.grad is not None]).sqrt()
        if clip_norm is not None:
            nn.utils.clip_grad_value_(params, clip_norm)
        return float(norm)


__all__ = ["PolicyStepper"]
