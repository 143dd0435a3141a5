"""Camera geometry as pure NumPy functions: intrinsics, back-projection, normals, alignment, export.

Aligning a multi-view reconstruction (Sim(3) by Umeyama, then ICP) is here too; its ICP is open3d's.

Conventions (the project's, see ``ghost.layers``): the OpenCV camera frame (x right, y down,
z forward); depth is z-depth in metres with 0 = invalid; ``K`` is a float64 (3, 3) matrix for the
image it belongs to; pixel (u, v) = (column, row) and integer coordinates are pixel *centres*, so
the image spans [-0.5, W - 0.5] and its centre is ((W - 1) / 2, (H - 1) / 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

AlignMode = Literal["scale_shift", "scale"]


# --- intrinsics -------------------------------------------------------------------------------


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) float64 pinhole matrix."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def intrinsics_from_fov(width: int, height: int, fov_x: float, fov_y: float | None = None) -> np.ndarray:
    """K from the full horizontal (and vertical) field of view in radians, principal point at the centre.

    fx = (W / 2) / tan(fov_x / 2) (the FOV spans the image edge to edge), fy likewise from fov_y, or
    fy = fx (square pixels) when fov_y is None. The centre is ((W - 1) / 2, (H - 1) / 2) in the
    pixel-centre convention, which is where a renderer's optical axis meets the film.
    """
    fx = (width / 2) / math.tan(fov_x / 2)
    fy = fx if fov_y is None else (height / 2) / math.tan(fov_y / 2)
    return intrinsics_matrix(fx, fy, (width - 1) / 2, (height - 1) / 2)


FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)


def intrinsics_from_35mm(width: int, height: int, focal_35mm: float) -> np.ndarray:
    """K from a focal length in 35 mm equivalent (EXIF FocalLengthIn35mmFilm), square pixels, centred.

    The equivalent focal length is defined on the diagonal: it is the focal length that gives a
    36x24 mm frame the photo's diagonal field of view, so f in pixels = f35 / 43.27 mm * the
    photo's diagonal in pixels, whatever its aspect or orientation.
    """
    f = focal_35mm / FULL_FRAME_DIAGONAL_MM * math.hypot(width, height)
    return intrinsics_matrix(f, f, (width - 1) / 2, (height - 1) / 2)


def intrinsics_from_yaml(path: str | Path, *, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """K from a ClearGrasp ``camera_intrinsics.yaml`` (keys fx, fy, cx, cy, optional xres, yres).

    With ``image_size=(H, W)`` different from the file's (yres, xres), K is rescaled to that size.
    """
    import yaml

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        values = yaml.safe_load(path.read_text())
        K = intrinsics_matrix(*(float(values[k]) for k in ("fx", "fy", "cx", "cy")))
    except Exception as error:
        raise ValueError(f"cannot read fx, fy, cx, cy from {path}: {error}") from error
    if image_size is not None and "xres" in values and "yres" in values:
        h, w = image_size
        K = scale_intrinsics(K, w / float(values["xres"]), h / float(values["yres"]))
    return K


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K for the image resized by (sx, sy) = (W' / W, H' / H).

    Pixel centres map as u' = (u + 0.5) sx - 0.5 (what cv2.resize does), hence the 0.5 terms.
    """
    out = np.array(K, dtype=np.float64)
    out[0] *= sx
    out[1] *= sy
    out[0, 2] += 0.5 * sx - 0.5
    out[1, 2] += 0.5 * sy - 0.5
    out[2] = (0.0, 0.0, 1.0)
    return out


def crop_intrinsics(K: np.ndarray, top: int, left: int) -> np.ndarray:
    """K for the image cropped with its top-left corner at pixel (left, top)."""
    out = np.array(K, dtype=np.float64)
    out[0, 2] -= left
    out[1, 2] -= top
    return out


def flip_intrinsics(K: np.ndarray, width: int) -> np.ndarray:
    """K for the image mirrored left-right: u' = W - 1 - u moves cx to W - 1 - cx.

    (The mirrored camera is a reflection of the scene, so normals' x and points' x change sign.)
    """
    out = np.array(K, dtype=np.float64)
    out[0, 2] = width - 1 - out[0, 2]
    return out


# --- rigid poses (world-to-camera, OpenCV camera) -------------------------------------------


