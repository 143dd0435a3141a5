"""Turn layers into pictures: colour maps, normal maps, and the paper's Fig. 1 layer strip.

All functions take float arrays in the project's conventions and return uint8 (H, W, 3) RGB images.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from ghost.layers import GhostLayers

FIG1_CAPTIONS = ("RGB", "Mask", "Alpha", "Foreground x Alpha", "Normals", "Confidence", "Textured", "Composite")
LAYER_STEMS = ("rgb", "mask", "alpha", "foreground", "normal", "confidence", "textured", "composite")  # the same order


def to_uint8(image: np.ndarray) -> np.ndarray:
    """[0, 1] float (H, W) or (H, W, 3) -> uint8 (H, W, 3)."""
    image = np.clip(np.nan_to_num(image), 0.0, 1.0)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    return (image * 255.0 + 0.5).astype(np.uint8)


def colormap(
    values: np.ndarray,
    *,
    vmin: float | None = None,
    vmax: float | None = None,
    valid: np.ndarray | None = None,
    cmap: int = cv2.COLORMAP_TURBO,
) -> np.ndarray:
    """Colour-map a scalar field; pixels outside ``valid`` are black.

    Pass the same ``vmin``/``vmax`` to several calls for a shared colour scale (raw vs GHOST depth);
    by default the 2nd and 98th percentiles of the valid values are used.
    """
    values = np.asarray(values, dtype=np.float32)
    valid = np.isfinite(values) if valid is None else (valid & np.isfinite(values))
    if not valid.any():
        return np.zeros((*values.shape, 3), np.uint8)
    if vmin is None or vmax is None:
        lo, hi = np.percentile(values[valid], [2, 98])
        vmin = lo if vmin is None else vmin
        vmax = hi if vmax is None else vmax
    scaled = (values - vmin) / max(vmax - vmin, 1e-12)
    grey = (np.clip(np.nan_to_num(scaled), 0, 1) * 255).astype(np.uint8)
    coloured = cv2.cvtColor(cv2.applyColorMap(grey, cmap), cv2.COLOR_BGR2RGB)
    coloured[~valid] = 0
    return coloured


def normal_to_rgb(normal: np.ndarray) -> np.ndarray:
    """Unit normals (OpenCV camera frame) -> the usual normal-map colours.

    Shown as x right, y up, z towards the viewer mapped to RGB, i.e. (n_x, -n_y, -n_z) * 0.5 + 0.5, so
    pictures match ClearGrasp's and the paper's. Zero normals (no estimate) are black.
    """
    shown = normal * np.array([1.0, -1.0, -1.0], np.float32) * 0.5 + 0.5
    shown[np.linalg.norm(normal, axis=-1) < 1e-6] = 0.0
    return to_uint8(shown)


def layer_images(layers: GhostLayers) -> dict[str, np.ndarray]:
    """The Fig. 1 panels as uint8 RGB images, keyed by file stem."""
    kappa = layers.confidence
    inside = layers.mask & (kappa > 0)
    return {
        "rgb": to_uint8(layers.rgb),
        "mask": to_uint8(layers.mask.astype(np.float32)),
        "alpha": to_uint8(layers.alpha),
        "foreground": to_uint8(layers.foreground_times_alpha),
        "normal": normal_to_rgb(layers.normal),
        # log kappa: the concentration spans orders of magnitude.
        "confidence": colormap(np.log(np.maximum(kappa, 1e-6)), valid=inside, cmap=cv2.COLORMAP_VIRIDIS),
        "textured": to_uint8(layers.textured),
        "composite": to_uint8(layers.composite),
    }


OUTLINE_COLOUR = (255, 40, 200)  # magenta: no photo, normal map or turbo ramp uses it


def outline(image: np.ndarray, mask: np.ndarray, *, colour: tuple[int, int, int] = OUTLINE_COLOUR) -> np.ndarray:
    """``image`` (H, W, 3) uint8 with the boundary of ``mask`` (H, W) drawn on it, about 1/250 of its size thick."""
    out = np.ascontiguousarray(image[..., :3]).copy()
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    thickness = max(1, round(min(out.shape[:2]) / 250))
    cv2.drawContours(out, contours, -1, colour, thickness, cv2.LINE_AA)
    return out


def difference(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """Where and how much ``after`` repaints ``before`` (both [0, 1] RGB): the per-pixel colour distance.

    The scale is fixed, 0 to 1 (one channel's full swing; larger distances saturate), so that two runs'
    pictures compare.
    """
    distance = np.linalg.norm(np.asarray(after, np.float32) - np.asarray(before, np.float32), axis=-1)
    return colormap(distance, vmin=0.0, vmax=1.0, cmap=cv2.COLORMAP_INFERNO)


def mask_probability(layers: GhostLayers) -> np.ndarray | None:
    """TransDINO's probability on a fixed 0-1 scale (viridis), the mask it was cut into outlined;
    None when a mask was given in TransDINO's place, which has no probability to show.

    The binary mask says what was found; this says how near the rest came. Glass missed at 0.3 is a
    threshold away, glass missed at 0.02 was not seen at all, and a false blob at 0.99 is a confident
    mistake: the three failures a real photo shows call for different fixes.
    """
    if "transdino" in layers.overrides:
        return None
    shown = colormap(layers.mask_prob, vmin=0.0, vmax=1.0, cmap=cv2.COLORMAP_VIRIDIS)
    return outline(shown, layers.mask)


def outlined_layer_images(layers: GhostLayers) -> dict[str, np.ndarray]:
    """``layer_images`` with the object mask outlined on the photo and on the composite, as the app and
    its figure show them (where a reader compares the repainted region with the input)."""
    pictures = layer_images(layers)
    for key in ("rgb", "composite"):
        pictures[key] = outline(pictures[key], layers.mask)
    return pictures


def layer_captions(layers: GhostLayers) -> dict[str, str]:
    """The Fig. 1 caption of each ``layer_images`` key, marked where a stage was replaced or skipped."""
    captions = dict(zip(LAYER_STEMS, FIG1_CAPTIONS, strict=True))
    for stage, how in layers.overrides.items():
        key = {"transdino": "mask", "transdecomp": "alpha", "dafnet": "normal"}.get(stage)
        if key is not None:
            captions[key] += f" ({how})"
    return captions


def caption(image: np.ndarray, text: str, *, band: int = 28) -> np.ndarray:
    """Put ``text`` in a white band under ``image``."""
    h, w = image.shape[:2]
    out = np.full((h + band, w, 3), 255, np.uint8)
    out[:h] = image
    scale = band / 40.0
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    org = (max((w - tw) // 2, 2), h + (band + th) // 2)
    cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def strip(images: Sequence[np.ndarray], captions: Sequence[str], *, height: int = 192, gap: int = 4) -> np.ndarray:
    """Lay captioned images side by side at a common height, like a row of the paper's figures."""
    tiles = []
    for image, text in zip(images, captions):
        h, w = image.shape[:2]
        resized = cv2.resize(image, (max(1, round(w * height / h)), height), interpolation=cv2.INTER_AREA)
        tiles.append(caption(resized, text))
        tiles.append(np.full((tiles[-1].shape[0], gap, 3), 255, np.uint8))
    return np.concatenate(tiles[:-1], axis=1)


def stack_rows(rows: Sequence[np.ndarray], *, gap: int = 8) -> np.ndarray:
    """Stack figure rows top to bottom on white, left-aligned (rows may differ in width)."""
    width = max(row.shape[1] for row in rows)
    height = sum(row.shape[0] for row in rows) + gap * (len(rows) - 1)
    out = np.full((height, width, 3), 255, np.uint8)
    top = 0
    for row in rows:
        out[top : top + row.shape[0], : row.shape[1]] = row
        top += row.shape[0] + gap
    return out


def figure_strip(layers: GhostLayers, *, height: int = 192) -> np.ndarray:
    """The paper's Fig. 1 top row (plus the composite), captioned; marked when the weights are untrained."""
    panels, captions = layer_images(layers), layer_captions(layers)
    figure = strip(list(panels.values()), [captions[key] for key in panels], height=height)
    if not layers.trained:
        figure = caption(figure, "UNTRAINED WEIGHTS: random initialisation, outputs are meaningless", band=32)
    return figure
