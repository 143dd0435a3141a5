"""Reader for ClearPose (Chen et al., ECCV 2022): RealSense L515 captures of 63 transparent objects.

Published layout (https://github.com/opipari/ClearPose, README "Dataset"; the data is on the Dropbox
linked there; project page https://progress.eecs.umich.edu/projects/clearpose/):

    <root>/set<k>/scene<m>/
        NNNNNN-color.png        rgb        8-bit RGB (640 x 480)
        NNNNNN-depth.png        raw_depth  the sensor's depth, 16-bit, in 1 / factor_depth metres
        NNNNNN-depth_true.png   depth      ground truth: the objects' rendered depth over the sensor's
        NNNNNN-label.png        mask       8-bit object id per pixel, 0 = background
        NNNNNN-normal_true.png  normals    8-bit RGB, (n + 1) * 255 / 2 per axis
        metadata.mat            K          a MATLAB struct per frame, named NNNNNN
    <root>/model/<object>/<object>.obj     the meshes (not read)

How each field is read, and why:

* ``mask`` is labels 1-63, the 63 ClearPose objects (glass or plastic, all transparent; ids as in
  the repository's data/objects.csv). Larger ids are the opaque YCB and HOPE objects of set8, which
  the authors' own loader drops too (he_ffb6d branch, datasets/clearpose/clearpose_dataset.py).
* ``depth`` and ``raw_depth`` are divided by the frame's ``factor_depth`` (1000: millimetres).
* ``K`` is the frame's ``intrinsic_matrix``: the name that the authors' loaders read and that
  ProgressLabeller, which wrote the files, saves. The README calls it ``camera_intrinsics``; a
  record with that name is read too.
* ``normals``: ProgressLabeller computes normal_true from depth_true with normalSpeed, in OpenCV
  axes, turned to point into the surface (away from the camera). They are turned back here to face
  the camera, as the project's normals do. A pixel of (127, 127, 127) held a zero vector, and a
  pixel without ground-truth depth got a normal from a depth of 0: both are invalid (0).

``root`` may be the dataset, one set or one scene; frames are named ``set<k>/scene<m>/NNNNNN``
(the part of that path below ``root``). ``every=n`` keeps the frames whose number is a multiple of
n in each scene: the paper's sparse views are ``every=500``. Every file of a frame is required.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import scipy.io

from ghost.data.base import FrameDataset
from ghost.data.io import read_image
from ghost.data.sample import Sample

COLOR_SUFFIX = "-color.png"
OBJECT_LABELS = (1, 63)  # the transparent objects' ids, inclusive; opaque distractors come after
INTRINSICS_FIELDS = ("intrinsic_matrix", "camera_intrinsics")


class ClearPose(FrameDataset):
    """ClearPose scenes under ``root`` (see the module docstring); ``every`` > 1 keeps sparse views."""

    layout = "clearpose"

    def __init__(self, root: str | Path, every: int = 1) -> None:
        if not isinstance(every, int) or every < 1:
            raise ValueError(f"every must be a whole number of frames >= 1, got {every!r}")
        root = Path(root)
        self.every = every
        self._scenes = dict(scene_folders(root))
        names = [
            f"{key}/{frame}" if key else frame
            for key, folder in self._scenes.items()
            for frame in frame_numbers(folder)
            if int(frame) % every == 0
        ]
        super().__init__(root, names)
        self._metadata: dict[str, dict] = {}  # per scene, read on its first frame

    @staticmethod
    def detect(root: Path) -> bool:
        return root.is_dir() and next(scene_folders(root), None) is not None

    def load(self, name: str) -> Sample:
        key, _, frame = name.rpartition("/")
        folder = self._scenes[key]
        f = lambda suffix: folder / f"{frame}-{suffix}"  # noqa: E731
        record = self._record(key, frame)
        factor = factor_depth(record, folder / "metadata.mat", frame)
        depth = read_depth_png(f("depth_true.png"), factor)
        labels = read_labels(f("label.png"))
        normals = read_normals(f("normal_true.png"))
        normals[depth == 0] = 0.0
        return Sample(
            name=name,
            rgb=read_image(f("color.png")),
            mask=(labels >= OBJECT_LABELS[0]) & (labels <= OBJECT_LABELS[1]),
            depth=depth,
            normals=normals,
            K=intrinsics(record, folder / "metadata.mat", frame),
            raw_depth=read_depth_png(f("depth.png"), factor),
        )

    def _record(self, key: str, frame: str) -> np.void:
        path = self._scenes[key] / "metadata.mat"
        if key not in self._metadata:
            self._metadata[key] = read_metadata(path)
        entry = self._metadata[key].get(frame)
        if not isinstance(entry, np.ndarray) or entry.size != 1 or entry.dtype.names is None:
            raise ValueError(f"{path} has no metadata struct for frame {frame!r}")
        return entry.flat[0]


def scene_folders(root: Path):
    """(name below root, folder) of each scene: root itself, or its scene*/ or set*/scene*/ folders,
    in natural order (scene2 before scene10). A scene has metadata.mat and colour frames."""
    if is_scene(root):
        yield "", root
        return
    found = [p for pattern in ("scene*", "set*/scene*") for p in root.glob(pattern) if is_scene(p)]
    for folder in sorted(found, key=lambda p: natural_key(p.relative_to(root).as_posix())):
        yield folder.relative_to(root).as_posix(), folder


def is_scene(folder: Path) -> bool:
    return (folder / "metadata.mat").is_file() and any(folder.glob(f"*{COLOR_SUFFIX}"))


def frame_numbers(folder: Path) -> list[str]:
    """The scene's frame names (NNNNNN of NNNNNN-color.png), in order; other files are not frames."""
    stems = (p.name[: -len(COLOR_SUFFIX)] for p in folder.glob(f"*{COLOR_SUFFIX}"))
    return sorted((s for s in stems if s.isdigit()), key=int)


