"""Where cells run. Every backend runs `run_cell_process` per cell: a thread pool of
``workers`` threads locally, one Ray task per cell remotely. A backend reports each cell's
`CellOutcome` as it ends; the driver (``run_grid``) writes status and tables from them.
"""

from __future__ import annotations

import json
import os
import queue
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..recipes.config import ConfigError
from ..training.run_folder import RunFolder
from .collect import cell_problem, skipped_flag
from .schema import Cell

__all__ = ["PARENT_PID_VARIABLE", "CellOutcome", "CellCommand", "cell_spec", "cell_command", "cell_env",
           "run_cell_process", "cell_outcome", "THREAD_VARIABLES", "usable_cpus", "default_threads", "LocalBackend",
           "RayBackend", "Backend"]

# The cell process's parent: it exits at once if that is not its parent any more (it died first).
PARENT_PID_VARIABLE = "DEPTH_RECIPES_PARENT_PID"
"""The environment variable naming a cell process's parent: the cell exits at once if its parent is gone."""
# The command line of a cell process from its spec; tests stub it to schedule without training.
CellCommand = Callable[[Mapping[str, Any]], Sequence[str]]
"""The type of a function from a cell's spec to its process's command line (`cell_command`; tests stub it)."""
Report = Callable[["CellOutcome"], None]


@dataclass
class CellOutcome:
    """How one cell's process ended: `status` is `"finished"`, `"skipped"` (finished before this run),
    `"flagged"` (finished, but more than `MAX_SKIPPED_SHARE` of its updates were skipped for non-finite
    values: kept out of the tables) or `"failed"`; `wall_s` its time, `log` its log file, `message` the
    error's last line (or the flag's reason), `host` where it ran.
    """
    cell: str
    status: str  # "finished", "skipped" (finished before this run), "flagged", "failed"
    wall_s: float = 0.0
    log: str = ""
    message: str = ""
    host: str = ""


def cell_spec(cell: Cell, out: Path, threads: int) -> dict[str, Any]:
    """What a cell's process needs, as JSON-able data: the recipe, its overrides, the cell's folder under
    `out/cells/` and its number of threads.
    """
    return {"recipe": cell.method.recipe, "overrides": dict(cell.overrides), "folder": str(out / "cells" / cell.name),
            "threads": threads}


def cell_command(spec: Mapping[str, Any]) -> list[str]:
    """The command line of a cell process: `python -m depth_recipes.ablate.cell SPEC` (`spec` as JSON)."""
    return [sys.executable, "-m", "depth_recipes.ablate.cell", json.dumps(spec)]


THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
"""The thread-count variables a cell process gets (`threads`) where the user has not set them."""


def usable_cpus() -> int:
    """The CPUs this process may run on: its affinity mask (a container's or ``taskset``'s
    limit), which `os.cpu_count` ignores; the count where the platform has no mask."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # macOS, Windows
        return max(1, os.cpu_count() or 1)


def default_threads(workers: int) -> int:
    """A local cell's torch threads: the user's ``OMP_NUM_THREADS`` where set, else the usable CPUs
    shared among ``workers``."""
    user = os.environ.get("OMP_NUM_THREADS", "").strip()
    if user.isdigit() and int(user) >= 1:
        return int(user)
    return max(1, usable_cpus() // workers)


def cell_env(threads: int, extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of a cell process: the driver's, ``extra`` on top, ``threads`` in each of
    `THREAD_VARIABLES` the user has not set (theirs are kept), and the parent's pid."""
    env = {**os.environ, **(extra or {})}
    for key in THREAD_VARIABLES:
        env.setdefault(key, str(threads))
    env[PARENT_PID_VARIABLE] = str(os.getpid())
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def run_cell_process(spec: Mapping[str, Any], env: Mapping[str, str] | None = None, *,
                     command: CellCommand = cell_command,
                     started: Callable[[subprocess.Popen], None] | None = None) -> dict[str, Any]:
    """Run one cell in a fresh process, its output appended to ``log.txt`` under a ``====``
    header per attempt; its return code, host and wall time."""
    folder = Path(spec["folder"])
    folder.mkdir(parents=True, exist_ok=True)
    host = socket.gethostname()
    start = time.monotonic()
    with open(folder / "log.txt", "a") as log:
        gpu = f", GPU {env['CUDA_VISIBLE_DEVICES']}" if env and "CUDA_VISIBLE_DEVICES" in env else ""
        log.write(f"\n==== {time.strftime('%Y-%m-%d %H:%M:%S')} host {host}, {spec['threads']} thread(s){gpu}\n")
        log.flush()
        process = subprocess.Popen(list(command(spec)), stdout=log, stderr=subprocess.STDOUT,
                                   env=cell_env(spec["threads"], env), stdin=subprocess.DEVNULL)
        if started is not None:
            started(process)
        try:
            code = process.wait()
        finally:  # an interrupted wait (the driver stopping) takes the cell down; its checkpoint stays
            if process.poll() is None:
                process.kill()
                process.wait()
    return {"returncode": code, "host": host, "wall_s": time.monotonic() - start}


def _last_line(log: Path) -> str:
    try:
        lines = [line for line in log.read_text(errors="replace").splitlines() if line.strip()]
    except OSError:
        return ""
    return lines[-1].strip()[:300] if lines else ""


