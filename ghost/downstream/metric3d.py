"""Metric3D v2 (YvanYin/Metric3D): metric depth in a canonical camera, rescaled by the true focal length.

``--depth metric3d-v2 --depth-weights metric_depth_vit_small_800k.pth --depth-option repo=/path/to/Metric3D``

* Install: there is no package. Clone the repository (``git clone
  https://github.com/YvanYin/Metric3D``) and ``pip install mmengine timm``; the clone's
  ``hubconf.py`` is loaded with ``torch.hub.load(repo, entry, source="local", pretrain=False)``, so
  nothing is downloaded. Pass the clone as ``repo=DIR``.
* Weights: from the Hugging Face repo ``JUGGHM/Metric3D``: ``metric_depth_vit_small_800k.pth``,
  ``metric_depth_vit_large_800k.pth``, ``metric_depth_vit_giant2_800k.pth`` (v2, ViT + RAFT
  decoder, with normals), ``convtiny_hourglass_v1.pth``, ``convlarge_hourglass_0.3_150_step750k_v1.1.pth``
  (v1 ConvNeXt). The variant is read from the file name or given as ``variant=vit_small`` etc.
* ViT variants need CUDA: the RAFT decoder creates its depth bins on "cuda" unconditionally.
* Input: keep-ratio resize to fit (616, 1064) for ViT, (544, 1216) for ConvNeXt; pad the rest with
  the mean colour [123.675, 116.28, 103.53] (centred, as upstream); normalise (x - mean) / std on
  the 0-255 scale with std [58.395, 57.12, 57.375].
* Output: ``pred_depth, confidence, output_dict = model.inference({"input": x})``, depth in a
  camera with focal length 1000 px at the model input. Unpad, resize to the input, multiply by
  ``fx_scaled / 1000`` (fx of the resized image) and clamp to [0, 300] m (pixels at 300 m -> 0).
  Metric only with a K: without one the canonical depth is returned as relative (metric=False).
  Metric3D predicts no intrinsics; its confidence is returned.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ghost.downstream.base import DepthPrediction
from ghost.downstream.common import (
    Letterbox,
    check_rgb,
    check_state_dict,
    clean_depth,
    find_weights,
    select_device,
    to_chw,
)

INSTALL = (
    "git clone https://github.com/YvanYin/Metric3D && pip install mmengine timm, "
    "then pass --depth-option repo=PATH_TO_CLONE"
)
WEIGHTS_SOURCE = "the Hugging Face repo JUGGHM/Metric3D (e.g. metric_depth_vit_small_800k.pth)"
MEAN = np.array([123.675, 116.28, 103.53], dtype=np.float32)
STD = np.array([58.395, 57.12, 57.375], dtype=np.float32)
CANONICAL_FOCAL = 1000.0
MAX_DEPTH = 300.0
VARIANTS = ("vit_small", "vit_large", "vit_giant2", "convnext_tiny", "convnext_large")
INPUT_SIZE = {"vit": (616, 1064), "convnext": (544, 1216)}


def variant_from_name(filename: str) -> str | None:
    """The hub entry suffix for a released checkpoint's file name, or None."""
    name = filename.lower()
    for pattern, variant in (
        (r"vit_?small", "vit_small"),
        (r"vit_?large", "vit_large"),
        (r"vit_?giant2?", "vit_giant2"),
        (r"conv_?tiny|convnext_?tiny", "convnext_tiny"),
        (r"conv_?large|convnext_?large", "convnext_large"),
    ):
        if re.search(pattern, name):
            return variant
    return None


def input_size(variant: str) -> tuple[int, int]:
    return INPUT_SIZE["vit" if variant.startswith("vit") else "convnext"]


def preprocess(
    rgb: np.ndarray, K: np.ndarray | None = None, *, variant: str = "vit_small"
) -> tuple[dict[str, Any], Letterbox]:
    """Our image -> {"image": (3, 616, 1064) normalised, "fx": fx of the resized image or None}."""
    import cv2

    rgb = check_rgb(rgb)
    h, w = rgb.shape[:2]
    ch, cw = input_size(variant)
    scale = min(ch / h, cw / w)
    rh, rw = int(h * scale), int(w * scale)  # upstream truncates
    image = cv2.resize(rgb * 255.0, (rw, rh), interpolation=cv2.INTER_LINEAR)
    top, left = (ch - rh) // 2, (cw - rw) // 2
    canvas = np.empty((ch, cw, 3), dtype=np.float32)
    canvas[:] = MEAN
    canvas[top : top + rh, left : left + rw] = image
    letterbox = Letterbox(input_size=(h, w), resized=(rh, rw), canvas=(ch, cw), offset=(top, left))
    # Upstream scales fx by the single keep-ratio factor, not by rw / w.
    fx = None if K is None else float(K[0, 0]) * scale
    return {"image": to_chw((canvas - MEAN) / STD), "fx": fx}, letterbox


