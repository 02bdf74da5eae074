"""The GPU check: the overhead, vmap, MAML and recipe-throughput benchmarks in one table.

On CUDA (when ``torch.cuda.is_available()``) it runs the CUDA rows — the fused and foreach
inner optimizers, bf16 autocast rows — sized to finish within about 5 minutes on one GPU
(``--quick``: a smoke run of every row); without CUDA it says the CUDA rows are skipped and why, and runs
small CPU rows instead, so it runs on every machine. ``--devices cpu,cuda`` runs both.

The workloads are the benchmark scripts' own, imported from them (not copied):

* **overhead** (``bench_meta_step``): a meta-iteration of ReptileOptimizer (L = 4 inner SGD
  steps and the meta step) on the 121-tensor MLP against 4 plain inner SGD steps; and
  (``bench_recipes.Overhead``) the same on the ResNet-18 DepthNet with inner AdamW;
* **vmap** (``bench_func``): ``BatchedReptile`` eager vmap and ``compile=True`` against the
  serial engine and a per-task deep-copy loop, sine MLP, K tasks (each engine's meta step is
  first checked against the loop's);
* **MAML** (``bench_maml``): second-order MAML against higher and TorchOpt where installed
  (gradients checked equal first);
* **recipes** (``bench_recipes.StageRunner``): the trainer's meta stage against its supervised
  stage through the stage runners' ``updates``, batches held in memory.

Variants of one benchmark run interleaved (A B C, then C B A), with ``torch.cuda.synchronize``
before and after every timing on CUDA; we report medians. Ratios: for overhead rows the
variant's time over its baseline's (lower is better); for the vmap and recipe rows the
baseline's time over the variant's, a speed-up or a throughput ratio, and for the MAML rows the
other library's time over reptile_opt's (higher is better). The baseline is named in the target
column. No target is asserted: "met?" only reads the measured ratio. A benchmark that fails
leaves an ERROR row (its traceback on stderr), the others still run, and the exit status is 1.

    .venv/bin/python benchmarks/gpu_check.py [--quick] [--devices auto|cpu|cuda|cpu,cuda]
        [--only overhead,vmap,maml,recipes]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_func  # noqa: E402
import bench_maml  # noqa: E402
import bench_meta_step  # noqa: E402
import bench_recipes  # noqa: E402

BENCHMARKS = ("overhead", "vmap", "maml", "recipes")


@dataclass(frozen=True)
class Size:
    """How big and how long, per device and mode."""

    mlp_repeats: int  # interleaved rounds of ``mlp_iterations`` meta-iterations
    mlp_iterations: int
    depth_size: int  # DepthNet overhead: image side, batch, rounds
    depth_batch: int
    depth_repeats: int
    tasks: int  # vmap: K
    vmap_repeats: int
    maml: tuple[int, int]  # K, L
    maml_repeats: int
    recipe_size: int  # recipe throughput: image side, batch, rounds
    recipe_batch: int
    recipe_repeats: int
    warmup: int = 1  # untimed calls of each variant first (--quick on CPU: none, for time)
    inner_steps: int = 4  # L of the DepthNet overhead and of the recipes' meta stage (--quick on CPU: 2)


SIZES = {
    # One GPU: estimated at 2–3 minutes (not yet run on one), much of it inductor compiling the
    # vmapped exploration; PyTorch's default precision settings (TF32 in cuDNN convolutions).
    ("cuda", False): Size(30, 5, 128, 8, 15, 32, 20, (32, 5), 15, 64, 8, 12),
    ("cuda", True): Size(5, 2, 64, 4, 3, 32, 5, (32, 1), 3, 64, 8, 3),
    # This project's 2-core CPU: about 1–2 minutes (the inductor compile is ~20 s of it).
    ("cpu", False): Size(15, 3, 64, 2, 5, 32, 5, (8, 1), 5, 32, 2, 4),
    # --quick on CPU checks that every row runs (tests/test_gpu_check.py): its numbers mean little.
    ("cpu", True): Size(3, 1, 32, 2, 1, 8, 2, (4, 1), 2, 32, 2, 1, warmup=0, inner_steps=2),
}


@dataclass
class Row:
    benchmark: str
    device: str
    variant: str
    median_ms: float | None = None
    ratio: float | None = None
    target: str = ""
    met: bool | None = None
    note: str = ""


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def interleaved(fns: dict[str, Callable[[], object]], repeats: int, device: torch.device,
                warmup: int = 1) -> dict[str, float]:
    """Median seconds per call of each function, run interleaved (bench_recipes.in_order)."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for round_ in range(repeats):
        for name, fn in bench_recipes.in_order(fns, round_):
            sync(device)
            start = time.perf_counter()
            fn()
            sync(device)
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(ts) for name, ts in times.items()}


