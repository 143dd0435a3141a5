"""The figure of ``ghost eval-recon``: a sequence's ground truth beside each reconstruction, as in Fig. 4.

Each panel shows one cloud, aligned onto the truth, from the sequence's middle camera lifted a little:
the scene's points in grey, the objects' points coloured by their distance to the true objects'
surface (the accuracy term of Table 4), on one colour scale for every panel.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ghost.data.sequence import Sequence, view_region

PANEL_POINTS = 40_000  # per panel and kind: enough to read a shape, few enough to draw in a second


def write_reconstruction_figure(
    path: str | Path,
    sequence: Sequence,
    reconstructions: dict,
    model: str,
    *,
    threshold: float = 0.01,
) -> Path:
    """Write the PNG; ``reconstructions`` maps a row ("raw", "ghost", ...) to (Reconstruction, Similarity)."""
    from matplotlib.figure import Figure
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    objects = np.stack([view_region(view, "objects") & (view.depth > 0) for view in sequence.views])
    truth_objects = sequence.world_points(region="objects")
    truth_tree = cKDTree(truth_objects)
    panels = [("ground truth", sequence.world_points(region="scene"), truth_objects, None)]
    for row, (reconstruction, alignment) in reconstructions.items():
        inside = alignment.apply(reconstruction.cloud(objects))
        distance = truth_tree.query(inside)[0] if len(inside) else np.zeros(0)
        label = {"raw": f"{model}, raw", "ghost": f"{model} + GHOST"}.get(row, f"{model}, {row}")
        panels.append((label, alignment.apply(reconstruction.cloud()), inside, distance))

    figure = Figure(figsize=(4.2 * len(panels), 4.6), dpi=150, layout="constrained")
    centre = np.median(truth_objects, axis=0)
    radius = max(float(np.percentile(np.linalg.norm(truth_objects - centre, axis=1), 98)) * 1.6, 0.05)
    elevation, azimuth = _view_angles(sequence, centre)
    scale = 2 * threshold
    for i, (label, scene, inside, distance) in enumerate(panels):
        axes = figure.add_subplot(1, len(panels), i + 1, projection="3d")
        near = scene[np.linalg.norm(scene - centre, axis=1) < 1.5 * radius]
        near = _subsample(near, rng)
        axes.scatter(*near.T, s=0.3, c="0.75", linewidths=0, depthshade=False)
        keep = rng.permutation(len(inside))[:PANEL_POINTS]
        if distance is None:  # the truth itself: one colour
            axes.scatter(*inside[keep].T, s=0.6, c="tab:blue", linewidths=0, depthshade=False)
        else:
            drawn = axes.scatter(*inside[keep].T, s=0.6, c=distance[keep], cmap="magma_r", vmin=0, vmax=scale,
                                 linewidths=0, depthshade=False)  # fmt: skip
        for axis, c in zip("xyz", centre, strict=True):
            getattr(axes, f"set_{axis}lim")(c - radius, c + radius)
        axes.set_box_aspect((1, 1, 1))
        axes.view_init(elev=elevation, azim=azimuth)
        axes.set_axis_off()
        axes.set_title(label, fontsize=11)
    if len(panels) > 1:
        bar = figure.colorbar(drawn, ax=figure.axes, shrink=0.6, pad=0.02)
        bar.set_label("distance to the true surface (m)")
    figure.suptitle(f"{sequence.name}: {len(sequence)} views, objects coloured by accuracy", fontsize=12)
    path = Path(path)
    figure.savefig(path)
    return path


def _subsample(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return points[rng.permutation(len(points))[:PANEL_POINTS]]


def _view_angles(sequence: Sequence, centre: np.ndarray) -> tuple[float, float]:
    """matplotlib's elevation and azimuth (degrees) of the middle camera seen from ``centre``, 10 deg higher."""
    camera = sequence.camera_centres()[len(sequence) // 2] - centre
    elevation = np.degrees(np.arctan2(camera[2], np.hypot(camera[0], camera[1])))
    azimuth = np.degrees(np.arctan2(camera[1], camera[0]))
    return float(min(elevation + 10, 80)), float(azimuth)
