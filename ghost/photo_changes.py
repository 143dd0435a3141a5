"""What a camera changes in a photo from one scene or setting to the next, as functions on an image.

Robustness checks run a model on a frame as it is and after each change, to see what a real upload
with other settings would get: auto exposure and auto white balance, another tone curve, JPEG, sensor
noise, a smaller or softer image. Each change is deterministic, so two models see the same photos.
"""

from __future__ import annotations

import io
from collections.abc import Callable

import cv2
import numpy as np
from PIL import Image

from ghost import geometry
from ghost.data.io import to_unit_float


def _jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    buffer = io.BytesIO()
    Image.fromarray((np.clip(image, 0, 1) * 255).round().astype(np.uint8)).save(buffer, "JPEG", quality=quality)
    return np.asarray(Image.open(buffer), dtype=np.float32) / 255


def _noise(image: np.ndarray, sigma: float) -> np.ndarray:
    rng = np.random.default_rng(0)
    return image + rng.normal(0.0, sigma, image.shape).astype(np.float32)


def _half_size(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    return cv2.resize(image, (w // 2, h // 2), interpolation=cv2.INTER_AREA)


# Each change takes an (H, W, 3) float32 image in [0, 1]; its result is clipped back there by apply().
# The names are command-line words (`ghost eval --change`): exposure and contrast are gains, gamma a
# power of the values, the white balances gains on red and blue, jpeg-30 the quality, noise-6 a
# Gaussian of 6 grey levels, blur-1.5 a Gaussian of sigma 1.5 px.
CHANGES: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "exposure-x0.6": lambda x: x * 0.6,
    "exposure-x1.4": lambda x: x * 1.4,
    "gamma-0.7": lambda x: x**0.7,
    "gamma-1.4": lambda x: x**1.4,
    "warm-white-balance": lambda x: x * np.float32([1.15, 1.0, 0.85]),
    "cool-white-balance": lambda x: x * np.float32([0.85, 1.0, 1.15]),
    "contrast-x0.6": lambda x: 0.5 + (x - 0.5) * 0.6,
    "jpeg-30": lambda x: _jpeg(x, 30),
    "noise-6": lambda x: _noise(x, 6 / 255),
    "half-size": _half_size,
    "blur-1.5": lambda x: cv2.GaussianBlur(x, (0, 0), 1.5),
    "greyscale": lambda x: np.repeat(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=-1),
}


AS_IS = "as-is"


def apply(name: str, rgb: np.ndarray, K: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """``rgb`` ((H, W, 3), 8- or 16-bit, or float in [0, 1]) after the change ``name``, as float32 in [0, 1],
    and ``K`` scaled with the image when the change resizes it ("as-is" changes nothing)."""
    image = np.ascontiguousarray(to_unit_float(rgb, "the photo"))
    if name == AS_IS:
        return image, K
    if name not in CHANGES:
        raise ValueError(f"unknown change {name!r}; the changes: {', '.join(CHANGES)}")
    changed = np.clip(CHANGES[name](image), 0, 1).astype(np.float32)
    if K is not None and changed.shape[:2] != image.shape[:2]:
        K = geometry.scale_intrinsics(K, changed.shape[1] / image.shape[1], changed.shape[0] / image.shape[0])
    return changed, K
