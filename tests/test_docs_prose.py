"""The docs read as a product: no provenance and no process talk in README.md or docs/ prose.

Commit hashes, host names and the story of a particular run (its date and clock time, its exact
wall time, which machine ran it, which sitting) belong in CHANGELOG.md and in the archived grids'
own files (docs/grids/*/: machine.jsonl, the cells), which this test does not read. So does the
story of the project's own work: the machine it ran on ("this machine", "this CPU", "here" for
that machine, its load average), the session or round of work, and what was tried before. The
docs state what the code does and what was measured, with the measurement's hardware named.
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
    "the project's own machine": re.compile(
        r"\b(?:this|our|the project's|this project's|these) (?:own )?(?:machines?|CPUs?|hosts?|hardware)\b"
        r"|\bour (?:own )?(?:machines|hardware)\b|\bthe CPU available\b", re.I),
    '"here" for the machine': re.compile(
        r"\b(?:measured|measurable|installed|available|piloted|timed|builds?|built|ran|run|hub|GPU|CPU|"
        r"a step|as good|learns?(?: to the gates)?|spread measured) here\b"
        r"|\b(?:builds?|install(?:s|ed)?)\b(?:[^.;|]|\.\d){0,30}\bhere\b"
        r"|\bhere \((?:default|ours)\)|\|\s*here\s*(?:\(|\|)", re.I),
    "a load average": re.compile(r"\bload average|\buptime\b|\b\d+[–-]\d+ other processes|"
                                 r"shared by (?:about )?\w+ (?:other )?processes", re.I),
    "a session or round of work": re.compile(
        r"\bsessions?\b"
        r"|\b(?:this|previous|last|earlier|next|that|an earlier|the first|one|each) rounds?(?:'s)?\b(?! trip)"
        r"|\brounds? of (?:work|fixes|review)", re.I),
    "the history of the work": re.compile(r"\bwhat we tried\b|\bmachine time\b", re.I),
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
    "`pretrained=False`: no hub here",
    "not measured here: no GPU was available",
    "so it runs on this machine's CPU",
    "it costs about 1.5× per step on this CPU",
    "| | paper (§4.4, supplement F) | here (default) |",
    "twenty processes (load average 11–25), which is why the protocol is reduced",
    "ran 20–23 other processes' load at the time (`uptime`)",
    "which this CPU could not run 36 times in the session",
    "Our machines have no model hub",
    "The other grids are the previous round's",
    "does not build on Python 3.11 here",
    "timm 1.0.31, installed here",
    "all five within 0.94–1.09 × of each other (this machine's noise)",
    "## What we tried",
    "`constraints.txt` is for this project's own machines only",
    "not piloted for lack of machine time",
    "beyond this machine's budget",
    "the two of five encoders piloted that learn to the gates here",
    "on a reduced protocol that fitted the CPU available",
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
    "a `dcp.save`/`dcp.load` round trip; the meta step rounds once; float32 rounding only",
    "`FineGrainedTasks(loader, opt)` takes L from here; here with `meta_bsz = 1`",
    "It steps when you call it. Here it is once per inner step",
    "`python benchmarks/bench_trainer.py --rounds 4 --only supervised`",
    "print({name: round(r['depth_mae'], 3) for name in results})",
    "a 2-core x86_64 CPU (Intel Xeon), torch 2.14.1; measured on an NVIDIA H100",
    "the gain is not reproduced at this scale; Dynamo's `eager` backend here",
])
def test_it_leaves_ordinary_prose_alone(text):
    assert not findings(text)