def natural_key(text: str) -> list[int | str]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text)]


def read_metadata(path: Path) -> dict:
    """A scene's metadata.mat: one struct per frame, keyed by frame name."""
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        return scipy.io.loadmat(str(path))
    except Exception as error:  # scipy raises several types, none naming the file
        raise ValueError(f"cannot read MATLAB file {path}: {error}") from error


def _field(record: np.void, names: tuple[str, ...], path: Path, frame: str) -> np.ndarray:
    for name in names:
        if name in record.dtype.names:
            return np.asarray(record[name])
    raise ValueError(f"{path}, frame {frame!r}: no {' or '.join(names)} (fields: {', '.join(record.dtype.names)})")


def intrinsics(record: np.void, path: Path, frame: str) -> np.ndarray:
    K = _field(record, INTRINSICS_FIELDS, path, frame).astype(np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"{path}, frame {frame!r}: intrinsics must be 3 x 3, got {K.shape}")
    return K


def factor_depth(record: np.void, path: Path, frame: str) -> float:
    """Depth PNG units per metre (1000 in the published data)."""
    factor = _field(record, ("factor_depth",), path, frame)
    if factor.size != 1 or not float(factor.flat[0]) > 0:
        raise ValueError(f"{path}, frame {frame!r}: factor_depth must be one positive number, got {factor}")
    return float(factor.flat[0])


def _read_png(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"cannot decode image {path}")
    return raw


def read_depth_png(path: Path, factor: float) -> np.ndarray:
    """A 16-bit depth PNG in 1 / factor metres as float32 (H, W) metres, 0 = invalid."""
    raw = _read_png(path)
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"depth PNG {path} must be single-channel 16-bit, got {raw.dtype} {raw.shape}")
    return raw.astype(np.float32) / np.float32(factor)


def read_labels(path: Path) -> np.ndarray:
    """An object-id PNG as integers (H, W)."""
    raw = _read_png(path)
    if raw.ndim != 2:
        raise ValueError(f"label PNG {path} must be single-channel object ids, got shape {raw.shape}")
    return raw


def read_normals(path: Path) -> np.ndarray:
    """A normal_true PNG as unit float32 (H, W, 3), OpenCV frame, facing the camera, 0 = invalid.

    The writer stored uint8((n + 1) * 255 / 2), which truncates, so each value is decoded at the
    centre of its step: 127 is exactly 0. The stored normals point away from the camera; they are
    negated, then renormalised (8 bits are off by up to half a degree).
    """
    raw = _read_png(path)
    if raw.dtype != np.uint8 or raw.ndim != 3 or raw.shape[2] < 3:
        raise ValueError(f"normal PNG {path} must be 8-bit RGB, got {raw.dtype} {raw.shape}")
    normals = 1.0 - (raw[..., 2::-1].astype(np.float32) + 0.5) / 127.5  # BGR(A) -> RGB, negated
    norm = np.linalg.norm(normals, axis=2, keepdims=True)
    valid = norm > 0.5
    return np.where(valid, normals / np.where(valid, norm, 1.0), 0.0).astype(np.float32)
