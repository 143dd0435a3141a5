"""Uploads -> arrays in the project's conventions, with caps, so a hostile or broken file is one error.

Everything a browser sends is untrusted: the kind of file is decided by its magic bytes (never by its
name or the browser's MIME type), the size is capped before decoding, and what the file will decode to
(pixels, and pixels x channels x bit depth) is read from its header and capped before any pixel is
decoded. Header walks only move forward and check every declared size against the bytes given. A photo
is shrunk to the working size in its own 8/16-bit samples before it becomes float. Every decoder
failure becomes an ``UploadError`` whose message names the file; the caller turns that into a
notification in the tab that sent it. docs/RELIABILITY.md lists the caps.

Accepted: photos as PNG (8/16-bit), JPEG, WEBP or EXR; masks as PNG/JPEG/WEBP/EXR; ground-truth depth
as ``.npy`` (metres), EXR (first channel, metres) or 16-bit PNG (millimetres); intrinsics as JSON or
YAML (``fx, fy, cx, cy`` with optional ``xres, yres``, or ``K`` as a 3x3 list) or plain text with 4 or 9
numbers, checked once scaled to the photo (``validate_intrinsics``).
"""

from __future__ import annotations

import io
import json
import math
import struct
import tempfile
import warnings
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np

from ghost import geometry
from ghost.data import Sample
from ghost.data.io import clean_depth, depth_from_png16

MAX_UPLOAD_BYTES = 50 * 2**20  # websockets already caps one message at 50 MB; a file gets the same
MAX_DECODE_PIXELS = 50_000_000  # a 50-megapixel photo is accepted (and shrunk); beyond, refused unread
# What one decode may allocate, in the decoder's own sample type (EXR: float32, as it is read): a 40 MP
# 16-bit RGBA PNG (305 MiB) passes, a 16-channel 4000x4000 EXR (977 MiB) does not.
MAX_DECODE_BYTES = 320 * 2**20
MAX_WORK_SIDE = 1280  # larger photos are shrunk for the models (the networks run at 256 anyway)
# GHOST's networks see every photo at 4:3 (256x192; TransDINO at 384x288) and mono-lite at 128 px wide:
# a photo longer than 4:1 would be squeezed more than 3x and give mono-lite an input of 128 x 512+.
MAX_PHOTO_ASPECT = 4.0
MIN_PHOTO_SIDE = 16
MAX_INTRINSICS_BYTES = 64 * 1024
MAX_INTRINSICS_NESTING = 8  # K is a list of lists: two levels under the top-level object are enough
MAX_EXR_ATTRIBUTES = 1024  # a real header holds a dozen; the walk stops here whatever the file says
EXR_NAME_LIMIT = 256  # bytes of an attribute's name or type, terminating zero included (the EXR spec's)
EXR_SAMPLE_BYTES = 4  # read_exr returns float32 whatever the file stores

Kind = Literal["png", "jpeg", "webp", "exr", "npy"]
PIL_FORMATS = {"png": "PNG", "jpeg": "JPEG", "webp": "WEBP"}
PNG_CHANNELS = {0: 1, 2: 3, 3: 4, 4: 4, 6: 4}  # colour type -> channels as OpenCV decodes it (palette may gain alpha)


class UploadError(ValueError):
    """An upload that cannot be used; the message is meant for the person who sent it."""


class Header(NamedTuple):
    """What a file says it decodes to, read without decoding a pixel."""

    width: int
    height: int
    channels: int
    bytes_per_sample: int
    orientation: int = 1  # EXIF's (1-8) for JPEG/WEBP: how the stored pixels are turned for display
    focal_35mm: float | None = None  # EXIF's FocalLengthIn35mmFilm (mm), as phones and most cameras write it

    @property
    def decoded_bytes(self) -> int:
        return self.width * self.height * self.channels * self.bytes_per_sample


class Photo(NamedTuple):
    """A decoded photo at its working size, the size it was uploaded at, and notes for the user."""

    rgb: np.ndarray  # float32 (h, w, 3) in [0, 1], longer side at most the working size
    original_size: tuple[int, int]  # (H, W) as uploaded, after the EXIF orientation
    notes: list[str]
    K: np.ndarray | None = None  # at the working size, from the EXIF focal length when the file has one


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


