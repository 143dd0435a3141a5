"""VGGT (facebookresearch/vggt): depth, confidence and the camera from one (or many) views; relative scale.

``--depth vggt --depth-weights DIR_OR_FILE``.

* Install: ``pip install git+https://github.com/facebookresearch/vggt.git`` (package ``vggt``, not
  on PyPI).
* Weights: ``model.pt`` (a plain state dict) from the Hugging Face repo ``facebook/VGGT-1B``
  (non-commercial) or ``facebook/VGGT-1B-Commercial`` (gated), or a ``from_pretrained`` folder with
  ``config.json`` + ``model.safetensors``.
* Input: as ``vggt.utils.load_fn.load_and_preprocess_images``: RGB in [0, 1] (ImageNet
  normalisation happens inside the aggregator), ``mode="crop"`` (default) 518 px wide, height kept
  in ratio and rounded to a multiple of 14, centre-cropped to 518 when taller (the cropped rows come
  back as 0 = invalid); ``mode="pad"``: the longer side 518, the shorter a multiple of 14, padded
  with white to 518 x 518. We resize the float image ourselves (bicubic as upstream's PIL resize
  when growing, area averaging when shrinking) instead of re-reading a file.
* Output: ``model(images)`` -> ``depth`` (B, S, h, w, 1), ``depth_conf`` (B, S, h, w),
  ``pose_enc`` (B, S, 9); ``pose_encoding_to_extri_intri(pose_enc, (h, w))`` gives the intrinsics
  in processed pixels with the principal point at (w / 2, h / 2). Depth is relative (frame 0 is
  the world frame, scale arbitrary): metric=False, aligned by the shared fit.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import numpy as np

from ghost.downstream.base import DepthPrediction
from ghost.downstream.common import (
    Letterbox,
    check_rgb,
    clean_depth,
    edge_to_centre,
    find_weights,
    import_package,
    load_state,
    resize_image,
    select_device,
    to_chw,
)

INSTALL = "pip install git+https://github.com/facebookresearch/vggt.git"
WEIGHTS_SOURCE = "the Hugging Face repo facebook/VGGT-1B (model.pt) or facebook/VGGT-1B-Commercial (gated)"
TARGET = 518
PATCH = 14
Mode = Literal["crop", "pad"]


def processed_layout(size: tuple[int, int], mode: Mode = "crop") -> Letterbox:
    """The Letterbox ``load_and_preprocess_images`` produces for an (H, W) image."""
    h, w = size
    if mode == "pad" and h > w:
        rh, rw = TARGET, round(w * (TARGET / h) / PATCH) * PATCH
    elif mode in ("crop", "pad"):
        rh, rw = round(h * (TARGET / w) / PATCH) * PATCH, TARGET
    else:
        raise ValueError(f"VGGT mode must be 'crop' or 'pad', not {mode!r}")
    rh, rw = max(PATCH, rh), max(PATCH, rw)
    if mode == "crop":
        ch = min(rh, TARGET)
        return Letterbox(input_size=(h, w), resized=(rh, rw), canvas=(ch, rw), offset=(-((rh - ch) // 2), 0))
    top, left = (TARGET - rh) // 2, (TARGET - rw) // 2
    return Letterbox(input_size=(h, w), resized=(rh, rw), canvas=(TARGET, TARGET), offset=(top, left))


def preprocess(
    rgb: np.ndarray, K: np.ndarray | None = None, *, mode: Mode = "crop"
) -> tuple[dict[str, Any], Letterbox]:
    """Our image -> {"images": (1, 3, h, w) in [0, 1]} and the Letterbox; VGGT takes no K."""
    rgb = check_rgb(rgb)
    letterbox = processed_layout(rgb.shape[:2], mode)
    resized = resize_image(rgb, letterbox.resized)
    canvas = np.ones(letterbox.canvas + (3,), dtype=np.float32)  # upstream pads with white
    rh, rw = letterbox.resized
    top, left = letterbox.offset
    r0, c0 = max(0, -top), max(0, -left)
    r1, c1 = min(rh, letterbox.canvas[0] - top), min(rw, letterbox.canvas[1] - left)
    canvas[r0 + top : r1 + top, c0 + left : c1 + left] = resized[r0:r1, c0:c1]
    return {"images": to_chw(canvas)[None]}, letterbox


def postprocess(outputs: dict[str, np.ndarray], letterbox: Letterbox) -> DepthPrediction:
    """One view's ``depth`` (h, w), ``depth_conf`` (h, w) and ``intrinsic`` (3, 3) -> DepthPrediction."""
    depth = letterbox.depth_to_input(clean_depth(outputs["depth"]))
    K = None
    if outputs.get("intrinsic") is not None:
        K = letterbox.K_to_input(edge_to_centre(np.asarray(outputs["intrinsic"], dtype=np.float64)))
    confidence = None if outputs.get("depth_conf") is None else letterbox.map_to_input(outputs["depth_conf"])
    return DepthPrediction(depth=depth, K=K, confidence=confidence, metric=False)