def invert_rigid(poses: np.ndarray) -> np.ndarray:
    """The inverses (N, 4, 4) of rigid transforms (N, 3|4, 4): camera-to-world <-> world-to-camera."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(f"rigid transforms must be (N, 3, 4) or (N, 4, 4), got {poses.shape}")
    rotation, translation = poses[:, :3, :3], poses[:, :3, 3]
    out = np.tile(np.eye(4), (len(poses), 1, 1))
    out[:, :3, :3] = rotation.transpose(0, 2, 1)
    out[:, :3, 3] = -np.einsum("nji,nj->ni", rotation, translation)
    return out


def camera_centres(poses: np.ndarray) -> np.ndarray:
    """(N, 3) optical centres of world-to-camera poses (N, 3|4, 4): -R^T t."""
    return invert_rigid(poses)[:, :3, 3]


def camera_to_world(points: np.ndarray, world_to_camera: np.ndarray) -> np.ndarray:
    """Camera points (..., 3) of one view into the world frame: R^T (x - t)."""
    pose = np.asarray(world_to_camera, dtype=np.float64)
    rotation, translation = pose[:3, :3], pose[:3, 3]
    return (np.asarray(points, dtype=np.float64) - translation) @ rotation


# --- back-projection --------------------------------------------------------------------------


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Points (H, W, 3) float32 in the camera frame from z-depth (H, W); invalid depth gives (0, 0, 0)."""
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T  # z = 1 on each ray
    z = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)
    return (rays * z[..., None]).astype(np.float32)


def project(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (..., 2) and z-depth (...) of points (..., 3); uv is NaN where z <= 0."""
    points = np.asarray(points, dtype=np.float64)
    uvw = points @ np.asarray(K, dtype=np.float64).T
    z = points[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[..., :2] / uvw[..., 2:3]
    uv[z <= 0] = np.nan
    return uv, z


def point_cloud(
    depth: np.ndarray, K: np.ndarray, *, mask: np.ndarray | None = None, rgb: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """The valid pixels of a depth map as points (N, 3), with their colours (N, 3) when rgb is given."""
    points = backproject(depth, K)
    keep = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        keep &= np.asarray(mask, dtype=bool)
    return points[keep], (None if rgb is None else np.asarray(rgb, dtype=np.float32)[keep])


def normal_baseline(height: int, width: int) -> int:
    """Pixels between neighbours for normals from depth, for an (H, W) map: max(1, round(min(H, W) / 128)).

    2 px at 256 x 192, 6 px at 1280 x 720: the baseline at which the ground-truth depth of synth-v1 and
    of ClearGrasp's real frames best reproduces their stored normals. ``ghost eval`` and the app both
    use it, so one frame scores the same in the table and in the browser.
    """
    return max(1, round(min(height, width) / 128))


def normals_from_depth(depth: np.ndarray, K: np.ndarray, *, baseline: int = 1) -> np.ndarray:
    """Unit normals (H, W, 3) of the back-projected surface, 0 where they cannot be formed.

    n = (P[v + b] - P[v - b]) x (P[u + b] - P[u - b]) for a baseline of b pixels, falling back to a
    one-sided difference where a neighbour is invalid or outside the image. The sign is chosen to face
    the camera (n . P < 0); metrics treat normals as unoriented anyway. Float16 depth (EXR) is
    quantised in steps of ~0.25 mm at 0.5 m, so use a baseline of several pixels on such data.
    """
    if baseline < 1:
        raise ValueError(f"baseline must be >= 1 pixel, got {baseline}")
    points = backproject(depth, K).astype(np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    du, ok_u = _difference(points, valid, baseline, axis=1)
    dv, ok_v = _difference(points, valid, baseline, axis=0)
    normals = np.cross(dv, du)  # (y down) x (x right) = -z: towards the camera for a fronto-parallel plane
    norm = np.linalg.norm(normals, axis=-1, keepdims=True)
    ok = valid & ok_u & ok_v & (norm[..., 0] > 0)
    normals = normals / np.where(norm > 0, norm, 1.0)
    normals *= np.where(np.sum(normals * points, axis=-1, keepdims=True) > 0, -1.0, 1.0)
    return np.where(ok[..., None], normals, 0.0).astype(np.float32)


def _difference(points: np.ndarray, valid: np.ndarray, b: int, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Central difference of points along an image axis with a b-pixel step, one-sided where needed."""
    n = points.shape[axis]
    index = np.arange(n)
    fwd, bwd = np.minimum(index + b, n - 1), np.maximum(index - b, 0)
    shape = (1, n) if axis == 1 else (n, 1)
    has_f = np.take(valid, fwd, axis=axis) & (fwd != index).reshape(shape)
    has_b = np.take(valid, bwd, axis=axis) & (bwd != index).reshape(shape)
    p_f = np.where(has_f[..., None], np.take(points, fwd, axis=axis), points)
    p_b = np.where(has_b[..., None], np.take(points, bwd, axis=axis), points)
    return p_f - p_b, has_f | has_b


def point_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    """Unoriented unit normals (N, 3) of a point cloud: the least-variance axis of each point's k neighbours."""
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    k = min(k, len(points))
    if k < 3:
        return np.zeros_like(points)  # a plane needs three points; zero normals score 90 degrees
    _, neighbours = cKDTree(points).query(points, k=k)
    local = points[neighbours] - points[neighbours].mean(axis=1, keepdims=True)
    _, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))
    return vectors[:, :, 0]  # eigh sorts eigenvalues ascending


