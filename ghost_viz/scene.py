"""Depth maps -> point clouds and camera frustums in a tab's viser scene.

``build_clouds`` back-projects each depth map once per run (raw, GHOST and, where there is one, the
ground truth, all with the run's single K) onto a strided pixel grid that keeps at most
``MAX_CLOUD_POINTS`` points. ``style_cloud`` then applies the 3D panel's settings (colour, mask-only,
confidence, and the display budget of ``shown_points`` per cloud) without touching the geometry, so
moving a slider costs no back-projection, and ``draw_clouds`` puts the result in the scene in a row
along x, spaced by their extents (``ghost_viz.framing``) so that no two overlap, each with its camera
frustum drawn with the true vertical field of view, as a wireframe: an image plane would hide the near
part of the cloud it sits in front of.

The scene's frame is the OpenCV camera frame (x right, y down, z forward), with "up" set to -y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ghost import geometry
from ghost.visualize import colormap, to_uint8
from ghost_viz.framing import Box, auto_gap, box_of, bulk_sample, side_by_side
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


@dataclass(frozen=True)
class CloudNodes:
    """One cloud's viser handles: the frame it hangs from (at its camera), and what hangs from it."""

    frame: object
    points: object
    frustum: object
    label: object


@dataclass(frozen=True)
class SceneLayout:
    """What ``draw_clouds`` put in the scene, in world coordinates, for the camera presets and the tests."""

    nodes: dict[str, CloudNodes]
    drawn: dict[str, int]  # name -> points sent to the browser
    boxes: dict[str, Box]  # visible clouds: the box of the bulk of the points drawn
    samples: dict[str, np.ndarray]  # visible clouds: (<= 2000, 3) of the points drawn, inside their box
    glass: dict[str, np.ndarray]  # visible clouds with glass: (<= 2000, 3) of their points inside the mask
    labels: dict[str, np.ndarray]  # visible clouds: where the title sits
    gap: float  # metres between neighbouring clouds

    @property
    def frames(self) -> dict[str, object]:
        return {name: nodes.frame for name, nodes in self.nodes.items()}

    def view_points(self, *, frustums: bool) -> np.ndarray:
        """Points a camera must show to frame every visible cloud with its title (and its frustum)."""
        parts = list(self.samples.values()) + [p[None] for p in self.labels.values()]
        if frustums:
            parts += [np.array([[float(self.frames[n].position[0]), 0.0, 0.0]]) for n in self.boxes]
        return np.concatenate(parts) if parts else np.zeros((1, 3))

    def glass_points(self) -> np.ndarray | None:
        """Points of every visible cloud's glass region, or None when no cloud has any."""
        return np.concatenate(list(self.glass.values())) if self.glass else None


def _local_box(points: np.ndarray) -> Box:
    """The bulk of a cloud in its own frame; a point a metre ahead when nothing is drawn."""
    return box_of(points) or Box(np.array([-0.05, -0.05, 0.95]), np.array([0.05, 0.05, 1.05]))


def draw_clouds(scene, clouds: dict[str, Cloud], view: ViewSettings) -> SceneLayout:
    """Put the clouds in ``scene`` (a tab's ``client.scene``) in a row, ``view.gap`` apart, and say where.

    Each visible cloud stands beside the previous one by the extent of what is drawn, so no two overlap
    whatever their scales; its title sits above it. Nodes are reused by name, so a redraw replaces rather
    than accumulates (viser frees the old ones).
    """
    error_max = error_scale(clouds)
    styled = {name: style_cloud(clouds[name], view, error_max=error_max) for name in CLOUDS if name in clouds}
    local = {name: _local_box(points) for name, (points, _) in styled.items()}
    visible = {name: box for name, box in local.items() if view.show.get(name, True)}
    gap = auto_gap(visible) if view.gap is None else view.gap
    offsets = side_by_side(visible, gap)
    nodes, drawn, boxes, samples, glass, labels = {}, {}, {}, {}, {}, {}
    for name in CLOUDS:
        if name not in clouds:
            scene.remove_by_name(f"/clouds/{name}")  # a ground-truth cloud from the previous frame
            continue
        cloud, (points, colours), box = clouds[name], styled[name], local[name]
        dx = offsets.get(name, 0.0)
        frame = scene.add_frame(f"/clouds/{name}", show_axes=False, position=(dx, 0.0, 0.0), visible=name in visible)
        drawn[name] = int(len(points))
        if len(points) == 0:  # viser wants at least one point; an empty view is a valid answer
            points, colours = np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8)
        cloud_handle = scene.add_point_cloud(
            f"/clouds/{name}/points",
            points,
            colours,
            point_size=view.point_size,
            point_shape="rounded",
            point_shading="flat",
        )
        h, w = cloud.size
        depth = float(box.centre[2])
        frustum = scene.add_camera_frustum(
            f"/clouds/{name}/frustum",
            fov=vertical_fov(cloud.K, h),
            aspect=w / h,
            scale=0.15 * depth,
            color=(90, 90, 90),
            thickness=0.004 * depth,
            visible=view.frustums,
        )
        label = np.array([box.centre[0], box.lo[1] - 0.06 * max(box.size[1], 0.01), box.centre[2]])
        title = scene.add_label(f"/clouds/{name}/label", CLOUD_TITLES[name], position=tuple(label))
        nodes[name] = CloudNodes(frame, cloud_handle, frustum, title)
        if name in visible:
            shift = np.array([dx, 0.0, 0.0])
            boxes[name] = box.shifted(dx)
            samples[name] = bulk_sample(points, box) + shift
            labels[name] = label + shift
            in_mask = cloud.points[cloud.mask]
            glass_box = box_of(in_mask)
            if glass_box is not None:
                glass[name] = bulk_sample(in_mask, glass_box) + shift
    return SceneLayout(nodes, drawn, boxes, samples, glass, labels, gap)
