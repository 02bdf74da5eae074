"""The table model (one table, rendered to Markdown and HTML, any label), the figures (matplotlib's
object API: the user's pyplot state untouched) and the self-contained HTML report."""

from __future__ import annotations

import sys

import pytest
import torch

from depth_recipes.reporting import (
    comparison_table,
    depth_panels_figure,
    loss_curves_figure,
    metrics_table,
    write_html_report,
)

RUN = {"mae": 0.5, "abs_rel": 0.1, "rmse": 0.7, "delta1": 0.8, "delta2": 0.9, "delta3": 0.95}


def test_a_pipe_or_markup_in_a_label_stays_in_its_cell():
    table = metrics_table({"DSL | lr <1e-3>": [RUN], "+Meta": [RUN, {**RUN, "abs_rel": 0.2}]})
    markdown = table.to_markdown().splitlines()
    assert markdown[0] == "| method | MAE (m) ↓ | AbsRel ↓ | RMSE (m) ↓ | δ1 (%) ↑ | δ2 (%) ↑ | δ3 (%) ↑ |"
    assert markdown[1] == "|---|" + "---:|" * 6
    assert markdown[2].startswith("| DSL \\| lr <1e-3> | 0.500 |")
    assert markdown[3] == ("| +Meta | 0.500 ± 0.000 | 0.150 ± 0.071 | 0.700 ± 0.000 | 80.0 ± 0.0 | 90.0 ± 0.0 "
                           "| 95.0 ± 0.0 |")
    html = table.to_html()
    assert "<td>DSL | lr &lt;1e-3&gt;</td>" in html and html.count("<tr>") == 3 and html.count("<td>") == 14
    assert str(table) == table.to_markdown()


def test_comparison_rows_and_row_width():
    table = comparison_table({"DSL": [RUN], "+Meta": [{**RUN, "abs_rel": 0.09}]}, "+Meta", ["DSL"])
    assert table.rows[-1][:3] == ["+Meta vs DSL, Δ%", "+0.0%", "-10.0%"]
    with pytest.raises(ValueError, match="A row of 2 cells for a table of 7 columns"):
        table.add("x", "y")


def test_figures_leave_pyplot_alone(tmp_path):
    before = sys.modules.get("matplotlib.pyplot")
    curves = {"DSL": [{"stage": "supervised", "step": s, "loss": 1.0 / s} for s in range(1, 4)]}
    images, gts = torch.rand(2, 3, 8, 8), torch.rand(2, 1, 8, 8) + 0.5
    figures = [loss_curves_figure(curves),
               depth_panels_figure(images, gts, torch.ones(2, 1, 8, 8, dtype=torch.bool), {"DSL": gts * 1.1})]
    path = write_html_report(tmp_path / "report.html", "t | <b>", [
        ("Table", "text & more", metrics_table({"a|b": [RUN]})), *[(f"F{i}", "", f) for i, f in enumerate(figures)]])
    text = path.read_text()
    assert text.count("src='data:image/png;base64,") == 2 and "<td>a|b</td>" in text
    assert "<title>t | &lt;b&gt;</title>" in text and "text &amp; more" in text
    if before is None:  # no pyplot import came with the figures
        assert "matplotlib.pyplot" not in sys.modules
    else:
        assert before.get_fignums() == []
    assert not list(tmp_path.glob(".*.tmp"))