def bf16(device: torch.device, fn: Callable[[], object]) -> Callable[[], object]:
    """``fn`` under bf16 autocast on ``device``."""

    def run():
        with torch.autocast(device.type, dtype=torch.bfloat16):
            return fn()

    return run


def at_most(limit: float) -> Callable[[float], bool]:
    return lambda ratio: ratio <= limit


def at_least(limit: float) -> Callable[[float], bool]:
    return lambda ratio: ratio >= limit


def compare(rows: list[Row], benchmark: str, device: torch.device, med: dict[str, float], unit: float,
            baseline: str, variants: dict[str, tuple[str, str, Callable[[float], bool] | None]],
            speedup: bool) -> None:
    """Rows for ``baseline`` and each variant: its median ms (per ``unit`` calls) and its ratio to
    the baseline, time over time (overhead) or the baseline's over its (``speedup``)."""
    rows.append(Row(benchmark, device.type, baseline, med[baseline] * 1e3 / unit, 1.0, "baseline"))
    for name, (against, target, test) in variants.items():
        ratio = med[against] / med[name] if speedup else med[name] / med[against]
        rows.append(Row(benchmark, device.type, name, med[name] * 1e3 / unit, ratio, target,
                        None if test is None else test(ratio)))


# ---- overhead ---------------------------------------------------------------------------------
def overhead_mlp(device: torch.device, size: Size) -> list[Row]:
    """bench_meta_step's MLP: ReptileOptimizer against plain SGD, per inner-SGD implementation."""
    cuda = device.type == "cuda"
    kinds = {"foreach": {"foreach": True}, "fused": {"fused": True}} if cuda else {"default": {}}
    x, y = torch.randn(bench_meta_step.BATCH, 64, device=device), torch.randn(bench_meta_step.BATCH, 1, device=device)
    fns, variants = {}, {}

    def timed(runner, autocast=False):
        def run():
            for _ in range(size.mlp_iterations):
                runner.meta_iteration(x, y)
        return bf16(device, run) if autocast else run

    for kind, options in kinds.items():
        plain = f"plain SGD ({kind})"
        fns[plain] = timed(bench_meta_step.Plain(device, **options))
        fns[f"ReptileOptimizer ({kind})"] = timed(bench_meta_step.Reptile(device, **options))
        variants[f"ReptileOptimizer ({kind})"] = (plain, f"≤ 1.05 × {plain}", at_most(1.05))
    kind, options = next(iter(kinds.items()))
    fns[f"check_finite=False ({kind})"] = timed(bench_meta_step.ReptileNoCheck(device, **options))
    variants[f"check_finite=False ({kind})"] = (f"plain SGD ({kind})", f"≤ 1.02 × plain SGD ({kind})", at_most(1.02))
    fns[f"plain SGD ({kind}, bf16 autocast)"] = timed(bench_meta_step.Plain(device, **options), True)
    fns[f"ReptileOptimizer ({kind}, bf16 autocast)"] = timed(bench_meta_step.Reptile(device, **options), True)
    variants[f"ReptileOptimizer ({kind}, bf16 autocast)"] = (
        f"plain SGD ({kind}, bf16 autocast)", f"≤ 1.05 × plain SGD ({kind}, bf16)", at_most(1.05))
    med = interleaved(fns, size.mlp_repeats, device, size.warmup)
    rows: list[Row] = []
    bench = "overhead: 121-tensor MLP, L=4 (ms/meta-iter)"
    for baseline in [n for n in fns if n.startswith("plain")]:
        mine = {n: v for n, v in variants.items() if v[0] == baseline}
        compare(rows, bench, device, med, size.mlp_iterations, baseline, mine, speedup=False)
    return rows


