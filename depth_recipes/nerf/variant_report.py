"""``report.html`` of a NeRF folder: the variants' table and test-view renders beside the truth."""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

from torch import Tensor

from ..files import atomic_write_text
from .supervision import true_distance

__all__ = ["write_report", "COLUMNS"]

# (key, header, format)
COLUMNS = (("psnr", "PSNR (dB) ↑", "{:.2f}"), ("ssim", "SSIM ↑", "{:.4f}"), ("depth_mae", "depth MAE (m) ↓", "{:.3f}"),
           ("depth_rmse", "depth RMSE (m) ↓", "{:.3f}"), ("supervised_fraction", "rays supervised", "{:.1%}"),
           ("source_mae", "d* MAE on train views (m)", "{:.3f}"), ("steps", "steps", "{:d}"),
           ("train_seconds", "train time (s)", "{:.0f}"))
"""The report table's columns: (results key, header, format)."""


def _png(figure) -> str:
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=90, bbox_inches="tight")
    plt.close(figure)
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def _view_figure(view: dict, renders: dict[str, tuple[Tensor, Tensor]], index: int):
    """Rows colour, ray distance, |distance error|; columns the truth then each variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = true_distance(view)
    valid = view["valid"][0]
    columns = ["ground truth", *renders]
    figure, axes = plt.subplots(3, len(columns), figsize=(2.2 * len(columns) + 0.8, 6.6), squeeze=False)
    low, high = float(truth[valid].min()), float(truth[valid].max())
    error_max = max((float((d[index] - truth).abs()[valid].quantile(0.99)) for _, d in renders.values()), default=1.0)
    depth_image = error_image = None
    for c, name in enumerate(columns):
        color, distance = (view["image"], truth) if c == 0 else (renders[name][0][index], renders[name][1][index])
        axes[0, c].imshow(color.permute(1, 2, 0).clamp(0, 1).numpy())
        axes[0, c].set_title(name, fontsize=9)
        depth_image = axes[1, c].imshow(distance.numpy(), cmap="magma_r", vmin=low, vmax=high)
        if c:
            error_image = axes[2, c].imshow((distance - truth).abs().masked_fill(~valid, 0).numpy(), cmap="viridis",
                                            vmin=0, vmax=max(error_max, 1e-3))
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    axes[2, 0].axis("off")
    axes[0, 0].set_ylabel("colour")
    axes[1, 0].set_ylabel("ray distance")
    axes[2, 1].set_ylabel("|error|")
    figure.colorbar(depth_image, ax=list(axes[1]), label="distance (m)", fraction=0.02)
    if error_image is not None:
        figure.colorbar(error_image, ax=list(axes[2]), label="|error| (m)", fraction=0.02)
    return figure


def _supervision_figure(view: dict, targets: dict[str, tuple[Tensor, Tensor]]):
    """Each source's d* on one training view, masked rays in grey."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = view["image"].shape[-2:]
    truth = true_distance(view)
    figure, axes = plt.subplots(1, len(targets) + 1, figsize=(2.2 * (len(targets) + 1) + 0.8, 2.4), squeeze=False)
    axes[0, 0].imshow(view["image"].permute(1, 2, 0).numpy())
    axes[0, 0].set_title("training view", fontsize=9)
    cmap = matplotlib.colormaps["magma_r"].with_extremes(bad="0.6")
    image = None
    for ax, (name, (distance, mask)) in zip(axes[0, 1:], targets.items(), strict=True):
        shown = distance.reshape(h, w).masked_fill(~mask.reshape(h, w), float("nan"))
        image = ax.imshow(shown.numpy(), cmap=cmap, vmin=float(truth.min()), vmax=float(truth.max()))
        ax.set_title(f"d*: {name}", fontsize=9)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    if image is not None:
        figure.colorbar(image, ax=list(axes[0]), label="distance (m); grey: masked", fraction=0.02)
    return figure


def _table(results: dict[str, dict]) -> str:
    rows = ["<tr><th>variant</th>" + "".join(f"<th>{html.escape(h)}</th>" for _, h, _ in COLUMNS) + "</tr>"]
    for name, metrics in results.items():
        cells = "".join(f"<td>{'–' if metrics.get(k) is None else f.format(metrics[k])}</td>"
                        for k, _, f in COLUMNS)
        rows.append(f"<tr><td>{html.escape(name)}</td>{cells}</tr>")
    return "<table>" + "".join(rows) + "</table>"


def write_report(path: str | Path, scene: str, settings: dict, results: dict[str, dict],
                 renders: dict[str, tuple[Tensor, Tensor]], test_views: list[dict],
                 supervision: tuple[dict, dict[str, tuple[Tensor, Tensor]]] | None = None,
                 views_shown: int = 3) -> Path:
    """Write `report.html` at `path`: the variants' metrics table (`COLUMNS`), the settings, the depth
    supervision of the first training view (when given), and up to `views_shown` test views rendered by
    each variant beside the truth. Returns the path.
    """
    parts = [f"<h1>NeRF on {html.escape(scene)}</h1>",
             "<p>Metrics on the held-out test views: PSNR and SSIM of colour, the error of rendered "
             "distance along the ray against the renderer's.</p>", _table(results),
             f"<details><summary>settings</summary><pre>{html.escape(str(settings))}</pre></details>"]
    if supervision is not None and supervision[1]:
        parts += ["<h2>Depth supervision (first training view)</h2>",
                  f"<img alt='supervision' src='data:image/png;base64,{_png(_supervision_figure(*supervision))}'>"]
    for i in range(min(views_shown, len(test_views))):
        figure = _view_figure(test_views[i], renders, i)
        parts += [f"<h2>Test view {i}</h2>", f"<img alt='test view {i}' src='data:image/png;base64,{_png(figure)}'>"]
    style = ("body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}img{max-width:100%}")
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>NeRF {html.escape(scene)}</title>"
            f"<style>{style}</style></head><body>{''.join(parts)}</body></html>")
    return atomic_write_text(path, page)
