"""The downstream depth protocol: every depth model, embedded, foundation or precomputed, looks like this."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class DepthPrediction:
    """One depth model's answer for one image, at the image's resolution.

    depth: (H, W) float32, z-depth in metres when ``metric`` else depth up to an unknown scale and
        shift (align it with ``ghost.geometry.align_depth``); 0 = invalid.
    K: (3, 3) intrinsics the model estimated for this image size, or None.
    confidence: (H, W) float32, larger = more certain (model-specific units), or None.
    metric: whether ``depth`` is in metres.
    """

    depth: np.ndarray
    K: np.ndarray | None = None
    confidence: np.ndarray | None = None
    metric: bool = True

    def __post_init__(self) -> None:
        if self.depth.ndim != 2:
            raise ValueError(f"DepthPrediction.depth must be (H, W), got {self.depth.shape}")
        if self.K is not None and np.shape(self.K) != (3, 3):
            raise ValueError(f"DepthPrediction.K must be (3, 3), got {np.shape(self.K)}")
        if self.confidence is not None and self.confidence.shape != self.depth.shape:
            shapes = f"{self.confidence.shape} vs depth {self.depth.shape}"
            raise ValueError(f"DepthPrediction.confidence must match depth: {shapes}")


@runtime_checkable
class DepthModel(Protocol):
    """A monocular depth model.

    ``predict`` takes an RGB image (H, W, 3), float in [0, 1] or uint8 / uint16 (``common.check_rgb``),
    and returns a DepthPrediction at (H, W). ``K`` (3, 3), when known, lets a model use the true
    focal length; ``key`` names the frame and the image variant ("<frame>/<variant>", e.g.
    "000000080/raw" or "000000080/ghost"): models that compute depth ignore it, the ``file`` model
    reads its answer by it.
    """

    name: str

    def predict(self, rgb: np.ndarray, *, K: np.ndarray | None = None, key: str | None = None) -> DepthPrediction: ...