def check_header(header: Header, name: str) -> None:
    """Refuse, before decoding, what would be empty or cost more than the pixel and memory caps."""
    width, height = header.width, header.height
    if width <= 0 or height <= 0:
        raise UploadError(f"{name} declares an empty image ({width}x{height})")
    if width * height > MAX_DECODE_PIXELS:
        raise UploadError(
            f"{name} declares {width}x{height} pixels ({width * height / 1e6:.0f} MP); "
            f"the limit is {MAX_DECODE_PIXELS / 1e6:.0f} MP"
        )
    if header.decoded_bytes > MAX_DECODE_BYTES:
        raise UploadError(
            f"{name} would decode to {header.decoded_bytes / 2**20:.0f} MB ({width}x{height}, {header.channels} "
            f"channels of {8 * header.bytes_per_sample} bits); the limit is {MAX_DECODE_BYTES / 2**20:.0f} MB"
        )


def check_photo_shape(width: int, height: int, name: str) -> None:
    """Refuse a photo the networks cannot use: a strip too thin, or too far from their 4:3."""
    if min(width, height) < MIN_PHOTO_SIDE:
        raise UploadError(f"{name} is {width}x{height}: a photo needs at least {MIN_PHOTO_SIDE} px on each side")
    aspect = max(width, height) / min(width, height)
    if aspect > MAX_PHOTO_ASPECT:
        raise UploadError(
            f"{name} is {width}x{height} ({aspect:.1f}:1): GHOST's networks see a photo at 4:3, so one beyond "
            f"{MAX_PHOTO_ASPECT:.0f}:1 would be squeezed past use; crop it to the glass first"
        )


def png_header(data: bytes, name: str) -> Header:
    """Size, channels and bit depth from a PNG's IHDR chunk (fixed offsets: nothing to walk)."""
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise UploadError(f"{name} is not a readable PNG image: no IHDR chunk")
    width, height = struct.unpack(">II", data[16:24])
    bit_depth, colour_type = data[24], data[25]
    if colour_type not in PNG_CHANNELS:
        raise UploadError(f"{name} is not a readable PNG image: colour type {colour_type}")
    return Header(width, height, PNG_CHANNELS[colour_type], 2 if bit_depth > 8 else 1)


def _c_string(data: bytes, pos: int, name: str) -> tuple[bytes, int]:
    """The zero-terminated string at ``pos`` (at most EXR_NAME_LIMIT bytes) and the position after it."""
    end = data.find(b"\x00", pos, pos + EXR_NAME_LIMIT)
    if end < 0:
        raise UploadError(f"{name} is not a readable EXR file: its header is cut or malformed")
    return data[pos:end], end + 1


def _exr_channel_count(value: bytes, name: str) -> int:
    """Channels in an EXR ``chlist``: (name, 0, pixel type, pLinear, 3 reserved, x/y sampling) each."""
    pos, count = 0, 0
    while True:
        channel, pos = _c_string(value, pos, name)
        if not channel:
            return count
        if pos + 16 > len(value):
            raise UploadError(f"{name} is not a readable EXR file: its channel list is cut")
        pos, count = pos + 16, count + 1


def exr_header(data: bytes, name: str) -> Header:
    """(W, H, channels) from an EXR header, read in one forward pass without decoding any pixel.

    Every attribute is (name, type, int32 size, value); each size is checked against the bytes given
    before the walk moves past it, and the walk ends after MAX_EXR_ATTRIBUTES whatever the file says.
    """
    pos, window, channels = 8, None, None  # magic + version
    for _ in range(MAX_EXR_ATTRIBUTES):
        attribute, pos = _c_string(data, pos, name)
        if not attribute:  # the header's terminating zero
            break
        _, pos = _c_string(data, pos, name)  # its type name
        if pos + 4 > len(data):
            raise UploadError(f"{name} is not a readable EXR file: its header is cut")
        (size,) = struct.unpack("<i", data[pos : pos + 4])
        pos += 4
        if size < 0 or pos + size > len(data):
            raise UploadError(
                f"{name} is not a readable EXR file: attribute {attribute[:40]!r} declares "
                f"{size} bytes, {len(data) - pos} remain"
            )
        value, pos = data[pos : pos + size], pos + size
        if attribute == b"dataWindow" and size == 16:
            xmin, ymin, xmax, ymax = struct.unpack("<4i", value)
            window = (xmax - xmin + 1, ymax - ymin + 1)
        elif attribute == b"channels":
            channels = _exr_channel_count(value, name)
    if window is None or not channels:
        raise UploadError(f"{name} is not a readable EXR file: no dataWindow or channels in its header")
    return Header(*window, channels, EXR_SAMPLE_BYTES)


