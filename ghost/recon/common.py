"""What the multi-view reconstruction adapters share: setup errors, camera conventions, the way back.

Every adapter (vggt, da3, pi3, mapanything) is split as the depth adapters are
(``ghost.downstream.common``):

* ``preprocess_views(views, ...) -> (inputs, Letterbox)``: pure NumPy, our N views (one size, so one
  ``Letterbox`` for all) to the arrays the model expects;
* the model call (``Adapter.run``, the only code that needs torch and the package), which returns
  per-view NumPy arrays at the model's resolution (the letterbox's canvas);
* ``postprocess(outputs, letterbox, ...) -> Reconstruction``: pure NumPy, through
  ``to_reconstruction`` here.

Every adapter turns its model's output into the same three things per view, at the canvas: z-depth,
K (our pixel convention: integer pixel centres) and a world-to-camera OpenCV pose. The world points
are that depth back-projected through K and the pose at the input resolution (as VGGT recommends
over its point head), so points, K and poses always agree: a point projects back onto its own pixel.

Known cameras: a model that takes poses as input (DA3, Pi3X, MapAnything) answers in a frame of its
own, normalised. ``to_reconstruction(..., given_poses=...)`` then returns the caller's poses, with
the model's depth rescaled by the ratio of the two camera layouts' sizes (``pose_scale``), as Depth
Anything 3's own API does with its input extrinsics: the reconstruction is in the caller's frame
and units.
"""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

import numpy as np

from ghost import geometry
from ghost.downstream.common import Letterbox, find_weights, import_package
from ghost.recon.base import Reconstruction

RECON_FLAG = "--recon-weights PATH"


def find_recon_weights(path: str | Path | None, *, model: str, names: tuple[str, ...], get: str) -> Path:
    """``ghost.downstream.common.find_weights`` with the reconstruction flag and wording."""
    return find_weights(path, model=model, names=names, get=get, flag=RECON_FLAG, kind="reconstruction model")


def import_recon_package(module: str, *, model: str, install: str) -> ModuleType:
    """``ghost.downstream.common.import_package`` with the reconstruction wording."""
    return import_package(module, model=model, install=install, kind="reconstruction model")


# --- camera conventions -------------------------------------------------------------------------


def homogeneous(extrinsics: np.ndarray) -> np.ndarray:
    """(N, 3, 4) or (N, 4, 4) rigid transforms as (N, 4, 4) float64."""
    extrinsics = np.asarray(extrinsics, dtype=np.float64)
    if extrinsics.ndim != 3 or extrinsics.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(f"extrinsics must be (N, 3, 4) or (N, 4, 4), got {extrinsics.shape}")
    out = np.tile(np.eye(4), (len(extrinsics), 1, 1))
    out[:, :3, :] = extrinsics[:, :3, :]
    return out


def edge_to_centre_K(K: np.ndarray) -> np.ndarray:
    """(N, 3, 3) K with the principal point in image-edge units (centre W / 2) in ours ((W - 1) / 2)."""
    out = np.array(K, dtype=np.float64)
    out[..., 0, 2] -= 0.5
    out[..., 1, 2] -= 0.5
    return out


def centre_to_edge_K(K: np.ndarray) -> np.ndarray:
    """Our (N, 3, 3) K in image-edge units, for a model that puts pixel u's centre at u + 0.5."""
    out = np.array(K, dtype=np.float64)
    out[..., 0, 2] += 0.5
    out[..., 1, 2] += 0.5
    return out


