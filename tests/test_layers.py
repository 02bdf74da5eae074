"""depth_recipes imports one way: data/models/metrics → recipes → training → evaluation →
report/ablate/demo → cli, function-local imports counted (read from the source, not imported)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "depth_recipes"

# Lower index: imported by the higher ones, never the other way.
LAYERS = [
    ("recipes", ["recipes"]),
    ("training", ["training"]),
    ("evaluation", ["protocols"]),
    ("users", ["pipeline", "reporting", "ablate", "demo", "nerf", "gates"]),
    ("cli", ["cli", "__main__"]),
]


# The parts below every layer: they import none of the layers.
PARTS = ["data", "models", "dpt", "losses", "metrics", "geometry", "files", "stats", "standin", "seeds"]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> set[str]:
    """The depth_recipes modules a file imports anywhere in it (relative imports resolved)."""
    package = module_name(path).split(".") if path.name == "__init__.py" else module_name(path).split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            target = ".".join(base + ([node.module] if node.module else []))
            if target.startswith("depth_recipes"):
                found.add(target)
                found.update(f"{target}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("depth_recipes"))
    return found


def layer_of(module: str) -> str | None:
    top = module.split(".")[1] if "." in module else ""
    return next((name for name, tops in LAYERS if top in tops), None)


def test_no_module_imports_a_layer_above_its_own():
    order = [name for name, _ in LAYERS]
    upward = []
    for path in sorted(ROOT.rglob("*.py")):
        source = module_name(path)
        own = layer_of(source)
        for target in imports(path):
            other = layer_of(target)
            if own is None and other is not None:
                upward.append((source, target))
            elif own is not None and other is not None and order.index(other) > order.index(own):
                upward.append((source, target))
    assert upward == []


def test_every_module_has_its_place():
    tops = {module_name(p).split(".")[1] for p in ROOT.rglob("*.py") if module_name(p) != "depth_recipes"}
    placed = set(PARTS) | {top for _, names in LAYERS for top in names}
    assert tops <= placed, "give the new module a place in LAYERS or PARTS"


def test_the_evaluation_layer_uses_trainings_data_helpers_never_the_trainer():
    used = imports(ROOT / "protocols.py")
    assert {m for m in used if m.startswith("depth_recipes.training")} <= {
        "depth_recipes.training.data", "depth_recipes.training.data.collate",
        "depth_recipes.training.data.create_test_dataset", "depth_recipes.training.runtime",
        "depth_recipes.training.runtime.bars_disabled"}


def test_the_layers_are_found():
    """The test reads real imports: the trainer's of the recipes layer and the CLI's of all."""
    assert "depth_recipes.recipes.config" in imports(ROOT / "training" / "trainer.py")
    cli = {layer_of(m) for m in imports(ROOT / "cli.py")}
    assert {"recipes", "training", "evaluation", "users"} <= cli


def _module_graph() -> dict[str, set[str]]:
    """Module → the depth_recipes modules it imports (a name imported from a module counts as
    that module)."""
    modules = {module_name(p): p for p in ROOT.rglob("*.py")}

    def owner(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    return {m: {o for t in imports(p) if (o := owner(t)) is not None and o != m} for m, p in modules.items()}


def test_no_import_cycle():
    graph, seen, path = _module_graph(), set(), []
    cycles = []

    def visit(module: str) -> None:
        if module in path:
            cycles.append(path[path.index(module):] + [module])
            return
        if module in seen:
            return
        seen.add(module)
        path.append(module)
        for target in sorted(graph[module]):
            visit(target)
        path.pop()

    for module in sorted(graph):
        visit(module)
    assert cycles == []
