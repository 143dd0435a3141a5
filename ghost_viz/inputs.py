"""Uploads -> arrays in the project's conventions, with caps, so a hostile or broken file is one error.

Everything a browser sends is untrusted: the kind of file is decided by its magic bytes (never by its
name or the browser's MIME type), the size is capped before decoding, the pixel count is read from the
header and capped before any pixel is decoded, and every decoder failure becomes an ``UploadError``
whose message names the file. The caller turns that into a notification in the tab that sent it.

Accepted: photos as PNG (8/16-bit), JPEG, WEBP or EXR; masks as PNG/JPEG/WEBP/EXR; ground-truth depth
as ``.npy`` (metres), EXR (first channel, metres) or 16-bit PNG (millimetres); intrinsics as JSON or
YAML (``fx, fy, cx, cy`` with optional ``xres, yres``, or ``K`` as a 3x3 list) or plain text with 4 or 9
numbers.
"""

from __future__ import annotations

import io
import json
import math
import struct
import tempfile
import warnings
from pathlib import Path
from typing import Literal

import numpy as np

from ghost import geometry
from ghost.data import Sample
from ghost.data.io import clean_depth, depth_from_png16

MAX_UPLOAD_BYTES = 50 * 2**20  # websockets already caps one message at 50 MB; a file gets the same
MAX_DECODE_PIXELS = 50_000_000  # a 50-megapixel photo decodes to 600 MB of float32: refuse beyond
MAX_WORK_SIDE = 1280  # larger photos are shrunk for the models (the networks run at 256 anyway)
MAX_INTRINSICS_BYTES = 64 * 1024

Kind = Literal["png", "jpeg", "webp", "exr", "npy"]
PIL_FORMATS = {"png": "PNG", "jpeg": "JPEG", "webp": "WEBP"}


class UploadError(ValueError):
    """An upload that cannot be used; the message is meant for the person who sent it."""


def sniff(data: bytes) -> Kind | None:
    """The file kind from its first bytes, or None."""
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if data.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    if data.startswith(b"\x76\x2f\x31\x01"):
        return "exr"
    if data.startswith(b"\x93NUMPY"):
        return "npy"
    return None


def check_size(data: bytes, name: str, limit: int = MAX_UPLOAD_BYTES) -> None:
    if len(data) == 0:
        raise UploadError(f"{name} is empty")
    if len(data) > limit:
        raise UploadError(f"{name} is {len(data) / 2**20:.1f} MB; the limit is {limit / 2**20:.0f} MB")


def _check_pixels(width: int, height: int, name: str) -> None:
    if width <= 0 or height <= 0:
        raise UploadError(f"{name} declares an empty image ({width}x{height})")
    if width * height > MAX_DECODE_PIXELS:
        raise UploadError(
            f"{name} declares {width}x{height} pixels ({width * height / 1e6:.0f} MP); "
            f"the limit is {MAX_DECODE_PIXELS / 1e6:.0f} MP"
        )


def exr_size(data: bytes, name: str) -> tuple[int, int]:
    """(W, H) from an EXR header's dataWindow, read without decoding any pixel."""
    pos = 8  # magic + version
    while pos < len(data):
        end = data.find(b"\x00", pos)
        if end < 0:
            break
        attr = data[pos:end]
        if not attr:
            break
        type_end = data.find(b"\x00", end + 1)
        if type_end < 0 or type_end + 5 > len(data):
            break
        (size,) = struct.unpack("<i", data[type_end + 1 : type_end + 5])
        value = data[type_end + 5 : type_end + 5 + size]
        if attr == b"dataWindow" and len(value) == 16:
            xmin, ymin, xmax, ymax = struct.unpack("<4i", value)
            return xmax - xmin + 1, ymax - ymin + 1
        pos = type_end + 5 + size
    raise UploadError(f"{name} is not a readable EXR file: no dataWindow in its header")


def _decode_exr(data: bytes, name: str) -> np.ndarray:
    from ghost.data.io import read_exr

    _check_pixels(*exr_size(data, name), name)
    # OpenEXR reads from paths only; the temporary file never takes the upload's name.
    with tempfile.TemporaryDirectory(prefix="ghost-viz-") as folder:
        path = Path(folder) / "upload.exr"
        path.write_bytes(data)
        try:
            return read_exr(path)
        except ValueError as error:
            raise UploadError(f"{name} is not a readable EXR file") from error


