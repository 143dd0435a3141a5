"""Reading images, masks, depth maps and normal maps from disk, normalised once at this edge.

Everything returned is float32 (or bool for masks), H x W (x C):

* ``read_image``: RGB in [0, 1]; grey is repeated to three channels, alpha is dropped (the
  datasets we read store opaque photos; a matte is never hidden in an alpha channel), 8- and
  16-bit are divided by their maximum, float images are taken as they are.
* ``read_exr``: the channels of an EXR file, float16 widened to float32.
* ``read_depth``: z-depth in metres, 0 where invalid (non-finite, negative or a hole).
* ``read_mask``: bool, True where any channel is non-zero.
* ``read_cleargrasp_normals``: ClearGrasp's normals converted to the OpenCV camera frame.

A missing file raises ``FileNotFoundError`` and an unreadable one ``ValueError``; both name the file.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Any

import cv2
import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
DEPTH_SUFFIXES = (".npy", ".exr", ".png")


def _existing(path: str | Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    return path


def to_unit_float(array: np.ndarray, source: str | Path = "the image") -> np.ndarray:
    """Pixels as float32 on the [0, 1] scale: 8- and 16-bit integers divided by their full scale,
    floats kept as they are (an EXR's may exceed 1). ``source`` names the pixels in the error."""
    array = np.asarray(array)
    if array.dtype == np.uint8:
        return array.astype(np.float32) / 255.0
    if array.dtype == np.uint16:
        return array.astype(np.float32) / 65535.0
    if np.issubdtype(array.dtype, np.floating):
        return array.astype(np.float32)
    raise ValueError(f"unsupported pixel type {array.dtype} in {source} (expected uint8, uint16 or float)")


def read_image(path: str | Path) -> np.ndarray:
    """An image file as RGB float32 (H, W, 3) in [0, 1] (EXR images are returned unclipped)."""
    path = _existing(path)
    if path.suffix.lower() == ".exr":
        image = read_exr(path)
    else:
        # IMREAD_UNCHANGED keeps 16-bit depth; EXIF orientation is then not applied, which is what
        # we want for dataset frames whose labels are stored unrotated.
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise ValueError(f"cannot decode image {path}")
        image = to_unit_float(raw, path)
        if image.ndim == 3:
            image = image[..., :3][..., ::-1]  # BGR(A) -> RGB
    if image.ndim == 2:
        image = image[..., None]
    if image.shape[2] == 1:
        image = np.repeat(image, 3, axis=2)
    elif image.shape[2] == 2:  # grey + alpha
        image = np.repeat(image[..., :1], 3, axis=2)
    return np.ascontiguousarray(image[..., :3], dtype=np.float32)


EXIF_IFD, FOCAL_LENGTH_IN_35MM_FILM = 0x8769, 0xA405


def exif_focal_35mm(image) -> float | None:
    """The focal length in 35 mm equivalent (mm) that a camera wrote in an opened Pillow image's EXIF
    (FocalLengthIn35mmFilm, in the Exif sub-IFD, as phones write it), or None when there is none or
    the block is broken. A file with only FocalLength gives None: turning that into pixels needs the
    sensor's size, which EXIF gives (FocalPlaneXResolution) in the sensor's own pixels, not the file's."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Pillow warns of the broken block that None reports
            focal = float(image.getexif().get_ifd(EXIF_IFD).get(FOCAL_LENGTH_IN_35MM_FILM, 0))
    except Exception:  # a broken EXIF block: no focal length, the photo still reads
        return None
    return focal if math.isfinite(focal) and focal > 0 else None


def read_exif_focal_35mm(path: str | Path) -> float | None:
    """``exif_focal_35mm`` of an image file (JPEG, WEBP, TIFF...); None for a file Pillow cannot open."""
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a broken EXIF block is reported by returning None
            with Image.open(path) as image:
                return exif_focal_35mm(image)
    except (OSError, SyntaxError, ValueError):
        return None


def read_exr(path: str | Path) -> np.ndarray:
    """The pixels of an EXR file as float32: (H, W) for one channel, else (H, W, C).

    Channels come in the file's grouping (RGB/RGBA first, then single channels by name).
    """
    import OpenEXR  # imported here so that code that never reads EXR does not need it

    path = _existing(path)
    try:
        with OpenEXR.File(str(path)) as exr:
            channels = exr.channels()
            arrays = [np.asarray(channels[name].pixels) for name in _channel_order(channels)]
    except Exception as error:  # OpenEXR raises bare RuntimeErrors without the path
        raise ValueError(f"cannot read EXR file {path}: {error}") from error
    if not arrays:
        raise ValueError(f"EXR file {path} has no channels")
    planes = [a if a.ndim == 3 else a[..., None] for a in arrays]
    if len({p.shape[:2] for p in planes}) != 1:
        raise ValueError(f"EXR file {path} has channels of different sizes (subsampled channels are not read)")
    # One float32 array filled plane by plane: the file's samples and this copy, never a third.
    image = np.empty((*planes[0].shape[:2], sum(p.shape[2] for p in planes)), np.float32)
    start = 0
    for plane in planes:
        image[..., start : start + plane.shape[2]] = plane
        start += plane.shape[2]
    return image[..., 0] if image.shape[2] == 1 else image


def _channel_order(channels: dict) -> list[str]:
    for group in ("RGBA", "RGB"):
        if group in channels:
            return [group] + sorted(k for k in channels if k != group)
    preferred = [k for k in ("R", "G", "B", "A", "Y") if k in channels]
    return preferred + sorted(k for k in channels if k not in preferred)


def read_depth(path: str | Path) -> np.ndarray:
    """A depth map as float32 (H, W) metres, 0 = invalid.

    ``.npy``: float, metres (inf/NaN become 0, MoGe marks its invalid pixels with inf).
    ``.exr``: the first channel (ClearGrasp repeats depth in R, G and B), metres.
    ``.png``: 16-bit, millimetres (the RealSense / ClearPose convention).
    """
    path = _existing(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except Exception as error:
            raise ValueError(f"cannot read depth array {path}: {error}") from error
        depth = np.squeeze(depth)
    elif suffix == ".exr":
        depth = read_exr(path)
        depth = depth if depth.ndim == 2 else depth[..., 0]
    elif suffix == ".png":
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise ValueError(f"cannot decode depth image {path}")
        depth = depth_from_png16(raw, path)
    else:
        raise ValueError(f"unknown depth format {suffix!r} for {path}; expected one of {DEPTH_SUFFIXES}")
    return clean_depth(depth, path)


def depth_from_png16(raw: np.ndarray, source: str | Path) -> np.ndarray:
    """A decoded depth PNG (uint16 millimetres) as float32 metres."""
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"depth PNG {source} must be single-channel 16-bit millimetres, got {raw.dtype} {raw.shape}")
    return raw.astype(np.float32) / 1000.0


def clean_depth(depth: np.ndarray, source: str | Path) -> np.ndarray:
    """Any decoded depth as float32 (H, W) metres with inf, NaN and negatives marked invalid (0)."""
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.number):
        raise ValueError(f"depth map {source} has shape {depth.shape} and type {depth.dtype}, expected (H, W) numbers")
    depth = depth.astype(np.float32)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def read_mask(path: str | Path) -> np.ndarray:
    """A mask image as bool (H, W): True where any channel is non-zero (ClearGrasp stores 0/255)."""
    path = _existing(path)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"cannot decode mask {path}")
    return raw.any(axis=2) if raw.ndim == 3 else raw > 0


def read_cleargrasp_normals(path: str | Path) -> np.ndarray:
    """ClearGrasp camera normals (EXR) as unit float32 (H, W, 3) in the OpenCV camera frame.

    ClearGrasp stores x right, y up, z towards the camera; OpenCV is x right, y down, z forward,
    so y and z change sign. The float16 vectors are renormalised; zero vectors stay 0 (invalid).
    """
    normals = read_exr(path)
    if normals.ndim != 3 or normals.shape[2] < 3:
        raise ValueError(f"normal map {path} has shape {normals.shape}, expected (H, W, 3)")
    normals = normals[..., :3] * np.array([1.0, -1.0, -1.0], dtype=np.float32)
    norm = np.linalg.norm(normals, axis=2, keepdims=True)
    valid = np.isfinite(norm) & (norm > 0.5)  # float16 unit vectors are far from 0; anything else is a hole
    return np.where(valid, normals / np.where(valid, norm, 1.0), 0.0).astype(np.float32)


def write_depth(path: str | Path, depth: np.ndarray) -> Path:
    """Write a depth map (H, W) in metres as ``.npy`` (float32), ``.exr`` (float32, one channel Y)
    or ``.png`` (16-bit millimetres, rounded; depths over 65.535 m become 0, i.e. invalid)."""
    path = Path(path)
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        np.save(path, depth)
    elif suffix == ".exr":
        import OpenEXR

        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, {"Y": depth}) as exr:
            exr.write(str(path))
    elif suffix == ".png":
        mm = np.round(np.nan_to_num(depth, nan=0.0, posinf=0.0) * 1000.0)
        mm[(mm < 0) | (mm > 65535)] = 0
        if not cv2.imwrite(str(path), mm.astype(np.uint16)):
            raise OSError(f"cannot write {path}")
    else:
        raise ValueError(f"unknown depth format {suffix!r} for {path}; expected one of {DEPTH_SUFFIXES}")
    return path


def strict_json(value: Any, **dumps_options: Any) -> str:
    """``value`` as standard JSON: NaN and infinities become null (JSON has neither), NumPy scalars
    and arrays plain numbers and lists, tuples lists."""

    def clean(item: Any) -> Any:
        if isinstance(item, dict):
            return {str(k): clean(v) for k, v in item.items()}
        if isinstance(item, (list, tuple)):
            return [clean(v) for v in item]
        if isinstance(item, np.ndarray):
            return clean(item.tolist())
        if isinstance(item, np.generic):
            item = item.item()
        if isinstance(item, float) and not math.isfinite(item):
            return None
        return item

    return json.dumps(clean(value), allow_nan=False, **dumps_options)