def _decode_exr(data: bytes, name: str) -> np.ndarray:
    from ghost.data.io import read_exr

    # OpenEXR reads from paths only; the temporary file never takes the upload's name.
    with tempfile.TemporaryDirectory(prefix="ghost-viz-") as folder:
        path = Path(folder) / "upload.exr"
        path.write_bytes(data)
        try:
            return read_exr(path)
        except ValueError as error:
            raise UploadError(f"{name} is not a readable EXR file") from error


def raster_header(data: bytes, kind: Kind, name: str) -> Header:
    """PNG from its IHDR; JPEG/WEBP from Pillow's lazy open (8-bit samples, one per band)."""
    if kind == "png":
        return png_header(data, name)
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # our own caps decide
            image = Image.open(io.BytesIO(data), formats=[PIL_FORMATS[kind]])
    except Image.DecompressionBombError as error:
        raise UploadError(f"{name} declares too many pixels; the limit is {MAX_DECODE_PIXELS / 1e6:.0f} MP") from error
    except (OSError, SyntaxError, ValueError) as error:
        raise UploadError(f"{name} is not a readable {kind.upper()} image: {error}") from error
    width, height = image.size
    orientation, focal_35mm = _exif_camera(image)
    return Header(width, height, max(len(image.getbands()), 3), 1, orientation, focal_35mm)


def read_header(data: bytes, kind: Kind, name: str) -> Header:
    return exr_header(data, name) if kind == "exr" else raster_header(data, kind, name)


def _decode_pixels(
    data: bytes, kind: Kind, name: str, header: Header | None = None, max_side: int | None = None
) -> np.ndarray:
    """Any image upload -> its decoded array, once its header (read here unless given) passes the caps."""
    header = header or read_header(data, kind, name)
    check_header(header, name)
    return _decode_exr(data, name) if kind == "exr" else _decode_raster(data, kind, name, header, max_side)


def _decode_raster(data: bytes, kind: Kind, name: str, header: Header, max_side: int | None = None) -> np.ndarray:
    """PNG/JPEG/WEBP -> uint8/uint16/float array, (H, W) or (H, W, C) in RGB(A) order, fully checked,
    turned by its EXIF orientation (JPEG, WEBP).

    With ``max_side``, a JPEG is decoded at the smallest DCT scale (1/2, 1/4, 1/8) that keeps its longer
    side at least that long.
    """
    if kind in ("png", "webp"):
        # OpenCV keeps 16-bit colour, which Pillow clips to 8 bits, and decodes a WEBP into one buffer
        # of its size (Pillow holds four times as much while it decodes one). None means a broken file.
        import cv2

        raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise UploadError(f"{name} is not a readable {kind.upper()} image")
        if raw.ndim == 3 and raw.shape[2] in (3, 4):  # BGR(A) -> RGB(A), in place: no second full-size copy
            cv2.cvtColor(raw, cv2.COLOR_BGR2RGB if raw.shape[2] == 3 else cv2.COLOR_BGRA2RGBA, dst=raw)
        return _orient(raw, header.orientation) if kind == "webp" else raw
    from PIL import Image, ImageOps

    try:
        image = Image.open(io.BytesIO(data), formats=[PIL_FORMATS[kind]])
        if kind == "jpeg" and max_side is not None and max(image.size) > max_side:
            scale = max_side / max(image.size)
            image.draft(image.mode, (math.ceil(image.width * scale), math.ceil(image.height * scale)))
        image.load()  # raises on truncated or corrupt data (LOAD_TRUNCATED_IMAGES stays off)
    except (OSError, SyntaxError, ValueError) as error:
        raise UploadError(f"{name} is not a readable {kind.upper()} image: {error}") from error
    # Phones store the orientation in EXIF; apply it once, here.
    image = ImageOps.exif_transpose(image)
    if image.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        return np.asarray(image)
    if image.mode not in ("L", "RGB", "RGBA", "LA"):
        image = image.convert("RGBA" if "transparency" in image.info else "RGB")
    return np.asarray(image)


