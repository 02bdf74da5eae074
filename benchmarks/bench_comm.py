"""Bytes all-reduced per meta-iteration: synced mode (DDP) against local mode.

Two gloo processes on CPU, the 121-tensor MLP of bench_meta_step.py, L = 4 inner SGD steps.
Synced mode counts what DDP's buckets carry through a comm hook (the default all-reduce hook
wrapped); local mode (``ReptileOptimizer(process_group=WORLD)``, a plain model) counts what
``torch.distributed.all_reduce`` is given. Both after one warm-up meta-iteration.

    .venv/bin/python benchmarks/bench_comm.py [--iterations 5]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn
from torch.distributed.algorithms.ddp_comm_hooks import default_hooks

from reptile_opt import ReptileOptimizer

WORLD, L, BATCH, META_LR, LR = 2, 4, 4, 0.5, 1e-3


def make_model():
    torch.manual_seed(0)
    return nn.Sequential(*[nn.Linear(64, 64) for _ in range(60)], nn.Linear(64, 1, bias=False))


def meta_iteration(net, opt, x, y):
    for _ in range(L):
        opt.zero_grad()
        nn.functional.mse_loss(net(x), y).backward()
        opt.step()


def counting_hook(counter, bucket):
    buffer = bucket.buffer()
    counter["bytes"] += buffer.numel() * buffer.element_size()
    counter["calls"] += 1
    return default_hooks.allreduce_hook(None, bucket)


def worker(rank, init_file, iterations, results):
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=WORLD)
    g = torch.Generator().manual_seed(rank)
    x, y = torch.randn(BATCH, 64, generator=g), torch.randn(BATCH, 1, generator=g)
    counter = {"bytes": 0, "calls": 0}

    synced = nn.parallel.DistributedDataParallel(make_model())
    synced.register_comm_hook(counter, counting_hook)
    opt = ReptileOptimizer(torch.optim.SGD(synced.parameters(), lr=LR), L, META_LR)
    modes = {"synced (DDP)": (synced, opt)}

    local = make_model()
    modes["local (process_group)"] = (
        local, ReptileOptimizer(torch.optim.SGD(local.parameters(), lr=LR), L, META_LR,
                                process_group=dist.group.WORLD))
    all_reduce = dist.all_reduce

    def counting_all_reduce(tensor, *args, **kwargs):
        counter["bytes"] += tensor.numel() * tensor.element_size()
        counter["calls"] += 1
        return all_reduce(tensor, *args, **kwargs)

    for name, (net, opt) in modes.items():
        # DDP's hook calls dist.all_reduce too: count it there only in local mode.
        dist.all_reduce = counting_all_reduce if opt.process_group is not None else all_reduce
        meta_iteration(net, opt, x, y)  # warm-up (DDP builds its buckets)
        counter.update(bytes=0, calls=0)
        dist.barrier()
        start = time.perf_counter()
        for _ in range(iterations):
            meta_iteration(net, opt, x, y)
        elapsed = (time.perf_counter() - start) / iterations
        if rank == 0:
            results[name] = (counter["bytes"] / iterations, counter["calls"] / iterations, elapsed)
    dist.all_reduce = all_reduce
    dist.destroy_process_group()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--iterations", type=int, default=5)
    args = parser.parse_args()
    param_bytes = sum(p.numel() * p.element_size() for p in make_model().parameters())
    with tempfile.TemporaryDirectory() as tmp, mp.Manager() as manager:
        results = manager.dict()
        mp.spawn(worker, args=(f"{tmp}/init", args.iterations, results), nprocs=WORLD, join=True)
        results = dict(results)
    print(f"{WORLD} gloo processes on CPU, 121-tensor MLP ({param_bytes} parameter bytes), L={L}; "
          f"mean of {args.iterations} meta-iterations after one warm-up")
    print(f"{'mode':24s} {'bytes / meta-iter':>18s} {'× params':>9s} {'all-reduces':>12s} {'ms / meta-iter':>15s}")
    for name, (sent, calls, elapsed) in results.items():
        print(f"{name:24s} {sent:18,.0f} {sent / param_bytes:9.3f} {calls:12.1f} {elapsed * 1e3:15.2f}")


if __name__ == "__main__":
    main()
