"""Cameras for photos that come without them: COLMAP's structure from motion (``pycolmap``).

``pycolmap`` (PyPI wheels, BSD licence), the project's Python bindings of COLMAP. SIFT features, exhaustive
matching and incremental mapping with one shared pinhole camera (square pixels when K is unknown),
as one phone or one RGB-D camera filmed the views. When the incremental mapper leaves views out (it
grows the model from one pair and drops a view it cannot attach), the same matches go to COLMAP's
global mapper (GLOMAP), which solves for all the rotations, then all the positions, at once, and often
places those views too; the model that places more views is kept. When K is known it is held fixed;
else COLMAP estimates the focal length. Both mappers are seeded, but multi-threaded: the cameras of
the same photos still move a little between runs, and a borderline view may be placed or not.

COLMAP's frame is up to a scale: ``CameraEstimate.observations`` keep, for every view, the pixels
where its sparse 3D points land and their depth in that frame, so that a metric depth model can set
the scale (``metric_scale``).

Pixel convention: COLMAP puts the first pixel's centre at (0.5, 0.5), ours (``ghost.geometry``) at
(0, 0); the principal point moves by half a pixel each way.
"""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

INSTALL = "pip install pycolmap"
SEED = 0


@dataclass(frozen=True)
class CameraEstimate:
    """K (N, 3, 3) and world-to-camera poses (N, 4, 4) in COLMAP's unscaled frame, and per view the
    (u, v) pixels (M, 2) and depths (M,) of the sparse points it sees."""

    K: np.ndarray
    poses: np.ndarray
    observations: tuple[tuple[np.ndarray, np.ndarray], ...]


MAPPERS = ("auto", "incremental", "global")


def estimate_cameras(
    views: Sequence[np.ndarray], K: np.ndarray | None = None, *, mapper: str = "auto"
) -> CameraEstimate:
    """Every view's camera by structure from motion; ValueError when COLMAP cannot place them all.

    mapper: "incremental", "global" (GLOMAP), or "auto": incremental, then global when views are left out.
    """
    if mapper not in MAPPERS:
        raise ValueError(f"mapper must be one of {', '.join(MAPPERS)}, not {mapper!r}")
    try:
        import pycolmap
    except ImportError as error:
        raise ValueError(f"photos without poses need COLMAP for their cameras: {INSTALL}") from error
    import cv2

    h, w = views[0].shape[:2]
    with tempfile.TemporaryDirectory() as tmp, _quiet(pycolmap):
        tmp = Path(tmp)
        images = tmp / "images"
        images.mkdir()
        names = [f"{i:04d}.png" for i in range(len(views))]
        for name, view in zip(names, views, strict=True):
            bgr = (np.clip(view, 0, 1) * 255).round().astype(np.uint8)[..., ::-1]
            cv2.imwrite(str(images / name), bgr)
        reader = pycolmap.ImageReaderOptions()
        # Unknown, the camera has square pixels (one focal length): a separate fx and fy is one unknown more,
        # which the mappers let drift apart by up to 2x on a few views. Known, it is kept as it is.
        reader.camera_model = "SIMPLE_PINHOLE" if K is None else "PINHOLE"
        if K is not None:  # one known camera: COLMAP keeps it
            k = np.asarray(K, dtype=np.float64)[0]
            reader.camera_params = f"{k[0, 0]},{k[1, 1]},{k[0, 2] + 0.5},{k[1, 2] + 0.5}"
        database = tmp / "database.db"
        pycolmap.extract_features(database, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  device=pycolmap.Device.cpu)  # fmt: skip
        pycolmap.match_exhaustive(database)
        models = _map(pycolmap, database, images, tmp, mapper, fixed_camera=K is not None, views=len(views))
    if not models:
        raise ValueError("COLMAP could not reconstruct these photos: give their poses, or photos with more overlap")
    model = max(models, key=lambda m: m.num_reg_images())
    by_name = {image.name: image for image in model.images.values() if image.has_pose}
    lost = [i for i, name in enumerate(names) if name not in by_name]
    if lost:
        raise ValueError(
            f"COLMAP placed {len(names) - len(lost)} of {len(names)} photos; views {', '.join(map(str, lost))} "
            "could not be placed: give the poses, or photos that overlap more"
        )
    Ks, poses, observations = [], [], []
    for name in names:
        image = by_name[name]
        camera = model.cameras[image.camera_id]
        k = np.array(camera.calibration_matrix(), dtype=np.float64)
        k[:2, 2] -= 0.5
        pose = np.eye(4)
        pose[:3] = np.asarray(image.cam_from_world().matrix(), dtype=np.float64)
        Ks.append(k)
        poses.append(pose)
        observations.append(_observations(model, image, pose, w, h))
    return CameraEstimate(np.stack(Ks), np.stack(poses), tuple(observations))


@contextlib.contextmanager
def _quiet(pycolmap) -> Iterator[None]:
    """COLMAP's log (glog, on stderr: every step, and its own errors when a mapper gives up) only while it
    runs: this module's ValueErrors say what went wrong."""
    before = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = int(pycolmap.logging.FATAL)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = before


def _map(pycolmap, database: Path, images: Path, tmp: Path, mapper: str, *, fixed_camera: bool, views: int) -> list:
    """COLMAP's models of the matched photos: the incremental mapper's, then (for "auto", when it left
    views out) the global mapper's."""
    incremental = pycolmap.IncrementalPipelineOptions()
    incremental.random_seed = SEED
    glomap = pycolmap.GlobalPipelineOptions()
    glomap.random_seed = glomap.mapper.random_seed = SEED
    if fixed_camera:
        incremental.ba_refine_focal_length = False
        incremental.ba_refine_principal_point = False
        glomap.mapper.bundle_adjustment.refine_focal_length = False
    models = []
    if mapper != "global":
        models += pycolmap.incremental_mapping(database, images, tmp / "incremental", options=incremental).values()
    if mapper != "incremental" and max((m.num_reg_images() for m in models), default=0) < views:
        models += pycolmap.global_mapping(database, images, tmp / "global", options=glomap).values()
    return models


def _observations(model, image, pose: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    points = [p for p in image.points2D if p.has_point3D()]
    if not points:
        return np.zeros((0, 2)), np.zeros(0)
    uv = np.array([p.xy for p in points], dtype=np.float64) - 0.5
    world = np.array([model.points3D[p.point3D_id].xyz for p in points], dtype=np.float64)
    z = (world @ pose[:3, :3].T + pose[:3, 3])[:, 2]
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= width - 1) & (uv[:, 1] <= height - 1)
    return uv[inside], z[inside]


def metric_scale(estimate: CameraEstimate, depths: Sequence[np.ndarray]) -> float:
    """Metres per COLMAP unit: the median over all views' sparse points of the depth model's depth at the
    point's pixel divided by the point's COLMAP depth."""
    ratios = []
    for (uv, z), depth in zip(estimate.observations, depths, strict=True):
        u, v = np.round(uv).astype(int).T if len(uv) else (np.zeros(0, int), np.zeros(0, int))
        metric = depth[v, u]
        keep = np.isfinite(metric) & (metric > 0)
        ratios.append(metric[keep] / z[keep])
    ratios = np.concatenate(ratios)
    if ratios.size < 10:
        raise ValueError("COLMAP's sparse points are too few to give its cameras a metric scale")
    return float(np.median(ratios))
