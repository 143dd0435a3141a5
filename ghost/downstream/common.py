"""What the foundation-model adapters share: clear setup errors, the resize record, output clean-up.

Every adapter (moge2, da3, depth_pro, metric3d, vggt) is split the same way:

* ``preprocess(rgb, K, ...) -> (inputs, Letterbox)``: pure NumPy, our (H, W, 3) [0, 1] image to the
  arrays the model expects, plus the record that undoes the resize, crop or padding;
* the model call (the only code that needs the package and torch), which turns the model's tensors
  into a dict of NumPy arrays;
* ``postprocess(outputs, letterbox, ...) -> DepthPrediction``: pure NumPy, back at the input
  resolution, invalid pixels as 0, K in input pixels.

The tests run ``preprocess`` and ``postprocess`` against stand-ins that follow each model's
documented output contract, and, where the package installs, against the real network.
"""

from __future__ import annotations

import importlib
import json
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import cv2
import numpy as np

from ghost import geometry
from ghost.data.io import to_unit_float

WEIGHTS_FLAG = "--depth-weights PATH"


class MissingPackageError(ImportError, ValueError):
    """A foundation model's package is not installed (a ValueError too, so CLIs report it cleanly)."""


class MissingWeightsError(FileNotFoundError):
    """A foundation model's weights were not given or are not where the user said."""


def import_package(module: str, *, model: str, install: str, kind: str = "depth model") -> ModuleType:
    """Import ``module`` or raise one message: what is missing and the command that installs it.
    ``kind`` names what the model is in that message ("depth model", "reconstruction model")."""
    try:
        return importlib.import_module(module)
    except ImportError as error:
        raise MissingPackageError(
            f"the {model} {kind} needs the Python module '{module}', which cannot be imported "
            f"({error}). Install it with: {install}  (nothing is downloaded at run time)."
        ) from error


def find_weights(
    path: str | Path | None,
    *,
    model: str,
    names: tuple[str, ...],
    get: str,
    flag: str = WEIGHTS_FLAG,
    kind: str = "depth model",
) -> Path:
    """The weights file or folder the user gave, checked before any package is imported.

    Args:
        path: what ``--depth-weights`` (or ``flag``) said; a file, or a folder holding one of ``names``.
        names: file or folder names accepted inside a folder, in order of preference; a name ending
            in "/" means the folder itself is the weights (e.g. "config.json/" for Hugging Face
            folders, returned as the folder).
        get: where to download them, for the message.
        flag: the flag that passes the weights, for the message ("--recon-weights PATH" for the
            reconstruction models of ``ghost.recon``).
        kind: what the model is, for the message ("depth model", "reconstruction model").
    """
    hint = f"pass {flag} (a local file or folder; nothing is downloaded). Get the weights from {get}"
    if path is None or str(path) == "":
        raise MissingWeightsError(f"the {model} {kind} needs its weights: {hint}")
    path = Path(path).expanduser()
    if not path.exists():
        raise MissingWeightsError(f"no {model} weights at {path}: {hint}")
    if path.is_file():
        return path
    for name in names:
        if name.endswith("/"):
            if (path / name.rstrip("/")).is_file():
                return path
        elif (path / name).exists():
            return path / name
    raise MissingWeightsError(f"{path} holds none of {', '.join(n.rstrip('/') for n in names)} for {model}: {hint}")


def read_json(path: Path) -> dict[str, Any]:
    try:
        value = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"cannot read {path}: {error}") from error
    if not isinstance(value, dict):
        raise ValueError(f"{path} must hold a JSON object")
    return value