# --- alignment --------------------------------------------------------------------------------


def align_depth(
    pred: np.ndarray,
    gt: np.ndarray,
    valid: np.ndarray,
    *,
    mode: AlignMode = "scale_shift",
    robust: bool = False,
) -> tuple[np.ndarray, float, float]:
    """Fit gt ~ scale * pred + shift over ``valid`` and return (aligned (H, W), scale, shift).

    The fit uses the pixels where ``valid`` holds, gt > 0 and pred > 0 (0 = invalid in both).
    Least squares: ``scale_shift`` solves min sum (s p + t - g)^2; ``scale`` solves min sum (s p - g)^2,
    s = sum(p g) / sum(p p), t = 0. Robust (median) variant: ``scale_shift`` matches the medians and
    the mean absolute deviations around them (the MiDaS fit): s = mad(g) / mad(p), t = med(g) - s med(p);
    ``scale`` takes s = median(g / p). The same call is used for the raw and the GHOST image.
    Invalid predictions stay 0 in ``aligned``; raises ValueError when too few pixels are left to fit.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or np.shape(valid) != gt.shape:
        raise ValueError(f"shapes differ: pred {pred.shape}, gt {gt.shape}, valid {np.shape(valid)}")
    pred_ok = np.isfinite(pred) & (pred > 0)
    fit = np.asarray(valid, dtype=bool) & pred_ok & np.isfinite(gt) & (gt > 0)
    p, g = pred[fit], gt[fit]
    needed = 2 if mode == "scale_shift" else 1
    if p.size < needed:
        raise ValueError(f"cannot align depth: {p.size} valid pixels, need at least {needed}")
    if mode == "scale_shift":
        if robust:
            mp, mg = np.median(p), np.median(g)
            dp = np.mean(np.abs(p - mp))
            if dp == 0:
                raise ValueError("cannot align depth: the prediction is constant over the valid pixels")
            scale = np.mean(np.abs(g - mg)) / dp
            shift = mg - scale * mp
        else:
            A = np.stack([p, np.ones_like(p)], axis=1)
            (scale, shift), *_ = np.linalg.lstsq(A, g, rcond=None)
    elif mode == "scale":
        scale = float(np.median(g / p)) if robust else float(np.dot(p, g) / np.dot(p, p))
        shift = 0.0
    else:
        raise ValueError(f"unknown alignment mode {mode!r}; expected 'scale_shift' or 'scale'")
    aligned = np.where(pred_ok, scale * pred + shift, 0.0).astype(np.float32)
    return aligned, float(scale), float(shift)


# --- aligning a reconstruction to the ground truth ------------------------------------------------


@dataclass(frozen=True)
class Similarity:
    """x -> scale * R x + t: a reconstruction's frame onto the ground truth's (the paper's Sim(3))."""

    scale: float
    rotation: np.ndarray  # (3, 3), det +1
    translation: np.ndarray  # (3,)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points, np.float64) @ self.rotation.T + self.translation

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.scale * self.rotation, self.translation
        return m

    @classmethod
    def from_matrix(cls, m: np.ndarray) -> Similarity:
        scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
        return cls(scale, m[:3, :3] / scale, m[:3, 3].copy())


def umeyama(source: np.ndarray, target: np.ndarray, *, with_scale: bool = True) -> Similarity:
    """The similarity that takes ``source`` (N, 3) onto ``target`` (N, 3) in least squares (Umeyama, 1991).

    A reflection is never returned: when the best orthogonal map would mirror, the rotation flips the
    axis of the smallest singular value instead. Needs three points that are not on one line.
    """
    source, target = np.asarray(source, np.float64), np.asarray(target, np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3 or len(source) < 3:
        raise ValueError(f"umeyama needs two (N >= 3, 3) arrays of matching points, got {source.shape}, {target.shape}")
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    xs, xt = source - mu_s, target - mu_t
    u, d, vt = np.linalg.svd(xt.T @ xs / len(source))
    flip = np.diag([1.0, 1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0])
    rotation = u @ flip @ vt
    variance = np.mean(np.sum(xs**2, axis=1))
    if variance == 0:
        raise ValueError("umeyama: the source points all coincide")
    scale = float(np.trace(np.diag(d) @ flip) / variance) if with_scale else 1.0
    return Similarity(scale, rotation, mu_t - scale * rotation @ mu_s)


def icp_refine(
    points: np.ndarray,
    gt_points: np.ndarray,
    start: Similarity,
    *,
    threshold: float,
    iterations: int = 50,
    with_scale: bool = False,
) -> Similarity:
    """``start`` refined by point-to-point ICP (open3d), pairing points closer than ``threshold`` metres
    once moved; ``start`` back unchanged when no pair is that close.

    ``with_scale`` lets ICP change the scale too. Off by default: then the scale stays the one ``start``
    took from the camera centres, and ICP cannot trade it against the reconstruction's own errors.
    """
    import open3d as o3d

    def cloud(xyz: np.ndarray):
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, np.float64).reshape(-1, 3)))

    result = o3d.pipelines.registration.registration_icp(
        cloud(points), cloud(gt_points), threshold, start.matrix(),
        o3d.pipelines.registration.TransformationEstimationPointToPoint(with_scaling=with_scale),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations),
    )  # fmt: skip
    return start if result.fitness == 0 else Similarity.from_matrix(np.asarray(result.transformation))


