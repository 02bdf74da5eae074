"""``reptile_<inner>`` optimizer names in timm's optimizer factory.

``import reptile_opt.integrations.timm`` registers, in timm's optimizer registry
(``timm.optim.list_optimizers()``), one ``reptile_<name>`` per optimizer name timm knows, and
from then on ``timm.optim.create_optimizer_v2(model, "reptile_adamw", lr=..., weight_decay=...)``
returns a ``ReptileOptimizer`` whose inner optimizer is exactly what
``create_optimizer_v2(model, "adamw", lr=..., weight_decay=...)`` builds: timm's param groups
(no weight decay on biases and norm weights, layer decay if asked), its per-optimizer defaults
(``sgd`` is Nesterov, momentum 0.9) and its handling of ``eps``/``betas``/``foreach``. It is the
name-level counterpart of timm's own ``lookahead_<name>``. (``import reptile_opt`` does not
register anything: it stays free of timm, an optional dependency that takes seconds to import.)

Reptile's own arguments are keywords with a ``reptile_`` prefix, popped before timm builds the
inner optimizer, so they can never reach it: ``reptile_inner_steps`` (L) and ``reptile_meta_lr``
(β), and any other ``ReptileOptimizer`` keyword the same way (``reptile_reset_inner_state``,
``reptile_on_nonfinite``, ``reptile_module=model``, ...). Any other ``reptile_`` keyword is a
``TypeError``; a bad value raises ``ReptileOptimizer``'s own error (``ValueError: Invalid
inner_steps: 0``). timm's ``train.py`` takes them as ``--opt-kwargs reptile_inner_steps=6``.

Defaults: ``inner_steps=6`` and ``meta_lr=0.5``, timm's ``Lookahead(k=6, alpha=0.5)`` (what
``lookahead_<name>`` uses). Lookahead is Reptile with L = k and β = α, so swapping
``lookahead_adamw`` for ``reptile_adamw`` keeps the schedule, and 0.5 is also the paper's β
and ``ReptileOptimizer``'s default. (``ReptileOptimizer`` itself has no default L: a by-name
factory needs one.) The two are not bit-identical: timm's Lookahead starts its slow weights
at the weights after the first k steps, so its first slow update moves nothing, and skips
parameters whose ``.grad`` is None; Reptile's meta weights start at the weights it was built on.

Names that combine the two wrappers, ``reptile_lookahead_<name>`` and
``lookahead_reptile_<name>``, are a ``ValueError``: Lookahead is already Reptile's special
case, and nesting one slow-weights scheme in another is not something to get by accident.
Any other name with a ``reptile`` token that is not registered fails as timm fails on a name
it does not know (``ValueError: Optimizer reptile_nosuch not found in registry``) rather
than building the name's last ``_``-token as timm would.

How: the entries are real ``OptimInfo`` registrations (they list, ``get_optimizer_info`` reads
the inner optimizer's ``has_eps``/``has_momentum``/``has_betas``/``second_order``), and each
entry's ``opt_class`` is a real ``torch.optim.Optimizer`` class, as timm's contract asks of every
registered name: ``get_optimizer_class("reptile_sgd", bind_defaults=False)`` is the class
``reptile_opt.integrations.timm.reptile_sgd``, a ``ReptileOptimizer`` subclass built as
``reptile_sgd(params, lr=0.1, reptile_inner_steps=4)`` (the inner optimizer from ``params``
and the other keywords, as timm builds ``sgd``). But timm's ``OptimizerRegistry.create_optimizer``
never looks a full name up: it keeps the last ``_``-token of the name (``reptile_adamw`` ->
``adamw``) and hard-codes the one prefix it knows, ``lookahead_``, with no hook for other
wrappers. So ``register`` also replaces, on that one registry *instance*, its
``create_optimizer`` with a wrapper that handles names with a ``reptile`` token (it builds the
inner optimizer through timm's own factory and wraps it in the name's class) and passes every
other call to the original, unchanged.

Each class is named ``ReptileOptimizer`` (``type(opt).__name__``): its messages and its
state_dict's ``kind`` are ``ReptileOptimizer``'s, so a checkpoint of ``reptile_adamw`` loads into
a hand-built ``ReptileOptimizer`` over the same AdamW and back. Its qualified name is the
registered name, and the default registry's classes are attributes of this module, so an
instance pickles by reference to its class, as a torch.optim optimizer does.

For timm's ``train.py``: ``is_second_order`` is the inner entry's ``second_order``, so
``reptile_adahessian`` gets the ``create_graph=True`` backward Adahessian needs, and
``sync_lookahead()``, which ``train.py`` calls at the end of every epoch, is
``ReptileOptimizer``'s: a meta step now if the meta-iteration has inner steps, so the epoch's
validation and checkpoint see the meta weights.

Names timm registers later (your own ``OptimInfo``) get their ``reptile_`` entry when
``register()`` is called again; it is idempotent.

timm's ``train.py`` does not import this module; run it through it instead:
``python -m reptile_opt.integrations.timm train.py --opt reptile_adamw ...``.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import runpy
import sys
from pathlib import Path
from typing import Any, ClassVar, cast

# timm.optim re-exports these without __all__, which mypy --strict does not count as an export.
from timm.optim._optim_factory import OptimizerRegistry, default_registry
from torch import nn
from torch.optim import Optimizer
from torch.optim.optimizer import ParamsT

from ..reptile import ReptileOptimizer

__all__ = ["DEFAULT_INNER_STEPS", "DEFAULT_META_LR", "PREFIX", "TimmReptileOptimizer", "register"]

PREFIX = "reptile_"  # of the optimizer names and of Reptile's keyword arguments
"""The prefix of the registered optimizer names and of Reptile's keyword arguments."""
DEFAULT_INNER_STEPS = 6  # timm's Lookahead k
"""The default inner steps per meta-update: timm's Lookahead `k`."""
DEFAULT_META_LR = 0.5  # timm's Lookahead alpha, the paper's β, ReptileOptimizer's default
"""The default meta learning rate: timm's Lookahead `alpha`, the paper's β, `ReptileOptimizer`'s default."""

