"""Depth Anything 3 (ByteDance-Seed/Depth-Anything-3) as a reconstruction model: N views in one pass.

``--recon da3 --recon-weights DIR`` where DIR is a Hugging Face snapshot (``config.json`` naming the
``model_name`` + ``model.safetensors``); a bare ``.safetensors`` file needs
``--recon-option variant=NAME``.

* Install: ``pip install --no-deps depth-anything-3 addict omegaconf einops`` beside an existing
  torch (the full ``pip install depth-anything-3`` pins numpy<2 and pulls xformers, open3d,
  pycolmap and a CUDA torch). As ``ghost.downstream.da3``, we build the network from the package's
  YAML preset and call it directly, not through ``depth_anything_3.api``.
* Weights (loaded with safetensors only): ``depth-anything/DA3-SMALL``, ``DA3-BASE`` (Apache-2.0),
  ``DA3-LARGE``, ``DA3-GIANT``, ``DA3NESTED-GIANT-LARGE`` (CC BY-NC 4.0); ``DA3METRIC-LARGE``
  (Apache-2.0) only with known cameras, see below; ``DA3MONO-LARGE`` is refused (one relative scale
  per view, no cameras: nothing to put the views together with).
* Input: each view as the API's ``upper_bound_resize`` (``ghost.downstream.da3.preprocess``: longest
  side ``process_res`` = 504, sides to the nearest multiple of 14, ImageNet mean/std), the views
  stacked as (1, N, 3, h, w).
* Output of ``DepthAnything3Net(x, extrinsics, intrinsics, ...)``: ``depth`` (1, N, h, w) z-depth,
  ``depth_conf`` (1, N, h, w), ``extrinsics`` (1, N, 3, 4) world-to-camera OpenCV (the camera
  decoder's pose encoding decodes to camera-to-world and ``_process_camera_estimation`` inverts it,
  ``depth_anything_3/model/da3.py``), ``intrinsics`` (1, N, 3, 3) processed pixels with the
  principal point at (w / 2, h / 2), image-edge units. The world frame is the reference view's
  camera, chosen by ``ref_view_strategy`` ("saddle_balanced", the API's default; "first" makes it
  view 0). Sky pixels (sky head >= 0.5, where there is one) become 0.
* Scale: ``da3-small|base|large|giant`` relative (metric=False); ``da3nested-giant-large`` metres
  (metric=True). ``da3metric-large`` estimates no cameras: it needs the views' K and poses, turns
  its canonical depth into metres with each view's focal length (``focal_px * depth / 300``) and
  places the views at the given poses (metric=True).
* Known K and poses: with both (and ``use_cameras``, the default), they condition the any-view
  and nested networks as the API's ``inference(extrinsics=, intrinsics=)`` does (the first camera
  made the identity, the camera distances divided by their median); with poses, the result comes
  back in the caller's frame and units: the given poses, the depth rescaled by the ratio of the
  given and predicted camera layouts (the API aligns by Umeyama for the same purpose). Given K
  replace the estimated ones in the result.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ghost.downstream.common import Letterbox, clean_depth, focal_from_K, select_device
from ghost.downstream.da3 import (
    INSTALL,
    METRIC_SCALE,
    SKY_THRESHOLD,
    WEIGHTS_SOURCE,
    Kind,
    load_network,
    preprocess,
    variant_kind,
)
from ghost.geometry import invert_rigid
from ghost.recon.base import Reconstruction, check_views
from ghost.recon.common import (
    edge_to_centre_K,
    find_recon_weights,
    homogeneous,
    import_recon_package,
    to_reconstruction,
)

MODEL = "Depth Anything 3"


def normalise_extrinsics(poses: np.ndarray) -> np.ndarray:
    """World-to-camera poses (N, 4, 4) as the API feeds them to the network: in the first camera's
    frame, translations divided by the median camera distance (at least 0.1) from it."""
    poses = homogeneous(poses)
    relative = poses @ invert_rigid(poses[:1])
    distances = np.linalg.norm(invert_rigid(relative)[:, :3, 3], axis=1)
    relative[:, :3, 3] /= max(float(np.median(distances)), 0.1)
    return relative


def preprocess_views(
    views: Sequence[np.ndarray],
    K: np.ndarray | None = None,
    poses: np.ndarray | None = None,
    *,
    process_res: int = 504,
) -> tuple[dict[str, Any], Letterbox]:
    """Our N views -> {"images": (N, 3, h, w) ImageNet-normalised, "K": (N, 3, 3) at (h, w) or None,
    "extrinsics": the normalised poses (N, 4, 4) when K and poses are both known, else None}."""
    inputs = [preprocess(view, None if K is None else K[i], process_res=process_res) for i, view in enumerate(views)]
    letterbox = inputs[0][1]
    K_canvas = None if K is None else np.stack([x["K"] for x, _ in inputs])
    extrinsics = None if K is None or poses is None else normalise_extrinsics(poses)
    return {"images": np.stack([x["image"] for x, _ in inputs]), "K": K_canvas, "extrinsics": extrinsics}, letterbox


def postprocess(
    outputs: dict[str, np.ndarray | None],
    letterbox: Letterbox,
    *,
    kind: Kind,
    K: np.ndarray | None = None,
    poses: np.ndarray | None = None,
    K_canvas: np.ndarray | None = None,
) -> Reconstruction:
    """The network's outputs for N views (NumPy: ``depth``, ``depth_conf``, ``sky`` (N, h, w),
    ``extrinsics`` (N, 3, 4), ``intrinsics`` (N, 3, 3)) -> Reconstruction at the input resolution.

    Args:
        kind: the variant's kind (``ghost.downstream.da3.VARIANTS``).
        K, poses: the caller's cameras (input pixels; world-to-camera), or None.
        K_canvas: ``K`` at the processed size (``preprocess_views``' "K"), for the metric variant.
    """
    depth = np.stack([clean_depth(d) for d in np.asarray(outputs["depth"])])
    if outputs.get("sky") is not None:
        depth[np.asarray(outputs["sky"]) >= SKY_THRESHOLD] = 0.0
    confidence = outputs.get("depth_conf")
    if kind == "mono":
        raise ValueError("da3mono-large predicts one relative scale per view and no cameras: it cannot reconstruct")
    if kind == "metric":
        if K_canvas is None or poses is None:
            raise ValueError(
                "da3metric-large estimates no cameras: a reconstruction with it needs the views' K and poses"
            )
        focal = np.array([focal_from_K(k) for k in K_canvas], dtype=np.float32)
        depth = depth * (focal / np.float32(METRIC_SCALE))[:, None, None]
        return to_reconstruction(depth, K_canvas, poses, letterbox, metric=True, confidence=confidence)
    return to_reconstruction(
        depth,
        edge_to_centre_K(outputs["intrinsics"]),
        outputs["extrinsics"],
        letterbox,
        metric=kind == "nested",
        confidence=confidence,
        given_K=K,
        given_poses=poses,
    )


class DA3Reconstruction:
    """The ReconstructionModel adapter for Depth Anything 3 (multi-view).

    Args:
        weights: snapshot folder (config.json + model.safetensors) or a .safetensors file.
        variant: the preset name (``ghost.downstream.da3.VARIANTS``) when config.json does not say it.
        process_res: longest side of the processed views (the API's default, 504).
        ref_view_strategy: how the network picks the reference view ("saddle_balanced", "first",
            "middle", "saddle_sim_range").
        use_cameras: condition the network on known K + poses (any-view and nested variants).
        device: "auto", "cpu", "cuda", ...
    """

    name = "da3"

    def __init__(
        self,
        weights: str | Path | None = None,
        *,
        device: str | None = "auto",
        variant: str | None = None,
        process_res: int = 504,
        ref_view_strategy: str = "saddle_balanced",
        use_cameras: bool = True,
    ) -> None:
        path = find_recon_weights(weights, model=MODEL, names=("config.json/", "model.safetensors"), get=WEIGHTS_SOURCE)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # omegaconf's deprecation notice at import
            import_recon_package("depth_anything_3.cfg", model=MODEL, install=INSTALL)
            import_recon_package("depth_anything_3.registry", model=MODEL, install=INSTALL)
        if variant is not None and variant_kind(variant) == "mono":
            raise ValueError("da3mono-large predicts one relative scale per view and no cameras: it cannot reconstruct")
        self.device = select_device(device)
        network, self.variant = load_network(path, variant)
        self.kind = variant_kind(self.variant)
        if self.kind == "mono":
            raise ValueError(
                f"{path} is da3mono-large, which predicts one relative scale per view: it cannot reconstruct"
            )
        self.network = network.to(self.device)
        self.process_res = int(process_res)
        self.ref_view_strategy = ref_view_strategy
        self.use_cameras = bool(use_cameras)

    def run(self, inputs: dict[str, Any]) -> dict[str, np.ndarray | None]:
        """The network on the N views: (1, N, 3, h, w) in, per-view depth / confidence / cameras out."""
        import torch

        x = torch.from_numpy(inputs["images"])[None].to(self.device)
        extrinsics = intrinsics = None
        if self.use_cameras and inputs.get("extrinsics") is not None and self.kind in ("anyview", "nested"):
            extrinsics = torch.from_numpy(inputs["extrinsics"]).float()[None].to(self.device)
            intrinsics = torch.from_numpy(inputs["K"]).float()[None].to(self.device)
        cuda = self.device.type == "cuda"
        dtype = torch.bfloat16 if cuda and torch.cuda.is_bf16_supported() else torch.float16
        with torch.inference_mode(), torch.autocast(device_type=self.device.type, dtype=dtype, enabled=cuda):
            out = self.network(x, extrinsics, intrinsics, [], False, False, self.ref_view_strategy)

        def views(name: str) -> np.ndarray | None:
            value = out.get(name)
            return None if value is None else value.float().cpu().numpy()[0]

        return {name: views(name) for name in ("depth", "depth_conf", "extrinsics", "intrinsics", "sky")}

    def reconstruct(
        self,
        views: Sequence[np.ndarray],
        *,
        K: np.ndarray | None = None,
        poses: np.ndarray | None = None,
        keys: Sequence[str] | None = None,
    ) -> Reconstruction:
        """The views' reconstruction: in DA3's frame, or in the caller's when ``poses`` are given."""
        views = check_views(views, K, poses)
        if self.kind == "metric" and (K is None or poses is None):
            raise ValueError(
                "da3metric-large estimates no cameras: a reconstruction with it needs the views' K and poses"
            )
        inputs, letterbox = preprocess_views(views, K, poses, process_res=self.process_res)
        return postprocess(self.run(inputs), letterbox, kind=self.kind, K=K, poses=poses, K_canvas=inputs["K"])
