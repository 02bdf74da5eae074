"""The trainer's own overhead: ``run_recipe`` against a bare PyTorch loop over the same work.

* **Supervised stage.** ``run_recipe(create_recipe("supervised", ...), out)`` against a bare loop: the
  same DepthNet (same seed, same init), the same synthetic dataset and batch order (the
  permutation of each epoch drawn from (seed, stage, epoch), as run folders promise), the
  same loss, ``torch.optim.AdamW`` with the recipe's lr and weight decay (fused where the trainer fuses it).
* **Meta stage.** ``run_recipe(create_recipe("meta_only", ...), out)`` against a bare
  ``ReptileOptimizer(SGD(α), L, β)`` + ``FineGrainedTasks`` loop over the same data.
* **Checkpoints.** The same run with ``checkpoint_every=4`` (a checkpoint every 4 optimizer
  steps) against the default; the difference per checkpoint, and what it makes at the default
  ``checkpoint_every``.
* **Evaluation.** ``depth-recipes eval RUN --data ...`` (in process, ``depth_recipes.cli.main``)
  on 2 and on ``2 + --eval-images`` test images; the difference per image.

The trainer is timed from outside, with no change to it: a global optimizer step hook
(``torch.optim.optimizer.register_optimizer_step_post_hook``) stamps every optimizer step of
the stage's outer optimizer (AdamW; ReptileOptimizer, once per inner step), and throughput is
image-steps per second from the first step's end to the last one's, so model building, data
set up, the final checkpoint and the evaluation are outside it, while everything the trainer
does per step (data loading, logging, the progress bar, checkpoints) is inside. The bare loops
are stamped by the same hook. After timing, the bare loop's final weights are compared with
the run's ``model.safetensors`` (the same computation, bit for bit, or the difference is printed).

Variants run interleaved (A B C ..., then reversed), one thread, each a fresh run; we report
medians of thread CPU time (the machine is shared: its waiting left out) and wall time, and the
per-round ratios (each round's variants are neighbours in time).

    .venv/bin/python benchmarks/bench_trainer.py [--rounds 3] [--size 48] [--encoder resnet18] [--steps 40]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import platform
import statistics
import sys
import tempfile
import time
import zlib
from pathlib import Path

import torch
from torch.optim.optimizer import register_optimizer_step_post_hook
from torch.utils.data import DataLoader, Subset

from depth_recipes.data import create_dataset
from depth_recipes.losses import DepthLoss
from depth_recipes.models import DepthNet
from depth_recipes.pipeline import run_recipe
from depth_recipes.recipes import create_recipe
from depth_recipes.training.stages import fused_if_supported
from reptile_opt import FineGrainedTasks, ReptileOptimizer

BATCH = 8
TEST = "synthetic/nyu"


class StepStamps:
    """Wall and thread-CPU time at the end of every ``step`` of optimizers of class ``name``."""

    def __init__(self, name: str) -> None:
        self.name, self.wall, self.cpu = name, [], []

    def __enter__(self) -> StepStamps:
        self._handle = register_optimizer_step_post_hook(self._stamp)
        return self

    def __exit__(self, *exc) -> None:
        self._handle.remove()

    def _stamp(self, optimizer, args, kwargs) -> None:
        if type(optimizer).__name__ == self.name:
            self.wall.append(time.perf_counter())
            self.cpu.append(time.thread_time())

    def rates(self) -> tuple[float, float, float]:
        """Image-steps per second from the first step's end to the last's (thread CPU, wall), and
        from the median step-to-step interval (thread CPU: robust to bursts of load on the machine,
        blind to costs that come once in a while, such as checkpoints)."""
        steps = len(self.cpu) - 1
        median = statistics.median(b - a for a, b in zip(self.cpu, self.cpu[1:], strict=False))
        return (steps * BATCH / (self.cpu[-1] - self.cpu[0]), steps * BATCH / (self.wall[-1] - self.wall[0]),
                BATCH / median)


def overrides(args: argparse.Namespace, stage: str) -> dict:
    images = args.steps * BATCH // (args.inner_steps if stage == "meta" else args.epochs)
    common = {"model.encoder": args.encoder, "model.init_depth": 2.0, "data.train": "synthetic/replica",
              "data.size": [args.size, args.size], "data.train_limit": images, "data.test": [TEST],
              "data.test_limit": 2, "device": "cpu", "seed": 0}
    if stage == "meta":  # one meta epoch of steps / L meta-iterations
        return {**common, "meta.epochs": 1, "meta.batch_size": BATCH, "meta.inner_steps": args.inner_steps}
    return {**common, "train.epochs": args.epochs, "train.batch_size": BATCH}


def recipe_for(args, stage: str, **extra):
    name = "meta_only" if stage == "meta" else "supervised"
    return create_recipe(name, overrides={**overrides(args, stage), **extra})


def trainer_run(args, stage: str, out: Path, **extra) -> StepStamps:
    recipe = recipe_for(args, stage, **extra)
    with StepStamps("ReptileOptimizer" if stage == "meta" else "AdamW") as stamps:
        run_recipe(recipe, out, progress=False)
    expected = args.steps
    if len(stamps.cpu) != expected:
        raise AssertionError(f"{stage}: {len(stamps.cpu)} optimizer steps stamped, expected {expected}")
    return stamps


def epoch_batches(dataset, seed: int, stage_index: int, epoch: int) -> DataLoader:
    """The epoch's batches in the run folders' order: a permutation seeded by (seed, "order", stage, epoch)."""
    key = zlib.crc32(f"{seed}/order/{stage_index}/{epoch}".encode())
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(key)).tolist()
    return DataLoader(dataset, batch_size=BATCH, sampler=order, drop_last=True,
                      collate_fn=lambda items: {k: torch.stack([i[k] for i in items]) for k in ("image", "depth",
                                                                                                  "valid")})


def bare_run(args, stage: str) -> tuple[StepStamps, DepthNet]:
    config = recipe_for(args, stage).config
    torch.manual_seed(config.seed)  # as the run seeds before building its model
    model = DepthNet(config.model.encoder, min_depth=config.model.min_depth, max_depth=config.model.max_depth,
                     init_depth=config.model.init_depth, layer_scale_init=config.model.layer_scale_init)
    data = create_dataset(config.data.train, "train", size=tuple(config.data.size), seed=0)
    data = Subset(data, range(config.data.train_limit))
    loss_fn = DepthLoss(config.loss.smoothness_weight)

    def loss_of(batch):
        return loss_fn(model(batch["image"]), batch["depth"], batch["valid"], batch["image"])

    model.train()
    if stage == "meta":
        meta = config.meta
        opt = ReptileOptimizer(torch.optim.SGD(model.parameters(), lr=meta.inner_lr), meta.inner_steps,
                               meta_lr=meta.meta_lr)
        with StepStamps("ReptileOptimizer") as stamps:
            for batch in FineGrainedTasks(epoch_batches(data, config.seed, 0, 0), meta.inner_steps, meta.mode):
                opt.zero_grad()
                loss_of(batch).backward()
                opt.step()
    else:
        train = config.train
        params = list(model.parameters())
        opt = torch.optim.AdamW(params, lr=train.lr, weight_decay=train.weight_decay,
                                **fused_if_supported(torch.optim.AdamW, params))
        with StepStamps("AdamW") as stamps:
            for epoch in range(train.epochs):
                for batch in epoch_batches(data, config.seed, 0, epoch):
                    opt.zero_grad()
                    loss_of(batch).backward()
                    opt.step()
    return stamps, model


def same_weights(model: torch.nn.Module, run: Path) -> str:
    from safetensors.torch import load_file

    saved = load_file(str(run / "model.safetensors"))
    diff = max((saved[k].float() - v.detach().float()).abs().max().item() for k, v in model.state_dict().items())
    return "bit for bit" if diff == 0 else f"max abs difference {diff:.2e}"


def quartile_cell(values: list[float]) -> str:
    if len(values) < 2:
        return f"{values[0]:.3f}"
    q1, q2, q3 = statistics.quantiles(values, n=4, method="inclusive")
    return f"{q2:.3f} ({q1:.3f}–{q3:.3f})"


def throughput(args, stages: list[str], root: Path) -> None:
    kinds = ("trainer", "bare", "checkpoint_every=4") if args.checkpoints else ("trainer", "bare")
    variants = [(stage, kind) for stage in stages for kind in kinds]
    rates = {v: [] for v in variants}
    checks = {}
    for stage in stages:  # warm-up: the process's first runs pay for allocator growth and kernel set-up
        trainer_run(args, stage, root / f"{stage}-warm-up")
        bare_run(args, stage)
    log("warm-up done")
    for r in range(args.rounds):
        for stage, kind in variants if r % 2 == 0 else variants[::-1]:
            out = root / f"{stage}-{kind}-{r}"
            if kind == "bare":
                stamps, model = bare_run(args, stage)
                checks.setdefault(stage, model)
            elif kind == "trainer":
                stamps = trainer_run(args, stage, out)
            else:
                stamps = trainer_run(args, stage, out, checkpoint_every=4)
            rates[(stage, kind)].append(stamps.rates())
            log(f"round {r + 1}: {stage}, {kind}: {stamps.rates()[0]:.1f} image-steps/s (thread CPU)")
    print("| stage | variant | image-steps/s: thread CPU, wall, median step (medians over runs) | "
          "/ bare loop, per round, median (quartiles): thread CPU | wall | median step |")
    print("|---|---|---|---|---|---|")
    for stage, kind in variants:
        runs, bare = rates[(stage, kind)], rates[(stage, "bare")]
        medians = " / ".join(f"{statistics.median(r[i] for r in runs):.2f}" for i in range(3))
        ratios = ["" if kind == "bare" else quartile_cell([r[i] / b[i] for r, b in zip(runs, bare, strict=True)])
                  for i in range(3)]
        print(f"| {stage} | {kind} | {medians} | " + " | ".join(ratios) + " |")
    print()
    for stage in stages if args.checkpoints else ():
        per_step = {k: [BATCH / r[0] for r in rates[(stage, k)]] for k in ("trainer", "checkpoint_every=4")}
        per_step_wall = {k: [BATCH / r[1] for r in rates[(stage, k)]] for k in ("trainer", "checkpoint_every=4")}
        # checkpoints inside the timed window: after steps 4, 8, ..., the last one's excluded
        inside = (args.steps - 1) // 4
        cost = [(a - b) * (args.steps - 1) / inside
                for a, b in zip(per_step["checkpoint_every=4"], per_step["trainer"], strict=True)]
        cost_wall = [(a - b) * (args.steps - 1) / inside
                     for a, b in zip(per_step_wall["checkpoint_every=4"], per_step_wall["trainer"], strict=True)]
        default = recipe_for(args, stage).config.checkpoint_every
        share = [c / (default * s) for c, s in zip(cost_wall, per_step_wall["trainer"], strict=True)]
        print(f"* {stage}: a checkpoint costs {statistics.median(cost) * 1e3:.0f} ms of thread CPU, "
              f"{statistics.median(cost_wall) * 1e3:.0f} ms of wall time (medians of {args.rounds} paired rounds, "
              f"{inside} checkpoints per run); at the default checkpoint_every={default} that is "
              f"{statistics.median(share) * 100:.2f} % of the training time (wall). "
              f"Bare loop vs the run's model.safetensors: {same_weights(checks[stage], root / f'{stage}-trainer-0')}.")
    print()


def evaluation(args, root: Path) -> None:
    from depth_recipes.cli import main as cli

    run = root / "supervised-trainer-0"
    sizes = (2, 2 + args.eval_images)
    times = {n: [] for n in sizes}
    for r in range(args.rounds):
        for n in sizes if r % 2 == 0 else sizes[::-1]:
            start_wall, start_cpu = time.perf_counter(), time.thread_time()
            with contextlib.redirect_stdout(io.StringIO()):
                cli(["eval", str(run), "--data", TEST, "--json", f"data.test_limit={n}"])
            times[n].append((time.thread_time() - start_cpu, time.perf_counter() - start_wall))
    per_cpu = [(b[0] - a[0]) / args.eval_images for a, b in zip(times[sizes[0]], times[sizes[1]], strict=True)]
    per_wall = [(b[1] - a[1]) / args.eval_images for a, b in zip(times[sizes[0]], times[sizes[1]], strict=True)]
    print(f"* Evaluation ({TEST}, rendered at the run's data.size, {args.size}², through `depth-recipes eval`): "
          f"{statistics.median(per_cpu) * 1e3:.1f} ms of thread CPU, {statistics.median(per_wall) * 1e3:.1f} ms "
          f"wall per test image (the difference between {sizes[1]} and {sizes[0]} images, medians of "
          f"{args.rounds} paired rounds); the fixed cost of one `eval` ({sizes[0]} images, model loading "
          f"included): {statistics.median(t[1] for t in times[sizes[0]]):.2f} s wall.")


def log(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--encoder", default="resnet18")
    parser.add_argument("--size", type=int, default=48)
    parser.add_argument("--steps", type=int, default=40, help="optimizer steps per run (each a batch of 8)")
    parser.add_argument("--epochs", type=int, default=4, help="supervised epochs the steps are spread over")
    parser.add_argument("--inner-steps", type=int, default=4, help="L of the meta stage")
    parser.add_argument("--eval-images", type=int, default=32)
    parser.add_argument("--only", default="supervised,meta,eval")
    parser.add_argument("--no-checkpoints", dest="checkpoints", action="store_false",
                        help="leave out the checkpoint_every=4 runs")
    args = parser.parse_args()
    if args.steps % args.epochs or args.steps % args.inner_steps:
        parser.error("--steps must be a multiple of --epochs and of --inner-steps")
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True, warn_only=True)  # what every run sets (deterministic=True)
    only = args.only.split(",")
    print(f"Machine: {platform.machine()}, {os.cpu_count()} cores; torch {torch.__version__}, one thread; "
          f"{args.encoder} DepthNet at {args.size}², batch {BATCH}, {args.steps} optimizer steps per run "
          f"({args.steps * BATCH} image-steps); load average {'/'.join(f'{x:.1f}' for x in os.getloadavg())} "
          "at the start.")
    print()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        stages = [s for s in ("supervised", "meta") if s in only]
        if "eval" in only and "supervised" not in stages:
            stages.insert(0, "supervised")
        throughput(args, stages, root)
        if "eval" in only:
            evaluation(args, root)
    print(f"\nLoad average at the end: {'/'.join(f'{x:.1f}' for x in os.getloadavg())}.")


if __name__ == "__main__":
    main()
