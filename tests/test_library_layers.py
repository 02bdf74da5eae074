"""reptile_opt's layering: torch and numpy at its core, every other framework only in its
``reptile_opt.integrations`` module and only once that is imported, nothing of depth_recipes.

Read two ways: from the source (every import statement, function-local ones too), and by
importing the library in a fresh interpreter and reading ``sys.modules``. Each check is also run
on a copy of the package with the import it refuses added, so a check that stopped seeing is a
failure too.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "reptile_opt"

CORE = {"torch", "numpy"}  # the dependencies of `pip install reptile-opt`
# The module that may import each optional framework (by its import names), and nothing else may.
INTEGRATIONS = {"reptile_opt.integrations.timm": {"timm"}, "reptile_opt.integrations.transformers": {"transformers"}}
TESTING = {"hypothesis"}  # reptile_opt.testing, the [testing] extra
OPTIONAL = {"timm", "transformers", "lightning", "pytorch_lightning", "lightning_fabric", "accelerate", *TESTING}
FIRST_PARTY = {"depth_recipes", "benchmarks", "examples", "tests"}  # the repository's other packages


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path, root: Path = ROOT) -> set[str]:
    """The modules a file imports anywhere in it, as absolute dotted names (relative imports
    resolved; ``from m import n`` counts as m and as m.n)."""
    name = module_name(path, root).split(".")
    package = name if path.name == "__init__.py" else name[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            target = ".".join(base + ([node.module] if node.module else []))
            found.add(target)
            found.update(f"{target}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return found


def allowed_third_party(module: str) -> set[str]:
    if module in INTEGRATIONS:
        return CORE | INTEGRATIONS[module]
    if module == "reptile_opt.testing" or module.startswith("reptile_opt.testing."):
        return CORE | TESTING
    return CORE


def layering_faults(root: Path = ROOT) -> list[str]:
    """Every import of the package at ``root`` that its layering refuses, one line each."""
    faults = []
    for path in sorted(root.rglob("*.py")):
        module = module_name(path, root)
        for target in sorted(imports(path, root)):
            top = target.split(".")[0]
            if top in FIRST_PARTY:
                faults.append(f"{module} imports {target} (reptile_opt depends on no other package of the repository)")
            elif top != "reptile_opt" and top not in sys.stdlib_module_names and top not in allowed_third_party(module):
                faults.append(f"{module} imports {target} (allowed there: {sorted(allowed_third_party(module))})")
    return faults


def test_reptile_opt_imports_torch_numpy_and_each_framework_in_its_integration_only():
    assert layering_faults() == []


def test_the_frameworks_integrations_are_all_listed():
    found = {module_name(p) for p in (ROOT / "integrations").glob("*.py") if p.name != "__init__.py"}
    assert found == set(INTEGRATIONS), "give a new integration module its framework in INTEGRATIONS"


def test_the_source_check_sees_what_it_refuses(tmp_path):
    copy = tmp_path / "reptile_opt"
    shutil.copytree(ROOT, copy, ignore=shutil.ignore_patterns("__pycache__"))
    lerp = copy / "lerp_sgd.py"
    lerp.write_text(lerp.read_text(encoding="utf-8") + "\n\ndef _late():\n    import depth_recipes.cli\n",
                    encoding="utf-8")
    init = copy / "__init__.py"
    init.write_text("import timm\n" + init.read_text(encoding="utf-8"), encoding="utf-8")
    maml = copy / "func" / "maml.py"
    maml.write_text(maml.read_text(encoding="utf-8") + "\nfrom .reptile import BatchedReptile\n", encoding="utf-8")
    faults = layering_faults(copy)
    assert any(f.startswith("reptile_opt.lerp_sgd imports depth_recipes.cli") for f in faults), faults
    assert any(f.startswith("reptile_opt imports timm") for f in faults), faults
    assert func_cross_imports(copy) == [("reptile_opt.func.maml", "reptile_opt.func.reptile")]


# --- the func layer: its algorithms share their checks through func/_checks.py -----------------

FUNC_ALGORITHMS = ("maml", "reptile")


def func_cross_imports(root: Path = ROOT) -> list[tuple[str, str]]:
    """(importer, imported) for each func algorithm module that imports another one."""
    names = [f"reptile_opt.func.{name}" for name in FUNC_ALGORITHMS]
    return [(module, other) for module in names for other in names if other != module
            and any(t == other or t.startswith(other + ".")
                    for t in imports(root / "func" / f"{module.rpartition('.')[2]}.py", root))]


def test_the_func_algorithms_do_not_import_each_other():
    assert func_cross_imports() == []


def test_the_func_algorithms_share_their_checks():
    shared = "reptile_opt.func._checks.check_tasks"
    assert all(shared in imports(ROOT / "func" / f"{name}.py") for name in FUNC_ALGORITHMS)


# --- what importing the library loads, in a fresh interpreter -------------------------------

LOADED = r"""
import importlib, json, sys
from pathlib import Path

import reptile_opt

root = Path(reptile_opt.__file__).parent
names = sorted(".".join(p.relative_to(root.parent).with_suffix("").parts).removesuffix(".__init__")
               for p in root.rglob("*.py"))
core = [n for n in names if not n.startswith(("reptile_opt.integrations.", "reptile_opt.testing"))]
optional = set(sys.argv[1].split(","))


def loaded():
    return sorted(m for m in sys.modules if m.split(".")[0] in optional)


after = {"reptile_opt": loaded()}
for name in core:
    importlib.import_module(name)
after["every module outside integrations and testing"] = loaded()
json.dump({"file": reptile_opt.__file__, "core": core, "after": after}, sys.stdout)
"""


def loaded_after_import(pythonpath: Path) -> dict:
    """Import reptile_opt, then each of its modules but the integrations' and testing's, in a
    fresh interpreter whose reptile_opt is the one under ``pythonpath``."""
    refused = ",".join(sorted(OPTIONAL | FIRST_PARTY))
    done = subprocess.run([sys.executable, "-c", LOADED, refused], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(pythonpath)}, cwd=pythonpath)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert Path(result["file"]).is_relative_to(pythonpath), result["file"]
    return result


def test_importing_the_library_loads_no_framework_and_nothing_of_depth_recipes():
    result = loaded_after_import(ROOT.parent)
    assert {"reptile_opt.func", "reptile_opt.distributed", "reptile_opt.integrations"} <= set(result["core"])
    assert result["after"] == {"reptile_opt": [], "every module outside integrations and testing": []}


@pytest.mark.skipif(importlib.util.find_spec("hypothesis") is None, reason="hypothesis is not installed")
def test_the_import_check_sees_an_optional_package_imported_at_the_top(tmp_path):
    # hypothesis, reptile_opt.testing's own, stands for every optional package: it imports in a
    # fraction of a second where timm, with torchvision, takes seconds.
    copy = tmp_path / "reptile_opt"
    shutil.copytree(ROOT, copy, ignore=shutil.ignore_patterns("__pycache__"))
    init = copy / "__init__.py"
    init.write_text("import hypothesis\n" + init.read_text(encoding="utf-8"), encoding="utf-8")
    assert "hypothesis" in loaded_after_import(tmp_path)["after"]["reptile_opt"]
