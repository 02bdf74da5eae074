"""ReptileOptimizer's meta weights and meta step under FSDP2 (``fully_shard``) against DDP.

Two gloo processes on CPU, one thread each, the same fp32 MLP (default 6 × Linear(1024, 1024)
with ReLUs, 6.3 M parameters), L = 4 inner SGD steps, β = 0.5. Variant A wraps the model in
``DistributedDataParallel``; variant B shards it with ``fully_shard`` per Linear, then the root,
on a 2-rank CPU mesh. Both live in the same two processes and run interleaved, A B A B ..., for
``--rounds`` rounds. Reported, per rank:

* the meta weights' bytes on the rank (the local shards' ``nbytes`` of ``opt.meta_parameters()``
  under FSDP2, the full tensors' under DDP);
* the meta step alone: after L − 1 inner steps (``opt.step()``) and a barrier, one explicit
  ``opt.meta_step()``, timed (wall and the thread's CPU time), ``--repeats`` times a round;
* the whole meta-iteration (L inner steps, the meta step in the L-th), ``--iterations`` a round;
* the meta step's kernels by hand in the same place (after L − 1 inner steps, on the same
  storage: the local shards under FSDP2): the AMP finiteness check, one ``_foreach_lerp_`` and
  one ``_foreach_copy_``, to split the meta step into kernel time and the rest (bookkeeping,
  DTensor unwrapping, the flag all-reduce);
* the flag all-reduce alone (``reptile_opt.distributed.any_rank`` after a barrier), FSDP2 only;
* the collectives issued inside ``meta_step()``: the ``torch.distributed`` collectives wrapped
  in a counter, and every ``c10d`` / ``_c10d_functional`` op seen by ``torch.profiler`` (a check
  that nothing bypasses the Python wrappers). One inner step is counted the same way as a
  control (FSDP2's all-gathers and reduce-scatters must show there).

Medians over each round's repeats; the B / A ratio per round, median (min–max) over rounds.

    .venv/bin/python benchmarks/bench_fsdp.py [--rounds 8] [--repeats 10] [--iterations 3]
        [--width 1024] [--layers 6] [--batch 8] [--inner sgd|adamw]
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import os
import platform
import statistics
import subprocess
import tempfile
import time

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn

from reptile_opt import ReptileOptimizer
from reptile_opt.distributed import any_rank
from reptile_opt.functional import found_non_finite_

WORLD, L, META_LR, LR = 2, 4, 0.5, 1e-3
COLLECTIVES = ("all_reduce", "all_gather", "all_gather_into_tensor", "all_gather_single", "reduce_scatter",
               "reduce_scatter_tensor", "reduce_scatter_single", "broadcast", "all_to_all",
               "all_to_all_single", "reduce", "gather", "scatter", "send", "recv", "isend", "irecv")
VARIANTS = ("DDP", "FSDP2")


def make_model(width: int, layers: int) -> nn.Module:
    torch.manual_seed(0)
    blocks: list[nn.Module] = []
    for i in range(layers):
        blocks.append(nn.Linear(width, width))
        if i < layers - 1:
            blocks.append(nn.ReLU())
    return nn.Sequential(*blocks)


def shard(net: nn.Module) -> nn.Module:
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import fully_shard

    mesh = init_device_mesh("cpu", (WORLD,))
    for layer in net:
        if isinstance(layer, nn.Linear):
            fully_shard(layer, mesh=mesh)
    return fully_shard(net, mesh=mesh)


def local(t: torch.Tensor) -> torch.Tensor:
    from torch.distributed.tensor import DTensor

    return t.to_local() if isinstance(t, DTensor) else t


def build(variant: str, args) -> tuple[nn.Module, ReptileOptimizer]:
    net = make_model(args.width, args.layers)
    net = nn.parallel.DistributedDataParallel(net) if variant == "DDP" else shard(net)
    params = list(net.parameters())
    inner = (torch.optim.SGD(params, lr=LR) if args.inner == "sgd"
             else torch.optim.AdamW(params, lr=LR, weight_decay=0.01))
    return net, ReptileOptimizer(inner, L, META_LR)


def inner_step(net, opt, x, y):
    opt.zero_grad()
    nn.functional.mse_loss(net(x), y).backward()
    opt.step()


class CountCollectives:
    """Count the torch.distributed collectives called inside the block, and their bytes."""

    def __init__(self):
        self.calls: dict[str, int] = {}
        self.bytes = 0

    @contextlib.contextmanager
    def __call__(self):
        saved = {name: getattr(dist, name) for name in COLLECTIVES if hasattr(dist, name)}

        def wrap(name, fn):
            def counted(*args, **kwargs):
                self.calls[name] = self.calls.get(name, 0) + 1
                # a call's size: its largest tensor (the all-reduced one, an all-gather's output,
                # a reduce-scatter's input)
                self.bytes += max((a.nbytes for a in (*args, *kwargs.values()) if isinstance(a, torch.Tensor)),
                                  default=0)
                return fn(*args, **kwargs)
            return counted

        for name, fn in saved.items():
            setattr(dist, name, wrap(name, fn))
        try:
            yield self
        finally:
            for name, fn in saved.items():
                setattr(dist, name, fn)


def profiled_collectives(fn) -> dict[str, int]:
    """The c10d ops torch.profiler records while ``fn()`` runs (whatever Python path issued them)."""
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        fn()
    ops: dict[str, int] = {}
    for event in prof.events():
        if event.name.startswith(("c10d::", "_c10d_functional::", "c10d_functional::")):
            ops[event.name] = ops.get(event.name, 0) + 1
    return ops


def bare_meta_step(meta: list[torch.Tensor], explored: list[torch.Tensor]) -> None:
    """The meta step's kernels alone on plain tensors: the check, the lerp into meta, the copy back."""
    with torch.no_grad():
        bool(found_non_finite_(explored, uniform=True))
        torch._foreach_lerp_(meta, explored, META_LR)
        torch._foreach_copy_(explored, meta)


