"""The multi-view mode's 3D scene: each reconstruction, and the ground truth, as a cloud with its cameras.

Each cloud is shown in the OpenCV frame of its first camera (x right, y down, z forward), the frame the
single-photo clouds use, so that ``ghost_viz.framing`` lays the clouds out side by side and fits the
oblique view exactly as it does for one photo. With ground truth, the reconstructions are first taken
onto it by ``score_reconstruction``'s alignment, and every cloud is then in the ground truth's first
camera: the three are the same scene, side by side. Without, each stands in its own first camera.

Every camera is drawn as a frustum holding its view's image (the photo, or GHOST's image for the GHOST
reconstruction). A cloud's box for the layout includes its cameras, so no frustum reaches a neighbour.
Clouds hang from ``/multiview``, the single-photo clouds from ``/clouds``: the tab shows one mode at a
time by hiding the other's root.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ghost import geometry
from ghost.data.sequence import Sequence
from ghost.visualize import to_uint8
from ghost_viz.framing import Box, auto_gap, box_of, bulk_sample, side_by_side
from ghost_viz.multiview_data import ROW_TITLES, MultiViewResult
from ghost_viz.scene import MASK_COLOUR
from ghost_viz.state import CLOUDS, ViewSettings

ROOT = "/multiview"
FRUSTUM_IMAGE_WIDTH = 128  # px of the image a frustum holds: 12 views x 3 clouds stay small on the wire
FRUSTUM_COLOURS = {"raw": (90, 90, 90), "ghost": (30, 110, 190), "gt": (40, 150, 60)}


@dataclass(frozen=True)
class Cameras:
    """N cameras in a cloud's display frame."""

    rotations: np.ndarray  # (N, 3, 3) camera-to-display: columns right, down, forward
    positions: np.ndarray  # (N, 3)
    K: np.ndarray  # (N, 3, 3)
    size: tuple[int, int]  # (H, W) of the views
    images: tuple[np.ndarray, ...]  # (h, w, 3) uint8 thumbnails, one per camera

    def __len__(self) -> int:
        return len(self.positions)


@dataclass(frozen=True)
class SceneCloud:
    """One cloud in its display frame; per-point arrays share their first axis."""

    name: str  # "raw", "ghost", "gt"
    title: str
    points: np.ndarray  # (M, 3) float32
    colours: np.ndarray  # (M, 3) uint8
    objects: np.ndarray | None  # (M,) bool: the objects' pixels, by the views' true masks, else by GHOST's
    cameras: Cameras


