"""Per-meta-iteration wall time of ReptileOptimizer against its alternatives.

A 121-tensor MLP (60 × Linear(64, 64) and a bias-free Linear(64, 1) head), batch 4, L = 4 inner
SGD steps, one thread. Variants run interleaved (A B C D A B C D ...) so that machine noise hits
all of them alike; we report medians and ratios to plain SGD.

    .venv/bin/python benchmarks/bench_meta_step.py [--repeats 40] [--iterations 5] [--breakdown]
        [--options] [--attempts] [--only NAME,...] [--clock cpu] [--baseline DIR]

``--attempts`` adds the ways of fusing the meta step's three passes (the finiteness check, the
lerp into the meta weights, the copy back into the model) that were tried, as hand-written meta
steps after plain SGD: the same kernels as ReptileOptimizer without its bookkeeping, the lerp
written into θᴸ then copied, and torch.compile (inductor) of the whole step, as one fused pass
writing both (with and without the check folded in) and of the two foreach calls. Compiling
them takes a minute or two before the timing starts.
"""

from __future__ import annotations

import argparse
import copy
import functools
import importlib.util
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from torch import nn

from reptile_opt import ReptileOptimizer

L, BATCH, META_LR, LR = 4, 4, 0.5, 1e-3


def make_model(device: str | torch.device = "cpu"):
    torch.manual_seed(0)
    return nn.Sequential(*[nn.Linear(64, 64) for _ in range(60)], nn.Linear(64, 1, bias=False)).to(device)


def inner_step(model, opt, x, y):
    opt.zero_grad()
    nn.functional.mse_loss(model(x), y).backward()
    opt.step()


class Plain:
    """Plain inner SGD; ``device`` and torch.optim.SGD's options (``foreach=``, ``fused=``) are
    benchmarks/gpu_check.py's, the defaults this script's."""

    def __init__(self, device: str | torch.device = "cpu", **sgd_options):
        self.model = make_model(device)
        self.opt = torch.optim.SGD(self.model.parameters(), lr=LR, **sgd_options)

    def meta_iteration(self, x, y):
        for _ in range(L):
            inner_step(self.model, self.opt, x, y)


class Reptile(Plain):
    options: dict = {}

    def __init__(self, device: str | torch.device = "cpu", **sgd_options):
        super().__init__(device, **sgd_options)
        self.opt = ReptileOptimizer(self.opt, L, META_LR, **self.options)


class ReptileNoCheck(Reptile):
    options = {"check_finite": False}


class ReptileForeach(Reptile):
    options = {"foreach": True}


class ReptileForeachNoCheck(Reptile):
    options = {"foreach": True, "check_finite": False}


class ReptileSingleTensor(Reptile):
    options = {"foreach": False}


class TimmLookahead(Plain):
    def __init__(self):
        from timm.optim import Lookahead

        super().__init__()
        self.opt = Lookahead(self.opt, alpha=META_LR, k=L)


class PaperPseudoCode:
    """The supplement's listing: deep-copy the model and build a new SGD every meta-iteration."""

    def __init__(self):
        self.meta_model = make_model()
        self.meta_optimizer = torch.optim.SGD(self.meta_model.parameters(), lr=META_LR)

    def meta_iteration(self, x, y):
        self.meta_optimizer.zero_grad()
        inner_model = copy.deepcopy(self.meta_model)
        inner_optimizer = torch.optim.SGD(inner_model.parameters(), lr=LR)
        for _ in range(L):
            inner_step(inner_model, inner_optimizer, x, y)
        with torch.no_grad():
            for meta_param, inner_param in zip(self.meta_model.parameters(), inner_model.parameters(), strict=True):
                meta_param.grad = meta_param - inner_param
        self.meta_optimizer.step()


class ReptileNoMetaStep(Plain):
    """Breakdown: the wrapper's per-inner-step cost alone (the meta step never comes)."""

    def __init__(self):
        super().__init__()
        self.opt = ReptileOptimizer(self.opt, 10**9, META_LR)


VARIANTS = {"plain SGD": Plain, "ReptileOptimizer": Reptile, "paper pseudo-code": PaperPseudoCode,
            "timm Lookahead": TimmLookahead}
