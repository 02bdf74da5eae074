"""Ablation grids: ``depth-recipes ablate GRID.yaml --out DIR`` (docs/ablation.md).

A grid file names methods (recipes with presets, overrides, variants, compute matching),
encoders, training sets, test sets and seeds; the cells are their cross product, plus any
explicit ``cells``. Each cell is one run folder ``DIR/cells/<method>__<encoder>__<train>__seed<N>``
trained by its own process (``--workers N`` local processes, or one Ray task each with
``--backend ray``); a cell writes only into its folder, and the driver collects the folders
into ``results.csv``, ``tables.md`` and ``report.html``.

| Module        | What it holds                                                              |
|---------------|----------------------------------------------------------------------------|
| `schema`      | the grid file's structured configs, `parse_grid`, `load_grid`              |
| `backends`    | `run_cell_process` and the local (thread pool) and Ray backends over it    |
| `cell`        | the cell process's entry point (not imported here: `python -m` runs it)    |
| `status`      | `status.json` and `grid.yaml`                                              |
| `collect`     | the finished cells and `results.csv`                                       |
| `tables`      | `tables.md`; `compare_methods` computes every Δ% cell                      |
| `grid_report` | `report.html`                                                              |
| `forest`      | the forest plot of paired Δ AbsRel with intervals                          |
| `runner`      | `run_grid` and `collect`                                                   |
"""

from .backends import CellOutcome, LocalBackend, RayBackend, cell_command, run_cell_process
from .collect import METRIC_COLUMNS, RESULT_COLUMNS, finished_results, write_results_csv
from .grid_report import write_report
from .runner import EXIT_CELLS_FAILED, EXIT_UNREADABLE, AblationResult, collect, run_grid
from .schema import Cell, CellSpec, CompareSpec, Grid, GridError, GridSpec, Method, MethodSpec, load_grid, parse_grid
from .tables import ablation_table, compare_methods, delta_table, grid_tables, write_tables

__all__ = ["GridError", "GridSpec", "MethodSpec", "CellSpec", "CompareSpec", "Method", "Cell", "Grid", "load_grid",
           "parse_grid", "CellOutcome", "AblationResult", "EXIT_CELLS_FAILED", "EXIT_UNREADABLE", "LocalBackend",
           "RayBackend", "cell_command", "run_cell_process", "run_grid", "collect", "finished_results",
           "write_results_csv", "write_tables", "write_report", "grid_tables", "ablation_table", "delta_table",
           "compare_methods", "RESULT_COLUMNS", "METRIC_COLUMNS"]