def load_model(path: Path, device: Any) -> Any:
    """VGGT from a model.pt state dict or a config.json + model.safetensors folder."""
    import torch

    models = import_package("vggt.models.vggt", model="VGGT", install=INSTALL)
    if path.is_dir():
        from safetensors.torch import load_file

        weights = path / "model.safetensors"
        if not weights.is_file():
            raise FileNotFoundError(f"no model.safetensors in {path}; get the weights from {WEIGHTS_SOURCE}")
        config = path / "config.json"
        from ghost.downstream.common import read_json

        model = models.VGGT(**(read_json(config) if config.is_file() else {}))
        state = load_file(str(weights))
    else:
        model = models.VGGT()
        state = torch.load(path, map_location="cpu", weights_only=True)
        weights = path
    load_state(model, state, model="VGGT", path=weights)
    return model.to(device).eval()


class VGGTDepth:
    """The DepthModel adapter for VGGT (single view).

    Args:
        weights: ``model.pt``, or a folder with ``config.json`` + ``model.safetensors`` (or model.pt).
        mode: "crop" (upstream's default) or "pad" (keeps every pixel of portrait images).
        device: "auto", "cpu", "cuda", ...
    """

    name = "vggt"

    def __init__(
        self,
        weights: str | Path | None = None,
        *,
        mode: Mode = "crop",
        device: str | None = "auto",
        variant: str | None = None,
    ) -> None:
        self.path = find_weights(weights, model="VGGT", names=("model.safetensors/", "model.pt"), get=WEIGHTS_SOURCE)
        self.device = select_device(device)
        self.model = load_model(self.path, self.device)
        self.mode = mode
        processed_layout((1, 1), mode)  # validate the mode now, not at the first image

    def run(self, inputs: dict[str, Any]) -> dict[str, np.ndarray]:
        import torch

        pose_enc = import_package("vggt.utils.pose_enc", model="VGGT", install=INSTALL)
        images = torch.from_numpy(inputs["images"]).to(self.device)
        cuda = self.device.type == "cuda"
        dtype = torch.bfloat16 if cuda and torch.cuda.get_device_capability()[0] >= 8 else torch.float16
        with torch.inference_mode(), torch.autocast(device_type=self.device.type, dtype=dtype, enabled=cuda):
            out = self.model(images)
        _extrinsic, intrinsic = pose_enc.pose_encoding_to_extri_intri(out["pose_enc"].float(), images.shape[-2:])
        h, w = images.shape[-2:]
        return {
            "depth": out["depth"].float().cpu().numpy().reshape(h, w),
            "depth_conf": out["depth_conf"].float().cpu().numpy().reshape(h, w),
            "intrinsic": intrinsic.float().cpu().numpy().reshape(3, 3),
        }

    def predict(self, rgb: np.ndarray, *, K: np.ndarray | None = None, key: str | None = None) -> DepthPrediction:
        inputs, letterbox = preprocess(rgb, K, mode=self.mode)
        return postprocess(self.run(inputs), letterbox)