def clocks():
    return time.perf_counter(), time.thread_time()


def since(start) -> tuple[float, float]:
    wall, cpu = clocks()
    return wall - start[0], cpu - start[1]


def worker(rank, init_file, args, results):
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=WORLD)
    try:
        run(rank, args, results)
        gc.collect()
        dist.barrier()
    finally:
        dist.destroy_process_group()


def run(rank, args, results):
    g = torch.Generator().manual_seed(rank)
    x, y = torch.randn(args.batch, args.width, generator=g), torch.randn(args.batch, args.width, generator=g)
    setups = {v: build(v, args) for v in VARIANTS}
    out: dict = {"samples": {v: {"meta": [], "meta_cpu": [], "bare": [], "flag": [], "iter": []}
                             for v in VARIANTS}}
    for v, (net, opt) in setups.items():
        for _ in range(2):  # warm-up: DDP's buckets, FSDP2's lazy init, the optimizer state
            for _ in range(L):
                inner_step(net, opt, x, y)
        meta = list(opt.meta_parameters())
        out.setdefault("meta_bytes", {})[v] = sum(local(m).nbytes for m in meta)
        out.setdefault("param_bytes", {})[v] = sum(local(p).nbytes for p in net.parameters())
        out.setdefault("tensors", {})[v] = len(meta)
        out.setdefault("foreach", {})[v] = (opt.meta_optimizer.param_groups[0]["foreach"],
                                           opt._foreach_for(True))
        # Collectives inside meta_step(), and in one inner step as a control.
        for _ in range(L - 1):
            inner_step(net, opt, x, y)
        counter, before = CountCollectives(), opt.meta_step_count
        with counter():
            opt.meta_step()
        assert opt.meta_step_count == before + 1
        inner = CountCollectives()
        with inner():
            inner_step(net, opt, x, y)
        ops = profiled_collectives(opt.meta_step)  # after that one inner step: a real meta step
        inner_ops = profiled_collectives(lambda net=net, opt=opt: inner_step(net, opt, x, y))
        opt.meta_step()
        out.setdefault("collectives", {})[v] = {"meta": (counter.calls, counter.bytes, ops),
                                                "inner": (inner.calls, inner.bytes, inner_ops)}

    for _ in range(args.rounds):
        for v, (net, opt) in setups.items():
            s = out["samples"][v]
            taken = {key: [] for key in s}
            meta_l = [local(m) for m in opt.meta_parameters()]  # views: the storage the meta step writes
            explored_l = [local(p).detach() for p in net.parameters()]
            for _ in range(args.repeats):
                for _ in range(L - 1):
                    inner_step(net, opt, x, y)
                dist.barrier()
                start = clocks()
                opt.meta_step()
                wall, cpu = since(start)
                taken["meta"].append(wall)
                taken["meta_cpu"].append(cpu)
                # The same arithmetic by hand in the same place (after L - 1 inner steps), on the
                # same storage; then an untimed meta_step() ends the iteration (a lerp onto itself).
                for _ in range(L - 1):
                    inner_step(net, opt, x, y)
                dist.barrier()
                start = clocks()
                bare_meta_step(meta_l, explored_l)
                taken["bare"].append(since(start)[1])
                opt.meta_step()
                if v == "FSDP2":
                    dist.barrier()
                    start = clocks()
                    any_rank([False, False], list(net.parameters()))
                    taken["flag"].append(since(start)[0])
            for _ in range(args.iterations):
                dist.barrier()
                start = clocks()
                for _ in range(L):
                    inner_step(net, opt, x, y)
                taken["iter"].append(since(start)[0])
            for key, values in taken.items():
                if values:
                    s[key].append(statistics.median(values))
    results[rank] = out


