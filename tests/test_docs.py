"""Every ```python block in README.md and docs/**/*.md runs, each in a fresh namespace.

A block that builds on the one above says so: the page states it in words, and the line right
before its fence (blank lines aside) is the marker ``<!-- continues -->``. Such a block runs
after the blocks it continues, in their namespace. A snippet that shows only the lines that
change in the reader's own loop is preceded by a prelude, an HTML comment that the page does not
render: ``<!-- prelude: what it stands for`` on its first line, then the code that makes the
reader's objects, then ``-->``; the test runs the prelude, then the block, in one namespace.
A block preceded by ``<!-- file: NAME -->`` is the content of a file the page names: the test
writes it to NAME in the working folder (and runs it), so the blocks that continue it can
import or name that file. Blocks run in a temporary working folder that links the repository's
``examples/``, as from the repository's root. The archived grids (docs/grids/) hold no pages.

The examples gallery (docs/examples.md) shows each script as a ``bash`` block with one
``python examples/...`` command, then a ``text`` block with what it prints; the test runs the
command in this process and compares the lines, numbers aside. A ``…`` line ends a cut output
(the lines above it are compared). The scripts that train run with fewer iterations (SHORTER).
``python tests/test_docs.py`` pastes fresh outputs of the other commands into the page.
"""

import contextlib
import io
import os
import re
import runpy
import shlex
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted(p for p in (ROOT / "docs").rglob("*.md")
                                     if "grids" not in p.relative_to(ROOT / "docs").parts)]
MARKER = "<!-- continues -->"
FILE_MARKER = re.compile(r"<!-- file: ([\w./-]+) -->")
PRELUDE = re.compile(r"<!-- prelude:[^\n]*\n(.*?)^-->\s*$", flags=re.S | re.M)
FENCE = re.compile(r"^([ \t]*)```python[ \t]*\n(.*?)^\1```", flags=re.S | re.M)  # indented ones too


def chains(page: Path) -> list[tuple[int, list[tuple[int, str]]]]:
    """The page's blocks grouped into runs: a block and the blocks that continue it."""
    text = page.read_text()
    runs: list[tuple[int, list[tuple[int, str]]]] = []
    previous_end = 0
    for match in FENCE.finditer(text):
        line = text.count("\n", 0, match.start()) + 1
        between = text[previous_end:match.start()]
        before = [s.strip() for s in between.splitlines() if s.strip()]
        block = (line, textwrap.dedent(match.group(2)))
        if before and before[-1] == "-->" and (prelude := list(PRELUDE.finditer(between))):
            start = previous_end + prelude[-1].start(1)
            runs.append((line, [(text.count("\n", 0, start), prelude[-1].group(1)), block]))
        elif before and before[-1] == MARKER:
            if not runs:
                raise AssertionError(f"{page.name}:{line}: {MARKER} before the page's first block")
            runs[-1][1].append(block)
        else:
            runs.append((line, [block]))
        previous_end = match.end()
    return runs


def file_of(page: Path, line: int) -> str | None:
    """The file name a ``<!-- file: NAME -->`` line right above the fence at ``line`` gives."""
    above = [s.strip() for s in page.read_text().splitlines()[:line - 1] if s.strip()]
    match = FILE_MARKER.fullmatch(above[-1]) if above else None
    return match.group(1) if match else None


CASES = [(page, run) for page in PAGES for _, run in chains(page)]