def align_reconstruction(
    points: np.ndarray,
    gt_points: np.ndarray,
    centres: np.ndarray,
    gt_centres: np.ndarray,
    *,
    icp_threshold: float,
    icp_scale: bool = False,
) -> Similarity:
    """The paper's protocol for Table 4: the Sim(3) of the predicted camera centres (N, 3) onto the true
    ones by Umeyama, then ICP of the predicted points onto the ground-truth points from there. The
    scale is the camera centres' unless ``icp_scale`` (see ``icp_refine``)."""
    start = umeyama(centres, gt_centres)
    return icp_refine(points, gt_points, start, threshold=icp_threshold, with_scale=icp_scale)


# --- export -----------------------------------------------------------------------------------


def save_point_cloud(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Write a coloured point cloud, chosen by extension: binary ``.ply`` or ``.glb`` (both via trimesh).

    Args:
        points: (N, 3) or (H, W, 3) in the OpenCV camera frame; all-zero and non-finite points
            (back-projected invalid depth) are dropped.
        colors: same leading shape, RGB float in [0, 1] or uint8.
    PLY keeps the OpenCV coordinates. GLB is rotated 180 degrees about x into glTF's y-up,
    z-towards-viewer frame, so that glTF viewers show the scene upright.
    (trimesh rather than open3d: open3d's wheel needs system libraries, e.g. libusb, that a bare
    machine may lack, and it is not needed for writing.)
    """
    import trimesh

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".ply", ".glb"):
        raise ValueError(f"unknown point-cloud format {suffix!r} for {path}; use .ply or .glb")
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    keep = np.isfinite(points).all(axis=1) & np.any(points != 0, axis=1)
    points = points[keep]
    rgba = None
    if colors is not None:
        colors = np.asarray(colors).reshape(-1, 3)[keep]
        rgb = colors if colors.dtype == np.uint8 else np.round(np.clip(colors, 0, 1) * 255).astype(np.uint8)
        rgba = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".glb":
        points = points * np.array([1.0, -1.0, -1.0])
    trimesh.PointCloud(points, colors=rgba).export(str(path), file_type=suffix[1:])
    return path