def overhead_depth(device: torch.device, size: Size) -> list[Row]:
    """bench_recipes.Overhead: ReptileOptimizer(AdamW) against plain AdamW on the ResNet-18 DepthNet."""
    from depth_recipes.data import create_dataset
    from depth_recipes.training import collate

    cuda = device.type == "cuda"
    data = create_dataset("synthetic/replica", "train", size=(size.depth_size, size.depth_size), seed=0)
    batch = {k: v.to(device) for k, v in collate([data[i] for i in range(size.depth_batch)]).items()}
    kinds = {"foreach": {"foreach": True}, "fused": {"fused": True}} if cuda else {"default": {}}
    fns, variants = {}, {}
    for kind, options in kinds.items():
        for reptile in (False, True):
            runner = bench_recipes.Overhead(reptile, size.inner_steps, device=device, **options)
            name = f"{'ReptileOptimizer' if reptile else 'plain'} AdamW ({kind})"
            fns[name] = lambda r=runner: r.meta_iteration(batch)
        variants[f"ReptileOptimizer AdamW ({kind})"] = (f"plain AdamW ({kind})", f"≤ 1.01 × plain AdamW ({kind})",
                                                        at_most(1.01))
    if cuda:  # bf16 autocast with the fused AdamW
        for reptile in (False, True):
            runner = bench_recipes.Overhead(reptile, size.inner_steps, device=device, fused=True)
            name = f"{'ReptileOptimizer' if reptile else 'plain'} AdamW (fused, bf16 autocast)"
            fns[name] = bf16(device, lambda r=runner: r.meta_iteration(batch))
        variants["ReptileOptimizer AdamW (fused, bf16 autocast)"] = (
            "plain AdamW (fused, bf16 autocast)", "≤ 1.01 × plain AdamW (fused, bf16)", at_most(1.01))
    med = interleaved(fns, size.depth_repeats, device, size.warmup)
    rows: list[Row] = []
    bench = (f"overhead: resnet18 DepthNet {size.depth_size}², batch {size.depth_batch}, L={size.inner_steps} "
             "(ms/meta-iter)")
    for baseline in [n for n in fns if n.startswith("plain")]:
        mine = {n: v for n, v in variants.items() if v[0] == baseline}
        compare(rows, bench, device, med, 1, baseline, mine, speedup=False)
    return rows


# ---- vmap -------------------------------------------------------------------------------------
def vmap(device: torch.device, size: Size, quick: bool) -> list[Row]:
    """bench_func's engines at K = size.tasks: eager vmap and compile=True against the loops."""
    k = size.tasks
    # --quick on CPU compiles with Dynamo's eager backend: the path, in seconds, not inductor's time.
    options = {"backend": "eager"} if quick and device.type == "cpu" else True
    compiled = "compile=True" if options is True else "compile (eager backend, --quick)"
    batch = bench_func.task_batch(k, torch.Generator().manual_seed(0), device=device)
    torch._dynamo.reset()
    runs = {"deep-copy loop": bench_func.DeepCopyLoop(device),
            "serial engine": bench_func.batched(device, engine="serial"),
            "vmap (eager)": bench_func.batched(device), compiled: bench_func.batched(device, compile=options)}
    sync(device)
    start = time.perf_counter()
    runs[compiled].step(batch)  # the compilation
    sync(device)
    first = time.perf_counter() - start
    for name, run in runs.items():
        if name != compiled:
            run.step(batch)
    bench_func.check_same_meta_step(runs["deep-copy loop"], [runs[n] for n in runs if n != "deep-copy loop"])
    med = interleaved({name: lambda r=run: r.step(batch) for name, run in runs.items()}, size.vmap_repeats, device,
                      size.warmup)
    rows: list[Row] = []
    bench = f"vmap: BatchedReptile, sine MLP, K={k}, L={bench_func.L} (ms/meta-iter)"
    compare(rows, bench, device, med, 1, "deep-copy loop", {
        "serial engine": ("deep-copy loop", "× deep-copy loop (no target)", None),
        "vmap (eager)": ("serial engine", "≥ 5 × serial engine", at_least(5)),
        compiled: ("deep-copy loop", "≥ 20 × deep-copy loop", at_least(20)),
    }, speedup=True)
    rows[-1].note = f"first step (compilation) {first:.1f} s"
    return rows


