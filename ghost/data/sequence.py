"""Sequence: one scene seen from several views, with the cameras and the true geometry of its objects.

The layout (``scripts/render_sequences.py`` writes it) is a folder per scene:

    <scene>/cameras.json    {"views": [{"name": "000000000", "K": 3x3, "world_to_camera": 4x4}, ...]}
    <scene>/objects.ply     optional: the transparent objects' surface, world frame, metres
    <scene>/rgb-imgs/...    one frame per view in a frame layout ``open_dataset`` reads (synth-v1 here)

``world_to_camera`` maps world points (metres) into the view's OpenCV camera (x right, y down, z
forward). A folder of photos with no ``cameras.json`` is a sequence without poses or ground truth: a
reconstruction model then estimates its cameras.

``open_sequences(path)`` finds every sequence at or below ``path``; each is read lazily, the whole
scene at a time, as a :class:`Sequence` record.
"""

from __future__ import annotations

import json
from collections.abc import Sequence as ListLike
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ghost import geometry
from ghost.data.sample import Sample

CAMERAS = "cameras.json"
OBJECTS = "objects.ply"


@dataclass(frozen=True)
class Sequence:
    """One scene's views, in order.

    views: the frames, one Sample each, all of one size; their ``K`` is the view's intrinsics.
    poses: (N, 4, 4) float64 world-to-camera (OpenCV camera), or None for photos without poses.
    objects: the transparent objects' surface as a ``trimesh.Trimesh`` in the world frame, or None.
    """

    name: str
    views: tuple[Sample, ...]
    poses: np.ndarray | None = None
    objects: object | None = None

    def __post_init__(self) -> None:
        if not self.views:
            raise ValueError(f"sequence {self.name!r} has no views")
        sizes = {view.size for view in self.views}
        if len(sizes) > 1:
            raise ValueError(f"sequence {self.name!r} mixes view sizes: {sorted(map(str, sizes))}")
        if self.poses is not None and np.shape(self.poses) != (len(self.views), 4, 4):
            shape = np.shape(self.poses)
            raise ValueError(f"sequence {self.name!r}: poses must be ({len(self.views)}, 4, 4), got {shape}")

    def __len__(self) -> int:
        return len(self.views)

    @property
    def size(self) -> tuple[int, int]:
        return self.views[0].size

    @property
    def K(self) -> np.ndarray | None:
        """(N, 3, 3) intrinsics of every view, or None when a view has none."""
        if any(view.K is None for view in self.views):
            return None
        return np.stack([view.K for view in self.views])

    def camera_centres(self) -> np.ndarray:
        """(N, 3) the views' optical centres in the world frame."""
        if self.poses is None:
            raise ValueError(f"sequence {self.name!r} has no poses")
        return geometry.camera_centres(self.poses)

    def world_points(self, *, region: str = "scene") -> np.ndarray:
        """The true surface seen by every view, (M, 3) world points from the views' depth.

        region "objects" keeps the transparent objects' pixels (the mask), as the paper scores Table 4;
        "scene" keeps every pixel with depth.
        """
        if self.poses is None:
            raise ValueError(f"sequence {self.name!r} has no poses")
        clouds = []
        for view, pose in zip(self.views, self.poses, strict=True):
            if view.depth is None or view.K is None:
                raise ValueError(f"sequence {self.name!r}: view {view.name!r} has no depth or K")
            keep = view_region(view, region) & (view.depth > 0)
            clouds.append(geometry.camera_to_world(geometry.backproject(view.depth, view.K)[keep], pose))
        return np.concatenate(clouds)


def view_region(view: Sample, region: str) -> np.ndarray:
    """(H, W) bool: the pixels a region names ("objects" = the mask, "scene" = all)."""
    if region == "scene":
        return np.ones(view.size, dtype=bool)
    if region == "objects":
        if view.mask is None:
            raise ValueError(f"view {view.name!r} has no mask, so it has no objects' region")
        return view.mask
    raise ValueError(f"region must be 'objects' or 'scene', not {region!r}")


def read_sequence(root: str | Path) -> Sequence:
    """The sequence in ``root``: its frames, and the cameras and objects when the folder has them."""
    from ghost.data.layout import open_dataset

    root = Path(root)
    frames = open_dataset(root)
    cameras = root / CAMERAS
    if not cameras.is_file():
        return Sequence(root.name, tuple(frames))
    views, poses = _read_cameras(cameras)
    missing = sorted(set(views) - set(frames.names))
    if missing:
        raise ValueError(f"{cameras} names views with no frame in {root}: {missing[:5]}")
    samples = tuple(frames.by_name(name).replace(K=K) for name, K in views.items())
    return Sequence(root.name, samples, poses=poses, objects=_read_objects(root / OBJECTS))


def _read_cameras(path: Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    try:
        entries = json.loads(path.read_text())["views"]
        views = {str(e["name"]): np.asarray(e["K"], dtype=np.float64).reshape(3, 3) for e in entries}
        poses = np.stack([np.asarray(e["world_to_camera"], dtype=np.float64).reshape(4, 4) for e in entries])
    except Exception as error:
        raise ValueError(f"cannot read the views' K and world_to_camera from {path}: {error!r}") from error
    if len(views) != len(entries):
        raise ValueError(f"{path} names a view twice")
    if not np.allclose(poses[:, 3], [0, 0, 0, 1]) or not np.allclose(
        poses[:, :3, :3] @ poses[:, :3, :3].transpose(0, 2, 1), np.eye(3), atol=1e-5
    ):
        raise ValueError(f"{path}: every world_to_camera must be a rigid transform [R t; 0 0 0 1]")
    return views, poses


def _read_objects(path: Path):
    if not path.is_file():
        return None
    import trimesh

    return trimesh.load(path, force="mesh")


def is_sequence(path: Path) -> bool:
    return (path / CAMERAS).is_file()


class SequenceSet(ListLike[Sequence]):
    """Every sequence at or below a folder (the folder itself, or its sub-folders with ``cameras.json``),
    sorted by name; ``set[i]`` reads the i-th scene from disk."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"no such folder of sequences: {self.root}")
        if is_sequence(self.root):
            self.folders = [self.root]
        else:
            self.folders = sorted(p for p in self.root.iterdir() if p.is_dir() and is_sequence(p))
        if not self.folders:
            expected = f"folders with {CAMERAS}, as scripts/render_sequences.py writes them"
            raise ValueError(f"no sequences in {self.root}: expected {expected}")

    @property
    def names(self) -> list[str]:
        return [folder.name for folder in self.folders]

    def __len__(self) -> int:
        return len(self.folders)

    def __getitem__(self, index: int) -> Sequence:  # type: ignore[override]
        return read_sequence(self.folders[index])

    def __repr__(self) -> str:
        return f"SequenceSet({str(self.root)!r}, {len(self)} sequences)"


def open_sequences(path: str | Path) -> SequenceSet:
    """The sequences under ``path`` (see the module docstring)."""
    return SequenceSet(path)
