"""Readers for ClearGrasp's two layouts: real RealSense captures and synthetic renders.

Real (e.g. ``real-val/d435``), one set of files per frame NNNNNNNNN plus one yaml:
    NNNNNNNNN-transparent-rgb-img.jpg    rgb          the input
    NNNNNNNNN-opaque-rgb-img.jpg         opaque_rgb   the objects spray-painted
    NNNNNNNNN-opaque-depth-img.exr       depth        ground truth (depth of the painted scene)
    NNNNNNNNN-transparent-depth-img.exr  raw_depth    the sensor's depth of the real scene
    NNNNNNNNN-mask.png                   mask
    NNNNNNNNN-normals.exr                normals
    camera_intrinsics.yaml               K (fx, fy, cx, cy at xres x yres)

Synthetic (e.g. ``synthetic-val/<object>``), one folder per kind:
    rgb-imgs/NNNNNNNNN-rgb.jpg, depth-imgs-rectified/NNNNNNNNN-depth-rectified.exr,
    camera-normals/NNNNNNNNN-cameraNormals.exr, segmentation-masks/NNNNNNNNN-segmentation-mask.png,
    json-files/NNNNNNNNN-masks.json (camera.field_of_view.{x,y}_axis_rads).

Normals are converted from ClearGrasp's frame to OpenCV's in ``read_cleargrasp_normals``.
Every file the layout names is required: a missing one raises FileNotFoundError with its path. The one
exception is a synthetic split without a ``camera-normals`` folder at all (a sequence shipped without
its normals, ``ghost.data.sequence``): its frames have no normals.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ghost import geometry
from ghost.data.base import FrameDataset
from ghost.data.io import read_cleargrasp_normals, read_depth, read_image, read_mask
from ghost.data.sample import Sample

REAL_SUFFIX = "-transparent-rgb-img.jpg"


class ClearGraspReal(FrameDataset):
    """ClearGrasp real captures in one folder (see the module docstring)."""

    layout = "cleargrasp-real"

    def __init__(self, root: str | Path) -> None:
        root = Path(root)
        names = sorted(p.name[: -len(REAL_SUFFIX)] for p in root.glob(f"*{REAL_SUFFIX}"))
        super().__init__(root, names)

    @staticmethod
    def detect(root: Path) -> bool:
        return (root / "camera_intrinsics.yaml").is_file() or any(root.glob(f"*{REAL_SUFFIX}"))

    def load(self, name: str) -> Sample:
        f = lambda suffix: self.root / f"{name}-{suffix}"  # noqa: E731
        rgb = read_image(f("transparent-rgb-img.jpg"))
        K = geometry.intrinsics_from_yaml(self.root / "camera_intrinsics.yaml", image_size=rgb.shape[:2])
        return Sample(
            name=name,
            rgb=rgb,
            mask=read_mask(f("mask.png")),
            depth=read_depth(f("opaque-depth-img.exr")),
            normals=read_cleargrasp_normals(f("normals.exr")),
            K=K,
            opaque_rgb=read_image(f("opaque-rgb-img.jpg")),
            raw_depth=read_depth(f("transparent-depth-img.exr")),
        )


class ClearGraspSynthetic(FrameDataset):
    """ClearGrasp synthetic renders: one folder per kind of file (see the module docstring)."""

    layout = "cleargrasp-synthetic"

    def __init__(self, root: str | Path) -> None:
        root = Path(root)
        names = sorted(p.name[: -len("-rgb.jpg")] for p in (root / "rgb-imgs").glob("*-rgb.jpg"))
        super().__init__(root, names)

    @staticmethod
    def detect(root: Path) -> bool:
        return (root / "rgb-imgs").is_dir()

    def load(self, name: str) -> Sample:
        rgb = read_image(self.root / "rgb-imgs" / f"{name}-rgb.jpg")
        return Sample(
            name=name,
            rgb=rgb,
            mask=read_mask(self.root / "segmentation-masks" / f"{name}-segmentation-mask.png"),
            depth=read_depth(self.root / "depth-imgs-rectified" / f"{name}-depth-rectified.exr"),
            normals=(
                read_cleargrasp_normals(self.root / "camera-normals" / f"{name}-cameraNormals.exr")
                if (self.root / "camera-normals").is_dir()
                else None
            ),
            K=intrinsics_from_json(self.root / "json-files" / f"{name}-masks.json", rgb.shape[:2]),
        )


def intrinsics_from_json(path: Path, image_size: tuple[int, int]) -> np.ndarray:
    """K from a ClearGrasp ``*-masks.json`` field of view, for an image of ``image_size`` (H, W)."""
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        fov = json.loads(path.read_text())["camera"]["field_of_view"]
        fov_x, fov_y = float(fov["x_axis_rads"]), float(fov["y_axis_rads"])
    except Exception as error:
        raise ValueError(f"cannot read camera.field_of_view from {path}: {error!r}") from error
    h, w = image_size
    return geometry.intrinsics_from_fov(w, h, fov_x, fov_y)