# ReptileOptimizer's keywords but `inner`, each taken as `reptile_<keyword>`.
_KEYWORDS = tuple(name for name in inspect.signature(ReptileOptimizer).parameters if name != "inner")


def _pop_reptile_kwargs(kwargs: dict[str, Any]) -> dict[str, Any]:
    """Take the ``reptile_`` keywords out of ``kwargs``: ReptileOptimizer's arguments, defaults filled in."""
    reptile_args: dict[str, Any] = {"inner_steps": DEFAULT_INNER_STEPS, "meta_lr": DEFAULT_META_LR}
    for key in [key for key in kwargs if key.startswith(PREFIX)]:
        name = key[len(PREFIX):]
        if name not in _KEYWORDS:
            known = ", ".join(PREFIX + keyword for keyword in _KEYWORDS)
            raise TypeError(f"Invalid keyword argument {key!r} for a Reptile optimizer (they are {known})")
        reptile_args[name] = kwargs.pop(key)
    return reptile_args


def _has_reptile_prefix(name: str) -> bool:
    return "reptile" in name.lower().split("_")[:-1]


class TimmReptileOptimizer(ReptileOptimizer):
    """The base of the ``opt_class`` of every ``reptile_<inner>`` entry: one subclass per name,
    ``timm.optim.get_optimizer_class("reptile_<inner>", bind_defaults=False)``.

    ``cls(params, **kwargs)`` is ``ReptileOptimizer(inner_class(params, **kwargs), ...)``, where
    ``inner_class`` is the ``<inner>`` entry's own class and Reptile's ``reptile_`` keywords are
    taken out of ``kwargs`` first (``reptile_inner_steps`` and ``reptile_meta_lr`` default to
    timm's Lookahead's 6 and 0.5). ``get_optimizer_class("reptile_<inner>")`` binds the inner
    entry's defaults, as it does for ``<inner>``. ``create_optimizer_v2`` does not call the class:
    it builds the inner optimizer through timm's own factory, param groups and all, and wraps that
    in an instance of the same class.

    Attributes:
        inner_name: the timm name of the inner optimizer (``"adamw"`` for ``reptile_adamw``).
        registry: the timm ``OptimizerRegistry`` the inner name is looked up in.
        is_second_order: the inner entry's ``second_order`` (timm's ``train.py`` reads it to
            backward with ``create_graph=True``).
    """

    inner_name: ClassVar[str]
    registry: ClassVar[OptimizerRegistry]
    is_second_order = False  # per name: the inner entry's second_order

    def __init__(self, params: ParamsT, **kwargs: Any) -> None:
        if "inner_name" not in type(self).__dict__:
            raise TypeError("TimmReptileOptimizer is the base of the reptile_<name> classes; get one with "
                            "timm.optim.get_optimizer_class('reptile_<name>')")
        reptile_args = _pop_reptile_kwargs(kwargs)
        inner_class = self.registry.get_optimizer_class(self.inner_name, bind_defaults=False)
        super().__init__(inner_class(params, **kwargs), **reptile_args)

    @classmethod
    def wrap(cls, inner: Optimizer, **reptile_args: Any) -> TimmReptileOptimizer:
        """An instance of this class over ``inner``, an optimizer built already (what
        ``create_optimizer_v2`` returns): ``reptile_args`` are ``ReptileOptimizer``'s keywords."""
        opt = cls.__new__(cls)
        ReptileOptimizer.__init__(opt, inner, **reptile_args)
        return opt


