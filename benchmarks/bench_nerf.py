"""NeRF training speed at the default protocol: steps/s and the wall time of one scene variant.

Per device (CPU on one thread; CUDA when present), the variants ``none`` (colour loss only) and
``gt`` (plus the depth loss) run interleaved, ``--repeats`` rounds of ``--steps`` training steps
each after a warm-up round; we report the median rate (per wall second, and per second of the
process's CPU time, which a loaded machine inflates less), the test-view render time, and the wall
time of one variant at the default step count (steps / median rate + rendering + evaluation).
``--full`` also trains one whole ``gt`` variant through ``run_nerf`` and reports its wall time.

    .venv/bin/python benchmarks/bench_nerf.py [--repeats 5] [--steps 20] [--full] [--devices cpu cuda]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

from depth_recipes.nerf import (
    DepthSource,
    NerfSettings,
    depth_targets,
    evaluate_field,
    load_views,
    render_views,
    run_nerf,
    scene_rays,
    train_field,
)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def bench_device(device: torch.device, settings: NerfSettings, repeats: int, steps: int) -> dict:
    scene = load_views(settings.scene, settings.train_views, settings.test_views, settings.size)
    rays = scene_rays(scene.train, scene.low, scene.high)
    shape = (settings.train_views, -1)
    gt = depth_targets(DepthSource("gt"), scene.train, rays.near.reshape(shape), rays.far.reshape(shape), device)
    targets = {"none": None, "gt": (gt[0].reshape(-1), gt[1].reshape(-1))}
    rates: dict[str, list[float]] = {name: [] for name in targets}
    cpu_rates: dict[str, list[float]] = {name: [] for name in targets}  # per second of this process's CPU time
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats + 1):
            for name, target in targets.items():
                folder = Path(tmp) / name
                _sync(device)
                start, cpu_start = time.perf_counter(), time.process_time()
                field, _ = train_field(settings, scene, rays, target, folder, device, progress=False, stop_after=steps)
                _sync(device)
                if r:  # round 0 warms up (allocator, caches)
                    rates[name].append(steps / (time.perf_counter() - start))
                    cpu_rates[name].append(steps / (time.process_time() - cpu_start))
        start, cpu_start = time.perf_counter(), time.process_time()
        colors, distances = render_views(field, settings, scene.test, scene.low, scene.high, device)
        evaluate_field(colors, distances, scene.test)
        _sync(device)
        render_seconds, render_cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
    median = {name: statistics.median(values) for name, values in rates.items()}
    cpu_median = {name: statistics.median(values) for name, values in cpu_rates.items()}
    return {"rates": rates, "median": median, "cpu_median": cpu_median, "render_seconds": render_seconds,
            "render_cpu_seconds": render_cpu_seconds, "variant_seconds": settings.steps / median["gt"] + render_seconds,
            "variant_cpu_seconds": settings.steps / cpu_median["gt"] + render_cpu_seconds}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=20, help="timed steps per round and variant")
    parser.add_argument("--devices", nargs="+", default=["cpu", "cuda"])
    parser.add_argument("--full", action="store_true", help="also train one whole gt variant per device")
    args = parser.parse_args()
    torch.set_num_threads(1)
    settings = NerfSettings()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"default protocol: {settings.scene}, {settings.train_views} train / {settings.test_views} test views, "
          f"{settings.size[0]}×{settings.size[1]}, {settings.steps} steps of {settings.rays_per_step} rays × "
          f"{settings.samples} samples; CPU: 1 thread")
    for name in args.devices:
        if name == "cuda" and not torch.cuda.is_available():
            print("cuda: skipped (no CUDA device here)")
            continue
        device = torch.device(name)
        result = bench_device(device, settings, args.repeats, args.steps)
        for variant, values in result["rates"].items():
            print(f"{name:4s} {variant:4s} {result['median'][variant]:7.2f} steps/s wall  (min {min(values):.2f}, max "
                  f"{max(values):.2f}; {len(values)} rounds of {args.steps}); {result['cpu_median'][variant]:.2f} "
                  "steps per CPU second")
        print(f"{name:4s} render + evaluate {settings.test_views} test views: {result['render_seconds']:.1f} s wall, "
              f"{result['render_cpu_seconds']:.1f} s CPU; one variant at {settings.steps} steps ≈ "
              f"{result['variant_seconds'] / 60:.1f} min wall, {result['variant_cpu_seconds'] / 60:.1f} min CPU")
        if args.full:
            with tempfile.TemporaryDirectory() as tmp:
                start = time.perf_counter()
                run_nerf(tmp, settings, ["gt"], device=device, progress=False, log=lambda *_: None)
                print(f"{name:4s} full gt variant through run_nerf: {(time.perf_counter() - start) / 60:.1f} min wall")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
