"""The API reference is complete and clean.

Every name in the ``__all__`` of every public module of ``reptile_opt`` and ``depth_recipes`` (a
module with an ``__all__`` and no ``_`` at the start of any part of its dotted name) is in the
built site's inventory, ``objects.inv``, which mkdocstrings writes with one entry per rendered
object and per alias of it: a name missing there is a name the reference silently drops
(mkdocstrings hides an object without a docstring). And the rendered text holds no Sphinx role
(``:class:`` …) and no RST table rule (``=====  =====``): docstrings are Google style and Markdown.

The site is built here (``mkdocs build`` into a temporary folder, about 10 s), so the test reads
the docstrings of the checkout, not a stale ``build/site``.
"""

from __future__ import annotations

import html
import importlib
import importlib.util
import os
import pkgutil
import re
import subprocess
import sys
import zlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("reptile_opt", "depth_recipes")

pytestmark = [
    pytest.mark.slow,
    pytest.mark.xdist_group("api_reference"),  # the site is built once: one worker runs it
    pytest.mark.skipif(
        importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("mkdocstrings_handlers") is None,
        reason="mkdocs and mkdocstrings[python] are not installed (the [docs] extra: pip install -e '.[docs]')"),
]


def public_modules() -> list[str]:
    """The dotted names of the public modules: an ``__all__``, and no part starting with ``_``."""
    names = []
    for package in PACKAGES:
        root = importlib.import_module(package)
        found = [package] + [info.name for info in pkgutil.walk_packages(root.__path__, package + ".")]
        for name in found:
            if any(part.startswith("_") for part in name.split(".")):
                continue
            if hasattr(importlib.import_module(name), "__all__"):
                names.append(name)
    return sorted(names)


def read_inventory(path: Path) -> dict[str, str]:
    """Name → ``domain:role`` of a Sphinx v2 inventory: four header lines, then zlib-compressed
    lines ``name domain:role priority uri display-name``."""
    *header, body = path.read_bytes().split(b"\n", 4)
    assert header[0] == b"# Sphinx inventory version 2", header[0]
    entries = {}
    for line in zlib.decompress(body).decode("utf-8").splitlines():
        match = re.match(r"(.+?)\s+(\S+:\S+)\s+-?\d+\s+\S*\s+.*", line)
        if match:
            entries[match.group(1)] = match.group(2)
    return entries


def defining_path(module: str, name: str) -> str | None:
    """Where a class or function of ``module.__all__`` is defined (``package.module.qualname``), the
    path it is documented under when the exported name is shadowed (``depth_recipes.ablate``'s
    ``collect`` is ``runner.collect``, not the ``collect`` submodule); None for other values."""
    obj = getattr(importlib.import_module(module), name)
    if isinstance(obj, type) or callable(obj) and hasattr(obj, "__qualname__") and hasattr(obj, "__module__"):
        return f"{obj.__module__}.{obj.__qualname__}"
    return None


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--quiet", "-f", str(ROOT / "mkdocs.yml"),
                           "-d", str(out)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"mkdocs build failed:\n{done.stdout}\n{done.stderr}"
    assert (out / "objects.inv").is_file(), "mkdocstrings wrote no objects.inv"
    return out


def test_public_modules_are_found() -> None:
    modules = public_modules()
    for expected in ("reptile_opt", "reptile_opt.distributed", "reptile_opt.func", "depth_recipes",
                     "depth_recipes.recipes.config", "depth_recipes.data.io", "depth_recipes.nerf",
                     "depth_recipes.pipeline", "depth_recipes.recipes.registry"):
        assert expected in modules
    assert not any(part.startswith("_") for name in modules for part in name.split("."))


def test_every_public_name_is_in_the_reference(site: Path) -> None:
    inventory = read_inventory(site / "objects.inv")
    names = [(module, name) for module in public_modules() for name in importlib.import_module(module).__all__]
    assert len(names) > 300
    missing = [f"{module}.{name}" for module, name in names
               if f"{module}.{name}" not in inventory and defining_path(module, name) not in inventory]
    assert not missing, (f"{len(missing)} of {len(names)} public names are not in the API reference (give each a "
                         "docstring and a ::: block in docs/api/*.md):\n  " + "\n  ".join(missing))


SPHINX_ROLE = re.compile(r":(?:class|func|meth|mod|attr|data|exc|obj):`?")
RST_RULE = re.compile(r"={3,}[ \t]+={3,}")


def page_text(page: Path) -> str:
    text = re.sub(r"<script\b.*?</script>|<style\b.*?</style>", " ", page.read_text(encoding="utf-8"), flags=re.S)
    return html.unescape(re.sub(r"<[^>]+>", "", text))


def test_no_sphinx_roles_or_rst_tables_in_the_site(site: Path) -> None:
    pages = sorted(site.rglob("*.html"))
    assert any(page.parent.name == "api" for page in pages)
    found = []
    for page in pages:
        text = page_text(page)
        for pattern in (SPHINX_ROLE, RST_RULE):
            for match in pattern.finditer(text):
                context = text[max(0, match.start() - 60):match.end() + 60].replace("\n", " ")
                found.append(f"{page.relative_to(site)}: …{context}…")
    assert not found, "reStructuredText in the rendered site (use Markdown and `names`):\n  " + "\n  ".join(found)
