"""Depth maps -> point clouds and camera frustums in a tab's viser scene.

``build_clouds`` back-projects each depth map once per run (raw, GHOST and, where there is one, the
ground truth, all with the run's single K) onto a strided pixel grid that keeps at most
``MAX_CLOUD_POINTS`` points. ``style_cloud`` then applies the 3D panel's settings (colour, mask-only,
confidence, and the display budget of ``shown_points`` per cloud) without touching the geometry, so
moving a slider costs no back-projection, and ``draw_clouds`` puts the result in the scene, side by
side along x, each with its camera frustum drawn with the true vertical field of view, as a wireframe:
an image plane would hide the near part of the cloud it sits in front of.

The scene's frame is the OpenCV camera frame (x right, y down, z forward), with "up" set to -y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ghost import geometry
from ghost.visualize import colormap, to_uint8
from ghost_viz.state import CLOUD_TITLES, CLOUDS, RunResult, ViewSettings

MAX_CLOUD_POINTS = 320_000  # a 640x480 photo keeps every pixel; 1280x720 keeps every second one
MASK_COLOUR = np.array([255, 40, 200], np.uint8)


@dataclass(frozen=True)
class Cloud:
    """One back-projected depth map on a strided grid; per-point arrays share their first axis."""

    name: str  # "raw", "ghost", "gt"
    points: np.ndarray  # (N, 3) float32, camera frame
    rgb: np.ndarray  # (N, 3) uint8: the image this depth came from
    mask: np.ndarray  # (N,) bool: the run's object mask
    error: np.ndarray | None  # (N,) |depth - gt| in metres (NaN where gt is invalid), or None
    confidence: np.ndarray | None  # (N,) larger = more certain, or None
    K: np.ndarray
    size: tuple[int, int]  # (H, W) of the depth map
    stride: int


def grid_stride(size: tuple[int, int], max_points: int = MAX_CLOUD_POINTS) -> int:
    """The smallest pixel stride that keeps at most ``max_points`` points of an (H, W) map."""
    h, w = size
    stride = 1
    while math.ceil(h / stride) * math.ceil(w / stride) > max_points:
        stride += 1
    return stride


def build_clouds(result: RunResult, *, max_points: int = MAX_CLOUD_POINTS) -> tuple[dict[str, Cloud], list[str]]:
    """The run's clouds by name and notes (e.g. that the clouds were thinned)."""
    layers, K, gt = result.layers, result.K, result.gt_depth
    h, w = layers.input_size
    stride = grid_stride((h, w), max_points)
    notes = (
        []
        if stride == 1
        else [f"clouds thinned to one pixel in {stride}x{stride} (at most {max_points:,} points each)"]
    )
    grid = np.s_[::stride, ::stride]
    painted = result.sample.opaque_rgb  # the ground-truth cloud wears the painted photo where there is one
    images = {"raw": layers.rgb, "ghost": layers.composite, "gt": painted if painted is not None else layers.rgb}
    maps = {name: result.depths[name].depth for name in ("raw", "ghost")}
    if gt is not None:
        maps["gt"] = gt
    mask = layers.mask if result.sample.mask is None else result.sample.mask
    clouds = {}
    for name, depth in maps.items():
        points = geometry.backproject(depth, K)[grid]
        d = depth[grid]
        valid = np.isfinite(d) & (d > 0)
        error = None
        if gt is not None and name != "gt":
            g = gt[grid]
            error = np.where(g > 0, np.abs(d - g), np.nan)[valid].astype(np.float32)
        confidence = None
        if name in result.depths and result.depths[name].confidence is not None:
            confidence = result.depths[name].confidence[grid][valid]
        elif name == "ghost" and layers.confidence.any():
            # GHOST's own certainty: DAF-Net's concentration inside the mask; outside it nothing is repainted.
            kappa = np.where(layers.mask, layers.confidence, np.inf)[grid]
            confidence = kappa[valid]
        clouds[name] = Cloud(
            name=name,
            points=np.ascontiguousarray(points[valid], np.float32),
            rgb=to_uint8(images[name][grid])[valid],
            mask=mask[grid][valid],
            error=error,
            confidence=confidence,
            K=K,
            size=(h, w),
            stride=stride,
        )
    return clouds, notes


def error_scale(clouds: dict[str, Cloud]) -> float:
    """One colour scale (metres) for every cloud's depth error: the 98th percentile of all errors."""
    errors = [c.error[np.isfinite(c.error)] for c in clouds.values() if c.error is not None]
    errors = [e for e in errors if e.size]
    return float(np.percentile(np.concatenate(errors), 98)) if errors else 0.0


