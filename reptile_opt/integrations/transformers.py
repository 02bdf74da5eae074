"""The Hugging Face ``transformers.Trainer`` on the meta weights: ``ReptileCallback``.

``Trainer(..., optimizers=(ReptileOptimizer(...), scheduler))`` trains as it is: every
``optimizer.step()`` the Trainer takes is one inner step, its scheduler schedules α, and its
checkpoints resume exactly, also from the middle of a meta-iteration. What it evaluates and
saves, though, is whatever the model holds at that moment: the meta weights right after a meta
step, the *explored* weights anywhere else, the end of training included. ``ReptileCallback``
makes every evaluation and every checkpoint the Trainer makes during ``train()`` fall on the
meta weights, and leaves the model on them when ``train()`` returns (docs/integrations.md,
"Hugging Face Trainer").

This module is the only one of reptile_opt that imports transformers.
"""

from __future__ import annotations

import warnings
from typing import Any

from transformers.trainer_callback import TrainerCallback, TrainerControl, TrainerState
from transformers.trainer_utils import IntervalStrategy, SaveStrategy
from transformers.training_args import TrainingArguments

from ..reptile import ReptileOptimizer

__all__ = ["ReptileCallback"]


class ReptileCallback(TrainerCallback):
    """Evaluate and save a ``transformers.Trainer`` run of a ``ReptileOptimizer`` on the meta weights.

    ``Trainer(model, args, ..., optimizers=(ReptileOptimizer(...), scheduler),
    callbacks=[ReptileCallback()])``; the callback finds the ``ReptileOptimizer`` behind the
    Trainer's (Accelerate-wrapped) optimizer when training begins.

    Counting. The Trainer calls ``optimizer.step()`` once per ``gradient_accumulation_steps``
    micro-batches, and ``state.global_step`` counts those calls: one inner step each. So
    ``inner_steps`` (L) counts optimizer steps, not batches: a meta-iteration is
    L × ``gradient_accumulation_steps`` micro-batches, and ``eval_steps``, ``save_steps`` and
    ``max_steps`` count inner steps.

    Alignment. Right after a meta step the model holds the meta weights, which are also where
    the next meta-iteration starts, so an evaluation or a checkpoint there is exactly the meta
    weights and the checkpoint resumes exactly. When training begins, the callback therefore
    requires ``eval_steps`` (with ``eval_strategy="steps"``) and ``save_steps`` (with
    ``save_strategy="steps"``) to be multiples of ``inner_steps`` and raises ``ValueError``
    otherwise; it does not adjust them, as that would move the checkpoints the run was set up
    to write.

    Evaluations and checkpoints that still fall inside a meta-iteration: whenever the Trainer
    is about to evaluate or save (``control.should_evaluate`` / ``should_save`` at the end of
    a step or an epoch) or training is about to stop, and the optimizer is in the middle of a
    meta-iteration, the callback ends it early with ``opt.meta_step()`` (a meta step from the
    inner steps taken so far) before the Trainer goes on. That happens

    * at the end of training when ``max_steps`` is not a multiple of ``inner_steps``: the last,
      shorter meta-iteration is closed, so the final evaluation, the final checkpoint and the
      model ``train()`` leaves behind (for ``trainer.evaluate()`` / ``trainer.save_model()``)
      are the meta weights. Silent: it is the documented end of a run;
    * at epoch ends with ``eval_strategy`` or ``save_strategy`` ``"epoch"`` when an epoch is
      not a multiple of ``inner_steps`` optimizer steps (and after such a cut, at step-based
      evaluations and saves whose meta-iterations it shifted);
    * after a step an fp16 GradScaler skipped: it advances ``global_step`` but never reaches
      ``ReptileOptimizer.step()``, so later boundaries leave the multiples of ``inner_steps``.

    The last two change the schedule of meta steps, so the first such cut of each ``train()``
    call warns.

    A run stopped early by another callback after this one's ``on_step_end`` is closed in
    ``on_train_end`` (unless ``load_best_model_at_end`` has put a checkpoint's weights on the
    model). With ``on_nonfinite="skip"``, a skipped closing meta step puts the model back on
    the meta weights all the same. Training logs (the loss) stay those of the inner steps.
    """

    def __init__(self) -> None:
        self.optimizer: ReptileOptimizer | None = None
        self._warned = False

    def on_train_begin(self, args: TrainingArguments, state: TrainerState, control: TrainerControl,
                       **kwargs: Any) -> None:
        opt = _find_reptile_optimizer(kwargs.get("optimizer"))
        _check_alignment(args, state, opt.inner_steps)
        self.optimizer = opt
        self._warned = False

    def on_step_end(self, args: TrainingArguments, state: TrainerState, control: TrainerControl,
                    **kwargs: Any) -> None:
        if control.should_training_stop:
            self._close()
        elif control.should_evaluate or control.should_save:
            self._close(f"step {state.global_step}")

    def on_epoch_end(self, args: TrainingArguments, state: TrainerState, control: TrainerControl,
                     **kwargs: Any) -> None:
        if control.should_evaluate or control.should_save:
            self._close(f"the end of epoch {round(state.epoch or 0.0, 2):g} (step {state.global_step})")

    def on_train_end(self, args: TrainingArguments, state: TrainerState, control: TrainerControl,
                     **kwargs: Any) -> None:
        if not (args.load_best_model_at_end and state.best_model_checkpoint is not None):
            self._close()

    def _close(self, where: str | None = None) -> None:
        """End the meta-iteration now if one is under way (``meta_step()`` is a no-op otherwise)."""
        opt = self.optimizer
        if opt is None:
            return
        before = (opt.meta_step_count, opt.skipped_steps)
        opt.meta_step()
        if where is None or (opt.meta_step_count, opt.skipped_steps) == before or self._warned:
            return
        self._warned = True
        warnings.warn(
            f"ReptileCallback: the evaluation or checkpoint due at {where} fell inside a meta-iteration, "
            f"so the meta step was taken early, after fewer than inner_steps={opt.inner_steps} inner steps. "
            f"Make every evaluation and save fall on a multiple of {opt.inner_steps} optimizer steps (with "
            f"eval_strategy/save_strategy='epoch': epochs of a multiple of {opt.inner_steps} optimizer steps) "
            "to keep the meta-iterations whole; this warns once per train()",
            stacklevel=2,
        )


