"""The embedded reconstruction: a depth model on every view, fused into one surface by TSDF integration.

It needs no foundation weights, so it works on a fresh machine: mono-lite (or any metric
``DepthModel``) predicts each view's depth; each view's depth is rescaled to agree with its
neighbours at the poses (``ghost.recon.scale``); open3d's TSDF volume integrates the views into a
truncated signed distance field (Curless and Levoy's volumetric fusion, as in KinectFusion); marching
cubes extracts the surface; and each view's points are that surface ray-cast from the view's camera.
So every view agrees with the others, as a multi-view model's do, and a view's depth errors are
averaged with its neighbours' where they overlap.

The cameras are the sequence's own when it has them. Photos without poses get theirs from COLMAP's
incremental structure from motion (``ghost.recon.colmap``), scaled to the depth model's metres by
the median ratio of the depth model's depth to COLMAP's sparse points.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from ghost import geometry
from ghost.downstream.base import DepthModel
from ghost.recon.base import Reconstruction, check_views
from ghost.recon.colmap import MAPPERS, CameraEstimate, estimate_cameras, metric_scale
from ghost.recon.scale import sweep_scales

WARM_UP_BLOCKS = 256


@dataclass(frozen=True)
class FusionSettings:
    """How views are fused (the defaults suit table-top scenes at 0.3-1 m).

    voxel: the TSDF voxel edge in metres, or None for ``voxel_fraction`` of the views' median depth.
    voxel_fraction: 1/150 of the median depth, about 3 mm at 0.45 m: 1-2 pixels of a 256 px view there.
    truncation: the signed distance is truncated at this many voxels (the usual 4-6).
    max_depth: depth beyond this many times the median depth is not integrated (stray far pixels).
    view_scale: rescale each view's depth so that the views agree in colour at their poses
        (``ghost.recon.scale``); without it, each view keeps the depth model's own scale.
    min_weight: a voxel joins the surface once this many views' depth reached it (open3d's weight).
    blocks: the hash map's initial capacity in 8^3-voxel blocks (it grows when needed).
    """

    voxel: float | None = None
    voxel_fraction: float = 1 / 150
    truncation: float = 5.0
    max_depth: float = 3.0
    view_scale: bool = True
    min_weight: float = 1.0
    blocks: int = 20000


class DepthFusion:
    """ReconstructionModel: a metric depth model per view + TSDF fusion at known (or COLMAP) poses.

    Args:
        depth: the depth model, or a registry spec (default ``mono-lite``, the embedded one).
        poses: "given" (the caller's; an error without them), "colmap" (always estimate), or "auto"
            (the caller's when given, else COLMAP's).
        mapper: COLMAP's mapper for photos without poses (``colmap.estimate_cameras``).
        settings: ``FusionSettings`` fields by name (``voxel=0.004``, ``truncation=4``, ...).
    """

    def __init__(
        self, depth: DepthModel | str = "mono-lite", *, poses: str = "auto", mapper: str = "auto", **settings: float
    ) -> None:
        if poses not in ("given", "colmap", "auto"):
            raise ValueError(f"poses must be 'given', 'colmap' or 'auto', not {poses!r}")
        if mapper not in MAPPERS:
            raise ValueError(f"mapper must be one of {', '.join(MAPPERS)}, not {mapper!r}")
        if isinstance(depth, str):
            from ghost.downstream import get_depth_model

            depth = get_depth_model(depth)
        self.depth_model = depth
        self.settings = FusionSettings(**settings)
        self.poses = poses
        self.mapper = mapper
        self.name = f"{getattr(depth, 'name', type(depth).__name__)}+tsdf"

    def reconstruct(
        self,
        views: Sequence[np.ndarray],
        *,
        K: np.ndarray | None = None,
        poses: np.ndarray | None = None,
        keys: Sequence[str] | None = None,
        cameras: CameraEstimate | None = None,
    ) -> Reconstruction:
        """As ``ReconstructionModel.reconstruct``; ``cameras``: COLMAP's cameras of these views, when the
        caller estimated them already (``colmap.estimate_cameras``, e.g. while GHOST ran), in place of
        ``K`` and ``poses``."""
        views = check_views(views, K, poses)
        keys = list(keys) if keys is not None else [f"{i:03d}" for i in range(len(views))]
        estimate = cameras
        if estimate is None and (poses is None or self.poses == "colmap"):
            if self.poses == "given":
                raise ValueError("this reconstruction fuses views at known poses, and none were given")
            estimate = estimate_cameras(views, K, mapper=self.mapper)
        if estimate is not None:
            if len(estimate.poses) != len(views):
                raise ValueError(f"COLMAP's cameras are for {len(estimate.poses)} views, not {len(views)}")
            K, poses = estimate.K, estimate.poses
        depths, estimated_K = self._predict(views, K, keys)
        if K is None:
            K = np.stack([estimated_K] * len(views))  # one camera filmed the sequence
        poses = np.asarray(poses, dtype=np.float64)
        if estimate is not None:  # COLMAP's world is up to a scale: the depth model's median sets it
            poses = poses.copy()
            poses[:, :3, 3] *= metric_scale(estimate, depths)
        if self.settings.view_scale:  # each view's depth to agree with the others at the poses
            scales = sweep_scales(views, depths, K, poses)
            depths = [depth * scale for depth, scale in zip(depths, scales, strict=True)]
        K = np.asarray(K, dtype=np.float64)
        surface = fuse(views, depths, K, poses, self.settings)
        points = raycast(surface, K, poses, views[0].shape[:2])
        return Reconstruction(points=points, poses=poses, K=K, metric=True, surface=surface)

    def warm_up(self) -> None:
        """Import open3d and pycolmap, and fuse and ray-cast a small flat wall once: about 2 s that a process
        otherwise pays on its first reconstruction (open3d's first fusion sets up its kernels), and a
        server pays at start instead."""
        with contextlib.suppress(ImportError):  # without it only photos without poses fail, and say why
            import pycolmap  # noqa: F401
        h, w = 24, 32
        K = np.stack([geometry.intrinsics_from_fov(w, h, np.radians(60))] * 2)
        poses = np.stack([np.eye(4)] * 2)
        poses[1, 0, 3] = 0.05
        views = [np.full((h, w, 3), 0.5, np.float32)] * 2
        small = replace(self.settings, blocks=WARM_UP_BLOCKS)  # (the default grid holds 200 MB)
        surface = fuse(views, [np.ones((h, w), np.float32)] * 2, K, poses, small)
        raycast(surface, K, poses, (h, w))

    def _predict(
        self, views: list[np.ndarray], K: np.ndarray | None, keys: list[str]
    ) -> tuple[list[np.ndarray], np.ndarray | None]:
        """Every view's metric depth, and (without K) the depth model's estimate of the first view's K."""
        depths, estimated_K = [], None
        for i, view in enumerate(views):
            prediction = self.depth_model.predict(view, K=None if K is None else K[i], key=keys[i])
            if not prediction.metric:
                raise ValueError(f"TSDF fusion needs metric depth; {self.depth_model.name} predicts relative depth")
            if K is None and i == 0:
                if prediction.K is None:
                    raise ValueError("the views have no intrinsics and the depth model estimates none")
                estimated_K = prediction.K
            depths.append(prediction.depth)
        return depths, estimated_K


def fuse(
    views: Sequence[np.ndarray],
    depths: Sequence[np.ndarray],
    K: np.ndarray,
    poses: np.ndarray,
    settings: FusionSettings,
):
    """The TSDF surface of ``depths`` at ``poses`` (world-to-camera), coloured by ``views``: a trimesh.Trimesh.

    open3d's tensor ``VoxelBlockGrid`` (a hashed grid of 8^3-voxel blocks, so only the space near the
    surface is stored); its legacy ``ScalableTSDFVolume`` extracts no surface at all in open3d 0.20.
    """
    import open3d as o3d
    import trimesh

    valid = np.concatenate([d[np.isfinite(d) & (d > 0)] for d in depths])
    if valid.size == 0:
        raise ValueError("the depth model found no depth in any view")
    median = float(np.median(valid))
    voxel = settings.voxel or settings.voxel_fraction * median
    far = settings.max_depth * median
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3d.core.float32, o3d.core.float32, o3d.core.float32),
        attr_channels=(1, 1, 3),
        voxel_size=voxel,
        block_resolution=8,
        block_count=settings.blocks,
    )
    for view, depth, k, pose in zip(views, depths, K, poses, strict=True):
        depth = o3d.t.geometry.Image(np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32))
        colour = o3d.t.geometry.Image(np.ascontiguousarray(view, dtype=np.float32))
        intrinsic, extrinsic = o3d.core.Tensor(open3d_intrinsics(k)), o3d.core.Tensor(pose)
        blocks = grid.compute_unique_block_coordinates(
            depth, intrinsic, extrinsic, 1.0, far, trunc_voxel_multiplier=float(settings.truncation)
        )
        grid.integrate(blocks, depth, colour, intrinsic, intrinsic, extrinsic, 1.0, far,
                       trunc_voxel_multiplier=float(settings.truncation))  # fmt: skip
    mesh = grid.extract_triangle_mesh(weight_threshold=float(settings.min_weight))
    faces = mesh.triangle.indices.numpy() if "indices" in mesh.triangle else np.zeros((0, 3), np.int64)
    if len(faces) == 0:
        raise ValueError("TSDF fusion found no surface: the views' depths do not overlap at these poses")
    colours = (np.clip(mesh.vertex.colors.numpy(), 0, 1) * 255).round().astype(np.uint8)
    vertices = mesh.vertex.positions.numpy().astype(np.float64)
    return trimesh.Trimesh(vertices, faces, vertex_colors=colours, process=False)


