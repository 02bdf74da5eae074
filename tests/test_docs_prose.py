"""The docs read as a product: no provenance in README.md or docs/ prose.

Commit hashes, host names and the story of a particular run (its date and clock time, its exact
wall time, which machine ran it, which sitting) belong in CHANGELOG.md and in the archived grids'
own files (docs/grids/*/: machine.jsonl, the cells), which this test does not read.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted(p for p in (ROOT / "docs").rglob("*.md")
                                     if "grids" not in p.relative_to(ROOT / "docs").parts)]

# A commit hash: 7-40 hex digits standing alone (not part of a longer word, a path, a number or
# a 64-digit sha256), with at least one digit and one letter a-f, so "deadbeef" or "1234567" pass.
HASH = re.compile(r"(?<![\w./#-])(?=[0-9a-f]*\d)(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}(?![\w/-]|\.\w)")
CLOCK = r"\b(?:[01]?\d|2[0-3]):[0-5]\d\b"
DATE = r"\b20\d\d-[01]\d-[0-3]\d\b"
PATTERNS = {
    "a commit hash": HASH,
    "a host name": re.compile(r"\b(?:vm|localhost)\b(?!\.)"),  # `hostname` here is "vm"
    "which host or machine ran it": re.compile(
        r"\b(?:this|that|another|other|which|a different) host\b|\b(?:the other|another|which) machine\b"
        r"|\bon (?:one|each) host\b|\bsitting", re.I),
    "a clock-time range of a run": re.compile(CLOCK + r"\s*(?:[–-]|to)\s*" + CLOCK),
    "a date next to a clock time": re.compile(DATE + r"[^.\n]{0,60}?" + CLOCK + "|" + CLOCK + r"[^.\n]{0,60}?" + DATE),
    "the exact wall time of a run": re.compile(r"\b\d+ min \d+ s\b|\b\d+ h \d+ min\b"),
}
# (page, text) pairs that are allowed: keep this short.
ALLOWED: set[tuple[str, str]] = set()


def findings(text: str, page: str = "") -> list[str]:
    """'line N: what: "match"' for every piece of provenance in ``text``."""
    found = []
    for number, line in enumerate(text.splitlines(), 1):
        for what, pattern in PATTERNS.items():
            for match in pattern.finditer(line):
                if not any(page == p and allowed in line for p, allowed in ALLOWED):
                    found.append(f"line {number}: {what}: {match.group(0)!r}")
    return found


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_no_provenance_in_the_prose(page):
    name = str(page.relative_to(ROOT))
    assert not findings(page.read_text(), name), f"{name}: move these to CHANGELOG.md:\n" + \
        "\n".join(findings(page.read_text(), name))


@pytest.mark.parametrize("text", [
    "the first cell ran at commit cbd6c71, 842 s on one thread",
    "the previous round's tables are in this page's git history (commit `c201c09`)",
    "seeds 0–2 at 6fa1344 and 05a98a2 (no code changed between them)",
    "from 01:35 to 07:37 on 2026-12-20 with breaks between sittings",
    "seeds 2–4 ran 22:04–23:13 on the project's machine",
    "On 2026-12-19 at 22:04 the grid resumed",
    "on another host in an earlier sitting the same seed failed",
    "rerun on this host it reproduces the table bit for bit",
    "`time make demo`: 6 min 54 s",
    "made for this grid on vm, one thread",
])
def test_it_flags_provenance(text):
    assert findings(text)


@pytest.mark.parametrize("text", [
    "sha256 `29ee8cc5147943d9ccae5d61a2c0f2b6a7738e75a78ee70472f8957365ac0e5e`",
    "lr 1e-3, α = 3e-3, deviations of 1.5e-08 and 3.0e-08; a deadbeef or 1234567 here",
    "one host sync per meta step; `vmap` over the tasks; the machine's 2 cores",
    "`make demo` takes about 7 minutes; AbsRel +2.4 % [−1.9, +8.1]",
    "ReptileOptimizer / plain SGD 1.072 | `bench_meta_step.py` | 2 cores, one thread | 2026-12-21",
    "NYUv2's Eigen crop (rows 45:471, cols 41:601) and a #1f4e79 colour, docs/grids/bench_table1/",
])
def test_it_leaves_ordinary_prose_alone(text):
    assert not findings(text)