# The meta step's options: the check off, and the two foreach choices forced.
OPTIONS = {"check_finite=False": ReptileNoCheck, "foreach=True": ReptileForeach,
           "foreach=True, no check": ReptileForeachNoCheck, "foreach=False": ReptileSingleTensor}
BREAKDOWN = {"Reptile without meta step": ReptileNoMetaStep}


# --- attempts at fusing the meta step (hand-written after plain SGD, see the docstring) -------


def eager_meta_step(meta, explored, beta, check=True):
    """ReptileOptimizer's kernels: the AMP inf check, one _foreach_lerp_, one _foreach_copy_."""
    if check:
        found = torch.zeros(1)
        torch._amp_foreach_non_finite_check_and_unscale_(explored, found, torch.ones(1))
        if found.item():
            raise FloatingPointError("non-finite θᴸ")
    torch._foreach_lerp_(meta, explored, beta)
    torch._foreach_copy_(explored, meta)


def lerp_into_explored(meta, explored, beta):
    """θᴸ ← lerp(θᴸ, θ_meta, 1 − β), then one copy into θ_meta: equal only up to rounding."""
    torch._foreach_lerp_(explored, meta, 1.0 - beta)
    torch._foreach_copy_(meta, explored)


def fused_pass(meta, explored, beta):
    """One pass writing both, the check folded in: where any θᴸ is not finite both keep θ_meta."""
    bad = torch.stack([e.isfinite().logical_not().any() for e in explored]).any()
    for m, e in zip(meta, explored, strict=True):
        new = torch.where(bad, m, torch.lerp(m, e, beta))
        m.copy_(new)
        e.copy_(new)
    return bad


def fused_pass_no_check(meta, explored, beta):
    for m, e in zip(meta, explored, strict=True):
        new = torch.lerp(m, e, beta)
        m.copy_(new)
        e.copy_(new)


class HandMetaStep(Plain):
    """Plain SGD for L steps, then ``meta_step(meta weights, parameters, β)``."""

    meta_step = staticmethod(eager_meta_step)
    compiled = False

    def __init__(self):
        super().__init__()
        self.params = [p.detach() for p in self.model.parameters()]
        self.meta = [p.clone() for p in self.params]
        self.step = torch.compile(self.meta_step, fullgraph=True) if self.compiled else self.meta_step
        if self.compiled:  # compile and check against the eager kernels before any timing
            meta, explored = [m.clone() for m in self.meta], [p + 0.01 for p in self.params]
            reference = [m.clone() for m in meta], [e.clone() for e in explored]
            self.step(meta, explored, META_LR)
            eager_meta_step(*reference, META_LR)
            assert all(torch.equal(a, b) for a, b in zip(meta + explored, reference[0] + reference[1], strict=True))

    def meta_iteration(self, x, y):
        super().meta_iteration(x, y)
        found = self.step(self.meta, self.params, META_LR)
        if isinstance(found, torch.Tensor) and found.item():
            raise FloatingPointError("non-finite θᴸ")


class HandNoCheck(HandMetaStep):
    meta_step = staticmethod(functools.partial(eager_meta_step, check=False))


class HandLerpIntoExplored(HandMetaStep):
    meta_step = staticmethod(lerp_into_explored)


class CompiledFused(HandMetaStep):
    meta_step, compiled = staticmethod(fused_pass), True


class CompiledFusedNoCheck(HandMetaStep):
    meta_step, compiled = staticmethod(fused_pass_no_check), True


class CompiledForeachNoCheck(HandMetaStep):
    meta_step, compiled = staticmethod(functools.partial(eager_meta_step, check=False)), True


ATTEMPTS = {"hand: check+lerp+copy": HandMetaStep, "hand: lerp+copy": HandNoCheck,
            "hand: lerp into θᴸ+copy": HandLerpIntoExplored, "compiled: fused+check": CompiledFused,
            "compiled: fused": CompiledFusedNoCheck, "compiled: foreach lerp+copy": CompiledForeachNoCheck}


