"""The paper's own numbers that our comparisons are read against (its Δ beside ours)."""

from __future__ import annotations

__all__ = ["PAPER_ABS_REL", "paper_change"]

# The paper's AbsRel, (baseline, treated), as docs/results.md quotes them: Table 1 (ConvNeXt-base,
# meta-only against DSL) and Tables 2-3 (ConvNeXt-base, +Meta against DSL), by (train, test).
PAPER_ABS_REL: dict[str, dict[tuple[str, str], tuple[float, float]]] = {
    "table1": {("synthetic/replica", "synthetic/va"): (0.538, 0.430),
               ("synthetic/hm3d", "synthetic/va"): (0.456, 0.369)},
    "tables23": {("synthetic/hm3d", "synthetic/va"): (0.176, 0.163),
                 ("synthetic/hm3d", "synthetic/nyu"): (0.208, 0.199),
                 ("synthetic/hm3d", "synthetic/replica"): (0.134, 0.117)},
}
"""The paper's AbsRel as (baseline, treated), by table (`table1`, `tables23`) and (train, test) pair:
the marks the forest plot draws beside our Δ."""


def paper_change(baseline: float, treated: float) -> float:
    """The paper's Δ in % of its baseline, as ours is stated."""
    return 100.0 * (treated - baseline) / baseline
