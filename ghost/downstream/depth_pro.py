"""Depth Pro (apple/ml-depth-pro): metric depth and the focal length from one image.

``--depth depth-pro --depth-weights depth_pro.pt`` (or a folder holding ``depth_pro.pt``).

* Install: ``pip install git+https://github.com/apple/ml-depth-pro.git`` (package ``depth_pro``,
  not on PyPI; it builds its DINOv2-L backbones through timm with ``pretrained=False``).
* Weights: ``depth_pro.pt`` from the Hugging Face repo ``apple/DepthPro`` (licence apple-amlr,
  research only). We replace the config's ``checkpoint_uri`` (``./checkpoints/depth_pro.pt``,
  relative to the working directory) by the given path; the state dict loads with strict=True.
* Input: RGB (3, H, W) normalised to [-1, 1] (mean 0.5, std 0.5), any size: ``infer`` resizes to
  1536 x 1536 inside and returns depth at (H, W).
* Output: ``{"depth": (H, W) metres, "focallength_px": scalar}``. Depth is 1 / clamp(inverse
  depth, 1e-4, 1e4): pixels at the 10 km clamp carry no depth and become 0 here. With a known K we
  pass ``f_px`` (as a tensor: a float breaks ``.squeeze()`` upstream), which fixes the metric scale;
  otherwise the focal length comes from Depth Pro's field-of-view head and gives our K (principal
  point at the image centre). Always metric; no confidence.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from ghost import geometry
from ghost.downstream.base import DepthPrediction
from ghost.downstream.common import (
    Letterbox,
    check_rgb,
    clean_depth,
    find_weights,
    import_package,
    select_device,
    to_chw,
)

INSTALL = "pip install git+https://github.com/apple/ml-depth-pro.git"
WEIGHTS_SOURCE = "the Hugging Face repo apple/DepthPro (depth_pro.pt)"
MAX_DEPTH = 1e4 * 0.999  # at the upstream clamp of inverse depth: no estimate


def preprocess(rgb: np.ndarray, K: np.ndarray | None = None, *, use_K: bool = True) -> tuple[dict[str, Any], Letterbox]:
    """Our image -> {"image": (3, H, W) in [-1, 1], "f_px": fx or None}; Depth Pro resizes itself."""
    rgb = check_rgb(rgb)
    f_px = float(K[0, 0]) if K is not None and use_K else None
    return {"image": to_chw(rgb * 2.0 - 1.0), "f_px": f_px}, Letterbox.identity(rgb.shape[:2])


def postprocess(outputs: dict[str, Any], letterbox: Letterbox) -> DepthPrediction:
    """``infer``'s dict as NumPy (depth (H, W), focallength_px scalar) -> DepthPrediction."""
    depth = letterbox.depth_to_input(clean_depth(outputs["depth"], max_depth=MAX_DEPTH))
    K = None
    focal = outputs.get("focallength_px")
    if focal is not None and np.isfinite(float(np.asarray(focal))):
        f = float(np.asarray(focal))
        ch, cw = letterbox.canvas
        K = letterbox.K_to_input(geometry.intrinsics_matrix(f, f, (cw - 1) / 2, (ch - 1) / 2))
    return DepthPrediction(depth=depth, K=K, confidence=None, metric=True)


def load_model(path: Path, device: Any, precision: Any) -> Any:
    """Depth Pro with the config's checkpoint_uri replaced by ``path`` (upstream loads it strictly)."""
    module = import_package("depth_pro.depth_pro", model="Depth Pro", install=INSTALL)
    config = dataclasses.replace(module.DEFAULT_MONODEPTH_CONFIG_DICT, checkpoint_uri=str(path))
    model, _transform = module.create_model_and_transforms(config=config, device=device, precision=precision)
    return model.eval()


class DepthProDepth:
    """The DepthModel adapter for Depth Pro.

    Args:
        weights: ``depth_pro.pt`` or a folder holding it.
        device: "auto", "cpu", "cuda", ...
        fp16: half precision on CUDA (upstream's recommendation); the CPU always runs fp32.
        use_K: pass the known focal length as ``f_px`` when ``predict`` gets a K.
    """

    name = "depth-pro"

    def __init__(
        self,
        weights: str | Path | None = None,
        *,
        device: str | None = "auto",
        fp16: bool = True,
        use_K: bool = True,
        variant: str | None = None,
    ) -> None:
        import torch

        self.path = find_weights(weights, model="Depth Pro", names=("depth_pro.pt",), get=WEIGHTS_SOURCE)
        self.device = select_device(device)
        self.precision = torch.half if fp16 and self.device.type == "cuda" else torch.float32
        self.model = load_model(self.path, self.device, self.precision)
        self.use_K = bool(use_K)

    def run(self, inputs: dict[str, Any]) -> dict[str, np.ndarray]:
        import torch

        x = torch.from_numpy(inputs["image"]).to(self.device, self.precision)
        f_px = None if inputs["f_px"] is None else torch.tensor(inputs["f_px"], device=self.device, dtype=torch.float32)
        with torch.inference_mode():
            out = self.model.infer(x, f_px=f_px)
        return {
            "depth": out["depth"].float().cpu().numpy(),
            "focallength_px": out["focallength_px"].float().cpu().numpy(),
        }

    def predict(self, rgb: np.ndarray, *, K: np.ndarray | None = None, key: str | None = None) -> DepthPrediction:
        inputs, letterbox = preprocess(rgb, K, use_K=self.use_K)
        return postprocess(self.run(inputs), letterbox)