def style_cloud(cloud: Cloud, view: ViewSettings, *, error_max: float) -> tuple[np.ndarray, np.ndarray]:
    """(points (M, 3), colours (M, 3) uint8) after the colour mode, mask-only and confidence filters."""
    keep = np.ones(len(cloud.points), bool)
    if view.mask_only:
        keep &= cloud.mask
    if view.min_confidence > 0 and cloud.confidence is not None:
        finite = np.isfinite(cloud.confidence)
        if finite.any():
            threshold = np.percentile(cloud.confidence[finite], view.min_confidence)
            keep &= ~finite | (cloud.confidence >= threshold)
    if view.color_by == "depth error" and cloud.error is not None and error_max > 0:
        colours = colormap(cloud.error[:, None], vmin=0.0, vmax=error_max, valid=np.isfinite(cloud.error[:, None]))[
            :, 0
        ]
    elif view.color_by == "mask":
        grey = cloud.rgb.mean(axis=1, keepdims=True).astype(np.uint8) // 2 + 64
        colours = np.where(cloud.mask[:, None], MASK_COLOUR, np.repeat(grey, 3, axis=1))
    else:
        colours = cloud.rgb
    index = np.flatnonzero(keep)
    if len(index) > view.shown_points:  # evenly spaced over the grid: the cloud thins, it is not cropped
        index = index[np.linspace(0, len(index) - 1, max(view.shown_points, 1)).round().astype(np.int64)]
    return cloud.points[index], np.ascontiguousarray(colours[index], np.uint8)


def vertical_fov(K: np.ndarray, height: int) -> float:
    """viser's frustum takes the vertical field of view (radians) of an (H, ...) image with intrinsics K."""
    return 2.0 * math.atan2(height / 2.0, float(K[1, 1]))


def cloud_offsets(names: list[str], spacing: float) -> dict[str, float]:
    """x offset of each visible cloud's camera, centred on 0."""
    return {name: (i - (len(names) - 1) / 2) * spacing for i, name in enumerate(names)}


def draw_clouds(scene, clouds: dict[str, Cloud], view: ViewSettings) -> tuple[dict[str, object], dict[str, int]]:
    """Put the clouds in ``scene`` (a tab's ``client.scene``); returns ({name: frame handle}, {name: points drawn}).

    Nodes are reused by name, so a redraw replaces rather than accumulates (viser frees the old ones).
    """
    error_max = error_scale(clouds)
    order = [name for name in CLOUDS if name in clouds]
    offsets = cloud_offsets(order, view.spacing)
    frames, drawn = {}, {}
    for name in CLOUDS:
        if name not in clouds:
            scene.remove_by_name(f"/clouds/{name}")  # a ground-truth cloud from the previous frame
            continue
        cloud = clouds[name]
        points, colours = style_cloud(cloud, view, error_max=error_max)
        visible = view.show.get(name, True)
        frames[name] = scene.add_frame(
            f"/clouds/{name}", show_axes=False, position=(offsets[name], 0.0, 0.0), visible=visible
        )
        if len(points) == 0:  # viser wants at least one point; an empty view is a valid answer
            points, colours = np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8)
        scene.add_point_cloud(
            f"/clouds/{name}/points",
            points,
            colours,
            point_size=view.point_size,
            point_shape="rounded",
            point_shading="flat",
        )
        h, w = cloud.size
        depth = np.median(cloud.points[:, 2]) if len(cloud.points) else 1.0
        scene.add_camera_frustum(
            f"/clouds/{name}/frustum",
            fov=vertical_fov(cloud.K, h),
            aspect=w / h,
            scale=0.15 * float(depth),
            color=(90, 90, 90),
            thickness=0.004 * float(depth),
            visible=view.frustums,
        )
        scene.add_label(f"/clouds/{name}/label", CLOUD_TITLES[name], position=(0.0, -0.12 * float(depth), 0.0))
        drawn[name] = int(len(points))
    return frames, drawn


def auto_spacing(clouds: dict[str, Cloud]) -> float:
    """Distance between the clouds' cameras that keeps the clouds apart: 1.1 x the raw cloud's width."""
    cloud = clouds.get("raw") or next(iter(clouds.values()), None)
    if cloud is None or len(cloud.points) < 2:
        return 0.6
    lo, hi = np.percentile(cloud.points[:, 0], [1, 99])
    return float(round(max(1.1 * (hi - lo), 0.05), 2))


def scene_centre(clouds: dict[str, Cloud]) -> float:
    """Median depth of the raw cloud (where the camera should look)."""
    cloud = clouds.get("raw") or next(iter(clouds.values()), None)
    return float(np.median(cloud.points[:, 2])) if cloud is not None and len(cloud.points) else 1.0