def machine() -> str:
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        name = next(line.split(":", 1)[1].strip() for line in lscpu.splitlines() if line.startswith("Model name"))
    except (OSError, StopIteration):
        name = platform.processor() or platform.machine()
    return f"{name}, {os.cpu_count()} cores, torch {torch.__version__}"


def ratio_summary(b: list[float], a: list[float]) -> str:
    ratios = [bb / aa for bb, aa in zip(b, a, strict=True)]
    return f"{statistics.median(ratios):.3f} ({min(ratios):.3f}–{max(ratios):.3f})"


def fmt_collectives(calls: dict[str, int], nbytes: int, ops: dict[str, int]) -> str:
    if not calls and not ops:
        return "none"
    py = f"{', '.join(f'{n} ×{c}' for n, c in sorted(calls.items()))} ({nbytes:,} B)" if calls else "none in Python"
    prof = ", ".join(f"{n.split('::')[-1]} ×{c}" for n, c in sorted(ops.items())) or "none"
    return f"{py}; profiler: {prof}"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=10, help="meta steps timed per variant and round")
    parser.add_argument("--iterations", type=int, default=3, help="meta-iterations timed per variant and round")
    parser.add_argument("--width", type=int, default=1024)
    parser.add_argument("--layers", type=int, default=6)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--inner", choices=("sgd", "adamw"), default="sgd")
    args = parser.parse_args()
    n_params = sum(p.numel() for p in make_model(args.width, args.layers).parameters())
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp, mp.Manager() as manager:
        results = manager.dict()
        mp.spawn(worker, args=(f"{tmp}/init", args, results), nprocs=WORLD, join=True)
        results = dict(results)
    elapsed = time.perf_counter() - started
    a, b = VARIANTS
    print(f"{machine()}; {WORLD} gloo ranks on CPU, one thread each")
    print(f"MLP {args.layers} × Linear({args.width}, {args.width}), {n_params:,} fp32 parameters "
          f"({results[0]['tensors'][a]} tensors), batch {args.batch} per rank, inner {args.inner}, L={L}, "
          f"β={META_LR}; {args.rounds} rounds A B, {args.repeats} meta steps and {args.iterations} "
          f"meta-iterations per variant and round; medians per round, then the median of the rounds")
    print(f"foreach in the meta step (LerpSGD group, copy): {a} {results[0]['foreach'][a]}, "
          f"{b} {results[0]['foreach'][b]}")
    print()
    print(f"| measurement | rank | {a} (A) | {b} (B) | B / A, per round: median (min–max) |")
    print("|---|---|---|---|---|")
    for rank in range(WORLD):
        r = results[rank]
        ma, mb = r["meta_bytes"][a], r["meta_bytes"][b]
        print(f"| meta weights, bytes on the rank | {rank} | {ma:,} | {mb:,} | {mb / ma:.3f} |")
    for rank in range(WORLD):
        r = results[rank]
        pa, pb = r["param_bytes"][a], r["param_bytes"][b]
        print(f"| parameters at rest, bytes on the rank | {rank} | {pa:,} | {pb:,} | {pb / pa:.3f} |")
    rows = (("meta", "meta step (`meta_step()`), wall ms"),
            ("meta_cpu", "meta step, thread CPU ms"),
            ("bare", "its kernels by hand (check, lerp, copy), thread CPU ms"),
            ("flag", "the flag all-reduce alone (`any_rank`), wall ms"),
            ("iter", "meta-iteration (L steps), wall ms"))
    for key, label in rows:
        for rank in range(WORLD):
            sa, sb = results[rank]["samples"][a][key], results[rank]["samples"][b][key]
            cell_a = f"{statistics.median(sa) * 1e3:.2f}" if sa else "—"
            ratio = ratio_summary(sb, sa) if sa else ""
            print(f"| {label} | {rank} | {cell_a} | {statistics.median(sb) * 1e3:.2f} | {ratio} |")
    for rank in range(WORLD):
        c = results[rank]["collectives"]
        print(f"| collectives in `meta_step()` | {rank} | {fmt_collectives(*c[a]['meta'])} | "
              f"{fmt_collectives(*c[b]['meta'])} | |")
    c = results[0]["collectives"]
    print(f"| control: collectives in one inner step | 0 | {fmt_collectives(*c[a]['inner'])} | "
          f"{fmt_collectives(*c[b]['inner'])} | |")
    print()
    print(f"whole run {elapsed:.0f} s")


if __name__ == "__main__":
    main()