def _optimizer_class(registry: OptimizerRegistry, name: str, second_order: bool) -> type[TimmReptileOptimizer]:
    """The ``opt_class`` of ``reptile_<name>``: a ``TimmReptileOptimizer`` named ``ReptileOptimizer``
    (messages and state_dict ``kind``), qualified as the registered name (pickle)."""
    reptile_name = PREFIX + name
    namespace = {
        "__module__": __name__,
        "__qualname__": reptile_name,
        "__doc__": f"ReptileOptimizer over timm's {name!r}: ``{reptile_name}(params, **kwargs)`` (see "
                   f"TimmReptileOptimizer).",
        "inner_name": name,
        "registry": registry,
        "is_second_order": bool(second_order),
    }
    return cast("type[TimmReptileOptimizer]", type("ReptileOptimizer", (TimmReptileOptimizer,), namespace))


class _CreateOptimizer:
    """``OptimizerRegistry.create_optimizer`` that builds the registered ``reptile_<inner>`` names.

    Installed on one registry instance by ``register``: timm's ``create_optimizer`` resolves a
    name by its last ``_``-token and knows only the ``lookahead_`` prefix, and has no hook for
    another wrapper, so this narrow patch is the only way to reach the entries by name. Names
    without a ``reptile`` token go to timm's method untouched.
    """

    def __init__(self, registry: OptimizerRegistry, original: Any) -> None:
        self.registry = registry
        self.original = original

    def __call__(self, model_or_params: nn.Module | ParamsT, opt: str, *args: Any, **kwargs: Any) -> Optimizer:
        if not _has_reptile_prefix(opt):
            return cast(Optimizer, self.original(model_or_params, opt, *args, **kwargs))
        name = opt.lower()
        if "lookahead" in name.split("_"):
            raise ValueError(
                f"Invalid optimizer name {opt!r}: Lookahead is Reptile with inner_steps=k and meta_lr=alpha, "
                f"so one wrapper is enough; use 'reptile_{name.split('_')[-1]}' (its defaults, "
                f"reptile_inner_steps={DEFAULT_INNER_STEPS} and reptile_meta_lr={DEFAULT_META_LR}, are "
                f"timm's Lookahead's)"
            )
        opt_class = self.registry.get_optimizer_info(name).opt_class  # timm's ValueError if not registered
        if not (isinstance(opt_class, type) and issubclass(opt_class, TimmReptileOptimizer)):
            return cast(Optimizer, self.original(model_or_params, opt, *args, **kwargs))  # someone else's entry
        reptile_args = _pop_reptile_kwargs(kwargs)
        inner = self.original(model_or_params, opt_class.inner_name, *args, **kwargs)
        return opt_class.wrap(inner, **reptile_args)


def register(registry: OptimizerRegistry | None = None) -> list[str]:
    """Register ``reptile_<name>`` in ``registry`` (timm's default one) for each name it knows.

    Each entry is the inner entry's ``OptimInfo`` with the name, the description and the
    ``opt_class`` (a ``TimmReptileOptimizer`` subclass) replaced; the default registry's classes
    also become attributes of this module, by their registered name. The registry's
    ``create_optimizer`` is wrapped once (see the module docstring for why). Idempotent: names
    registered already, by this function or by anyone, are left alone. Returns the names
    registered by this call.
    """
    registry = default_registry if registry is None else registry
    if not isinstance(registry.create_optimizer, _CreateOptimizer):
        registry.create_optimizer = _CreateOptimizer(registry, registry.create_optimizer)  # type: ignore[method-assign]
    known = [name for name in registry.list_optimizers() if isinstance(name, str)]
    added = []
    for name in known:
        reptile_name = PREFIX + name
        if "reptile" in name.split("_") or reptile_name in known:
            continue
        inner_info = registry.get_optimizer_info(name)
        opt_class = _optimizer_class(registry, name, inner_info.second_order)
        registry.register(dataclasses.replace(
            inner_info,
            name=reptile_name,
            opt_class=opt_class,
            description=f"Reptile (reptile_opt.ReptileOptimizer) over {name}: {inner_info.description}",
        ))
        if registry is default_registry:  # what pickle finds the class by
            globals()[reptile_name] = opt_class
        added.append(reptile_name)
    return added


def _main(argv: list[str]) -> None:
    """``python -m reptile_opt.integrations.timm SCRIPT [ARGS...]``: run SCRIPT (timm's
    ``train.py``) as ``python SCRIPT ARGS...`` would, with the ``reptile_`` names registered."""
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: python -m reptile_opt.integrations.timm SCRIPT [ARGS...]\n"
              "Runs SCRIPT (e.g. timm's train.py --opt reptile_adamw) with reptile_<name> registered "
              "in timm's optimizer factory.", file=sys.stderr)
        raise SystemExit(0 if argv else 2)
    # Register through the imported module, not this __main__ copy of it: a script that imports
    # reptile_opt.integrations.timm itself then finds the same classes.
    importlib.import_module("reptile_opt.integrations.timm")
    script = argv[0]
    sys.argv = list(argv)
    sys.path.insert(0, str(Path(script).resolve().parent))
    runpy.run_path(script, run_name="__main__")


if __name__ == "__main__":
    _main(sys.argv[1:])
else:
    register()