def _exif_camera(image) -> tuple[int, float | None]:
    """(orientation 1-8, focal length in 35 mm equivalent or None) from the EXIF block a phone wrote in
    a lazily opened Pillow image; a missing or broken block gives (1, None): the photo as stored, and
    no focal length."""
    from ghost.data.io import exif_focal_35mm

    try:
        orientation = int(image.getexif().get(0x0112, 1))
    except Exception:
        return 1, None
    return orientation, exif_focal_35mm(image)


def _orient(array: np.ndarray, orientation: int) -> np.ndarray:
    """The stored pixels turned the way EXIF says they are displayed (views, no copy)."""
    turned = {
        2: lambda a: a[:, ::-1], 3: lambda a: a[::-1, ::-1], 4: lambda a: a[::-1],
        5: lambda a: a.swapaxes(0, 1), 6: lambda a: np.rot90(a, -1), 7: lambda a: np.rot90(a, 2).swapaxes(0, 1),
        8: lambda a: np.rot90(a, 1),
    }  # fmt: skip
    return turned[orientation](array) if orientation in turned else array


def _shrink(array: np.ndarray, max_side: int) -> np.ndarray:
    """Area-average ``array`` so its longer side is ``max_side``, in its own sample type (before any float copy)."""
    import cv2

    h, w = array.shape[:2]
    if max(h, w) <= max_side:
        return array
    scale = max_side / max(h, w)
    if array.dtype not in (np.uint8, np.uint16, np.float32):
        array = array.astype(np.float32)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    if array.ndim == 3 and array.shape[2] > 4:  # OpenCV resizes at most 4 channels at a time
        groups = [
            cv2.resize(np.ascontiguousarray(array[..., i : i + 4]), size, interpolation=cv2.INTER_AREA)
            for i in range(0, array.shape[2], 4)
        ]
        return np.dstack(groups)
    return cv2.resize(array, size, interpolation=cv2.INTER_AREA)


def _to_rgb(array: np.ndarray, name: str) -> np.ndarray:
    """Any decoded array -> float32 (H, W, 3) in [0, 1]; alpha is dropped (like ghost.data.io.read_image)."""
    if array.ndim == 3 and array.shape[2] > 3:
        array = array[..., :3]  # before the float copy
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


def decode_image(data: bytes, name: str, max_side: int = MAX_WORK_SIDE) -> Photo:
    """A photo upload -> its RGB at the working size (longer side at most ``max_side``), original size, notes.

    The header decides first: caps (``check_header``) and shape (``check_photo_shape``). Pixels are
    shrunk in the file's own 8/16-bit or float samples, so the float32 copy is the working size's.
    """
    check_size(data, name)
    kind = _kind(data, name, ("png", "jpeg", "webp", "exr"))
    header = read_header(data, kind, name)
    check_photo_shape(header.width, header.height, name)
    notes: list[str] = []
    if kind == "exr":
        # every channel is shrunk: slicing off the extra ones first would copy the full-size array
        linear = _shrink(_decode_pixels(data, kind, name, header), max_side)
        original = (header.height, header.width)
        if linear.ndim == 3 and linear.shape[2] > 3:
            linear = linear[..., :3]
        rgb = _to_rgb(_linear_to_srgb(linear), name)
        notes.append("EXR read as linear light and converted to sRGB")
    else:
        raw = _decode_pixels(data, kind, name, header, max_side)
        turned = (raw.shape[0] >= raw.shape[1]) != (header.height >= header.width)  # EXIF turned it a quarter
        original = (header.width, header.height) if turned else (header.height, header.width)
        rgb = _to_rgb(_shrink(raw, max_side), name)
    if rgb.shape[:2] != tuple(original):
        notes.append(f"{original[1]}x{original[0]} photo shrunk to {rgb.shape[1]}x{rgb.shape[0]} for the models")
    return Photo(rgb, tuple(original), notes, _exif_intrinsics(header, rgb.shape[:2], name, notes))


