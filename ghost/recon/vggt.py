"""VGGT (facebookresearch/vggt) as a reconstruction model: all N views in one forward pass; relative scale.

``--recon vggt --recon-weights DIR_OR_FILE``.

* Install: ``pip install git+https://github.com/facebookresearch/vggt.git`` (package ``vggt``, not
  on PyPI).
* Weights: ``model.pt`` (a plain state dict) from the Hugging Face repo ``facebook/VGGT-1B``
  (non-commercial licence) or ``facebook/VGGT-1B-Commercial`` (gated, commercial use on approval),
  or a ``from_pretrained`` folder with ``config.json`` + ``model.safetensors``. Loaded with
  safetensors or ``torch.load(weights_only=True)`` (``ghost.downstream.vggt.load_model``).
* Input: every view as ``vggt.utils.load_fn.load_and_preprocess_images`` makes it
  (``ghost.downstream.vggt.preprocess``): RGB in [0, 1] (ImageNet normalisation happens inside the
  aggregator), ``mode="crop"`` (default) 518 px wide, height a multiple of 14, centre-cropped to 518
  when taller (the cropped rows come back as 0 = no point); ``mode="pad"`` the longer side 518,
  padded with white to 518 x 518. The views go in together as ``images`` (1, N, 3, h, w).
* Output: ``model(images)`` -> ``depth`` (1, N, h, w, 1) z-depth, ``depth_conf`` (1, N, h, w)
  (>= 1, larger = surer: our confidence), ``pose_enc`` (1, N, 9);
  ``vggt.utils.pose_enc.pose_encoding_to_extri_intri(pose_enc, (h, w))`` gives extrinsics
  (1, N, 3, 4) camera-from-world (world-to-camera), OpenCV axes (x right, y down, z forward), and
  intrinsics in processed pixels with the principal point at (w / 2, h / 2) in image-edge units
  (``vggt/utils/geometry.py`` unprojects pixel u at u + 0.5). The world frame is the first view's
  camera: the aggregator gives frame 0 its own camera and register tokens
  (``vggt/models/aggregator.py``) and training expresses every scene in the first camera
  (``training/train_utils/normalization.py``).
* World points: the depth back-projected through those cameras at the input resolution (VGGT's
  README calls this more accurate than its point head), K converted to input pixels.
* Scale: arbitrary (metric=False). Known K and poses are not inputs of VGGT and are ignored.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ghost.downstream.common import Letterbox, select_device
from ghost.downstream.vggt import INSTALL, WEIGHTS_SOURCE, Mode, load_model, preprocess, processed_layout
from ghost.recon.base import Reconstruction, check_views
from ghost.recon.common import edge_to_centre_K, find_recon_weights, import_recon_package, to_reconstruction


def preprocess_views(views: Sequence[np.ndarray], *, mode: Mode = "crop") -> tuple[dict[str, Any], Letterbox]:
    """Our N views (one size) -> {"images": (N, 3, h, w) in [0, 1]} and their (shared) Letterbox."""
    inputs = [preprocess(view, mode=mode) for view in views]
    return {"images": np.concatenate([images["images"] for images, _ in inputs])}, inputs[0][1]


def postprocess(outputs: dict[str, np.ndarray], letterbox: Letterbox) -> Reconstruction:
    """``depth`` (N, h, w), ``depth_conf`` (N, h, w), ``extrinsic`` (N, 3, 4) world-to-camera and
    ``intrinsic`` (N, 3, 3) processed pixels, principal point in edge units -> Reconstruction."""
    return to_reconstruction(
        outputs["depth"],
        edge_to_centre_K(outputs["intrinsic"]),
        outputs["extrinsic"],
        letterbox,
        confidence=outputs.get("depth_conf"),
        metric=False,
    )


class VGGTReconstruction:
    """The ReconstructionModel adapter for VGGT.

    Args:
        weights: ``model.pt``, or a folder with ``config.json`` + ``model.safetensors`` (or model.pt).
        mode: "crop" (upstream's default) or "pad" (keeps every pixel of portrait views).
        device: "auto", "cpu", "cuda", ...
    """

    name = "vggt"

    def __init__(self, weights: str | Path | None = None, *, device: str | None = "auto", mode: Mode = "crop") -> None:
        self.path = find_recon_weights(
            weights, model="VGGT", names=("model.safetensors/", "model.pt"), get=WEIGHTS_SOURCE
        )
        processed_layout((1, 1), mode)  # validate the mode before loading a billion parameters
        import_recon_package("vggt.models.vggt", model="VGGT", install=INSTALL)
        self.pose_enc = import_recon_package("vggt.utils.pose_enc", model="VGGT", install=INSTALL)
        self.device = select_device(device)
        self.model = load_model(self.path, self.device)
        self.mode = mode

    def run(self, inputs: dict[str, Any]) -> dict[str, np.ndarray]:
        """The network on the N views at once: (1, N, 3, h, w) in, per-view NumPy arrays out."""
        import torch

        images = torch.from_numpy(inputs["images"])[None].to(self.device)
        cuda = self.device.type == "cuda"
        dtype = torch.bfloat16 if cuda and torch.cuda.get_device_capability()[0] >= 8 else torch.float16
        with torch.inference_mode(), torch.autocast(device_type=self.device.type, dtype=dtype, enabled=cuda):
            out = self.model(images)
        h, w = images.shape[-2:]
        extrinsic, intrinsic = self.pose_enc.pose_encoding_to_extri_intri(out["pose_enc"].float(), (h, w))
        n = images.shape[1]
        return {
            "depth": out["depth"].float().cpu().numpy().reshape(n, h, w),
            "depth_conf": out["depth_conf"].float().cpu().numpy().reshape(n, h, w),
            "extrinsic": extrinsic.float().cpu().numpy().reshape(n, 3, 4),
            "intrinsic": intrinsic.float().cpu().numpy().reshape(n, 3, 3),
        }

    def reconstruct(
        self,
        views: Sequence[np.ndarray],
        *,
        K: np.ndarray | None = None,
        poses: np.ndarray | None = None,
        keys: Sequence[str] | None = None,
    ) -> Reconstruction:
        """The views' reconstruction in VGGT's frame (view 0's camera); ``K`` and ``poses`` are ignored."""
        views = check_views(views, K, poses)
        inputs, letterbox = preprocess_views(views, mode=self.mode)
        return postprocess(self.run(inputs), letterbox)
