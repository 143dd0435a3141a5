"""The reconstruction protocol: a model that turns N views of one scene into one 3D reconstruction.

Beside ``ghost.downstream.DepthModel`` (one image -> depth), a ``ReconstructionModel`` sees all of a
scene's views at once, as the feed-forward models of the paper's Table 4 do (DUSt3R, VGGT, Pi3,
MapAnything), and answers with a ``Reconstruction``: every view's pixels as world points, the
cameras it used or estimated, and a confidence.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Reconstruction:
    """A reconstruction of N views of size (H, W), in the model's own world frame.

    points: (N, H, W, 3) float32 world point each pixel sees; (0, 0, 0) where it sees none.
    poses: (N, 4, 4) float64 world-to-camera (OpenCV camera: x right, y down, z forward).
    K: (N, 3, 3) float64 intrinsics of the (H, W) views.
    confidence: (N, H, W) float32, larger = more certain (model-specific units), or None.
    metric: whether the world frame is in metres (else its scale is arbitrary, as VGGT's is).
    surface: the fused surface as a ``trimesh.Trimesh`` when the model builds one (TSDF fusion), or None.
    """

    points: np.ndarray
    poses: np.ndarray
    K: np.ndarray
    confidence: np.ndarray | None = None
    metric: bool = True
    surface: object | None = None

    def __post_init__(self) -> None:
        if self.points.ndim != 4 or self.points.shape[-1] != 3:
            raise ValueError(f"Reconstruction.points must be (N, H, W, 3), got {self.points.shape}")
        n = len(self.points)
        if np.shape(self.poses) != (n, 4, 4):
            raise ValueError(f"Reconstruction.poses must be ({n}, 4, 4), got {np.shape(self.poses)}")
        if np.shape(self.K) != (n, 3, 3):
            raise ValueError(f"Reconstruction.K must be ({n}, 3, 3), got {np.shape(self.K)}")
        if self.confidence is not None and self.confidence.shape != self.points.shape[:3]:
            shapes = f"{self.confidence.shape} vs points {self.points.shape[:3]}"
            raise ValueError(f"Reconstruction.confidence must be (N, H, W): {shapes}")

    def __len__(self) -> int:
        return len(self.points)

    @property
    def valid(self) -> np.ndarray:
        """(N, H, W) bool: the pixels that see a point."""
        return np.isfinite(self.points).all(axis=-1) & np.any(self.points != 0, axis=-1)

    def camera_centres(self) -> np.ndarray:
        """(N, 3) the cameras' optical centres in the reconstruction's world frame."""
        from ghost.geometry import camera_centres

        return camera_centres(self.poses)

    def cloud(self, region: np.ndarray | None = None) -> np.ndarray:
        """(M, 3) float64 the valid points, of the pixels where ``region`` (N, H, W) is True when given."""
        keep = self.valid if region is None else self.valid & np.asarray(region, dtype=bool)
        return self.points[keep].astype(np.float64)


@runtime_checkable
class ReconstructionModel(Protocol):
    """A multi-view reconstruction model.

    ``reconstruct`` takes the views of one scene, RGB images (H, W, 3) of one size, float in [0, 1] or
    uint8 (``ghost.downstream.common.check_rgb``), and returns their Reconstruction. ``K`` (N, 3, 3) and
    ``poses`` (N, 4, 4, world-to-camera), when known, let a model use the true cameras (a model that
    cannot takes no notice); ``keys`` name the views as ``DepthModel.predict`` does ("<view>/<variant>").
    """

    name: str

    def reconstruct(
        self,
        views: Sequence[np.ndarray],
        *,
        K: np.ndarray | None = None,
        poses: np.ndarray | None = None,
        keys: Sequence[str] | None = None,
    ) -> Reconstruction: ...


def check_views(views: Sequence[np.ndarray], K: np.ndarray | None, poses: np.ndarray | None) -> list[np.ndarray]:
    """The views as float32 RGB in [0, 1], once checked: at least two, one size, K and poses that fit.

    The messages name what is wrong, so that an app or a CLI can show them as they are.
    """
    from ghost.downstream.common import check_rgb

    views = [check_rgb(view) for view in views]
    if len(views) < 2:
        raise ValueError(f"a reconstruction needs at least 2 views of the scene, got {len(views)}")
    sizes = sorted({view.shape[:2] for view in views})
    if len(sizes) > 1:
        raise ValueError(f"the views must share one size; got {', '.join(f'{w}x{h}' for h, w in sizes)}")
    n = len(views)
    if K is not None and np.shape(K) != (n, 3, 3):
        raise ValueError(f"K must be ({n}, 3, 3) for {n} views, got {np.shape(K)}")
    if poses is not None and np.shape(poses) != (n, 4, 4):
        raise ValueError(f"poses must be ({n}, 4, 4) for {n} views, got {np.shape(poses)}")
    return views
