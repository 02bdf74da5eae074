"""Peer benchmarks: reptile_opt against the Lookahead wrappers, deep-copy loops, higher and TorchOpt.

Prints the Markdown of docs/benchmarks.md's "Peers" section. First every implementation's
trajectory is checked against a hand-written reference of the published algorithm (tiny
models, peer_checks.py); then, per workload (the 121-tensor MLP of bench_meta_step.py, and
the ResNet-18 DepthNet at 128², batch 8), the variants run interleaved (A B C, C B A, ...)
on the same model (same seed) and the same batches, one thread; medians and ratios. Peak
memory: the first two meta-iterations (building the optimizer included) run under the profiler
and the allocations and frees of torch's CPU allocator are summed (peer_harness.peak_bytes).
Needs the ``bench`` extra (``pip install -e '.[bench]'``); a peer that is not installed or
fails is reported as such. About 6 minutes on the CI machine at load average 5 (2 cores); longer when it is busier.

    .venv/bin/python benchmarks/peers/run_all.py [--only checks,fresh,same,maml] [--no-depth]
        [--rounds-micro 24] [--rounds-depth 4] [--clock cpu|wall]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import torch  # noqa: E402
from peer_algorithms import FRESH, MAML_IMPLEMENTATIONS, SAME, sgd  # noqa: E402
from peer_checks import LOOKAHEAD_VARIANTS, TOL, run_checks  # noqa: E402
from peer_harness import first_line, header, interleaved, load, peak_bytes, quartiles, table, version  # noqa: E402
from peer_workloads import Workload, depth, maml_depth, maml_micro, micro  # noqa: E402

COMMAND = ".venv/bin/python benchmarks/peers/run_all.py"
MiB = 2**20


def log(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def checks_section() -> tuple[list[str], bool]:
    checks = run_checks()
    rows = []
    for c in checks:
        name = c.implementation if c.dist is None else f"{c.implementation} ({c.dist} {version(c.dist) or '—'})"
        if not c.installed:
            rows.append([c.mode, name, c.reference, "—", "not installed"])
            continue
        if c.error:
            rows.append([c.mode, name, c.reference, "—", f"**failed**: `{c.error}`"])
            continue
        if c.found is None:
            verdict = f"**unexplained deviation** (expected: {c.expected})"
        elif c.found == "paper" or c.mode != "fresh":
            verdict = "matches"
        else:
            verdict = f"**deviates**: {LOOKAHEAD_VARIANTS[c.found]}; matches that variant to {c.found_diff:.1e}"
        if c.found is not None and c.found != c.expected:
            verdict += f" — **not the documented behaviour** ({c.expected})"
        rows.append([c.mode, name, c.reference, f"{c.max_diff:.1e}", verdict])
    ok = all(c.ok for c in checks if c.installed)
    lines = ["### Trajectory checks (before timing)", "",
             "Tiny models, float32. Fresh: 10 steps of SGD(0.05, momentum 0.9), k = 3, α = 0.5, the "
             "weights compared after every step with Lookahead written out (`lookahead_reference`). "
             "Same: 3 meta-iterations of L = 3 SGD(0.05) steps, β = 0.5, against eq. 1 on tensors "
             "(`reptile_reference`). MAML: the meta-gradient of a 1-16-16-1 tanh MLP, K = 3 tasks, "
             "L = 2, against `torch.autograd.grad(create_graph=True)` task by task (`maml_reference`). "
             f"Tolerance {TOL:.0e}.", "",
             table(["mode", "implementation", "compared with", "max abs difference", "verdict"], rows)]
    return lines, ok


def param_bytes(model: torch.nn.Module) -> int:
    return sum(p.numel() * p.element_size() for p in model.parameters())


def ratio_cell(num: list[float], den: list[float]) -> str:
    q1, q2, q3 = quartiles([a / b for a, b in zip(num, den, strict=True)])
    return f"{q2:.3f} ({q1:.3f}–{q3:.3f})"


def mode_section(title: str, variants: dict, workload: Workload, clock, anchor: str) -> list[str]:
    """Time the variants of one mode on one workload; a table with ratios and peak memory."""
    runners, peaks, failed = {}, {}, {}
    model_bytes = None
    for name, (factory, dist) in variants.items():
        if version(dist) is None:
            failed[name] = "not installed"
            continue
        model = workload.make_model()
        model_bytes = param_bytes(model)

        def build(factory=factory, model=model):
            runner = factory(model, workload.loss_fn, workload.pool, sgd(workload.lr), workload.inner_steps,
                             workload.beta)
            # Warm-up, profiled for memory: two meta-iterations, so that state created lazily in the
            # first (timm's slow weights) is live through a whole second one.
            runner.meta_iteration()
            runner.meta_iteration()
            return runner

        try:
            runners[name], peaks[name] = peak_bytes(build)
        except Exception as error:
            failed[name] = f"**failed**: `{first_line(error)}`"
    log(f"{title}, {workload.name}: {len(runners)} variants, {workload.rounds} rounds")
    times = interleaved({n: r.meta_iteration for n, r in runners.items()}, workload.rounds, workload.iterations,
                        clock)
    plain = next((n for n in times if n.startswith("plain")), None)
    rows = []
    for name in variants:
        if name in failed:
            rows.append([name, failed[name], "", "", "", "", ""])
            continue
        med = statistics.median(times[name])
        rows.append([
            f"**{name}**" if name == anchor else name,
            f"{med * 1e3:.2f}",
            f"{med / statistics.median(times[plain]):.3f}" if plain else "",
            f"{med / statistics.median(times[anchor]):.3f}" if anchor in times else "",
            ratio_cell(times[name], times[anchor]) if anchor in times and name != anchor else "",
            f"{peaks[name] / MiB:.2f} ({peaks[name] / model_bytes:.2f}×)",
            f"{(peaks[name] - peaks[plain]) / model_bytes:+.2f}×" if plain in peaks else "",
        ])
    return [f"#### {workload.name}", "",
            f"L = k = {workload.inner_steps} inner SGD steps (lr {workload.lr:g}) per meta-iteration, "
            f"β = α = {workload.beta}; medians of {workload.rounds} interleaved rounds of {workload.iterations} "
            f"meta-iteration(s); parameters {model_bytes / MiB:.2f} MiB. Peak memory: from building the "
            "optimizer through two meta-iterations, above the model.", "",
            table(["variant", "median ms / meta-iteration", "/ plain", "/ ReptileOptimizer",
                   "per-round / ReptileOptimizer: median (quartiles)", "peak MiB (× parameters)",
                   "peak − plain's (× parameters)"], rows)]


def maml_section(workload, clock) -> list[str]:
    anchor = next(iter(MAML_IMPLEMENTATIONS))
    models, peaks, grads, failed = {}, {}, {}, {}
    for name, (fn, dist) in MAML_IMPLEMENTATIONS.items():
        if version(dist) is None:
            failed[name] = "not installed"
            continue
        model = workload.make_model()
        try:
            _, peaks[name] = peak_bytes(lambda fn=fn, model=model: fn(
                model, workload.loss, workload.support, workload.query, workload.inner_steps, workload.lr))
        except Exception as error:
            failed[name] = f"**failed**: `{first_line(error)}`"
            continue
        models[name] = model
        grads[name] = [p.grad.clone() for p in model.parameters()]
    model_bytes = param_bytes(workload.make_model())
    log(f"MAML, {workload.name}: {len(models)} implementations, {workload.rounds} rounds")

    def run(name):
        fn = MAML_IMPLEMENTATIONS[name][0]
        model = models[name]

        def step():
            model.zero_grad()
            fn(model, workload.loss, workload.support, workload.query, workload.inner_steps, workload.lr)
        return step

    times = interleaved({n: run(n) for n in models}, workload.rounds, 1, clock)
    rows = []
    for name in MAML_IMPLEMENTATIONS:
        if name in failed:
            rows.append([name, failed[name], "", "", "", ""])
            continue
        med = statistics.median(times[name])
        agree = ""
        if anchor in grads and name != anchor:
            scale = max(g.abs().max().item() for g in grads[anchor])
            diff = max((a - b).abs().max().item() for a, b in zip(grads[name], grads[anchor], strict=True))
            agree = f"{diff / scale:.1e}"
        rows.append([f"**{name}**" if name == anchor else name, f"{med * 1e3:.1f}",
                     f"{med / statistics.median(times[anchor]):.2f}" if anchor in times else "",
                     ratio_cell(times[name], times[anchor]) if anchor in times and name != anchor else "",
                     f"{peaks[name] / MiB:.1f} ({peaks[name] / model_bytes:.2f}×)", agree])
    return [f"#### {workload.name}", "",
            f"One step = the mean query loss over the K tasks after L inner SGD steps (lr {workload.lr:g}) "
            f"and its backward to the parameters; medians of {workload.rounds} interleaved steps.", "",
            table(["implementation", "median ms / step", "/ func.MAML", "per-round / func.MAML: median (quartiles)",
                   "peak MiB (× parameters)", "gradient vs func.MAML (max rel. difference)"], rows)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="checks,fresh,same,maml", help="comma-separated sections")
    parser.add_argument("--no-depth", action="store_true", help="the micro workload only")
    parser.add_argument("--rounds-micro", type=int, default=24)
    parser.add_argument("--rounds-depth", type=int, default=4)
    parser.add_argument("--rounds-maml-micro", type=int, default=15)
    parser.add_argument("--rounds-maml-depth", type=int, default=3)
    parser.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                        help="cpu (default): this thread's CPU time, which leaves out waiting for a core "
                             "on a shared machine (one thread: forward, backward and the steps run on it)")
    args = parser.parse_args()
    sections = set(args.only.split(","))
    torch.set_num_threads(1)
    clock = time.thread_time if args.clock == "cpu" else time.perf_counter
    start = time.perf_counter()
    out = ["```", COMMAND + ("" if args.only == "checks,fresh,same,maml" and not args.no_depth else
                             "  # " + " ".join(sys.argv[1:])), "```", "", *header(args.clock), ""]
    if "checks" in sections:
        log("trajectory checks")
        lines, ok = checks_section()
        out += lines + [""]
        if not ok:
            out += ["**Some checks failed; the timings below compare different computations.**", ""]
    workloads = [micro(args.rounds_micro)]
    maml_workloads = [maml_micro(args.rounds_maml_micro)]
    if not args.no_depth:
        if sections & {"fresh", "same"}:
            workloads.append(depth(args.rounds_depth))
        if "maml" in sections:
            maml_workloads.append(maml_depth(args.rounds_maml_depth))
    if "fresh" in sections:
        out += ["### Fresh mode against the Lookahead wrappers", "",
                "`ReptileOptimizer` fed by `FineGrainedTasks(mode=\"fresh\")` (a new batch per inner step) "
                "against timm's, torch-optimizer's and pytorch_optimizer's `Lookahead` around the same "
                "`torch.optim.SGD`, k = L, α = β, each calling `zero_grad()` as a user would. After the "
                "warm-up every timed meta-iteration has exactly one sync in every implementation, so the "
                "deviations found above (where the slow weights start) do not change the work timed.", ""]
        for workload in workloads:
            out += mode_section("fresh", FRESH, workload, clock, "ReptileOptimizer, fresh") + [""]
    if "same" in sections:
        out += ["### Same mode against the deep-copy loops", "",
                "`ReptileOptimizer` fed by `FineGrainedTasks(mode=\"same\")` (each batch served L times) "
                "against the paper's pseudo-code (deep copy of the model and a new SGD each meta-iteration, "
                "meta step `SGD(β)` on `θ − θᴸ`) and learn2learn's per-task deep-copy loop written by hand "
                "(`meta_bsz = 1`, the inner optimizer's `state_dict` handed on, `.grad` accumulation, "
                "`SGD(meta_lr)`): the same computation (checked above).", ""]
        for workload in workloads:
            out += mode_section("same", SAME, workload, clock, "ReptileOptimizer, same") + [""]
    if "maml" in sections:
        out += ["### Second-order MAML against higher and TorchOpt", "",
                "`reptile_opt.func.MAML` (`torch.func`) against higher's `innerloop_ctx` and TorchOpt's "
                "`MetaSGD` (task by task, as their documentation writes it; the loops of bench_maml.py). "
                "func.MAML in its default (`chunk_size='auto'`: every task vmapped at once on the MLP, one "
                "at a time on DepthNet) and in both of its modes: `chunk_size=1` (each task adapted, "
                "backpropagated and freed before the next) and `chunk_size=None` (all tasks in one "
                "vmapped graph).", ""]
        for workload in maml_workloads:
            out += maml_section(workload, clock) + [""]
    out += [f"Load average at the end: {load()}; the whole run took {time.perf_counter() - start:.0f} s."]
    print("\n".join(out))


if __name__ == "__main__":
    main()
