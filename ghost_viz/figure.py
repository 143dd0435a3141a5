"""The figure a paper takes: the layers, each depth map with its colour bar, the clouds in 3D, the metrics.

matplotlib lays it out, through its object API (no pyplot: no global state, no display), so that the
same figure is a PNG at any DPI or a PDF whose text, colour bars and table are vectors. Rows, top down:

1. the paper's Fig. 1 layers, with the object mask outlined on the photo and on the composite;
2. the depth maps, each on its own scale with its own colour bar, then the two error maps on one
   shared scale (``panels.depth_maps``);
3. each cloud rendered by the browser from a camera fitted to it, with an inset of its glass region;
4. the metrics, raw vs GHOST, and which mask and alignment they use.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import cv2
import numpy as np
from matplotlib import colormaps
from matplotlib.colors import Colormap
from matplotlib.figure import Figure

from ghost.visualize import OUTLINE_COLOUR, layer_captions, outlined_layer_images
from ghost_viz.panels import MAX_DPI, METRIC_ROWS, TITLES, depth_maps
from ghost_viz.state import CLOUD_TITLES, RunResult

FORMATS = ("png", "pdf")
WIDTH_IN = 16.0  # a two-column figure at full page width
FIGURE_METRICS = ("rmse", "rel", "delta_1.05", "delta_1.25", "normal_mean", "normal_within_11.25")
_OUTLINE = tuple(c / 255 for c in OUTLINE_COLOUR)


@dataclass(frozen=True)
class CloudRender:
    """One cloud as the browser drew it: from a camera fitted to the whole cloud, and to its glass."""

    view: np.ndarray  # (H, W, 3) uint8
    glass: np.ndarray | None  # (h, w, 3) uint8, or None when the mask is empty


def _shrink(image: np.ndarray, width_px: int) -> np.ndarray:
    """An image no wider than its cell prints (a 1280 px map in a 2 in cell at 300 DPI needs 600 px)."""
    h, w = image.shape[:2]
    if w <= width_px:
        return image
    size = (width_px, max(1, round(h * width_px / w)))
    interpolation = cv2.INTER_NEAREST if image.dtype != np.uint8 else cv2.INTER_AREA  # NaN must stay NaN
    return cv2.resize(image, size, interpolation=interpolation)


def _turbo() -> Colormap:
    return colormaps["turbo"].with_extremes(bad="black")  # black: no depth, as the app's maps show it


def _picture(ax, image: np.ndarray, title: str, *, fontsize: float = 9) -> None:
    ax.imshow(image, interpolation="lanczos" if image.dtype == np.uint8 else "nearest")
    ax.set_title(title, fontsize=fontsize, pad=3)
    ax.set_axis_off()


def _layers_row(sub, result: RunResult, width_px: int) -> None:
    pictures, captions = outlined_layer_images(result.layers), layer_captions(result.layers)
    axes = sub.subplots(1, len(pictures))
    for ax, (key, image) in zip(axes, pictures.items()):
        _picture(ax, _shrink(image, width_px), captions[key])


def _depth_row(sub, result: RunResult, width_px: int) -> None:
    maps = depth_maps(result)
    axes = np.atleast_1d(sub.subplots(1, len(maps)))
    error_images, error_axes = None, []
    for ax, (key, m) in zip(axes, maps.items()):
        image = ax.imshow(_shrink(m.values, width_px), cmap=_turbo(), vmin=m.lo, vmax=m.hi, interpolation="nearest")
        ax.set_title(TITLES[key], fontsize=9, pad=3)
        ax.set_axis_off()
        if key.startswith("depth"):
            bar = sub.colorbar(image, ax=ax, fraction=0.046, pad=0.02, location="bottom")
            bar.set_label("depth (m)", fontsize=8)
            bar.ax.tick_params(labelsize=7)
        else:
            error_images = image
            error_axes.append(ax)
    if error_images is not None:  # one bar under both error maps: they share a scale
        bar = sub.colorbar(error_images, ax=error_axes, fraction=0.046, pad=0.02, location="bottom")
        bar.set_label("|depth - ground truth| (m)", fontsize=8)
        bar.ax.tick_params(labelsize=7)


def _clouds_row(sub, renders: dict[str, CloudRender], width_px: int) -> None:
    axes = np.atleast_1d(sub.subplots(1, len(renders)))
    for ax, (name, render) in zip(axes, renders.items()):
        _picture(ax, _shrink(render.view, width_px), f"3D: {CLOUD_TITLES[name]}", fontsize=10)
        if render.glass is not None:
            inset = ax.inset_axes((0.64, 0.0, 0.36, 0.36))
            inset.imshow(_shrink(render.glass, width_px // 2), interpolation="lanczos")
            inset.set_xticks([])
            inset.set_yticks([])
            for spine in inset.spines.values():
                spine.set_edgecolor(_OUTLINE)
                spine.set_linewidth(1.5)
            inset.set_title("glass", fontsize=7, pad=1, color=_OUTLINE)


def _metrics_row(sub, result: RunResult) -> None:
    ax = sub.subplots()
    ax.set_axis_off()
    if not result.metrics:
        ax.text(0.5, 0.5, "No ground truth for this frame: no metrics.", ha="center", va="center", fontsize=10)
        return
    raw, ghost = result.metrics.get("raw", {}), result.metrics.get("ghost", {})
    titles = dict(METRIC_ROWS)
    rows = []
    for key in FIGURE_METRICS:
        a, b = raw.get(key, float("nan")), ghost.get(key, float("nan"))
        if np.isfinite(a) or np.isfinite(b):
            change = f"{100 * (b - a) / abs(a):+.1f} %" if np.isfinite(a) and np.isfinite(b) and a != 0 else ""
            rows.append([titles[key], f"{a:.3f}", f"{b:.3f}", change])
    table = ax.table(
        cellText=rows, colLabels=["metric", "raw", "GHOST", "change"], loc="center", cellLoc="center", colLoc="center"
    )
    table.auto_set_font_size(False)
    table.set_fontsize(9)
    table.scale(0.55, 1.25)
    ax.set_title(
        f"Inside the {result.metrics_mask} mask; depth alignment: {result.alignment}", fontsize=9, pad=2, y=1.0
    )


def build_figure(result: RunResult, renders: dict[str, CloudRender], *, dpi: int) -> Figure:
    """The figure, laid out for ``dpi`` (the pictures are resampled to what a cell prints at it)."""
    h, w = result.layers.input_size
    aspect = h / w
    n_maps = len(depth_maps(result))
    heights = [
        WIDTH_IN / 8 * aspect + 0.35,
        WIDTH_IN / max(n_maps, 3) * aspect + 0.9,
        WIDTH_IN / max(len(renders), 3) * 0.75 * 0.92 + 0.3 if renders else 0.01,
        0.35 + 0.25 * (len(FIGURE_METRICS) + 1) if result.metrics else 0.5,
    ]
    figure = Figure(figsize=(WIDTH_IN, sum(heights)), dpi=dpi, layout="constrained")
    rows = figure.subfigures(4, 1, height_ratios=heights)
    _layers_row(rows[0], result, round(WIDTH_IN / 8 * dpi))
    _depth_row(rows[1], result, round(WIDTH_IN / max(n_maps, 3) * dpi))
    if renders:
        _clouds_row(rows[2], renders, round(WIDTH_IN / max(len(renders), 3) * dpi))
    _metrics_row(rows[3], result)
    if not result.layers.trained:
        figure.suptitle("UNTRAINED WEIGHTS: random initialisation, outputs are meaningless", color="red", fontsize=11)
    return figure


def figure_bytes(result: RunResult, renders: dict[str, CloudRender], *, fmt: str = "png", dpi: int = 200) -> bytes:
    """The figure as PNG or PDF bytes; ``dpi`` sets the PNG's pixels and the resolution of a PDF's pictures."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown figure format {fmt!r}: use one of {', '.join(FORMATS)}")
    if not 50 <= dpi <= MAX_DPI:
        raise ValueError(f"a figure's DPI must lie in 50-{MAX_DPI}, not {dpi}")
    figure = build_figure(result, renders, dpi=dpi)
    buffer = io.BytesIO()
    figure.savefig(buffer, format=fmt, dpi=dpi, facecolor="white")
    return buffer.getvalue()