def _decode_raster(data: bytes, kind: Kind, name: str) -> np.ndarray:
    """PNG/JPEG/WEBP -> uint8/uint16/float array, (H, W) or (H, W, C) in RGB(A) order, fully checked."""
    from PIL import Image, ImageOps

    with warnings.catch_warnings():
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        try:
            image = Image.open(io.BytesIO(data), formats=[PIL_FORMATS[kind]])
            _check_pixels(*image.size, name)
            image.load()  # raises on truncated or corrupt data (LOAD_TRUNCATED_IMAGES stays off)
        except UploadError:
            raise
        except (Image.DecompressionBombError, Image.DecompressionBombWarning) as error:
            raise UploadError(f"{name} declares too many pixels; the limit is {MAX_DECODE_PIXELS / 1e6:.0f} MP") from error
        except (OSError, SyntaxError, ValueError) as error:
            raise UploadError(f"{name} is not a readable {kind.upper()} image: {error}") from error
    if kind == "png":
        # Pillow clips 16-bit colour PNGs to 8 bits; OpenCV keeps them. Pillow has already checked the file.
        import cv2

        raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise UploadError(f"{name} is not a readable PNG image")
        if raw.ndim == 3:
            raw = raw[..., [2, 1, 0, 3][: raw.shape[2]]] if raw.shape[2] >= 3 else raw
        return raw
    # Phones store the orientation in EXIF; apply it once, here.
    image = ImageOps.exif_transpose(image)
    if image.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        return np.asarray(image)
    if image.mode not in ("L", "RGB", "RGBA", "LA"):
        image = image.convert("RGBA" if "transparency" in image.info else "RGB")
    return np.asarray(image)


def _to_rgb(array: np.ndarray, name: str) -> np.ndarray:
    """Any decoded array -> float32 (H, W, 3) in [0, 1]; alpha is dropped (like ghost.data.io.read_image)."""
    if array.dtype == np.uint8:
        image = array.astype(np.float32) / 255.0
    elif array.dtype == np.uint16:
        image = array.astype(np.float32) / 65535.0
    elif array.dtype in (np.int32, np.uint32):
        peak = max(float(array.max()), 1.0)
        image = array.astype(np.float32) / (65535.0 if peak <= 65535 else peak)
    elif np.issubdtype(array.dtype, np.floating):
        image = np.nan_to_num(array.astype(np.float32), nan=0.0, posinf=1.0, neginf=0.0)
    else:
        raise UploadError(f"{name}: unsupported pixel type {array.dtype}")
    if image.ndim == 2:
        image = image[..., None]
    if image.shape[2] in (1, 2):  # grey, grey + alpha
        image = np.repeat(image[..., :1], 3, axis=2)
    return np.ascontiguousarray(np.clip(image[..., :3], 0.0, 1.0), dtype=np.float32)


def _linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    linear = np.clip(linear, 0.0, 1.0)
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.power(linear, 1 / 2.4) - 0.055).astype(np.float32)


def _kind(data: bytes, name: str, allowed: tuple[Kind, ...]) -> Kind:
    kind = sniff(data)
    if kind not in allowed:
        what = "an unknown format" if kind is None else kind.upper()
        raise UploadError(f"{name} is {what}; expected {', '.join(k.upper() for k in allowed)}")
    return kind


def decode_image(data: bytes, name: str) -> tuple[np.ndarray, list[str]]:
    """A photo upload -> (RGB float32 (H, W, 3) in [0, 1], notes for the user)."""
    check_size(data, name)
    kind = _kind(data, name, ("png", "jpeg", "webp", "exr"))
    notes: list[str] = []
    if kind == "exr":
        linear = _decode_exr(data, name)
        if linear.ndim == 3 and linear.shape[2] > 3:
            linear = linear[..., :3]
        notes.append("EXR read as linear light and converted to sRGB")
        return _to_rgb(_linear_to_srgb(linear), name), notes
    return _to_rgb(_decode_raster(data, kind, name), name), notes


def decode_mask(data: bytes, name: str) -> np.ndarray:
    """A mask upload -> bool (H, W): True where any colour channel is non-zero."""
    check_size(data, name)
    kind = _kind(data, name, ("png", "jpeg", "webp", "exr"))
    raw = _decode_exr(data, name) if kind == "exr" else _decode_raster(data, kind, name)
    if raw.ndim == 3:
        raw = raw[..., :3] if raw.shape[2] >= 3 else raw[..., :1]
        return np.any(raw > (127 if kind == "jpeg" else 0), axis=2)
    return raw > (127 if kind == "jpeg" else 0)  # JPEG ringing would otherwise grow the mask