def baseline_variant(path: str) -> type:
    """A variant running the ReptileOptimizer of the package copy in ``path``."""
    init = Path(path) / "__init__.py"
    spec = importlib.util.spec_from_file_location("reptile_baseline", init,
                                                  submodule_search_locations=[str(init.parent)])
    module = importlib.util.module_from_spec(spec)
    sys.modules["reptile_baseline"] = module
    spec.loader.exec_module(module)

    class Baseline(Plain):
        def __init__(self):
            super().__init__()
            self.opt = module.ReptileOptimizer(self.opt, L, META_LR)

    return Baseline


def extra_bytes(opt: ReptileOptimizer) -> tuple[int, int]:
    """Bytes the default meta step holds beyond the model, and the model's parameter bytes."""
    params = [p for g in opt.param_groups for p in g["params"]]
    held = sum(s.numel() * s.element_size() for s in opt.meta_parameters())
    held += sum(t.numel() * t.element_size() for st in opt.meta_optimizer.state.values()
                for t in st.values() if isinstance(t, torch.Tensor))
    held += sum(s.grad.numel() * s.grad.element_size() for s in opt.meta_parameters() if s.grad is not None)
    return held, sum(p.numel() * p.element_size() for p in params)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=40)
    parser.add_argument("--iterations", type=int, default=5, help="meta-iterations per timing")
    parser.add_argument("--breakdown", action="store_true", help="also time Reptile without its meta step")
    parser.add_argument("--options", action="store_true",
                        help="also time ReptileOptimizer with check_finite=False and foreach forced")
    parser.add_argument("--attempts", action="store_true",
                        help="also time the attempts at fusing the meta step (compiles for a minute or two)")
    parser.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                        help="cpu: this thread's CPU time (time.thread_time), which leaves out the "
                             "time the process waits for a core on a shared machine")
    parser.add_argument("--baseline", metavar="DIR",
                        help="also time the ReptileOptimizer of another copy of the package, e.g. "
                             "git archive HEAD~1 reptile_opt | tar -x -C /tmp/old; --baseline "
                             "/tmp/old/reptile_opt")
    parser.add_argument("--only", metavar="NAMES",
                        help="comma-separated variants to time (plain SGD always): fewer models "
                             "interleaved, less cache pressure")
    args = parser.parse_args()
    torch.set_num_threads(1)
    clock = time.thread_time if args.clock == "cpu" else time.perf_counter
    x, y = torch.randn(BATCH, 64), torch.randn(BATCH, 1)
    variants = dict(VARIANTS)
    variants.update({**(OPTIONS if args.options else {}), **(BREAKDOWN if args.breakdown else {}),
                     **(ATTEMPTS if args.attempts else {})})
    if args.baseline:
        variants["baseline ReptileOptimizer"] = baseline_variant(args.baseline)
    if args.only:
        keep = {"plain SGD", *args.only.split(",")}
        if keep - set(variants):
            parser.error(f"unknown variants {sorted(keep - set(variants))}; valid: {sorted(variants)}")
        variants = {name: cls for name, cls in variants.items() if name in keep}
    runners = {name: cls() for name, cls in variants.items()}
    n_tensors = len(list(runners["plain SGD"].model.parameters()))
    times: dict[str, list[float]] = {name: [] for name in runners}
    for runner in runners.values():  # warm-up
        for _ in range(3):
            runner.meta_iteration(x, y)
    for _ in range(args.repeats):
        for name, runner in runners.items():
            start = clock()
            for _ in range(args.iterations):
                runner.meta_iteration(x, y)
            times[name].append((clock() - start) / args.iterations)

    print(f"machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"1 thread, {args.clock} clock; {n_tensors}-tensor MLP, batch {BATCH}, L={L}; "
          f"{args.repeats} interleaved repeats of {args.iterations} meta-iterations")
    base = statistics.median(times["plain SGD"])
    reptile = statistics.median(times["ReptileOptimizer"])
    print(f"{'variant':28s} {'median ms':>10s} {'/ plain':>8s} {'Reptile / this':>15s}")
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"{name:28s} {med * 1e3:10.3f} {med / base:8.3f} {reptile / med:15.3f}")
    held, model_bytes = extra_bytes(runners["ReptileOptimizer"].opt)
    print(f"memory held by the default meta step: {held} bytes = {held / model_bytes:.3f} × parameters")


if __name__ == "__main__":
    main()