# ---- MAML -------------------------------------------------------------------------------------
def maml(device: torch.device, size: Size) -> tuple[list[Row], list[str]]:
    """bench_maml: reptile_opt's second-order MAML against higher and TorchOpt (where installed)."""
    k, steps = size.maml
    implementations, missing = {}, []
    for name, fn in bench_maml.IMPLEMENTATIONS.items():
        module = {"higher": "higher", "TorchOpt": "torchopt"}.get(name)
        try:
            if module:
                __import__(module)
            implementations[name] = fn
        except ImportError:
            missing.append(f"MAML/{name}: not installed (pip install higher torchopt)")
    support, query = bench_maml.batch(k, device)
    bench_maml.check_same_gradients(support, query, steps, implementations, device)
    models = {name: bench_maml.mlp().to(device) for name in implementations}

    def step(name):
        models[name].zero_grad()
        implementations[name](models[name], support, query, steps)

    med = interleaved({name: lambda n=name: step(n) for name in implementations}, size.maml_repeats, device,
                      size.warmup)
    rows: list[Row] = []
    compare(rows, f"MAML (2nd order): sine MLP, K={k}, L={steps} (ms/step)", device, med, 1, "reptile_opt MAML",
            {name: ("reptile_opt MAML", "≥ 1: its time / reptile_opt MAML's", at_least(1)) for name in implementations
             if name != "reptile_opt MAML"}, speedup=False)  # this one's time over ours: our speed-up
    return rows, missing


# ---- recipe throughput ------------------------------------------------------------------------
def recipes(device: torch.device, size: Size, out: str) -> list[Row]:
    """bench_recipes.StageRunner: the meta stage against the supervised stage, batches in memory."""
    steps = size.inner_steps  # one meta-iteration, or as many supervised updates
    common = {"device": str(device), "data.size": [size.recipe_size] * 2, "meta.inner_steps": steps,
              "meta.batch_size": size.recipe_batch, "train.batch_size": size.recipe_batch}
    specs = {name: bench_recipes.STAGE_VARIANTS[key] for name, key in (
        ("supervised AdamW", "supervised, memory"), ("meta (same)", "meta, memory"),
        ("meta (fresh + discard BN)", "meta fresh+BN, memory"), ("supervised SGD", "supervised SGD, memory"))}
    fns = {}
    for name, (recipe, stage, overrides, data) in specs.items():
        runner = bench_recipes.StageRunner(recipe, stage, {**common, **overrides}, data, steps, out)
        fns[name] = runner.unit
    cuda = device.type == "cuda"
    for name in ("supervised AdamW", "meta (same)") if cuda else ():  # the same stages, in bf16
        fns[f"{name}, bf16 autocast"] = bf16(device, fns[name])
    med = interleaved(fns, size.recipe_repeats, device, size.warmup)
    rows: list[Row] = []
    bench = (f"recipes: resnet18 DepthNet {size.recipe_size}², batch {size.recipe_batch}, "
             f"{steps} optimizer steps (ms; ratio = throughput)")
    target = ("≥ 0.97 × supervised AdamW", at_least(0.97))
    compare(rows, bench, device, med, 1, "supervised AdamW", {
        "meta (same)": ("supervised AdamW", *target),
        "meta (fresh + discard BN)": ("supervised AdamW", *target)}, speedup=True)
    compare(rows, bench, device, med, 1, "supervised SGD", {
        "meta (same)": ("supervised SGD", "× supervised SGD: the meta machinery alone", None)}, speedup=True)
    rows[-1].variant = "meta (same), vs SGD"
    if cuda:
        compare(rows, bench, device, med, 1, "supervised AdamW, bf16 autocast", {
            "meta (same), bf16 autocast": ("supervised AdamW, bf16 autocast", "≥ 0.97 × supervised AdamW (bf16)",
                                           at_least(0.97))}, speedup=True)
    return rows


# ---- the table --------------------------------------------------------------------------------
def print_table(rows: list[Row]) -> None:
    header = ("benchmark", "device", "variant", "median ms", "ratio", "target", "met?")
    cells = [header] + [(
        r.benchmark, r.device, r.variant,
        f"{r.median_ms:.2f}" if r.median_ms is not None else "error" if r.target.startswith("ERROR") else "skipped",
        "" if r.ratio is None else f"{r.ratio:.3f}",
        r.target,
        "—" if r.met is None else ("yes" if r.met else "NO"),
    ) for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(header))]
    line = lambda c: "| " + " | ".join(s.ljust(w) for s, w in zip(c, widths, strict=True)) + " |"  # noqa: E731
    print(line(header))
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for c in cells[1:]:
        print(line(c))
    notes = [f"  {r.device} {r.variant}: {r.note}" for r in rows if r.note]
    if notes:
        print("notes:\n" + "\n".join(notes))