def cell_outcome(cell: Cell, out: Path, result: Mapping[str, Any]) -> CellOutcome:
    """What ``run_cell_process``'s result means for the cell, read from its folder and log."""
    folder = out / "cells" / cell.name
    log = folder / "log.txt"
    returncode, host = result["returncode"], result.get("host", "")
    if returncode == 0 and RunFolder(folder).finished:
        problem = cell_problem(out, cell)
        if problem is not None:
            return CellOutcome(cell.name, "failed", result["wall_s"], str(log), problem, host)
        flag = skipped_flag(RunFolder(folder).read_results())
        if flag is not None:
            return CellOutcome(cell.name, "flagged", result["wall_s"], str(log), flag, host)
        return CellOutcome(cell.name, "finished", result["wall_s"], str(log), host=host)
    if returncode == 0:
        message = (f"the cell succeeded on {host or 'its worker'} but {folder} is not finished here: --out must "
                   "be on a filesystem every worker shares")
    elif returncode < 0:
        message = f"killed by signal {-returncode}"
    else:
        message = _last_line(log) or f"exit status {returncode}"
    return CellOutcome(cell.name, "failed", result["wall_s"], str(log), message, host)


class LocalBackend:
    """``workers`` cell processes at once, ``threads`` torch threads each; with several visible
    GPUs, the k-th worker slot's cells see GPU k mod count."""

    def __init__(self, workers: int = 1, threads: int | None = None, *, command: CellCommand = cell_command) -> None:
        if workers < 1:
            raise ConfigError(f"Invalid --workers: {workers} (must be ≥ 1)")
        if threads is not None and threads < 1:
            raise ConfigError(f"Invalid --threads: {threads} (must be ≥ 1)")
        self.workers = workers
        self.threads = threads or default_threads(workers)
        self.command = command

    def describe(self) -> str:
        return f"{self.workers} local worker(s), {self.threads} thread(s) each"

    def run(self, cells: list[Cell], out: Path, report: Report) -> None:
        gpus = _visible_gpus()
        slots: queue.Queue[int] = queue.Queue()
        for slot in range(self.workers):
            slots.put(slot)
        live: set[subprocess.Popen] = set()
        lock = threading.Lock()

        def started(process: subprocess.Popen) -> None:
            with lock:
                live.add(process)

        def run_one(cell: Cell) -> dict[str, Any]:
            slot = slots.get()
            try:
                env = {"CUDA_VISIBLE_DEVICES": gpus[slot % len(gpus)]} if len(gpus) > 1 else None
                return run_cell_process(cell_spec(cell, out, self.threads), env, command=self.command, started=started)
            finally:
                slots.put(slot)

        pool = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="cell")
        futures = {pool.submit(run_one, cell): cell for cell in cells}
        try:
            for future in as_completed(futures):
                report(cell_outcome(futures[future], out, future.result()))
        finally:  # a stopped driver (Ctrl-C, an error in report) takes its cells down with it
            pool.shutdown(wait=False, cancel_futures=True)
            with lock:
                for process in live:
                    if process.poll() is None:
                        process.kill()
            pool.shutdown(wait=True)


def _visible_gpus() -> list[str]:
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        return [g for g in visible.split(",") if g.strip()]
    return [str(i) for i in range(torch.cuda.device_count())]


class RayBackend:
    """One Ray task per cell, requesting ``cpus`` CPUs and ``gpus`` GPUs; the task runs the cell
    in a process of its own, so a worker's lost task resumes from the cell's checkpoint."""

    def __init__(self, address: str | None = None, cpus: int | None = None, gpus: float = 0.0, *,
                 command: CellCommand = cell_command) -> None:
        if cpus is not None and cpus < 1:
            raise ConfigError(f"Invalid --threads: {cpus} (must be ≥ 1)")
        self.address = address or os.environ.get("RAY_ADDRESS") or None
        _check_reachable(self.address)  # before the folder is touched
        self.cpus, self.gpus, self.command = cpus or 1, gpus, command

    def describe(self) -> str:
        return (f"Ray ({self.address or 'a local instance'}), {self.cpus} CPU(s)"
                f"{f', {self.gpus} GPU(s)' if self.gpus else ''} per cell")

    def run(self, cells: list[Cell], out: Path, report: Report) -> None:
        try:
            import ray
        except ImportError:
            raise ConfigError("--backend ray needs Ray: pip install 'reptile-opt[ray]'") from None
        started = not ray.is_initialized()
        if started:
            try:
                ray.init(address=self.address, include_dashboard=False, log_to_driver=False, configure_logging=False)
            except (ConnectionError, ValueError, RuntimeError) as error:
                raise ConfigError(f"Could not connect to the Ray cluster at --ray-address {self.address}: "
                                  f"{str(error).splitlines()[0] if str(error) else type(error).__name__}") from error
        task = ray.remote(num_cpus=self.cpus, num_gpus=self.gpus, max_retries=2)(run_cell_process)
        pending = {task.remote(cell_spec(cell, out, self.cpus), command=self.command): cell for cell in cells}
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    cell = pending.pop(ref)
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayError as error:  # the task itself was lost (node died, retries spent)
                        outcome = CellOutcome(cell.name, "failed", 0.0, str(out / "cells" / cell.name / "log.txt"),
                                              f"Ray task failed: {str(error).splitlines()[0]}")
                    else:  # reading the outcome from the cell's folder: an error here is a bug, and raises
                        outcome = cell_outcome(cell, out, result)
                    report(outcome)
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
            if started:
                ray.shutdown()


def _check_reachable(address: str | None, timeout: float = 10.0) -> None:
    """A ``host:port`` (or ``ray://host:port``) that takes no TCP connection is refused within
    ``timeout`` seconds; Ray itself retries for minutes before it gives up."""
    if not address or address in ("auto", "local"):
        return
    target = address.removeprefix("ray://")
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise ConfigError(f"Invalid --ray-address: {address!r} (expected host:port, ray://host:port, auto or local)")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as error:
        raise ConfigError(f"Could not reach the Ray cluster at --ray-address {address}: "
                          f"{error.strerror or error}") from error


Backend = LocalBackend | RayBackend
"""A backend `run_grid` accepts: `LocalBackend` or `RayBackend`."""