def _exif_intrinsics(header: Header, size: tuple[int, int], name: str, notes: list[str]) -> np.ndarray | None:
    """K at the working ``size`` from the photo's EXIF focal length, or None; a focal length no
    camera has (a field of view outside validate_intrinsics' range) is left out, with a note."""
    if header.focal_35mm is None:
        return None
    h, w = size
    K = geometry.intrinsics_from_35mm(w, h, header.focal_35mm)
    try:
        K = validate_intrinsics(K, size, name)
    except UploadError as error:
        notes.append(f"EXIF focal length {header.focal_35mm:g} mm (35 mm equivalent) not used: {error}")
        return None
    fov = math.degrees(2 * math.atan(w / 2 / K[0, 0]))
    notes.append(f"intrinsics from EXIF: {header.focal_35mm:g} mm in 35 mm equivalent, {fov:.0f} degrees across")
    return K


def decode_mask(data: bytes, name: str) -> np.ndarray:
    """A mask upload -> bool (H, W): True where any colour channel is non-zero."""
    check_size(data, name)
    kind = _kind(data, name, ("png", "jpeg", "webp", "exr"))
    raw = _decode_pixels(data, kind, name)
    if raw.ndim == 3:
        raw = raw[..., :3] if raw.shape[2] >= 3 else raw[..., :1]
        return np.any(raw > (127 if kind == "jpeg" else 0), axis=2)
    return raw > (127 if kind == "jpeg" else 0)  # JPEG ringing would otherwise grow the mask


def _load_npy(data: bytes, name: str) -> np.ndarray:
    """A .npy upload, its declared shape checked against the caps and the bytes sent before reading."""
    from numpy.lib import format as npy

    stream = io.BytesIO(data)
    try:
        version = npy.read_magic(stream)
        read_header = {(1, 0): npy.read_array_header_1_0, (2, 0): npy.read_array_header_2_0}.get(version)
        if read_header is None:
            raise ValueError(f"format version {version} (1.0 and 2.0 are read)")
        shape, _, dtype = read_header(stream)
    except Exception as error:  # numpy raises ValueError, EOFError, ... for broken headers
        raise UploadError(f"{name} is not a readable .npy array: {error}") from error
    if dtype.hasobject:
        raise UploadError(f"{name} holds Python objects; a depth map is an array of numbers")
    count = math.prod(shape)
    if count > MAX_DECODE_PIXELS or count * dtype.itemsize > len(data):
        raise UploadError(
            f"{name} declares an array of shape {shape} that its {len(data)} bytes cannot hold "
            f"or that exceeds {MAX_DECODE_PIXELS / 1e6:.0f} M values"
        )
    try:
        return np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as error:
        raise UploadError(f"{name} is not a readable .npy array: {error}") from error


def decode_depth(data: bytes, name: str) -> np.ndarray:
    """A depth upload -> float32 (H, W) metres, 0 = invalid (the rules of ghost.data.io.read_depth)."""
    check_size(data, name)
    kind = _kind(data, name, ("npy", "exr", "png"))
    if kind == "npy":
        depth = np.squeeze(_load_npy(data, name))
    else:
        depth = _decode_pixels(data, kind, name)
        if kind == "exr" and depth.ndim == 3:
            depth = depth[..., 0]
    try:  # the library's rules for depth files, reported to the person who sent this one
        if kind == "png":
            depth = depth_from_png16(depth, name)
        depth = clean_depth(depth, name)
    except ValueError as error:
        raise UploadError(str(error)) from error
    return depth


def _nesting(value: object, limit: int) -> int:
    """How deeply lists and dicts nest in ``value`` (iteratively, and no further than ``limit + 1``)."""
    deepest, stack = 0, [(value, 0)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, (list, dict)):
            deepest = max(deepest, depth + 1)
            if deepest > limit:
                break
            stack.extend((child, depth + 1) for child in (item.values() if isinstance(item, dict) else item))
    return deepest


def _load_yaml(text: str) -> object:
    """YAML without anchors or aliases (whose expansion is unbounded) and at most MAX_INTRINSICS_NESTING deep.

    The event stream is read first: its length is bounded by the text's, and nothing is built from it.
    """
    import yaml

    depth = 0
    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
            raise ValueError("anchors and aliases are not accepted")
        if isinstance(event, yaml.CollectionStartEvent):
            depth += 1
            if depth > MAX_INTRINSICS_NESTING:
                raise ValueError(f"nested deeper than {MAX_INTRINSICS_NESTING} levels")
        elif isinstance(event, yaml.CollectionEndEvent):
            depth -= 1
    return yaml.safe_load(text)