def transform(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """(M, 3) points through a (4, 4) transform."""
    return np.asarray(points, np.float64) @ matrix[:3, :3].T + matrix[:3, 3]


def display_matrix(display: np.ndarray, alignment=None) -> np.ndarray:
    """(4, 4): reconstruction world -> display, the ``alignment`` (a Similarity) first when given."""
    return display @ (alignment.matrix() if alignment is not None else np.eye(4))


def cameras_in(poses: np.ndarray, K: np.ndarray, size: tuple[int, int], images, matrix: np.ndarray) -> Cameras:
    """The cameras of world-to-camera ``poses`` (N, 4, 4) seen through ``matrix`` (world -> display,
    possibly with a scale)."""
    scale = float(np.cbrt(np.linalg.det(matrix[:3, :3])))
    rotation = matrix[:3, :3] / scale
    to_world = geometry.invert_rigid(poses)
    positions = transform(to_world[:, :3, 3], matrix)
    rotations = np.einsum("ij,njk->nik", rotation, to_world[:, :3, :3])
    return Cameras(rotations, positions, np.asarray(K, np.float64), size, tuple(_thumb(i) for i in images))


def _thumb(image: np.ndarray) -> np.ndarray:
    image = to_uint8(image)
    h, w = image.shape[:2]
    if w <= FRUSTUM_IMAGE_WIDTH:
        return image
    size = (FRUSTUM_IMAGE_WIDTH, max(1, round(h * FRUSTUM_IMAGE_WIDTH / w)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def _objects(sequence: Sequence) -> np.ndarray | None:
    """(N, H, W) bool masks of every view, or None when a view has none."""
    if any(v.mask is None for v in sequence.views):
        return None
    return np.stack([v.mask for v in sequence.views])


def reconstruction_cloud(result: MultiViewResult, row: str, *, aligned: bool) -> SceneCloud:
    """A row's reconstruction: in the ground truth's first camera when ``aligned`` (and aligned onto
    it), else in its own first camera."""
    recon, sequence = result.reconstructions[row], result.sequence
    alignment = result.alignments.get(row) if aligned and result.alignments else None
    display = sequence.poses[0] if alignment is not None else recon.poses[0]
    matrix = display_matrix(np.asarray(display, np.float64), alignment)
    valid = recon.valid
    images = result.images(row)
    # The true masks where the views have them; else the glass GHOST found (uploaded photos).
    masks = _objects(sequence)
    if masks is None and result.masks is not None:
        masks = np.stack(result.masks)
    return SceneCloud(
        name=row,
        title=f"{'GHOST' if row == 'ghost' else 'raw'}: {result.model}",
        points=transform(recon.points[valid], matrix).astype(np.float32),
        colours=to_uint8(np.stack(images))[valid],
        objects=None if masks is None else masks[valid],
        cameras=cameras_in(recon.poses, recon.K, sequence.size, images, matrix),
    )


def truth_cloud(sequence: Sequence) -> SceneCloud:
    """The true surface every view sees (``world_points("scene")``), in the first camera, objects marked."""
    points = sequence.world_points(region="scene")
    keep = [v.depth > 0 for v in sequence.views]  # world_points' pixels, in its order
    colours = np.concatenate([to_uint8(v.rgb)[k] for v, k in zip(sequence.views, keep, strict=True)])
    masks = _objects(sequence)
    objects = None if masks is None else np.concatenate([m[k] for m, k in zip(masks, keep, strict=True)])
    if len(colours) != len(points):  # world_points chose other pixels: grey, rather than wrong colours
        colours, objects = np.full((len(points), 3), 160, np.uint8), None
    display = np.asarray(sequence.poses[0], np.float64)
    return SceneCloud(
        name="gt",
        title=ROW_TITLES["gt"],
        points=transform(points, display).astype(np.float32),
        colours=colours,
        objects=objects,
        cameras=cameras_in(sequence.poses, sequence.K, sequence.size, [v.rgb for v in sequence.views], display),
    )


def scene_clouds(result: MultiViewResult, truth: SceneCloud | None = None) -> dict[str, SceneCloud]:
    """Raw, GHOST and (with ground truth) the truth, ``truth`` when it is already built; the
    reconstructions aligned onto the truth once the alignments are known."""
    aligned = result.alignments is not None
    clouds = {row: reconstruction_cloud(result, row, aligned=aligned) for row in ("raw", "ghost")}
    if result.input.has_truth:
        clouds["gt"] = truth if truth is not None else truth_cloud(result.sequence)
    return clouds


def export_bytes(result: MultiViewResult, row: str, fmt: str) -> bytes:
    """Every valid pixel of a row's reconstruction as .ply or .glb, in the frame it is shown in (the
    ground truth's first camera once aligned, else its own first camera: OpenCV, as
    ``geometry.save_point_cloud`` expects)."""
    if fmt not in ("ply", "glb"):
        raise ValueError(f"unknown point-cloud format {fmt!r}")
    cloud = reconstruction_cloud(result, row, aligned=result.alignments is not None)
    with tempfile.TemporaryDirectory(prefix="ghost-viz-") as folder:
        return geometry.save_point_cloud(Path(folder) / f"cloud.{fmt}", cloud.points, cloud.colours).read_bytes()


# --- drawing ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MultiViewLayout:
    """What ``draw_multiview`` put in the scene, in world coordinates (camera presets and tests)."""

    frames: dict[str, object]  # name -> the cloud's frame handle
    points: dict[str, object]  # name -> its point-cloud handle
    frustums: dict[str, list[object]]  # name -> its camera frustums' handles
    drawn: dict[str, int]  # points sent to the browser
    boxes: dict[str, Box]  # visible clouds: the bulk of the points and the cameras, shifted into place
    samples: dict[str, np.ndarray]  # visible clouds: (<= 2000, 3) of the points and every camera
    glass: dict[str, np.ndarray]  # visible clouds with objects: (<= 2000, 3) of their objects' points
    labels: dict[str, np.ndarray]
    gap: float

    def view_points(self) -> np.ndarray:
        parts = list(self.samples.values()) + [p[None] for p in self.labels.values()]
        return np.concatenate(parts) if parts else np.zeros((1, 3))

    def glass_points(self) -> np.ndarray | None:
        return np.concatenate(list(self.glass.values())) if self.glass else None


def bulk_box(cloud: SceneCloud) -> Box | None:
    """The box of the bulk of a cloud's points (every 4th point is enough for its quantiles)."""
    return box_of(cloud.points[::4])


def frustum_scale(cloud: SceneCloud, bulk: Box | None) -> float:
    """A frustum's size: a tenth of the cameras' median distance to the middle of the cloud's ``bulk``."""
    middle = bulk.centre if bulk is not None else np.zeros(3)
    distance = float(np.median(np.linalg.norm(cloud.cameras.positions - middle, axis=1))) if len(cloud.cameras) else 0
    return max(0.1 * distance, 0.005)


def cloud_box(cloud: SceneCloud, bulk: Box | None, frustum: float) -> Box:
    """The ``bulk`` of the points, grown to hold every camera and its frustum."""
    box = bulk or Box(np.full(3, -0.05), np.full(3, 0.05))
    if len(cloud.cameras):
        box = Box(
            np.minimum(box.lo, cloud.cameras.positions.min(axis=0) - frustum),
            np.maximum(box.hi, cloud.cameras.positions.max(axis=0) + frustum),
        )
    return box


def style(cloud: SceneCloud, view: ViewSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(points, colours, objects) thinned evenly to the display budget; the objects of the ground truth
    (of every cloud, with "Colour by: mask") in the mask colour."""
    index = np.arange(len(cloud.points))
    if len(index) > view.shown_points:
        index = index[np.linspace(0, len(index) - 1, max(view.shown_points, 1)).round().astype(np.int64)]
    points, colours = cloud.points[index], cloud.colours[index].copy()
    objects = cloud.objects[index] if cloud.objects is not None else None
    if view.color_by == "mask":
        grey = colours.mean(axis=1, keepdims=True).astype(np.uint8) // 2 + 64
        colours = np.repeat(grey, 3, axis=1)
    if objects is not None and (cloud.name == "gt" or view.color_by == "mask"):
        colours[objects] = MASK_COLOUR
    return points, np.ascontiguousarray(colours), objects


def draw_multiview(scene, clouds: dict[str, SceneCloud], view: ViewSettings) -> MultiViewLayout:
    """Put ``clouds`` under ``/multiview`` in a row (``view.gap`` apart, or ``framing.auto_gap``), each
    with its frustums and title; ``view.show`` hides a cloud, ``view.frustums`` the frustums."""
    bulks = {name: bulk_box(c) for name, c in clouds.items()}
    scales = {name: frustum_scale(c, bulks[name]) for name, c in clouds.items()}
    boxes = {name: cloud_box(c, bulks[name], scales[name]) for name, c in clouds.items()}
    shown = {name: box for name, box in boxes.items() if view.show.get(name, True)}
    gap = auto_gap(shown) if view.gap is None else view.gap
    offsets = side_by_side(shown, gap)
    layout = MultiViewLayout({}, {}, {}, {}, {}, {}, {}, {}, gap)
    for name in CLOUDS:
        scene.remove_by_name(f"{ROOT}/{name}")  # also its cameras, however many the last draw had
        if name not in clouds:
            continue
        cloud, dx = clouds[name], offsets.get(name, 0.0)
        points, colours, objects = style(cloud, view)
        layout.frames[name] = scene.add_frame(
            f"{ROOT}/{name}", show_axes=False, position=(dx, 0.0, 0.0), visible=name in shown
        )
        layout.drawn[name] = len(points)
        shown_points = points if len(points) else np.zeros((1, 3), np.float32)
        layout.points[name] = scene.add_point_cloud(
            f"{ROOT}/{name}/points", shown_points, colours if len(points) else np.zeros((1, 3), np.uint8),
            point_size=view.point_size, point_shape="rounded", point_shading="flat",
        )  # fmt: skip
        layout.frustums[name] = _draw_cameras(scene, name, cloud.cameras, scales[name], view.frustums)
        box = boxes[name]
        label = np.array([box.centre[0], box.lo[1] - 0.06 * max(box.size[1], 0.01), box.centre[2]])
        scene.add_label(f"{ROOT}/{name}/label", cloud.title, position=tuple(label))
        if name in shown:
            shift = np.array([dx, 0.0, 0.0])
            layout.boxes[name] = box.shifted(dx)
            bulk = bulks[name]
            sample = bulk_sample(points, bulk) if bulk is not None else np.zeros((0, 3))
            layout.samples[name] = np.concatenate([sample, cloud.cameras.positions]) + shift
            layout.labels[name] = label + shift
            if objects is not None and objects.any():
                inside = points[objects]
                layout.glass[name] = bulk_sample(inside, box_of(inside)) + shift
    return layout


def _draw_cameras(scene, name: str, cameras: Cameras, scale: float, visible: bool) -> list[object]:
    from viser import transforms

    h, w = cameras.size
    handles = []
    for i in range(len(cameras)):
        handles.append(
            scene.add_camera_frustum(
                f"{ROOT}/{name}/cameras/{i:03d}",
                fov=2.0 * math.atan2(h / 2.0, float(cameras.K[i][1, 1])),
                aspect=w / h,
                scale=scale,
                thickness=0.02 * scale,
                color=FRUSTUM_COLOURS[name],
                image=cameras.images[i],
                format="jpeg",
                jpeg_quality=80,
                wxyz=transforms.SO3.from_matrix(cameras.rotations[i]).wxyz,
                position=cameras.positions[i],
                visible=visible,
            )
        )
    return handles
