"""Sample: one frame of a dataset, with whatever ground truth the dataset has.

Every field except ``name`` is optional; those present share one (H, W):

* ``rgb`` (H, W, 3) float32 in [0, 1]: the photo with its transparent objects, the pipeline's input.
* ``mask`` (H, W) bool: the transparent objects.
* ``depth`` (H, W) float32 z-depth in metres of the first surface, glass included (0 = invalid).
* ``normals`` (H, W, 3) float32 unit, OpenCV camera frame (0 = invalid).
* ``K`` (3, 3) float64 intrinsics of this image size.
* ``opaque_rgb`` (H, W, 3): the same view with the objects painted (an upper bound for GHOST).
* ``background`` (H, W, 3): the same view without the objects (TransDecomp's B).
* ``background_depth`` (H, W): depth of that background (what a see-through model reports).
* ``raw_depth`` (H, W): a depth sensor's reading of the scene (holes = 0).

Geometric transforms (resize, crop, horizontal flip) change K and the normals with the pixels.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from ghost import geometry

COLOUR_FIELDS = ("rgb", "opaque_rgb", "background")
DEPTH_FIELDS = ("depth", "background_depth", "raw_depth")
ARRAY_FIELDS = COLOUR_FIELDS + ("mask",) + DEPTH_FIELDS + ("normals",)


@dataclass(frozen=True)
class Sample:
    """One frame (see the module docstring for each field's shape and units)."""

    name: str
    rgb: np.ndarray | None = None
    mask: np.ndarray | None = None
    depth: np.ndarray | None = None
    normals: np.ndarray | None = None
    K: np.ndarray | None = None
    opaque_rgb: np.ndarray | None = None
    background: np.ndarray | None = None
    background_depth: np.ndarray | None = None
    raw_depth: np.ndarray | None = None

    def __post_init__(self) -> None:
        sizes = {f: getattr(self, f).shape[:2] for f in ARRAY_FIELDS if getattr(self, f) is not None}
        if len(set(sizes.values())) > 1:
            raise ValueError(f"Sample {self.name!r} mixes image sizes: {sizes}")
        if self.mask is not None and self.mask.dtype != np.bool_:
            raise ValueError(f"Sample {self.name!r}: mask must be bool, got {self.mask.dtype}")
        if self.K is not None and np.shape(self.K) != (3, 3):
            raise ValueError(f"Sample {self.name!r}: K must be (3, 3), got {np.shape(self.K)}")

    @property
    def size(self) -> tuple[int, int] | None:
        """(H, W) of the arrays, or None for a sample without any."""
        for f in ARRAY_FIELDS:
            if getattr(self, f) is not None:
                return getattr(self, f).shape[:2]
        return None

    def fields(self) -> dict[str, np.ndarray]:
        """The arrays that are present, by field name (K included)."""
        present = {f: getattr(self, f) for f in ARRAY_FIELDS + ("K",)}
        return {k: v for k, v in present.items() if v is not None}

    def replace(self, **changes: object) -> Sample:
        return dataclasses.replace(self, **changes)

    def resized(self, height: int, width: int) -> Sample:
        """The sample at (height, width), K rescaled with it.

        Colours use area averaging when shrinking (linear when growing); mask, depth and normals use
        nearest neighbour, so that no depth is invented between a surface and a hole or between two
        surfaces, and normals stay unit.
        """
        h, w = self.size or (height, width)
        if (h, w) == (height, width):
            return self
        shrink = height * width < h * w
        changes: dict[str, object] = {}
        for f in ARRAY_FIELDS:
            a = getattr(self, f)
            if a is None:
                continue
            if f in COLOUR_FIELDS:
                interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
                changes[f] = cv2.resize(a, (width, height), interpolation=interp)
            else:
                source = a.astype(np.uint8) if f == "mask" else a  # cv2 cannot resize bool
                out = cv2.resize(source, (width, height), interpolation=cv2.INTER_NEAREST)
                changes[f] = out.astype(bool) if f == "mask" else out
        if self.K is not None:
            changes["K"] = geometry.scale_intrinsics(self.K, width / w, height / h)
        return self.replace(**changes)

    def cropped(self, top: int, left: int, height: int, width: int) -> Sample:
        """The (height, width) window with its top-left corner at (left, top); K's centre moves."""
        h, w = self.size or (0, 0)
        if top < 0 or left < 0 or top + height > h or left + width > w:
            raise ValueError(f"crop {(top, left, height, width)} outside the {(h, w)} image of {self.name!r}")
        window = np.s_[top : top + height, left : left + width]
        changes: dict[str, object] = {
            f: np.ascontiguousarray(getattr(self, f)[window]) for f in ARRAY_FIELDS if getattr(self, f) is not None
        }
        if self.K is not None:
            changes["K"] = geometry.crop_intrinsics(self.K, top, left)
        return self.replace(**changes)

    def flipped(self) -> Sample:
        """The sample mirrored left-right: pixels flip, normal x changes sign, cx moves to W - 1 - cx."""
        changes: dict[str, object] = {
            f: np.ascontiguousarray(getattr(self, f)[:, ::-1]) for f in ARRAY_FIELDS if getattr(self, f) is not None
        }
        if self.normals is not None:
            changes["normals"] = changes["normals"] * np.array([-1.0, 1.0, 1.0], dtype=np.float32)
        if self.K is not None:
            changes["K"] = geometry.flip_intrinsics(self.K, self.size[1])
        return self.replace(**changes)
