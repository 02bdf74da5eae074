"""Training runs in child processes, for the tests that SIGKILL a run and resume it: each child is
forked from a server process that imported the training stack once (multiprocessing's
forkserver), so a kill test pays no interpreter start and no imports. The server itself never
trains: every child starts from the same freshly imported state, one thread, as a new process."""

from __future__ import annotations

import multiprocessing
import signal
from collections.abc import Callable
from typing import Any

_CONTEXT = multiprocessing.get_context("forkserver")
_CONTEXT.set_forkserver_preload(["torch", "timm", "depth_recipes.pipeline", "depth_recipes.cli", "tests.children"])


def _enter(target: Callable[..., Any], args: tuple) -> None:
    import torch

    torch.set_num_threads(1)  # as the test process (tests/conftest.py): the same kernels, the same rounding
    target(*args)


def start(target: Callable[..., Any], *args: Any) -> multiprocessing.process.BaseProcess:
    """``target(*args)`` in a child process (``target`` a module-level function, so it pickles)."""
    child = _CONTEXT.Process(target=_enter, args=(target, args), daemon=True)
    child.start()
    return child


def run_killed(target: Callable[..., Any], *args: Any, timeout: float = 300) -> None:
    """``target(*args)`` in a child that must end by SIGKILL (sent by itself), within ``timeout`` s."""
    child = start(target, *args)
    child.join(timeout)
    if child.is_alive():  # a guard against a hang, not a timing
        child.kill()
        child.join()
        raise AssertionError(f"the child running {target.__name__} did not end within {timeout} s")
    assert child.exitcode == -signal.SIGKILL, f"{target.__name__} ended with exit code {child.exitcode}, not SIGKILL"


def train(recipe: str, overrides: dict, folder: str) -> None:
    """(In a child) ``recipe`` with ``overrides`` into ``folder``, as `depth-recipes run` does."""
    from depth_recipes.pipeline import run_recipe
    from depth_recipes.recipes import create_recipe

    run_recipe(create_recipe(recipe, overrides=overrides), folder, progress=False)


def kill_after_checkpoint(when: Callable[[Any, dict], bool]) -> None:
    """From now on in this (child) process, the run SIGKILLs itself right after writing a checkpoint
    for which ``when(run_folder, state)`` holds."""
    import os

    from depth_recipes.training import RunFolder

    save = RunFolder.save_checkpoint

    def save_then_die(self, state):
        save(self, state)
        if when(self, state):
            os.kill(os.getpid(), signal.SIGKILL)

    RunFolder.save_checkpoint = save_then_die
