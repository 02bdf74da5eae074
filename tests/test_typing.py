"""The library's types as a contract, checked from a user's side.

``tests/typing/user_script.py`` uses the documented public API as the docs show it; mypy --strict
must accept it (with pyproject.toml's [tool.mypy] settings, which also cover the reptile_opt
modules it imports), and it must run.
"""

from __future__ import annotations

import runpy
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "tests" / "typing" / "user_script.py"


def test_user_script_type_checks_strictly() -> None:
    pytest.importorskip("mypy")
    # The default cache (.mypy_cache, gitignored), shared with `make lint`, which runs first under
    # `make test`: torch's modules are then read from it, and the check takes seconds, not ~20 s.
    result = subprocess.run(
        [sys.executable, "-m", "mypy", "--strict", "--cache-dir", str(ROOT / ".mypy_cache"),
         "--no-color-output", "--no-error-summary", str(SCRIPT.relative_to(ROOT))],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )
    assert result.returncode == 0, f"mypy --strict {SCRIPT.name}:\n{result.stdout}{result.stderr}"


def test_user_script_runs() -> None:
    runpy.run_path(str(SCRIPT), run_name="__main__")