def select_device(device: str | None) -> Any:
    """A torch.device: "auto" (or None) picks CUDA when there is one, else the CPU."""
    import torch

    if device in (None, "", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def load_state(module: Any, state: dict[str, Any], *, model: str, path: Path, ignore: tuple[str, ...] = ()) -> None:
    """Load ``state`` into ``module``, refusing a checkpoint that leaves parameters random.

    A key counts as loaded when it aliases a loaded tensor: safetensors' ``save_model`` (and so the
    Hugging Face mixins) store tied weights once.
    """
    missing, unexpected = module.load_state_dict(state, strict=False)
    own = module.state_dict()
    loaded = {own[k].data_ptr() for k in state if k in own}
    missing = [k for k in missing if own[k].data_ptr() not in loaded]
    check_state_dict(missing, unexpected, model=model, path=path, ignore=ignore)


def check_state_dict(
    missing: list[str], unexpected: list[str], *, model: str, path: Path, ignore: tuple[str, ...] = ()
) -> None:
    """Refuse a checkpoint that leaves parameters at their random initialisation (no silent fallback)."""
    missing = [k for k in missing if not any(part in k for part in ignore)]
    if missing or unexpected:
        raise ValueError(
            f"{path} does not fit the {model} network: {len(missing)} missing keys {missing[:4]}, "
            f"{len(unexpected)} unexpected keys {unexpected[:4]}; check the variant and the file"
        )


# --- geometry of the model input ----------------------------------------------------------------


@dataclass(frozen=True)
class Letterbox:
    """How our (H, W) image became the model's (canvas_h, canvas_w) input, so that it can be undone.

    The image is resized to ``resized`` = (h, w) and placed with its top-left corner at ``offset`` =
    (top, left) on the canvas: positive offsets are padding, negative ones are a crop. Canvas pixels
    outside the resized image are padding and give no depth; image pixels outside the canvas were
    cropped away and come back as 0 (invalid).
    """

    input_size: tuple[int, int]
    resized: tuple[int, int]
    canvas: tuple[int, int]
    offset: tuple[int, int] = (0, 0)

    @classmethod
    def identity(cls, size: tuple[int, int]) -> Letterbox:
        size = (int(size[0]), int(size[1]))
        return cls(size, size, size)

    @property
    def scale(self) -> tuple[float, float]:
        """(sx, sy): resized / input."""
        return self.resized[1] / self.input_size[1], self.resized[0] / self.input_size[0]

    def K_to_canvas(self, K: np.ndarray) -> np.ndarray:
        """Our K (input pixels) as the model's K (canvas pixels)."""
        sx, sy = self.scale
        K = geometry.scale_intrinsics(K, sx, sy)
        return geometry.crop_intrinsics(K, -self.offset[0], -self.offset[1])

    def K_to_input(self, K: np.ndarray) -> np.ndarray:
        """The model's K (canvas pixels) as K for the input image."""
        K = geometry.crop_intrinsics(K, self.offset[0], self.offset[1])
        sx, sy = self.scale
        return geometry.scale_intrinsics(K, 1.0 / sx, 1.0 / sy)

    def uncanvas(self, array: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """(canvas_h, canvas_w) -> (h, w): padding removed, cropped-away pixels filled with ``fill``."""
        (h, w), (ch, cw), (top, left) = self.resized, self.canvas, self.offset
        if array.shape[:2] != (ch, cw):
            raise ValueError(f"expected a {(ch, cw)} model output, got {array.shape[:2]}")
        out = np.full((h, w) + array.shape[2:], fill, dtype=array.dtype)
        r0, c0 = max(0, -top), max(0, -left)  # first resized-image pixel on the canvas
        r1, c1 = min(h, ch - top), min(w, cw - left)
        if r1 > r0 and c1 > c0:
            out[r0:r1, c0:c1] = array[r0 + top : r1 + top, c0 + left : c1 + left]
        return out

    def depth_to_input(self, depth: np.ndarray) -> np.ndarray:
        """A canvas depth map (0 = invalid) at the input size (see ``resize_depth``)."""
        return resize_depth(self.uncanvas(clean_depth(depth)), self.input_size)

    def map_to_input(self, values: np.ndarray) -> np.ndarray:
        """A canvas map of smooth values (confidence) at the input size, bilinear."""
        values = self.uncanvas(np.nan_to_num(np.asarray(values, dtype=np.float32)))
        h, w = self.input_size
        return values if values.shape == (h, w) else cv2.resize(values, (w, h), interpolation=cv2.INTER_LINEAR)


def resize_image(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """RGB (H, W, 3) float32 at (h, w): area averaging when shrinking, bicubic when growing, in [0, 1]."""
    h, w = size
    if rgb.shape[:2] == (h, w):
        return np.ascontiguousarray(rgb, dtype=np.float32)
    shrink = h * w < rgb.shape[0] * rgb.shape[1]
    out = cv2.resize(
        np.asarray(rgb, dtype=np.float32), (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC
    )
    return np.clip(out, 0.0, 1.0)


def clean_depth(depth: np.ndarray, *, max_depth: float | None = None) -> np.ndarray:
    """float32 depth with every non-finite, non-positive (or beyond ``max_depth``) pixel set to 0."""
    depth = np.asarray(depth, dtype=np.float32).copy()
    bad = ~np.isfinite(depth) | (depth <= 0)
    if max_depth is not None:
        bad |= depth >= max_depth
    depth[bad] = 0.0
    return depth


def resize_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Depth (0 = invalid) at (H, W): bilinear among valid pixels, validity by nearest neighbour.

    Plain bilinear would blend valid depth with the zeros of invalid pixels into depths that exist
    nowhere; dividing the interpolated depth by the interpolated validity weights averages valid
    neighbours only, and the nearest-neighbour validity keeps holes the size they were.
    """
    h, w = size
    depth = np.asarray(depth, dtype=np.float32)
    if depth.shape == (h, w):
        return depth
    valid = (depth > 0).astype(np.float32)
    weight = cv2.resize(valid, (w, h), interpolation=cv2.INTER_LINEAR)
    total = cv2.resize(depth * valid, (w, h), interpolation=cv2.INTER_LINEAR)
    keep = cv2.resize(valid, (w, h), interpolation=cv2.INTER_NEAREST) > 0.5
    keep &= weight > 1e-6
    return np.where(keep, total / np.maximum(weight, 1e-6), 0.0).astype(np.float32)


def focal_from_K(K: np.ndarray | None) -> float | None:
    """The mean of fx and fy of a (3, 3) K, or None."""
    if K is None:
        return None
    K = np.asarray(K, dtype=np.float64)
    return float((K[0, 0] + K[1, 1]) / 2)


def edge_to_centre(K: np.ndarray) -> np.ndarray:
    """K whose principal point uses the image-edge convention (centre = W / 2) in ours (centre = (W - 1) / 2).

    VGGT and Depth Anything 3 put the principal point of their estimated cameras at (W / 2, H / 2),
    coordinates in which the image spans [0, W]; our pixel centres are integers, the image spans
    [-0.5, W - 0.5], so the same physical point is half a pixel lower.
    """
    out = np.array(K, dtype=np.float64)
    out[0, 2] -= 0.5
    out[1, 2] -= 0.5
    return out


def to_chw(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) -> (3, H, W) float32, contiguous."""
    return np.ascontiguousarray(np.asarray(rgb, dtype=np.float32).transpose(2, 0, 1))


def check_rgb(rgb: np.ndarray) -> np.ndarray:
    """A depth model's input photo as float32 (H, W, 3) clipped to [0, 1]; uint8 / uint16 photos are
    brought to that scale first (ImageNet normalisation of 0-255 values would be silent nonsense)."""
    rgb = to_unit_float(rgb, "rgb")
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3), got shape {rgb.shape}")
    return np.clip(rgb, 0.0, 1.0)


def parse_depth_options(items: list[str] | None) -> dict[str, Any]:
    """``["key=value", ...]`` (the repeatable ``--depth-option``) as keyword options.

    Values are read as JSON where they parse (``5``, ``true``, ``0.5``, ``null``) and kept as strings
    otherwise (``repo=/opt/Metric3D``, ``device=cuda:1``); dashes in keys become underscores.
    """
    options: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--depth-option takes KEY=VALUE, got {item!r}")
        try:
            parsed: Any = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        options[key.strip().replace("-", "_")] = parsed
    return options