@pytest.mark.parametrize("page, run", CASES, ids=[f"{p.name}:{run[0][0]}" for p, run in CASES])
def test_python_blocks_run(page, run, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "examples").symlink_to(ROOT / "examples")
    namespace: dict = {"__name__": "__docs__"}
    for line, source in run:
        if name := file_of(page, line):
            (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
            (tmp_path / name).write_text(source)
        # Padding keeps tracebacks pointing at the page's own line numbers.
        exec(compile("\n" * line + source, str(page), "exec"), namespace)


def test_the_marker_is_recognised(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("```python\na = 1\n```\n\nContinuing:\n\n<!-- continues -->\n\n```python\nb = a\n```\n\n"
                    "* a list item:\n\n  ```python\n  c = 2\n  ```\n")
    assert [[line for line, _ in run] for _, run in chains(page)] == [[1, 9], [15]]
    assert chains(page)[1][1][0][1] == "c = 2\n"


def test_a_prelude_runs_before_its_block(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("Intro.\n\n<!-- prelude: the reader's model\nmodel = 3\n-->\n\n```python\nout = model + 1\n```\n")
    [(line, run)] = chains(page)
    assert line == 7 and run == [(3, "model = 3\n"), (7, "out = model + 1\n")]
    namespace: dict = {}
    for number, source in run:
        exec(compile("\n" * number + source, str(page), "exec"), namespace)
    assert namespace["out"] == 4


def test_a_file_block_is_named(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("Save it:\n\n<!-- file: mod.py -->\n\n```python\nX = 1\n```\n\n```python\ny = 2\n```\n")
    assert [file_of(page, line) for _, run in chains(page) for line, _ in run] == ["mod.py", None]


GALLERY = ROOT / "docs" / "examples.md"
COMMAND = re.compile(r"^```bash\n(python examples/[^\n]+)\n```\s*\n```text\n(.*?)^```", flags=re.S | re.M)
NUMBER = re.compile(r"[-+−]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")
# The scripts that train: fewer iterations, and the test is slow. Their numbers change, not their lines.
SHORTER = {
    "few_shot_regression.py": ["--iterations", "10"],
    "sine_func_comparison.py": ["--iterations", "5"],
    "pilot_bench.py": ["data.train_limit=16", "data.test_limit=8", "data.size=[32,32]"],
}


def gallery() -> list[tuple[list[str], list[str]]]:
    """(argv, the lines shown) for every command of the examples gallery."""
    return [(shlex.split(command)[1:], output.splitlines()) for command, output in COMMAND.findall(GALLERY.read_text())]


def shape(lines: list[str]) -> list[str]:
    """The lines with every number replaced by #, and runs of blanks (padding) by one."""
    return [" ".join(NUMBER.sub("#", line).split()) for line in lines]


def test_every_example_script_is_in_the_gallery():
    text = GALLERY.read_text()
    assert [s.name for s in sorted((ROOT / "examples").glob("*.py")) if f"### `{s.name}`" not in text] == []
    shown = {Path(argv[0]).name for argv, _ in gallery()}
    # own_model.py is a module (a python block builds it); sine_tasks.py is what the sine scripts import.
    assert shown | {"own_model.py", "sine_tasks.py"} == {s.name for s in (ROOT / "examples").glob("*.py")}


GALLERY_CASES = [pytest.param(argv, shown, id=Path(argv[0]).name,
                              marks=[pytest.mark.slow] if Path(argv[0]).name in SHORTER else [])
                 for argv, shown in gallery()]


def run_example(argv: list[str], folder: Path) -> list[str]:
    """The lines ``python examples/...`` prints, run in this process from ``folder`` (given links to
    examples/ and docs/), with sys.path, sys.argv, the working folder and torch's threads restored."""
    import torch

    for name in ("examples", "docs"):
        if not (folder / name).exists():
            (folder / name).symlink_to(ROOT / name)
    path, args, cwd, threads = list(sys.path), list(sys.argv), os.getcwd(), torch.get_num_threads()
    out = io.StringIO()
    try:
        os.chdir(folder)
        sys.argv = list(argv)
        with contextlib.redirect_stdout(out):
            runpy.run_path(argv[0], run_name="__main__")
    finally:
        sys.path[:], sys.argv = path, args  # the sine scripts prepend examples/
        os.chdir(cwd)
        torch.set_num_threads(threads)  # the scripts take one thread
    return out.getvalue().splitlines()


@pytest.mark.parametrize("argv, shown", GALLERY_CASES)
def test_an_example_prints_what_the_gallery_shows(argv, shown, tmp_path):
    pytest.importorskip("torch")
    printed = run_example(argv + SHORTER.get(Path(argv[0]).name, []), tmp_path)
    cut = shown[-1:] == ["…"]
    expected = shape(shown[:-1] if cut else shown)
    got = shape(printed[:len(expected)] if cut else printed)
    assert got == expected, (f"{' '.join(argv)} printed (`python tests/test_docs.py` pastes the outputs of "
                             "the commands that train nothing):\n" + "\n".join(printed))


def test_a_gallery_output_compares_numbers_aside():
    shown = shape(["plain    trained in  75.2s", "m=+1.0%, s=24.3%, n_plug=>200 "])
    assert shown == shape(["plain    trained in 175.2s", "m=-1.5%, s=4.3%, n_plug=>3"])
    assert shown == ["plain trained in #s", "m=#%, s=#%, n_plug=>#"]


REPRODUCE = ROOT / "docs" / "howto" / "reproduce.md"


def run_commands(page: Path) -> list[tuple[str, list[str]]]:
    """(recipe, overrides) of every complete ``depth-recipes run`` line in the page's bash blocks,
    with the blocks' ``NAME='...'`` variables put in for ``"$NAME"``."""
    commands = []
    for block in re.findall(r"^```bash\n(.*?)^```", page.read_text(), flags=re.S | re.M):
        variables = dict(re.findall(r"^(\w+)='([^']*)'$", block, flags=re.M))
        for line in block.splitlines():
            if line.startswith("depth-recipes run ") and not line.rstrip().endswith("..."):
                for name, value in variables.items():
                    line = line.replace(f'"${name}"', shlex.quote(value))
                recipe, *rest = shlex.split(line)[2:]
                commands.append((recipe, [arg for arg in rest if "=" in arg and not arg.startswith("--")]))
    return commands


def test_the_paper_commands_resolve():
    """Each table's command on docs/howto/reproduce.md is a valid recipe and config (nothing trains)."""
    pytest.importorskip("timm")
    from depth_recipes.recipes import create_recipe

    commands = run_commands(REPRODUCE)
    assert len(commands) >= 8
    for recipe, overrides in commands:
        config = create_recipe(recipe, overrides=overrides).config
        assert config.data.options, f"depth-recipes run {recipe}: the datasets' folders are not passed"


def write_gallery() -> None:
    """Paste fresh outputs of the gallery's commands that train nothing (the scripts that read the
    archived grids) into docs/examples.md, keeping each cut output's length: after the grids or
    the statistics change, ``python tests/test_docs.py``."""

    def fresh(match: re.Match[str]) -> str:
        argv, shown = shlex.split(match.group(1))[1:], match.group(2).splitlines()
        if Path(argv[0]).name in SHORTER:
            return match.group(0)
        with tempfile.TemporaryDirectory() as folder:
            printed = run_example(argv, Path(folder))
        if shown[-1:] == ["…"]:
            printed = printed[:len(shown) - 1] + ["…"]
        return match.group(0).replace(match.group(2), "\n".join(printed) + "\n")

    GALLERY.write_text(COMMAND.sub(fresh, GALLERY.read_text()))


if __name__ == "__main__":
    write_gallery()
