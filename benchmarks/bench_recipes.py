"""The recipes trainer's meta stage against its supervised stage, and ReptileOptimizer's overhead on
the depth net.

1. **Stage throughput.** Image-steps per second (one image through one forward + backward +
   optimizer step) of the ``meta`` stage of ``meta_only`` against the ``supervised`` stage of
   ``supervised``: the same ResNet-18 DepthNet, batch 8, 64 × 64 (the demo's workload), each stage
   built by the trainer itself (``Trainer.runner``: the stage's runner and its optimizer) and
   driven through the runner's ``updates``, the loop that ``Trainer.fit`` runs. A timing unit is
   ``--steps`` optimizer steps (4: one meta-iteration, or four supervised updates). Two data
   sources: the trainer's own ``DataLoader`` (``Trainer.loader`` over the synthetic preset,
   rendering included; the ``same`` meta mode renders one batch per L steps, the supervised
   stage one per step), and batches collated once and held in memory (training alone). The
   timings leave out what ``Trainer._run_stage`` does around ``updates``: one log row per
   update, the progress bar, and a checkpoint every ``checkpoint_every`` optimizer steps, which
   both stages pay per optimizer step alike. The meta stage's inner optimizer is plain SGD and
   the supervised stage's AdamW (the recipes' own); a breakdown variant runs the supervised stage
   with SGD too, so that its ratio is the cost of the meta machinery alone.
2. **ReptileOptimizer overhead.** A meta-iteration (L = 4 inner AdamW steps and the meta step)
   of ``ReptileOptimizer(AdamW, 4, meta_lr=0.5)`` against 4 plain AdamW steps, ResNet-18 DepthNet
   at 128 × 128, batch 8, L2 loss; the meta step alone is timed in place by meta-step pre/post
   hooks, and its three passes (finiteness check, lerp, copy back) once more in isolation.

Variants run interleaved, A B C in even rounds and C B A in odd ones (no variant always first),
so that machine noise hits all alike; we report medians, and the spread of the per-round ratios
(each round's variants are neighbours in time).

    .venv/bin/python benchmarks/bench_recipes.py [--repeats 12] [--overhead-repeats 10] [--breakdown] [--threads 1]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time

import torch

from depth_recipes.losses import DepthLoss
from depth_recipes.models import DepthNet
from depth_recipes.protocols import evaluate_all
from depth_recipes.recipes import create_recipe
from depth_recipes.training import Trainer, build_model, collate, create_train_dataset, seed_everything
from reptile_opt import ReptileOptimizer, functional

BATCH = 8
# The demo's workload (depth_recipes/demo.py), one stage each, a batch of 8 for both stages.
COMMON = {
    "model.encoder": "resnet18", "data.train": "synthetic/replica", "data.size": [64, 64],
    "data.options": {"synthetic/replica": {"views_per_environment": 16}},
    "meta.batch_size": BATCH, "train.batch_size": BATCH, "device": "cpu",
}
STAGE_VARIANTS = {  # name: (recipe, stage, overrides, data)
    "supervised, loader": ("supervised", "supervised", {}, "loader"),
    "meta, loader": ("meta_only", "meta", {}, "loader"),
    "meta fresh+BN, loader": ("meta_only", "meta", {"meta.mode": "fresh", "meta.discard_bn_stats": True}, "loader"),
    "supervised, memory": ("supervised", "supervised", {}, "memory"),
    "meta, memory": ("meta_only", "meta", {}, "memory"),
    "meta fresh+BN, memory": ("meta_only", "meta", {"meta.mode": "fresh", "meta.discard_bn_stats": True}, "memory"),
    # Breakdown: the supervised stage with the meta stage's inner optimizer (plain SGD, α = 1e-3),
    # so that the ratio to it is the meta machinery alone (tasks, meta step, bookkeeping).
    "supervised SGD, memory": ("supervised", "supervised",
                               {"train.optimizer": "sgd", "train.lr": 1e-3, "train.weight_decay": 0.0}, "memory"),
}


class StageRunner:
    """One stage as the trainer builds and runs it; ``unit()`` runs ``steps`` optimizer steps."""

    def __init__(self, recipe: str, stage_name: str, overrides: dict, data: str, steps: int, out: str) -> None:
        recipe_ = create_recipe(recipe, overrides={**COMMON, **overrides})
        self.config, stages = recipe_.config, recipe_.stages()
        self.index = [s.name for s in stages].index(stage_name)
        self.stage = stages[self.index]
        if steps % self.stage.steps_per_update:
            raise ValueError(f"--steps must be a multiple of {self.stage.steps_per_update}")
        self.updates = steps // self.stage.steps_per_update
        self.batches = self.updates * self.stage.batches_per_update
        self.trainer = Trainer(self.config, stages, out, evaluate=evaluate_all, progress=False)
        seed_everything(self.config.seed)  # as Trainer.fit does (inside deterministic_algorithms)
        self.model = build_model(self.config).to(self.trainer.device)
        self.dataset = create_train_dataset(self.config)
        self.per_epoch = len(self.dataset) // self.stage.batch_size
        self.runner = self.trainer.runner(self.index, self.model, self.per_epoch)
        self.model.train()
        self.data, self.epoch, self.cursor = data, 0, 0
        if data == "memory":  # the first batches of the epoch's order, collated once
            self.held = list(self._loader())

    def _loader(self):
        if self.cursor + self.batches > self.per_epoch:
            self.epoch, self.cursor = self.epoch + 1, 0
        loader = self.trainer.loader(self.dataset, self.index, self.epoch, self.cursor, self.cursor + self.batches)
        self.cursor += self.batches
        return loader

    def unit(self) -> float:
        source = self.held if self.data == "memory" else self._loader()
        done = 0
        for _ in self.runner.updates(self.model, source):
            done += 1
        assert done == self.updates, (done, self.updates)
        return done


def stage_throughput(args: argparse.Namespace) -> None:
    steps = args.steps
    with tempfile.TemporaryDirectory() as out:
        runners = {name: StageRunner(*spec, steps, out) for name, spec in STAGE_VARIANTS.items()}
        times: dict[str, list[float]] = {name: [] for name in runners}
        for runner in runners.values():  # warm-up: allocator, AdamW state, first renders
            runner.unit()
        for round_ in range(args.repeats):
            for name, runner in in_order(runners, round_):
                start = time.perf_counter()
                runner.unit()
                times[name].append(time.perf_counter() - start)
    image_steps = steps * BATCH
    print(f"\n1. stage throughput: resnet18 DepthNet, {COMMON['data.size'][0]}², batch {BATCH}, "
          f"{steps} optimizer steps ({image_steps} image-steps) per timing, {args.repeats} interleaved rounds")
    print(f"{'variant':24s} {'median s':>9s} {'image-steps/s':>14s} {'min':>7s} {'max':>7s}")
    for name, ts in times.items():
        print(f"{name:24s} {statistics.median(ts):9.3f} {image_steps / statistics.median(ts):14.1f} "
              f"{image_steps / max(ts):7.1f} {image_steps / min(ts):7.1f}")
    for data in ("loader", "memory"):
        base = times[f"supervised, {data}"]
        for meta in ("meta", "meta fresh+BN"):
            report_ratio(f"{meta} / supervised, {data} (throughput)", base, times[f"{meta}, {data}"])
    for meta in ("meta", "meta fresh+BN"):
        report_ratio(f"{meta} / supervised SGD, memory (throughput)", times["supervised SGD, memory"],
                     times[f"{meta}, memory"])


def in_order(variants: dict, round_: int) -> list:
    """A B C ... in even rounds, ... C B A in odd ones: no variant always runs first (or last)."""
    items = list(variants.items())
    return items if round_ % 2 == 0 else items[::-1]


def report_ratio(label: str, numerator_times: list[float], denominator_times: list[float]) -> None:
    """Median-of-medians ratio and the quartiles of the per-round ratios (of times: a / b)."""
    per_round = sorted(a / b for a, b in zip(numerator_times, denominator_times, strict=True))
    q = statistics.quantiles(per_round, n=4) if len(per_round) > 1 else per_round * 3
    ratio = statistics.median(numerator_times) / statistics.median(denominator_times)
    print(f"  {label}: {ratio:.3f} (per round: median {statistics.median(per_round):.3f}, "
          f"quartiles {q[0]:.3f}–{q[2]:.3f}, range {per_round[0]:.3f}–{per_round[-1]:.3f})")


class Overhead:
    """4 inner AdamW steps on the depth net; with ``reptile``, wrapped in ReptileOptimizer.

    ``device`` and AdamW's options (``foreach=``, ``fused=``) are for benchmarks/gpu_check.py. The
    meta-step hooks time on the host: on CUDA they see kernel launches, not kernels."""

    def __init__(self, reptile: bool, inner_steps: int, meta_every: int | None = None, *,
                 device: str | torch.device = "cpu", **adamw_options) -> None:
        torch.manual_seed(0)
        self.model = DepthNet("resnet18", max_depth=10.0).to(device).train()
        self.inner_steps = inner_steps
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=3e-4, weight_decay=0.01, **adamw_options)
        self.meta_times: list[float] = []
        if reptile:
            self.opt = ReptileOptimizer(self.opt, meta_every or inner_steps, meta_lr=0.5)
            self.opt.register_meta_step_pre_hook(lambda opt: self.meta_times.append(-time.perf_counter()))
            self.opt.register_meta_step_post_hook(lambda opt: self.meta_times.__setitem__(
                -1, self.meta_times[-1] + time.perf_counter()))
        self.loss_fn = DepthLoss()

    def meta_iteration(self, batch: dict) -> None:
        for _ in range(self.inner_steps):
            self.opt.zero_grad()
            self.loss_fn(self.model(batch["image"]), batch["depth"], batch["valid"]).backward()
            self.opt.step()


def pieces(model: torch.nn.Module, calls: int) -> dict[str, float]:
    """Median ms of the meta step's three passes over the model's parameters, in isolation."""
    params = list(model.parameters())
    slow = [p.detach().clone() for p in params]
    # The meta step's own check: the in-place AMP kernel where the library has it, else all_finite.
    if hasattr(functional, "found_non_finite_"):
        check = ("finiteness check (found_non_finite_)", lambda: bool(functional.found_non_finite_(params)))
    else:
        check = ("finiteness check (all_finite)", lambda: functional.all_finite(params))
    passes = {
        check[0]: check[1],
        "lerp": lambda: [s.lerp_(p, 0.5) for s, p in zip(slow, params, strict=True)],
        "copy back": lambda: [p.copy_(s) for p, s in zip(params, slow, strict=True)],
    }
    times: dict[str, list[float]] = {name: [] for name in passes}
    with torch.no_grad():
        for _ in range(calls):
            for name, run in passes.items():
                start = time.perf_counter()
                run()
                times[name].append(time.perf_counter() - start)
    return {name: statistics.median(ts) * 1e3 for name, ts in times.items()}


def overhead(args: argparse.Namespace) -> None:
    from depth_recipes.data import create_dataset

    data = create_dataset("synthetic/replica", "train", size=(128, 128), seed=0)
    batch = collate([data[i] for i in range(BATCH)])
    plain, reptile = Overhead(False, args.inner_steps), Overhead(True, args.inner_steps)
    runners = {"plain AdamW": plain, "ReptileOptimizer": reptile}
    if args.breakdown:  # the wrapper's per-inner-step cost alone: its meta step never comes
        runners["Reptile, no meta step"] = Overhead(True, args.inner_steps, meta_every=10**9)
    for runner in runners.values():  # warm-up
        runner.meta_iteration(batch)
    reptile.meta_times.clear()
    times: dict[str, list[float]] = {name: [] for name in runners}
    for round_ in range(args.overhead_repeats):
        for name, runner in in_order(runners, round_):
            start = time.perf_counter()
            runner.meta_iteration(batch)
            times[name].append(time.perf_counter() - start)
    assert reptile.opt.meta_step_count == args.overhead_repeats + 1
    n_params = sum(p.numel() for p in plain.model.parameters())
    print(f"\n2. ReptileOptimizer overhead: resnet18 DepthNet ({n_params / 1e6:.1f} M parameters in "
          f"{len(list(plain.model.parameters()))} tensors), 128², batch {BATCH}, inner AdamW, "
          f"L={args.inner_steps}, {args.overhead_repeats} interleaved rounds of one meta-iteration")
    base = statistics.median(times["plain AdamW"])
    for name, ts in times.items():
        print(f"{name:24s} {statistics.median(ts) * 1e3:9.1f} ms  / plain {statistics.median(ts) / base:.4f}  "
              f"(min {min(ts) * 1e3:.1f}, max {max(ts) * 1e3:.1f})")
    for name in list(times)[1:]:
        report_ratio(f"{name} / plain AdamW (time)", times[name], times["plain AdamW"])
    meta = statistics.median(reptile.meta_times)
    print(f"  meta step alone (in place, pre→post hook): median {meta * 1e3:.1f} ms = {meta / base:.4f} × "
          f"{args.inner_steps} AdamW steps (min {min(reptile.meta_times) * 1e3:.1f}, "
          f"max {max(reptile.meta_times) * 1e3:.1f})")
    print("  its passes in isolation, median ms: "
          + ", ".join(f"{k} {v:.1f}" for k, v in pieces(reptile.model, 20).items()))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=12, help="interleaved rounds of the stage throughput")
    parser.add_argument("--steps", type=int, default=4, help="optimizer steps per stage timing")
    parser.add_argument("--overhead-repeats", type=int, default=10, help="interleaved rounds of the overhead")
    parser.add_argument("--inner-steps", type=int, default=4, help="L of the overhead measurement")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--breakdown", action="store_true",
                        help="overhead: also time a ReptileOptimizer whose meta step never comes")
    parser.add_argument("--only", choices=("throughput", "overhead"), help="run one of the two")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} thread(s)")
    if args.only != "overhead":
        stage_throughput(args)
    if args.only != "throughput":
        overhead(args)


if __name__ == "__main__":
    main()