def open3d_intrinsics(K: np.ndarray) -> np.ndarray:
    """K for open3d's integration: it reads the depth pixel at floor(u), floor(v) of a voxel's projection,
    while our K puts pixel centres at whole numbers, so the principal point moves by half a pixel to make
    that floor a rounding (without it the surface lies half a pixel's depth change behind the truth)."""
    shifted = np.array(K, dtype=np.float64)
    shifted[:2, 2] += 0.5
    return shifted


def raycast(surface, K: np.ndarray, poses: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(N, H, W, 3) float32: the first point of ``surface`` each pixel of each camera sees (0 = none)."""
    import open3d as o3d

    h, w = size
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(surface.vertices, np.float32)),
        o3d.core.Tensor(np.asarray(surface.faces, np.uint32)),
    )
    v, u = np.mgrid[0:h, 0:w]
    pixels = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3).astype(np.float64)
    # Camera rays (z = 1) into the world frame, all the views' in one call.
    directions = np.stack([(pixels @ np.linalg.inv(k).T) @ pose[:3, :3] for k, pose in zip(K, poses, strict=True)])
    origins = np.broadcast_to(geometry.camera_centres(poses)[:, None], directions.shape)
    rays = np.concatenate([origins, directions], axis=-1).reshape(-1, 6).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(len(poses), -1, 1)
    seen = np.isfinite(hit)
    points = np.where(seen, origins + directions * np.where(seen, hit, 0), 0)
    out = points.reshape(len(poses), h, w, 3).astype(np.float32)
    return out