def _find_reptile_optimizer(optimizer: object) -> ReptileOptimizer:
    """The ``ReptileOptimizer`` itself, behind the wrappers that keep it in ``.optimizer``
    (Accelerate's ``AcceleratedOptimizer``, which the Trainer puts around it)."""
    seen = optimizer
    for _ in range(8):
        if isinstance(optimizer, ReptileOptimizer):
            return optimizer
        optimizer = getattr(optimizer, "optimizer", None)
        if optimizer is None:
            break
    raise TypeError(
        f"ReptileCallback: the Trainer's optimizer is {type(seen).__name__}, not a ReptileOptimizer; "
        "pass optimizers=(ReptileOptimizer(...), scheduler) to the Trainer"
    )


def _check_alignment(args: TrainingArguments, state: TrainerState, inner_steps: int) -> None:
    """Step-based evaluations and saves fall on meta-iteration boundaries, or a ValueError naming the argument.

    Checks the intervals the Trainer will use: ``state``'s, resolved from fractions of
    ``max_steps`` and, on resume, taken from the checkpoint's trainer_state.json."""
    intervals = []
    if args.eval_strategy == IntervalStrategy.STEPS:
        intervals.append(("eval_steps", "evaluations", state.eval_steps))
    if args.save_strategy == SaveStrategy.STEPS:
        intervals.append(("save_steps", "checkpoints", state.save_steps))
    for name, what, steps in intervals:
        if steps % inner_steps == 0:
            continue
        given = getattr(args, name)
        source = ""
        if given is not None and given < 1:
            source = f" ({name}={given:g} of max_steps={state.max_steps})"
        elif given != steps:
            source = f" (from the checkpoint's trainer_state.json, which the Trainer prefers to {name}={given:g})"
        raise ValueError(
            f"Invalid {name}: {steps:g}{source} is not a multiple of the ReptileOptimizer's inner_steps={inner_steps}, "
            f"so {what} would fall inside meta-iterations; use a multiple of {inner_steps} (both count optimizer "
            "steps, one inner step each, whatever gradient_accumulation_steps is)"
        )