def jobs(name: str, device: torch.device, quick: bool, out: str) -> dict[str, Callable[[], object]]:
    """The benchmark's parts, each run (and failing) on its own."""
    size = SIZES[(device.type, quick)]
    return {
        "overhead": {"overhead (MLP)": lambda: overhead_mlp(device, size),
                     "overhead (DepthNet)": lambda: overhead_depth(device, size)},
        "vmap": {"vmap": lambda: vmap(device, size, quick)},
        "maml": {"maml": lambda: maml(device, size)},
        "recipes": {"recipes": lambda: recipes(device, size, out)},
    }[name]


def cuda_unavailable_reason() -> str:
    if torch.version.cuda is None:
        return f"this torch ({torch.__version__}) is built without CUDA"
    return (f"torch.cuda.is_available() is False: torch {torch.__version__} (CUDA {torch.version.cuda}) "
            "found no CUDA device or driver")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes and few rounds (the test's mode)")
    parser.add_argument("--devices", default="auto",
                        help="auto (CUDA if present, else CPU), cpu, cuda, or cpu,cuda")
    parser.add_argument("--only", metavar="NAMES", help=f"comma-separated subset of {','.join(BENCHMARKS)}")
    parser.add_argument("--threads", type=int, default=1, help="CPU threads (the benchmarks' one by default)")
    args = parser.parse_args(argv)
    only = BENCHMARKS if not args.only else tuple(args.only.split(","))
    if set(only) - set(BENCHMARKS):
        parser.error(f"unknown benchmarks {sorted(set(only) - set(BENCHMARKS))}; valid: {','.join(BENCHMARKS)}")
    cuda = torch.cuda.is_available()
    wanted = ["cuda"] if args.devices == "auto" else args.devices.split(",")
    if set(wanted) - {"cpu", "cuda"}:
        parser.error(f"--devices: cpu, cuda, cpu,cuda or auto, not {args.devices!r}")
    torch.set_num_threads(args.threads)
    skipped: list[str] = []
    devices = []
    for name in wanted:
        if name == "cuda" and not cuda:
            skipped.append(f"CUDA rows skipped: {cuda_unavailable_reason()}; ran the small CPU rows instead")
            if "cpu" not in wanted:
                devices.append(torch.device("cpu"))
        else:
            devices.append(torch.device(name))
    gpu = torch.cuda.get_device_name() if cuda else "none"
    print(f"gpu_check: {platform.machine()}, torch {torch.__version__}, GPU: {gpu}, "
          f"{torch.get_num_threads()} CPU thread(s){', --quick' if args.quick else ''}")
    for line in skipped:
        print(line)
    rows: list[Row] = []
    failed: list[str] = []
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        for device in devices:
            for name, job in ((n, j) for benchmark in only for n, j in jobs(benchmark, device, args.quick,
                                                                             out).items()):
                began = time.perf_counter()
                try:
                    result = job()
                except Exception as error:  # one failing benchmark still leaves the others' rows
                    traceback.print_exc()
                    failed.append(f"{name} on {device.type}")
                    message = str(error).splitlines()[0] if str(error) else ""
                    result = [Row(name, device.type, "all", target=f"ERROR: {type(error).__name__}: {message}"[:120])]
                if isinstance(result, tuple):  # maml: rows, and the comparisons it could not run
                    result, missing = result
                    skipped.extend(missing)
                rows.extend(result)
                print(f"  {name} on {device.type}: {time.perf_counter() - began:.1f} s", flush=True)
    if not cuda and "cuda" in wanted:
        rows.extend(Row(f"{name} (CUDA rows)", "cuda", "all", target="skipped: no CUDA device") for name in only)
    print()
    print_table(rows)
    for line in skipped:
        print(line)
    if args.quick:
        print("--quick: a few rounds (on CPU no warm-up): the rows are checked to run, the figures are no measurement")
    print(f"total {time.perf_counter() - started:.1f} s")
    if failed:
        sys.exit(f"gpu_check: failed: {', '.join(failed)} (tracebacks above)")


if __name__ == "__main__":
    main()