def postprocess(outputs: dict[str, np.ndarray], letterbox: Letterbox, *, fx: float | None) -> DepthPrediction:
    """``inference``'s canonical depth and confidence ((ch, cw) NumPy) -> DepthPrediction.

    The canonical depth is resized to the input first and rescaled after, as upstream does; both
    orders give the same numbers since the factor is one scalar.
    """
    depth = letterbox.depth_to_input(clean_depth(outputs["depth"]))
    metric = fx is not None
    if metric:
        depth = depth * np.float32(fx / CANONICAL_FOCAL)
        depth[depth >= MAX_DEPTH] = 0.0  # upstream clamps here: saturated, not a measurement
    confidence = None if outputs.get("confidence") is None else letterbox.map_to_input(outputs["confidence"])
    return DepthPrediction(depth=depth, K=None, confidence=confidence, metric=metric)


def load_model(repo: Path, variant: str, path: Path, *, trust_checkpoint: bool = False) -> Any:
    """The hub entry ``metric3d_<variant>`` from the local clone, weights from ``path``."""
    import torch

    if not (repo / "hubconf.py").is_file():
        raise FileNotFoundError(f"{repo} is not a Metric3D clone (no hubconf.py); get it with: {INSTALL}")
    try:
        model = torch.hub.load(str(repo), f"metric3d_{variant}", source="local", pretrain=False, trust_repo=True)
    except ImportError as error:
        from ghost.downstream.common import MissingPackageError

        raise MissingPackageError(f"Metric3D's hubconf could not import {error.name or error}: {INSTALL}") from error
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=not trust_checkpoint)
    except Exception as error:  # torch raises UnpicklingError subclasses that differ across versions
        raise ValueError(
            f"{path} holds more than tensors and plain containers ({type(error).__name__}); if you trust the file, "
            "pass --depth-option trust_checkpoint=true to unpickle it"
        ) from error
    state = checkpoint.get("model_state_dict", checkpoint) if isinstance(checkpoint, dict) else None
    if not isinstance(state, dict):
        raise ValueError(f"{path} holds no Metric3D state dict (expected a dict with 'model_state_dict')")
    missing, unexpected = model.load_state_dict(state, strict=False)
    check_state_dict(missing, unexpected, model=f"Metric3D ({variant})", path=path)
    return model.eval()


class Metric3DDepth:
    """The DepthModel adapter for Metric3D v2 (and the v1 ConvNeXt checkpoints).

    Args:
        weights: the ``.pth`` checkpoint (or a folder holding exactly one).
        repo: the local clone of the Metric3D repository (holding hubconf.py).
        variant: one of ``VARIANTS``; default: read from the checkpoint's file name.
        device: "auto", "cuda", ...; the ViT variants refuse the CPU.
        trust_checkpoint: unpickle a checkpoint that holds more than tensors (off: weights_only).
    """

    name = "metric3d-v2"

    def __init__(
        self,
        weights: str | Path | None = None,
        *,
        repo: str | Path | None = None,
        variant: str | None = None,
        device: str | None = "auto",
        trust_checkpoint: bool = False,
    ) -> None:
        self.path = find_weights(weights, model="Metric3D v2", names=_pth_names(weights), get=WEIGHTS_SOURCE)
        self.variant = variant or variant_from_name(self.path.name)
        if self.variant not in VARIANTS:
            raise ValueError(
                f"cannot tell the Metric3D variant of {self.path.name}; pass variant=NAME, one of {', '.join(VARIANTS)}"
            )
        if repo is None:
            raise FileNotFoundError(f"Metric3D v2 needs its repository: {INSTALL}")
        self.device = select_device(device)
        if self.variant.startswith("vit") and self.device.type != "cuda":
            raise ValueError(
                f"Metric3D {self.variant} runs only on CUDA (its RAFT decoder allocates on 'cuda'); "
                "run it on a GPU machine and read its maps back with --depth file:DIR (docs/DOWNSTREAM.md, Round trip)"
            )
        self.model = load_model(
            Path(repo).expanduser(), self.variant, self.path, trust_checkpoint=bool(trust_checkpoint)
        ).to(self.device)

    def run(self, inputs: dict[str, Any]) -> dict[str, np.ndarray]:
        import torch

        x = torch.from_numpy(inputs["image"])[None].to(self.device)
        with torch.inference_mode():
            depth, confidence, _ = self.model.inference({"input": x})
        out = {"depth": depth.float().cpu().numpy().reshape(depth.shape[-2:])}
        if confidence is not None:
            out["confidence"] = confidence.float().cpu().numpy().reshape(confidence.shape[-2:])
        return out

    def predict(self, rgb: np.ndarray, *, K: np.ndarray | None = None, key: str | None = None) -> DepthPrediction:
        inputs, letterbox = preprocess(rgb, K, variant=self.variant)
        if inputs["fx"] is None:
            warnings.warn("Metric3D without K: returning canonical-camera depth as relative depth", stacklevel=2)
        return postprocess(self.run(inputs), letterbox, fx=inputs["fx"])


def _pth_names(weights: str | Path | None) -> tuple[str, ...]:
    """Inside a folder, accept the single .pth it holds."""
    if weights is None or not Path(weights).is_dir():
        return ()
    return tuple(sorted(p.name for p in Path(weights).glob("*.pth")))[:1] or ("*.pth",)