def decode_depth(data: bytes, name: str) -> np.ndarray:
    """A depth upload -> float32 (H, W) metres, 0 = invalid (the rules of ghost.data.io.read_depth)."""
    check_size(data, name)
    kind = _kind(data, name, ("npy", "exr", "png"))
    if kind == "npy":
        try:
            depth = np.squeeze(np.load(io.BytesIO(data), allow_pickle=False))
        except Exception as error:  # numpy raises ValueError, EOFError, ... for broken headers
            raise UploadError(f"{name} is not a readable .npy array: {error}") from error
    elif kind == "exr":
        depth = _decode_exr(data, name)
        depth = depth if depth.ndim == 2 else depth[..., 0]
    else:
        depth = _decode_raster(data, "png", name)
    try:  # the library's rules for depth files, reported to the person who sent this one
        if kind == "png":
            depth = depth_from_png16(depth, name)
        depth = clean_depth(depth, name)
    except ValueError as error:
        raise UploadError(str(error)) from error
    _check_pixels(depth.shape[1], depth.shape[0], name)
    return depth


def parse_intrinsics(data: bytes, name: str) -> tuple[np.ndarray, tuple[int, int] | None]:
    """An intrinsics upload -> (K (3, 3), (H, W) it belongs to or None when the file does not say)."""
    check_size(data, name, MAX_INTRINSICS_BYTES)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise UploadError(f"{name} is not a text file") from error
    values: object = None
    try:
        values = json.loads(text)
    except json.JSONDecodeError:
        try:
            import yaml

            values = yaml.safe_load(text)
        except Exception:
            values = None
    size = None
    if isinstance(values, dict):
        try:
            if "K" in values:
                K = np.asarray(values["K"], dtype=np.float64).reshape(3, 3)
            else:
                K = geometry.intrinsics_matrix(*(float(values[k]) for k in ("fx", "fy", "cx", "cy")))
            if "xres" in values and "yres" in values:
                size = (int(values["yres"]), int(values["xres"]))
        except (KeyError, TypeError, ValueError) as error:
            raise UploadError(f"{name}: expected fx, fy, cx, cy (or K as a 3x3 list): {error}") from error
    else:
        try:
            numbers = [float(t) for t in text.replace(",", " ").replace("[", " ").replace("]", " ").split()]
        except ValueError as error:
            raise UploadError(f"{name}: expected JSON/YAML with fx, fy, cx, cy or 4 / 9 numbers") from error
        if len(numbers) == 4:
            K = geometry.intrinsics_matrix(*numbers)
        elif len(numbers) == 9:
            K = np.asarray(numbers, dtype=np.float64).reshape(3, 3)
        else:
            raise UploadError(f"{name}: expected 4 numbers (fx fy cx cy) or 9 (K), found {len(numbers)}")
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise UploadError(f"{name}: the focal lengths must be positive and finite")
    return K, size


def fit_for_models(sample: Sample, max_side: int = MAX_WORK_SIDE) -> tuple[Sample, list[str]]:
    """Shrink a large frame (K, mask, depth and normals with it) so that its longer side is ``max_side``."""
    h, w = sample.size
    if max(h, w) <= max_side:
        return sample, []
    scale = max_side / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    return sample.resized(nh, nw), [f"{w}x{h} photo shrunk to {nw}x{nh} for the models"]


def match_size(array: np.ndarray, size: tuple[int, int], what: str, original: tuple[int, int]) -> np.ndarray:
    """An extra layer (mask, depth) uploaded for the photo -> the working size (nearest neighbour).

    It must have the photo's original size or its working size (or the same aspect ratio, within a pixel).
    """
    import cv2

    h, w = array.shape[:2]
    if (h, w) == tuple(size):
        return array
    oh, ow = original
    if not (math.isclose(w / h, ow / oh, rel_tol=0.01) or (h, w) == tuple(original)):
        raise UploadError(f"the {what} is {w}x{h} but the photo is {ow}x{oh}: they must show the same view")
    source = array.astype(np.uint8) if array.dtype == np.bool_ else array
    out = cv2.resize(source, (size[1], size[0]), interpolation=cv2.INTER_NEAREST)
    return out.astype(bool) if array.dtype == np.bool_ else out
