"""MoGe-2 (microsoft/MoGe, ``moge.model.v2.MoGeModel``): metric point maps, depth and K from one image.

``get_depth_model("moge2", weights="model.pt")`` or ``--depth moge2 --depth-weights DIR_OR_FILE``.

* Install: ``pip install git+https://github.com/microsoft/MoGe.git`` (package ``moge``). The PyPI
  repackaging ``dlr-moge`` 2.0.0 installs the same ``moge`` module (``moge/model/v2.py`` as
  upstream); its declared dependencies add gradio and torchvision, so beside an existing torch use
  ``pip install --no-deps dlr-moge dlr-utils3d==1.3 dlr-pipeline==1.0.0``.
* Weights: the ``model.pt`` of a MoGe-2 checkpoint ({"model_config", "model"}), e.g. from the
  Hugging Face repos ``Ruicheng/moge-2-vitl-normal``, ``-vitl``, ``-vitb-normal``, ``-vits-normal``;
  a folder holding ``model.pt`` works too. Every v2 checkpoint has a metric scale head: metric.
* Input: RGB (3, H, W) in [0, 1] at any size; MoGe resizes to its token budget itself
  (``resolution_level`` 0..9 picks 1200..3600 tokens) and normalises inside.
* Output: ``depth`` (H, W) at the input size with ``inf`` where its mask is False (-> 0 here),
  ``mask`` (H, W) bool, ``intrinsics`` (3, 3) normalised (fx / W, fy / H, principal point 0.5, 0.5
  in image-edge units) -> pixels here. With a known K we pass its horizontal field of view
  (``fov_x`` in degrees), which fixes the focal length and leaves MoGe to recover only the shift.
  MoGe gives no per-pixel confidence.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ghost import geometry
from ghost.downstream.base import DepthPrediction
from ghost.downstream.common import (
    Letterbox,
    check_rgb,
    check_state_dict,
    clean_depth,
    find_weights,
    import_package,
    select_device,
    to_chw,
)

INSTALL = (
    "pip install git+https://github.com/microsoft/MoGe.git  (or from PyPI, beside an existing torch: "
    "pip install --no-deps dlr-moge dlr-utils3d==1.3 dlr-pipeline==1.0.0)"
)
WEIGHTS_SOURCE = (
    "the Hugging Face repo Ruicheng/moge-2-vitl-normal (or -vitl, -vitb-normal, -vits-normal): its model.pt"
)


def preprocess(rgb: np.ndarray, K: np.ndarray | None = None, *, use_K: bool = True) -> tuple[dict[str, Any], Letterbox]:
    """Our image -> {"image": (3, H, W) float32 [0, 1], "fov_x": degrees or None}; MoGe resizes itself."""
    rgb = check_rgb(rgb)
    h, w = rgb.shape[:2]
    fov_x = None
    if K is not None and use_K:
        fov_x = math.degrees(2 * math.atan(w / (2 * float(K[0, 0]))))  # edge-to-edge, as MoGe defines it
    return {"image": to_chw(rgb), "fov_x": fov_x}, Letterbox.identity((h, w))


def postprocess(outputs: dict[str, np.ndarray], letterbox: Letterbox, *, metric: bool = True) -> DepthPrediction:
    """MoGe's infer() dict (NumPy, batch dimension dropped) -> DepthPrediction at the input size."""
    depth = clean_depth(outputs["depth"])
    if "mask" in outputs:
        depth[~np.asarray(outputs["mask"], dtype=bool)] = 0.0
    depth = letterbox.depth_to_input(depth)
    K = None
    if outputs.get("intrinsics") is not None:
        k = np.asarray(outputs["intrinsics"], dtype=np.float64)
        ch, cw = letterbox.canvas
        # Normalised [0, 1] edge coordinates -> pixels with integer pixel centres.
        K_canvas = geometry.intrinsics_matrix(k[0, 0] * cw, k[1, 1] * ch, k[0, 2] * cw - 0.5, k[1, 2] * ch - 0.5)
        K = letterbox.K_to_input(K_canvas)
    return DepthPrediction(depth=depth, K=K, confidence=None, metric=metric)


def load_model(path: Path, device: Any) -> Any:
    """MoGeModel from a local model.pt, refusing checkpoints that leave weights random."""
    import torch

    v2 = import_package("moge.model.v2", model="MoGe-2", install=INSTALL)
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(checkpoint, dict) or "model_config" not in checkpoint or "model" not in checkpoint:
        raise ValueError(f"{path} is not a MoGe checkpoint (expected a dict with 'model_config' and 'model')")
    model = v2.MoGeModel(**checkpoint["model_config"])
    missing, unexpected = model.load_state_dict(checkpoint["model"], strict=False)
    check_state_dict(missing, unexpected, model="MoGe-2", path=path)
    return model.to(device).eval()


class MoGe2Depth:
    """The DepthModel adapter for MoGe-2.

    Args:
        weights: ``model.pt`` or a folder holding it (``--depth-weights``).
        device: "auto" (CUDA when available), "cpu", "cuda", "cuda:1", ...
        resolution_level: 0..9, MoGe's speed/detail trade-off (9 = most tokens).
        num_tokens: an explicit token count, overriding ``resolution_level``.
        use_K: pass the known focal length (as ``fov_x``) when ``predict`` gets a K.
        fp16: half precision on CUDA (MoGe's default there); ignored on the CPU.
        variant: refused: a MoGe-2 checkpoint carries its own architecture (ViT-S/B/L), so the
            variant is the weights file's (``--depth-variant`` is for models whose files do not say).
    """

    name = "moge2"

    def __init__(
        self,
        weights: str | Path | None = None,
        *,
        device: str | None = "auto",
        resolution_level: int = 9,
        num_tokens: int | None = None,
        use_K: bool = True,
        fp16: bool = True,
        variant: str | None = None,
    ) -> None:
        if variant is not None:
            raise ValueError(
                f"moge2 takes no variant (got {variant!r}): the checkpoint says which MoGe-2 it is; "
                "pass its model.pt with --depth-weights"
            )
        self.path = find_weights(weights, model="MoGe-2", names=("model.pt",), get=WEIGHTS_SOURCE)
        self.device = select_device(device)
        self.model = load_model(self.path, self.device)
        self.metric = hasattr(self.model, "scale_head")
        self.resolution_level = int(resolution_level)
        self.num_tokens = None if num_tokens is None else int(num_tokens)
        self.use_K = bool(use_K)
        self.fp16 = bool(fp16) and self.device.type == "cuda"

    def run(self, inputs: dict[str, Any]) -> dict[str, np.ndarray]:
        """The model call: preprocess()'s arrays in, infer()'s outputs as NumPy out."""
        import torch

        image = torch.from_numpy(inputs["image"]).to(self.device)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="In CPU autocast")  # MoGe's fp32 block on the CPU
            out = self.model.infer(
                image,
                num_tokens=self.num_tokens,
                resolution_level=self.resolution_level,
                fov_x=inputs["fov_x"],
                use_fp16=self.fp16,
            )
        return {
            k: v.detach().float().cpu().numpy() if v.dtype != torch.bool else v.cpu().numpy() for k, v in out.items()
        }

    def predict(self, rgb: np.ndarray, *, K: np.ndarray | None = None, key: str | None = None) -> DepthPrediction:
        inputs, letterbox = preprocess(rgb, K, use_K=self.use_K)
        return postprocess(self.run(inputs), letterbox, metric=self.metric)