def _structured(text: str, name: str) -> object:
    """The JSON or YAML object in ``text``, or None when it is neither (then it may be plain numbers)."""
    try:
        values = json.loads(text)
    except RecursionError as error:
        raise UploadError(f"{name}: nested too deeply to be intrinsics") from error
    except json.JSONDecodeError:
        try:
            values = _load_yaml(text)
        except ValueError as error:
            raise UploadError(f"{name}: {error}") from error
        except Exception:  # not YAML either: plain numbers, or nothing
            return None
    if _nesting(values, MAX_INTRINSICS_NESTING) > MAX_INTRINSICS_NESTING:
        raise UploadError(f"{name}: nested deeper than {MAX_INTRINSICS_NESTING} levels")
    return values


def _image_size(values: dict, name: str) -> tuple[int, int] | None:
    """(H, W) from ``xres``/``yres`` when both are given: whole, positive numbers of pixels."""
    if "xres" not in values or "yres" not in values:
        return None
    size = []
    for key in ("yres", "xres"):
        try:
            value = float(values[key])
        except (TypeError, ValueError, OverflowError) as error:
            raise UploadError(f"{name}: {key} must be a number of pixels: {error}") from error
        if not (math.isfinite(value) and value.is_integer() and 1 <= value <= 1_000_000):
            raise UploadError(f"{name}: {key} must be a whole number of pixels from 1 to 1000000, not {values[key]!r}")
        size.append(int(value))
    return size[0], size[1]


def parse_intrinsics(data: bytes, name: str) -> tuple[np.ndarray, tuple[int, int] | None]:
    """An intrinsics upload -> (K (3, 3), (H, W) it belongs to or None when the file does not say).

    K is only parsed here; ``validate_intrinsics`` checks it once it is scaled to the photo.
    """
    check_size(data, name, MAX_INTRINSICS_BYTES)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise UploadError(f"{name} is not a text file") from error
    values = _structured(text, name)
    size = None
    try:
        if isinstance(values, dict):
            if "K" in values:
                K = np.asarray(values["K"], dtype=np.float64).reshape(3, 3)
            else:
                K = geometry.intrinsics_matrix(*(float(values[k]) for k in ("fx", "fy", "cx", "cy")))
            size = _image_size(values, name)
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
    except UploadError:
        raise
    except (KeyError, TypeError, ValueError, OverflowError) as error:
        raise UploadError(f"{name}: expected fx, fy, cx, cy (or K as a 3x3 list): {error}") from error
    if not np.all(np.isfinite(K)):
        raise UploadError(f"{name}: every entry of K must be a finite number")
    if abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9 or K[2, 2] <= 0:
        raise UploadError(f"{name}: K's last row must be (0, 0, 1), not {tuple(K[2])}")
    return K / K[2, 2], size


def validate_intrinsics(K: np.ndarray, size: tuple[int, int], name: str) -> np.ndarray:
    """K once it is scaled to the (H, W) photo: finite, positive focal lengths, both fields of view
    within (1, 179) degrees, the principal point within a photo's width/height of the photo, invertible."""
    h, w = size
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise UploadError(f"{name}: K must be a 3x3 matrix of finite numbers")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (fx > 0 and fy > 0):
        raise UploadError(f"{name}: the focal lengths must be positive (fx {fx:g}, fy {fy:g})")
    fov_x, fov_y = (math.degrees(2 * math.atan2(side / 2, f)) for side, f in ((w, fx), (h, fy)))
    if not (1 < fov_x < 179 and 1 < fov_y < 179):
        raise UploadError(
            f"{name}: fx {fx:g}, fy {fy:g} give a field of view of {fov_x:.3g} x {fov_y:.3g} degrees "
            f"on this {w}x{h} photo; a camera's lies between 1 and 179"
        )
    if not (-w <= cx <= 2 * w and -h <= cy <= 2 * h):
        raise UploadError(f"{name}: the principal point ({cx:g}, {cy:g}) lies far outside this {w}x{h} photo")
    if abs(np.linalg.det(K)) < 1e-12 * fx * fy:
        raise UploadError(f"{name}: K is not invertible")
    return K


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
