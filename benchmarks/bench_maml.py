"""Second-order MAML step time and peak memory: reptile_opt.func.MAML against higher and TorchOpt.

Two workloads: the sine task (1-40-40-1 ReLU MLP, 10 support + 10 query points per task) and
DepthNet (ResNet-18, BatchNorm in eval mode, 128², K = 2 tasks of 4 + 4 images, L = 1: the
peer benchmarks' MAML workload). One step = the mean query loss over K tasks after L inner SGD
steps and its backward to the parameters (no outer optimizer step). ``func.MAML`` runs in its
default mode (``chunk_size="auto"``: all K tasks vmapped on the small MLP, one at a time on
DepthNet) and in the other one (``chunk_size=1``, memory-bounded, on the MLP;
``chunk_size=None``, all at once, on DepthNet). Every variant's gradients are first checked
against the default's; then the variants run interleaved (A B C D, D C B A, ...), one thread,
and we report medians of thread CPU time (the machine is shared) and the per-round ratios.

Peak memory: each variant in a **fresh process**, after one warm-up step: on CPU the peak
resident set of that process (its high-water mark reset through ``/proc/self/clear_refs`` just
before the step, glibc told to return freed blocks of 64 KiB and more to the system) above the
resident set at the start of the step, and the peak of live bytes in torch's CPU allocator
(every allocation and free reported to ``torch.profiler``, summed in time order); on CUDA
``torch.cuda.max_memory_allocated`` after ``reset_peak_memory_stats``. Both see allocations
made below the process's earlier peak, which the growth of ``ru_maxrss`` cannot.
Needs the ``bench`` extra (higher, torchopt).

    .venv/bin/python benchmarks/bench_maml.py [--repeats 11] [--depth-repeats 5] [--no-depth] [--device cpu]
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from torch import nn

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "examples"))
sys.path.insert(0, str(HERE / "peers"))
from peer_algorithms import maml_higher, maml_torchopt  # noqa: E402
from peer_harness import machine, peak_bytes, quartiles  # noqa: E402
from sine_tasks import mlp, sample_points, sample_tasks  # noqa: E402

from reptile_opt.func import MAML  # noqa: E402

mse = nn.functional.mse_loss
LR = 0.01
MiB = 2**20


def func_maml(chunk_size):
    def run(model, loss, support, query, steps, lr):
        MAML(model, loss, inner_steps=steps, inner_lr=lr, chunk_size=chunk_size).step(support, query)
    return run


VARIANTS = {  # (model, loss, support, query, inner_steps, lr) -> None; gradients left on the model
    "func.MAML default": func_maml("auto"),
    "func.MAML chunk_size=1": func_maml(1),
    "func.MAML chunk_size=None": func_maml(None),
    "higher": maml_higher,
    "TorchOpt": maml_torchopt,
}
# The sine MLP's step as benchmarks/gpu_check.py calls it: (model, support, query, steps).
IMPLEMENTATIONS = {
    "reptile_opt MAML": lambda m, s, q, steps: VARIANTS["func.MAML default"](m, mse, s, q, steps, LR),
    "higher": lambda m, s, q, steps: maml_higher(m, mse, s, q, steps, LR),
    "TorchOpt": lambda m, s, q, steps: maml_torchopt(m, mse, s, q, steps, LR),
}


def batch(k: int, device: str | torch.device = "cpu"):
    g = torch.Generator().manual_seed(k)
    tasks = sample_tasks(k, g)
    support, query = sample_points(*tasks, 10, g), sample_points(*tasks, 10, g)
    return tuple(t.to(device) for t in support), tuple(t.to(device) for t in query)


def check_same_gradients(support, query, steps: int, implementations=None,
                         device: str | torch.device = "cpu") -> None:
    """The implementations leave the same gradients on the sine MLP (to 1e-4) as reptile_opt's MAML."""
    grads = {}
    for name, fn in (implementations or IMPLEMENTATIONS).items():
        model = mlp().to(device)
        fn(model, support, query, steps)
        grads[name] = [p.grad.clone() for p in model.parameters()]
    for name in grads:
        for a, b in zip(grads["reptile_opt MAML"], grads[name], strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


class Workload:
    """A model factory, its loss, K tasks of support and query data, L and the inner lr."""

    def __init__(self, name: str, k: int, steps: int, device: str = "cpu") -> None:
        self.name, self.k, self.steps = name, k, steps
        if name == "sine":
            self.make_model, self.loss, self.lr = mlp, mse, LR
            self.support, self.query = batch(k, device)
            self.label = f"sine MLP, K={k}, L={steps}"
        elif name == "depth":
            from peer_workloads import maml_depth

            w = maml_depth()
            if k != w.support[0].shape[0] or steps != w.inner_steps:
                raise ValueError(f"the DepthNet workload has K={w.support[0].shape[0]}, L={w.inner_steps}")
            self.make_model, self.loss, self.lr = w.make_model, w.loss, w.lr
            self.support = tuple(t.to(device) for t in w.support)
            self.query = tuple(t.to(device) for t in w.query)
            self.label = f"DepthNet resnet18 (BatchNorm eval), 128², K={k} × 4+4 images, L={steps}"
        else:
            raise ValueError(f"Unknown workload: {name}")
        self.device = device

    def model(self) -> nn.Module:
        return self.make_model().to(self.device)

    def step(self, variant: str, model: nn.Module) -> None:
        VARIANTS[variant](model, self.loss, self.support, self.query, self.steps, self.lr)

    def variants(self) -> list[str]:
        """The default, the other func.MAML mode (whichever the default did not pick), the peers."""
        chunk = MAML(self.model(), self.loss, inner_steps=self.steps).tasks_per_chunk(self.k)
        other = "func.MAML chunk_size=1" if chunk > 1 else "func.MAML chunk_size=None"
        return ["func.MAML default", other, "higher", "TorchOpt"]

    def default_chunk(self) -> int:
        return MAML(self.model(), self.loss, inner_steps=self.steps).tasks_per_chunk(self.k)


def param_bytes(model: nn.Module) -> int:
    return sum(p.numel() * p.element_size() for p in model.parameters())


# ---- peak memory, one fresh process per variant ------------------------------------------------

def _status_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        return int(re.search(rf"^{field}:\s+(\d+) kB", f.read(), re.M).group(1))


def memory_child(workload: str, k: int, steps: int, variant: str, device: str) -> None:
    """In a fresh process: the step's peak memory (JSON on stdout)."""
    import higher  # noqa: F401  # every variant's process holds the same libraries
    import torchopt  # noqa: F401

    torch.set_num_threads(1)
    w = Workload(workload, k, steps, device)
    model = w.model()
    w.step(variant, model)  # warm-up: lazy initialisations, first-call caches
    model.zero_grad(set_to_none=True)
    gc.collect()
    result = {"params": param_bytes(model)}
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        w.step(variant, model)
        torch.cuda.synchronize()
        result["cuda_peak"] = torch.cuda.max_memory_allocated() - base
    else:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # reset this process's peak resident set (VmHWM) to its current one
        base = _status_kib("VmRSS")
        w.step(variant, model)
        result["rss_peak"] = (_status_kib("VmHWM") - base) * 1024
        model.zero_grad(set_to_none=True)
        result["allocator_peak"] = peak_bytes(lambda: w.step(variant, model))[1]
    print(json.dumps(result))


def peak_memory(workload: str, k: int, steps: int, variant: str, device: str) -> dict:
    # glibc would otherwise keep freed blocks in its heap (its mmap threshold grows with the
    # largest block freed), and the resident set would not follow live memory.
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536", "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, __file__, "--memory-child", workload, str(k), str(steps), variant,
                          "--device", device], capture_output=True, text=True, env=env)
    if out.returncode:
        raise RuntimeError(f"{variant} on {workload}: {out.stderr.strip().splitlines()[-1]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


# ---- timing ----------------------------------------------------------------------------------

def time_variants(w: Workload, variants: list[str], rounds: int, clock) -> dict[str, list[float]]:
    models = {n: w.model() for n in variants}
    grads = {}
    for n in variants:  # the same computation first (and a warm-up)
        w.step(n, models[n])
        grads[n] = [p.grad.clone() for p in models[n].parameters()]
    scale = max(g.abs().max().item() for g in grads[variants[0]])
    for n in variants:
        diff = max((a - b).abs().max().item() for a, b in zip(grads[n], grads[variants[0]], strict=True))
        if diff > 1e-4 * scale:
            raise AssertionError(f"{n}: gradients differ from {variants[0]}'s by {diff:.2e} (scale {scale:.2e})")
    times = {n: [] for n in variants}
    for r in range(rounds):
        for n in variants if r % 2 == 0 else variants[::-1]:
            models[n].zero_grad(set_to_none=True)
            start = clock()
            w.step(n, models[n])
            times[n].append(clock() - start)
    return times


def ratio_cell(num: list[float], den: list[float]) -> str:
    q1, q2, q3 = quartiles([a / b for a, b in zip(num, den, strict=True)])
    return f"{q2:.2f} ({q1:.2f}–{q3:.2f})"


def speed_table(cases: list[Workload], rounds: dict[str, int], clock) -> list[str]:
    lines = ["| workload | variant | median ms / step | TorchOpt / this: per round, median (quartiles) | "
             "higher / this: per round, median (quartiles) |", "|---|---|---|---|---|"]
    for w in cases:
        variants = w.variants()
        times = time_variants(w, variants, rounds[w.name], clock)
        for n in variants:
            label = f"{n} ({w.default_chunk()} task(s) per chunk)" if n == "func.MAML default" else n
            peer = n in ("higher", "TorchOpt")
            lines.append(f"| {w.label} | {label} | {statistics.median(times[n]) * 1e3:.1f} | "
                         f"{'' if peer else ratio_cell(times['TorchOpt'], times[n])} | "
                         f"{'' if peer else ratio_cell(times['higher'], times[n])} |")
        print(f"[{time.strftime('%H:%M:%S')}] timed {w.label}", file=sys.stderr, flush=True)
    return lines


def memory_table(cases: list[Workload], device: str) -> list[str]:
    cuda = device.startswith("cuda")
    head = "CUDA max_memory_allocated above the start, MiB (× parameters)" if cuda else \
        "peak RSS above the start, MiB (× parameters) | torch allocator peak, MiB (× parameters)"
    lines = [f"| workload | variant | {head} |", "|---|---|---|" + ("" if cuda else "---|")]
    for w in cases:
        for n in w.variants():
            m = peak_memory(w.name, w.k, w.steps, n, device)
            cells = [m["cuda_peak"]] if cuda else [m["rss_peak"], m["allocator_peak"]]
            label = f"{n} ({w.default_chunk()} task(s) per chunk)" if n == "func.MAML default" else n
            lines.append(f"| {w.label} | {label} | " + " | ".join(
                f"{c / MiB:.2f} ({c / m['params']:.2f}×)" for c in cells) + " |")
        print(f"[{time.strftime('%H:%M:%S')}] measured memory of {w.label}", file=sys.stderr, flush=True)
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=11, help="interleaved rounds on the sine MLP")
    parser.add_argument("--depth-repeats", type=int, default=5, help="interleaved rounds on DepthNet")
    parser.add_argument("--no-depth", action="store_true", help="the sine MLP only")
    parser.add_argument("--only", default="speed,memory")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                        help="cpu: this thread's CPU time (a shared machine's waiting left out); wall on CUDA")
    parser.add_argument("--memory-child", nargs=4, metavar=("WORKLOAD", "K", "L", "VARIANT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.memory_child:
        workload, k, steps, variant = args.memory_child
        memory_child(workload, int(k), int(steps), variant, args.device)
        return
    torch.set_num_threads(1)
    clock = time.thread_time if args.clock == "cpu" and args.device == "cpu" else time.perf_counter
    print(f"Machine: {machine()}; torch {torch.__version__}, device {args.device}, one thread; "
          f"load average {'/'.join(f'{x:.1f}' for x in os.getloadavg())} at the start; "
          f"{platform.python_version()}.")
    sine = [Workload("sine", k, steps, args.device) for k, steps in ((8, 1), (32, 1), (32, 5))]
    depth = [] if args.no_depth else [Workload("depth", 2, 1, args.device)]
    if "speed" in args.only:
        print("\n" + "\n".join(speed_table(sine + depth, {"sine": args.repeats, "depth": args.depth_repeats},
                                           clock)))
    if "memory" in args.only:
        memory_cases = [Workload("sine", 32, 5, args.device), Workload("sine", 256, 5, args.device), *depth]
        print("\n" + "\n".join(memory_table(memory_cases, args.device)))
    print(f"\nLoad average at the end: {'/'.join(f'{x:.1f}' for x in os.getloadavg())}.")


if __name__ == "__main__":
    main()
