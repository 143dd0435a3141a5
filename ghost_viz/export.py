"""Downloads: each cloud as PLY/GLB, the layers as NPZ (the figure: ``ghost_viz.figure``). All return bytes.

Nothing here touches the disk under a name the user chose: point clouds go through a private
temporary folder (open3d and trimesh write to paths) and the browser gets a fixed, safe file name.
"""

from __future__ import annotations

import io
import re
import tempfile
from pathlib import Path

import numpy as np

from ghost import geometry
from ghost.data.io import strict_json
from ghost_viz.state import RunResult


def safe_stem(name: str, fallback: str = "frame") -> str:
    """A file-name stem from an upload or frame name: no directories, no odd characters, short."""
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", name.replace("\\", "/").split("/")[-1]).strip("._")
    stem = re.sub(r"\.(png|jpe?g|webp|exr)$", "", stem, flags=re.IGNORECASE)
    return (stem or fallback)[:64]


def full_cloud(result: RunResult, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Every valid pixel of one cloud (no thinning): points (N, 3) and colours (N, 3) in [0, 1]."""
    layers = result.layers
    if name == "gt":
        if result.gt_depth is None:
            raise ValueError("this frame has no ground-truth depth")
        depth, rgb = result.gt_depth, layers.rgb
    else:
        depth, rgb = result.depths[name].depth, (layers.rgb if name == "raw" else layers.composite)
    points, colours = geometry.point_cloud(depth, result.K, rgb=rgb)
    return points, colours


def cloud_bytes(result: RunResult, name: str, fmt: str) -> bytes:
    """One cloud as a .ply (OpenCV frame) or .glb (glTF's y-up frame) file."""
    if fmt not in ("ply", "glb"):
        raise ValueError(f"unknown point-cloud format {fmt!r}")
    points, colours = full_cloud(result, name)
    with tempfile.TemporaryDirectory(prefix="ghost-viz-") as folder:
        path = geometry.save_point_cloud(Path(folder) / f"cloud.{fmt}", points, colours)
        return path.read_bytes()


def layers_npz(result: RunResult) -> bytes:
    """Every layer, both depth maps (and the ground truth), K and the run's record, as one NPZ."""
    arrays = dict(result.layers.arrays())
    for row, shown in result.depths.items():
        arrays[f"depth_{row}"] = shown.depth
        if shown.confidence is not None:
            arrays[f"depth_{row}_confidence"] = shown.confidence
    if result.gt_depth is not None:
        arrays["depth_gt"] = result.gt_depth
    arrays["K"] = np.asarray(result.K)
    info = {
        "frame": result.sample.name, "K_source": result.K_source, "timings": result.timings,
        "overrides": result.layers.overrides, "metrics": result.metrics, "notes": list(result.notes),
        "trained": result.layers.trained, "alignment": result.alignment,
    }  # fmt: skip
    arrays["info_json"] = np.array(strict_json(info))
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()
