"""Every ```python block in README.md and docs/**/*.md runs, each in a fresh namespace.

A block that builds on the one above says so: the page states it in words, and the line right
before its fence (blank lines aside) is the marker ``<!-- continues -->``. Such a block runs
after the blocks it continues, in their namespace. A snippet that shows only the lines that
change in the reader's own loop is preceded by a prelude, an HTML comment that the page does not
render: ``<!-- prelude: what it stands for`` on its first line, then the code that makes the
reader's objects, then ``-->``; the test runs the prelude, then the block, in one namespace.
Blocks run in a temporary working folder. The archived grids (docs/grids/) hold no pages.
"""

import re
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted(p for p in (ROOT / "docs").rglob("*.md")
                                     if "grids" not in p.relative_to(ROOT / "docs").parts)]
MARKER = "<!-- continues -->"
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


CASES = [(page, run) for page in PAGES for _, run in chains(page)]


@pytest.mark.parametrize("page, run", CASES, ids=[f"{p.name}:{run[0][0]}" for p, run in CASES])
def test_python_blocks_run(page, run, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__docs__"}
    for line, source in run:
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
