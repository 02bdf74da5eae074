"""The forest plot at the top of docs/results.md, from the archived grids (docs/grids/*/results.csv)::

    python examples/forest_plot.py [GRIDS_FOLDER] [OUT.png]

Defaults: docs/grids and docs/results_forest.png. Each row is a comparison's mean paired Δ AbsRel
(% of the baseline) with its 95 % paired-t interval, computed as the grids' tables.md compute
their Δ cells (depth_recipes.ablate.forest), the paper's Δ marked beside it; it prints the rows too.
"""

from __future__ import annotations

import sys
from pathlib import Path

from depth_recipes.ablate.forest import forest_figure, results_rows

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str]) -> None:
    grids = Path(argv[0]) if argv else ROOT / "docs" / "grids"
    out = Path(argv[1]) if len(argv) > 1 else ROOT / "docs" / "results_forest.png"
    panels = results_rows(grids)
    for title, rows in panels.items():
        print(title)
        for row in rows:
            paper = "" if row.paper is None else f"  (paper {row.paper:+.1f}%)"
            print(f"  {row.group}, {row.label}: {row.text}{paper}")
    forest_figure(panels).savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(sys.argv[1:])
