"""Which hook runs at which stage of :class:`torchrl.trainers.Trainer`, in which order: one table.

One Trainer batch is one real episode (a ``Collector`` with ``trajs_per_batch=1``). Per batch,
the Trainer runs its stages in the order below, and the hooks of a stage in the order they
were registered, which is the order of :data:`RUN_HOOKS`:

==========================  ====================================================================
Trainer stage               here
==========================  ====================================================================
``batch_process``           the episode is checked, then joins the data (``ReplayBufferTrainer``)
``pre_steps_log``           :class:`~.bookkeeping.EpisodeLog`: score the episode, write its row;
                            the checkpoint before the update
``pre_optim_steps``         :class:`~.refit.ModelRefit`: refit the dynamics model, redraw the
                            paths (and start states), restart the schedules;
                            :class:`~.refit.GoalFeedbackLQR`: the goal gain of the new model;
                            :class:`~.selection.BestImaginedPolicy`: score the start
``process_optim_batch``     the loss input (:meth:`~.refit.ModelRefit.start_states`);
                            :class:`~.search_rules.ExplosionGuard`, then
                            :class:`~.search_rules.UpdateGuard`: end or fall back
``optimization_stepper``    :class:`~.stepper.PolicyStepper`: one clipped Adam step on
                            ``PILCOLoss``
``post_optim``              :class:`~.search_rules.UpdateGuard`: undo a step that kept too
                            little; the best policy so far; TorchRL's ``LRSchedulerHook``;
                            :class:`~.schedules.RewardWidthSchedule`; a timed checkpoint
``post_steps``              the best policy loaded; ``UpdateWeights``: the collector gets it
``post_steps_log``          :class:`~.bookkeeping.PolicyEvaluation`: the update's stats, the new
                            policy's real rollouts; :class:`~.deployment.GateHook`: what the
                            next episode runs; :class:`~.deployment.ShieldRefresh`: the
                            shield's paths; the checkpoint after the episode
==========================  ====================================================================

After the last episode no update runs: the episode log asks the Trainer to stop.
:class:`HookTable` registers the table on a Trainer (through the public ``register_op``,
``register_module`` and TorchRL hooks' own ``register``) and runs one stage's hooks itself
when a resumed run finishes the update a checkpoint cut off.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from tensordict import TensorDictBase
from torchrl.trainers import Trainer

#: the Trainer stages whose hooks take the batch (the others take no argument)
BATCH_STAGES = frozenset(
    {"batch_process", "process_optim_batch", "pre_steps_log", "post_steps_log"}
)


@dataclass(frozen=True)
class Hook:
    """One entry of the table: at ``stage``, the run calls ``component``'s ``method``.

    Attributes:
        stage: the Trainer stage (``Trainer.register_op``'s ``dest``).
        component: the name of the run's component (a key of the components registered).
        method: the method called; ``None``: the component is a TorchRL hook that registers
            itself at ``stage`` (its own ``register``, which also checkpoints it).
        reason: why it stands where it does among the stage's hooks.
    """

    stage: str
    component: str
    method: str | None = "__call__"
    reason: str = ""


#: The hooks of a run, in the order they are registered; the Trainer runs a stage's hooks in
#: this order. A component a config turns off (``None``) is left out.
RUN_HOOKS: tuple[Hook, ...] = (
    Hook("batch_process", "episode_check", reason="refuses a broken episode before it is stored"),
    Hook("batch_process", "replay_buffer", "extend", "the episode joins the data"),
    Hook("pre_steps_log", "episode_log", reason="the row, and the stop after the last episode"),
    Hook("pre_steps_log", "checkpoints", "before_update", "the checkpoint holds the new row"),
    Hook("pre_optim_steps", "model_refit", reason="fits the model the rest of the update uses"),
    Hook("pre_optim_steps", "goal_feedback_lqr", reason="needs the refitted model"),
    Hook("pre_optim_steps", "best_imagined_policy", "start", "scores the start with the new gain"),
    Hook("process_optim_batch", "model_refit", "start_states", "the loss input the rest pass on"),
    Hook(
        "process_optim_batch", "explosion_guard", "before_step", "an update it ends takes no step"
    ),
    Hook("process_optim_batch", "update_guard", "before_step", "keeps the parameters stepped from"),
    Hook("post_optim", "update_guard", "after_step", "the later hooks see an undone step undone"),
    Hook("post_optim", "best_imagined_policy", "after_step", "scores the parameters kept"),
    Hook("post_optim", "lr_scheduler", None, "decays the rate after every step"),
    Hook("post_optim", "reward_width", reason="narrows the reward after every step"),
    Hook("post_optim", "checkpoints", "in_update", "after the decay: holds the next step's rate"),
    Hook("post_steps", "best_imagined_policy", "finish", "loads the best policy of the update"),
    Hook("post_steps", "update_weights", None, "the collector runs the policy loaded"),
    Hook("post_steps_log", "policy_evaluation", reason="the update's stats and evaluation"),
    Hook("post_steps_log", "gate_hook", reason="certifies what the next episode runs"),
    Hook("post_steps_log", "shield_refresh", reason="the shield's paths of the refitted model"),
    Hook("post_steps_log", "update_progress", "finish", "the update is done"),
    Hook("post_steps_log", "checkpoints", "after_batch", "last: holds the episode and its update"),
    Hook("shutdown", "run", "_finish", "closes the display and the evaluation envs"),
)

#: The run's components checkpointed with the Trainer (``trainer_module.<name>``), in the
#: order they are registered; the TorchRL hooks of :data:`RUN_HOOKS` checkpoint themselves.
CHECKPOINTED: tuple[str, ...] = (
    "run_state",
    "model",
    "last_safe_policy",
    "goal_feedback_lqr",
    "explosion_guard",
    "best_imagined_policy",
    "update_progress",
    "deployment_gate",
)


class HookTable:
    """Registers the hooks of a table on a Trainer, in order, and runs a stage of them.

    While :meth:`resuming_update` is active the ``pre_optim_steps`` hooks are skipped: a
    resumed update restores from its checkpoint what they would prepare.

    Args:
        hooks: the table (default: :data:`RUN_HOOKS`).
        checkpointed: the components registered as Trainer modules (default:
            :data:`CHECKPOINTED`).

    Examples:
        >>> calls = []
        >>> class Rule:
        ...     def __call__(self): calls.append("start")
        ...     def after_step(self): calls.append("after_step")
        >>> class Recorder:  # stands in for the Trainer
        ...     def register_op(self, stage, op): pass
        ...     def register_module(self, name, module): pass
        >>> table = HookTable(
        ...     (Hook("pre_optim_steps", "rule"), Hook("post_optim", "rule", "after_step"),
        ...      Hook("post_optim", "off", "after_step")),
        ...     checkpointed=(),
        ... )
        >>> table.register(Recorder(), {"rule": Rule(), "off": None})
        >>> table.registered_names()
        [('pre_optim_steps', 'rule', '__call__'), ('post_optim', 'rule', 'after_step')]
        >>> with table.resuming_update():
        ...     _ = table.run("pre_optim_steps"), table.run("post_optim")
        >>> calls
        ['after_step']
    """

    def __init__(
        self, hooks: tuple[Hook, ...] = RUN_HOOKS, checkpointed: tuple[str, ...] = CHECKPOINTED
    ) -> None:
        self.hooks = hooks
        self.checkpointed = checkpointed
        self.registered: list[tuple[Hook, Callable[..., Any]]] = []
        self.resuming = False

    def register(
        self,
        trainer: Trainer,
        components: Mapping[str, Any],
        *,
        names: Mapping[str, str] | None = None,
    ) -> None:
        """Registers ``components`` (``None`` ones are left out): the checkpointed ones as
        modules (named by ``names``, else by their key), then the table's hooks in order.

        Raises:
            KeyError: if the table names a component ``components`` has no key for.
        """
        names = dict(names or {})
        for key in self.checkpointed:
            if components[key] is not None:
                trainer.register_module(names.get(key, key), components[key])
        for hook in self.hooks:
            component = components[hook.component]
            if component is None:
                continue
            if hook.method is None:  # a TorchRL hook: it registers itself
                component.register(trainer)
                op = component
            else:
                op = component if hook.method == "__call__" else getattr(component, hook.method)
                if hook.stage == "pre_optim_steps":
                    op = self._unless_resuming(op)
                trainer.register_op(hook.stage, op)
            self.registered.append((hook, op))

    def registered_names(self) -> list[tuple[str, str, str | None]]:
        """``(stage, component, method)`` of every hook registered, in order."""
        return [(hook.stage, hook.component, hook.method) for hook, _ in self.registered]

    def run(self, stage: str, batch: TensorDictBase | None = None) -> TensorDictBase | None:
        """Runs the registered hooks of ``stage`` in order, as the Trainer does (a batch
        stage's hook that returns a tensordict hands it to the next); returns the batch."""
        for hook, op in self.registered:
            if hook.stage != stage:
                continue
            if stage not in BATCH_STAGES:
                op()
                continue
            out = op(batch)
            if isinstance(out, TensorDictBase):
                batch = out
        return batch

    @contextlib.contextmanager
    def resuming_update(self) -> Iterator[None]:
        """Skips the ``pre_optim_steps`` hooks inside the block."""
        self.resuming = True
        try:
            yield
        finally:
            self.resuming = False

    def _unless_resuming(self, op: Callable[[], None]) -> Callable[[], None]:
        def pre_optim_steps() -> None:
            if not self.resuming:
                op()

        pre_optim_steps.__name__ = getattr(op, "__name__", type(op).__name__)
        pre_optim_steps.__wrapped__ = op
        return pre_optim_steps


__all__ = ["BATCH_STAGES", "CHECKPOINTED", "RUN_HOOKS", "Hook", "HookTable"]
