"""Where things go in the 3D view: clouds side by side, and cameras fitted to what they should show.

Pure functions on boxes and poses in the scene's frame, the OpenCV camera frame of the photo (x right,
y down, z forward). A pose follows viser's camera convention: ``wxyz`` is the rotation whose columns are
the camera's right, down and forward axes in the world, as in OpenCV.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# The default view looks at the clouds from above, behind and to the left of the photo's camera, so that a
# back-projected depth map reads as a surface rather than as the flat photo it looks like head-on.
AZIMUTH_DEG = 25.0
ELEVATION_DEG = 30.0
# The bulk of a cloud: the quantiles that bound it, so that a few flying pixels do not set the layout.
BOX_QUANTILES = (0.005, 0.995)


@dataclass(frozen=True)
class Box:
    """An axis-aligned box, ``lo`` and ``hi`` of shape (3,)."""

    lo: np.ndarray
    hi: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        return (self.lo + self.hi) / 2

    @property
    def size(self) -> np.ndarray:
        return self.hi - self.lo

    def shifted(self, dx: float) -> Box:
        offset = np.array([dx, 0.0, 0.0])
        return Box(self.lo + offset, self.hi + offset)


def box_of(points: np.ndarray, quantiles: tuple[float, float] = BOX_QUANTILES) -> Box | None:
    """The box holding the bulk of ``points`` (N, 3), or None without finite points."""
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) == 0:
        return None
    lo, hi = np.quantile(points, quantiles, axis=0)
    return Box(np.asarray(lo, float), np.asarray(hi, float))


def bulk_sample(points: np.ndarray, box: Box, count: int = 2000) -> np.ndarray:
    """At most ``count`` of ``points`` (N, 3) inside ``box``, evenly spread: what a fitted camera must show."""
    inside = points[np.all((points >= box.lo) & (points <= box.hi), axis=1)]
    if len(inside) <= count:
        return inside
    return inside[np.linspace(0, len(inside) - 1, count).round().astype(np.int64)]


def side_by_side(boxes: dict[str, Box], gap: float) -> dict[str, float]:
    """x offset of each box (in the given order) so that they stand in a row ``gap`` apart, centred on 0."""
    offsets, cursor = {}, 0.0
    for name, box in boxes.items():
        offsets[name] = cursor - box.lo[0]
        cursor += box.size[0] + gap
    middle = (cursor - gap) / 2
    return {name: dx - middle for name, dx in offsets.items()}


def auto_gap(boxes: dict[str, Box]) -> float:
    """The gap the layout starts with: a fifth of the widest box, in centimetres."""
    if not boxes:
        return 0.1
    return float(round(max(0.2 * max(b.size[0] for b in boxes.values()), 0.01), 2))


def oblique_direction(azimuth_deg: float = AZIMUTH_DEG, elevation_deg: float = ELEVATION_DEG) -> np.ndarray:
    """The unit direction a camera looks along: the photo's forward (+z) turned right and down (y is down)."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.sin(a) * math.cos(e), math.sin(e), math.cos(a) * math.cos(e)])


@dataclass(frozen=True)
class CameraPose:
    position: np.ndarray  # (3,)
    look_at: np.ndarray  # (3,)
    rotation: np.ndarray  # (3, 3), columns: right, down, forward

    @property
    def wxyz(self) -> np.ndarray:
        """The rotation as a unit quaternion (w, x, y, z), as viser's camera and get_render take it."""
        from scipy.spatial.transform import Rotation

        x, y, z, w = Rotation.from_matrix(self.rotation).as_quat()
        return np.array([w, x, y, z])


def look_rotation(forward: np.ndarray) -> np.ndarray:
    """Columns right, down, forward of a camera looking along ``forward`` with the scene's -y kept up."""
    forward = forward / np.linalg.norm(forward)
    down = np.array([0.0, 1.0, 0.0]) - forward[1] * forward
    if np.linalg.norm(down) < 1e-6:  # looking straight up or down: any right will do
        down = np.array([0.0, 0.0, 1.0]) - forward[2] * forward
    down /= np.linalg.norm(down)
    return np.stack([np.cross(down, forward), down, forward], axis=1)


def _distance(q: np.ndarray, rotation: np.ndarray, tan_x: float, tan_y: float) -> float:
    """How far back along the view a camera aimed at the origin must stand to see every point q (N, 3)."""
    right, down, forward = rotation.T
    # A point is seen at depth q.forward + t; it fits when |q.right| <= tan_x * depth, and so for y.
    needed = np.maximum(np.abs(q @ right) / tan_x, np.abs(q @ down) / tan_y) - q @ forward
    size = float(np.ptp(q, axis=0).max()) or 1.0
    return max(float(needed.max()), float(-(q @ forward).min()) + 0.05 * size, 1e-3)  # and all in front


def fit_camera(
    points: np.ndarray, *, direction: np.ndarray, fov_y: float, aspect: float, margin: float = 0.9
) -> CameraPose:
    """The camera looking along ``direction`` at ``points`` (N, 3) from as near as shows them all.

    Every point lands inside ``margin`` of the image's half-width and half-height, for a vertical field of
    view ``fov_y`` (radians) and ``aspect`` = width / height. Perspective makes the near side of an oblique
    view look larger, so the aim moves across the view until the points' image is centred.
    """
    rotation = look_rotation(np.asarray(direction, float))
    right, down, forward = rotation.T
    tan_y = math.tan(fov_y / 2) * margin
    tan_x = tan_y * aspect
    centre = (points.min(axis=0) + points.max(axis=0)) / 2
    for _ in range(3):
        q = points - centre
        t = _distance(q, rotation, tan_x, tan_y)
        depth = q @ forward + t
        x, y = (q @ right) / (depth * tan_x), (q @ down) / (depth * tan_y)
        # An offset u of the image's middle, in units of the half-size, is u * tan * t across the view.
        centre = centre + right * (x.max() + x.min()) / 2 * tan_x * t + down * (y.max() + y.min()) / 2 * tan_y * t
    t = _distance(points - centre, rotation, tan_x, tan_y)
    return CameraPose(position=centre - t * forward, look_at=centre, rotation=rotation)


def project_ndc(points: np.ndarray, pose: CameraPose, *, fov_y: float, aspect: float) -> np.ndarray:
    """(N, 3) world points -> (N, 3): x and y in [-1, 1] inside the image, and the depth along the view."""
    local = (points - pose.position) @ pose.rotation
    depth = local[:, 2]
    tan_y = math.tan(fov_y / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = local[:, 0] / (depth * tan_y * aspect)
        y = local[:, 1] / (depth * tan_y)
    return np.stack([x, y, depth], axis=1)