def world_points(depth: np.ndarray, K: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(N, H, W, 3) float32 world points of z-depth maps (N, H, W) seen by cameras K (N, 3, 3) at
    world-to-camera ``poses`` (N, 4, 4); (0, 0, 0) where the depth is invalid (0, inf or NaN)."""
    depth = np.asarray(depth)
    poses = homogeneous(poses)
    out = np.zeros(depth.shape + (3,), dtype=np.float32)
    for i, (d, k, pose) in enumerate(zip(depth, np.asarray(K, dtype=np.float64), poses, strict=True)):
        world = geometry.camera_to_world(geometry.backproject(d, k), pose)
        valid = np.isfinite(d) & (d > 0)
        out[i][valid] = world[valid]
    return out


def camera_spread(poses: np.ndarray) -> float:
    """The RMS distance of the cameras' centres (of world-to-camera ``poses``) from their mean."""
    centres = geometry.camera_centres(homogeneous(poses))
    return float(np.sqrt(np.mean(np.sum((centres - centres.mean(axis=0)) ** 2, axis=1))))


def pose_scale(predicted: np.ndarray, given: np.ndarray, *, eps: float = 1e-9) -> float:
    """How much larger the ``given`` camera layout is than the ``predicted`` one (both world-to-camera):
    the factor that brings the model's depth to the given poses' units. 1 when either layout has no
    extent (one camera, or cameras that only rotate), where nothing fixes the scale."""
    spread_predicted, spread_given = camera_spread(predicted), camera_spread(given)
    if spread_predicted < eps or spread_given < eps:
        return 1.0
    return spread_given / spread_predicted


def fit_intrinsics(points: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """The pinhole K (3, 3) that best explains camera-frame points (H, W, 3), one per pixel.

    The principal point is the image centre ((W - 1) / 2, (H - 1) / 2, our convention); fx and fy are
    the least-squares fits of u - cx = fx x / z and v - cy = fy y / z over the valid pixels (z > 0).
    """
    points = np.asarray(points, dtype=np.float64)
    h, w = points.shape[:2]
    z = points[..., 2]
    keep = np.isfinite(points).all(axis=-1) & (z > 1e-12)
    if valid is not None:
        keep &= np.asarray(valid, dtype=bool)
    cx, cy = (w - 1) / 2, (h - 1) / 2
    if keep.sum() < 2:
        raise ValueError("cannot fit intrinsics: fewer than 2 pixels have a point in front of the camera")
    v, u = np.mgrid[0:h, 0:w]
    x, y = points[..., 0][keep] / z[keep], points[..., 1][keep] / z[keep]
    fx = float(np.sum(x * (u[keep] - cx)) / max(np.sum(x * x), 1e-12))
    fy = float(np.sum(y * (v[keep] - cy)) / max(np.sum(y * y), 1e-12))
    return geometry.intrinsics_matrix(fx, fy, cx, cy)


# --- back at the input resolution ---------------------------------------------------------------


def to_reconstruction(
    depth: np.ndarray,
    K: np.ndarray,
    poses: np.ndarray,
    letterbox: Letterbox,
    *,
    metric: bool,
    confidence: np.ndarray | None = None,
    given_K: np.ndarray | None = None,
    given_poses: np.ndarray | None = None,
) -> Reconstruction:
    """The model's per-view output at the canvas -> a Reconstruction at the input resolution.

    Args:
        depth: (N, ch, cw) z-depth at the model's resolution; 0, inf and NaN are invalid.
        K: (N, 3, 3) the model's intrinsics in canvas pixels, our convention (integer pixel centres).
        poses: (N, 3|4, 4) the model's world-to-camera OpenCV poses.
        letterbox: how the views became the canvas (padding dropped, cropped pixels invalid).
        confidence: (N, ch, cw) or None.
        given_K: (N, 3, 3) the caller's K (input pixels), returned instead of the model's.
        given_poses: (N, 4, 4) the caller's world-to-camera poses: returned instead of the model's, the
            depth rescaled by ``pose_scale`` to their units (for models that take the poses as input).
    """
    depth = np.stack([letterbox.depth_to_input(d) for d in np.asarray(depth)])
    K_input = np.stack([letterbox.K_to_input(k) for k in np.asarray(K, dtype=np.float64)])
    poses = homogeneous(poses)
    if given_poses is not None:
        depth = depth * np.float32(pose_scale(poses, given_poses))
        poses = homogeneous(given_poses)
    if given_K is not None:
        K_input = np.asarray(given_K, dtype=np.float64).copy()
    if confidence is not None:
        confidence = np.stack([letterbox.map_to_input(c) for c in np.asarray(confidence)]).astype(np.float32)
    return Reconstruction(
        points=world_points(depth, K_input, poses),
        poses=poses,
        K=K_input,
        confidence=confidence,
        metric=metric,
    )
