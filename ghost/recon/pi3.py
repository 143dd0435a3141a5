"""Pi3 and Pi3X (yyfz/Pi3) as reconstruction models: N views in one pass, no reference view.

``--recon pi3 --recon-weights DIR_OR_FILE [--recon-option variant=pi3|pi3x]``.

* Install: ``pip install git+https://github.com/yyfz/Pi3.git`` (package ``pi3``, not on PyPI; its
  code is BSD-3).
* Weights: ``model.safetensors`` from the Hugging Face repos ``yyfz233/Pi3`` or ``yyfz233/Pi3X``
  (CC BY-NC 4.0, non-commercial), the file or its ``from_pretrained`` folder; a ``.pt``/``.pth``
  state dict loads with ``torch.load(weights_only=True)``. The variant is read from the weights
  (Pi3X has a metric head) unless ``variant`` says it; every parameter must be filled (Pi3X is built
  with its multimodal branch, which its checkpoint holds).
* Input: as ``pi3.utils.basic.load_images_as_tensor``: every view resized (we use area averaging
  when shrinking, bicubic when growing, where upstream uses Lanczos) to the size with at most
  ``pixel_limit`` = 255,000 pixels, sides multiples of 14, the aspect ratio kept as well as that
  allows; RGB in [0, 1] as (1, N, 3, H, W) (ImageNet normalisation happens inside).
* Output: ``local_points`` (1, N, H, W, 3) in each camera's frame, OpenCV axes, whose z is our
  depth; ``camera_poses`` (1, N, 4, 4) camera-to-world, OpenCV (the model computes
  ``points = camera_poses @ local_points``; the README says "Camera-to-world transformation
  matrices (4x4 in OpenCV format)"), inverted here to world-to-camera; ``conf`` (1, N, H, W, 1)
  logits, our confidence after a sigmoid. Pi3 predicts no K: we fit a pinhole K to the local points
  (principal point at the centre, least squares for fx and fy, as upstream's
  ``recover_intrinsic_from_rays_d(force_center_principal_point=True)``). The world frame is the
  model's own (Pi3 has no reference view; it is not view 0's camera).
* Scale: Pi3 arbitrary (metric=False); Pi3X multiplies its output by a predicted metric scale,
  approximately metres (metric=True).
* Known K and poses: Pi3 takes neither (ignored). Pi3X takes both as conditions (``intrinsics``
  in pixels, image-edge units; ``poses`` camera-to-world); with ``use_priors`` (default) they are
  passed, and with poses the result comes back in the caller's frame and units (the given poses,
  the depth rescaled by the ratio of the camera layouts). Given K replace the fitted ones.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ghost.downstream.common import Letterbox, load_state, read_json, resize_image, select_device, to_chw
from ghost.geometry import invert_rigid
from ghost.recon.base import Reconstruction, check_views
from ghost.recon.common import (
    centre_to_edge_K,
    find_recon_weights,
    fit_intrinsics,
    import_recon_package,
    to_reconstruction,
)

INSTALL = "pip install git+https://github.com/yyfz/Pi3.git"
WEIGHTS_SOURCE = "the Hugging Face repos yyfz233/Pi3 or yyfz233/Pi3X (model.safetensors; CC BY-NC 4.0)"
PATCH = 14
PIXEL_LIMIT = 255_000
Variant = Literal["pi3", "pi3x"]
MODULES = {"pi3": ("pi3.models.pi3", "Pi3"), "pi3x": ("pi3.models.pi3x", "Pi3X")}


def processed_size(size: tuple[int, int], pixel_limit: int = PIXEL_LIMIT) -> tuple[int, int]:
    """(h, w) ``load_images_as_tensor`` gives an (H, W) image: at most ``pixel_limit`` pixels, multiples of 14."""
    h, w = size
    scale = math.sqrt(pixel_limit / (w * h))
    target_w, target_h = w * scale, h * scale
    k, m = round(target_w / PATCH), round(target_h / PATCH)
    while (k * PATCH) * (m * PATCH) > pixel_limit:
        if k / m > target_w / target_h:
            k -= 1
        else:
            m -= 1
    return max(1, m) * PATCH, max(1, k) * PATCH


def preprocess_views(
    views: Sequence[np.ndarray],
    K: np.ndarray | None = None,
    poses: np.ndarray | None = None,
    *,
    pixel_limit: int = PIXEL_LIMIT,
) -> tuple[dict[str, Any], Letterbox]:
    """Our N views -> {"images": (N, 3, h, w) in [0, 1], "K": (N, 3, 3) processed pixels in image-edge
    units (Pi3X's convention) or None, "poses": camera-to-world (N, 4, 4) or None} and the Letterbox."""
    size = processed_size(views[0].shape[:2], pixel_limit)
    letterbox = Letterbox(input_size=views[0].shape[:2], resized=size, canvas=size)
    images = np.stack([to_chw(resize_image(view, size)) for view in views])
    K_model = None if K is None else centre_to_edge_K(np.stack([letterbox.K_to_canvas(k) for k in K]))
    c2w = None if poses is None else invert_rigid(poses)
    return {"images": images, "K": K_model, "poses": c2w}, letterbox


def postprocess(
    outputs: dict[str, np.ndarray],
    letterbox: Letterbox,
    *,
    metric: bool,
    K: np.ndarray | None = None,
    poses: np.ndarray | None = None,
) -> Reconstruction:
    """``local_points`` (N, h, w, 3), ``conf`` (N, h, w) logits and ``camera_poses`` (N, 4, 4)
    camera-to-world -> Reconstruction; ``K``, ``poses``: the caller's cameras when Pi3X took them."""
    local = np.asarray(outputs["local_points"], dtype=np.float64)
    depth = local[..., 2].astype(np.float32)
    K_canvas = np.stack([fit_intrinsics(points) for points in local])
    confidence = None
    if outputs.get("conf") is not None:
        confidence = (1.0 / (1.0 + np.exp(-np.asarray(outputs["conf"], dtype=np.float64)))).astype(np.float32)
    return to_reconstruction(
        depth,
        K_canvas,
        invert_rigid(outputs["camera_poses"]),
        letterbox,
        metric=metric,
        confidence=confidence,
        given_K=K,
        given_poses=poses,
    )


def read_state(path: Path) -> dict[str, Any]:
    """The state dict of a .safetensors file (or, with weights_only, a .pt / .pth one)."""
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    import torch

    state = torch.load(path, map_location="cpu", weights_only=True)
    return state.get("model", state) if isinstance(state, dict) and "model" in state else state


def constructor_options(cls: type, path: Path, variant: Variant) -> dict[str, Any]:
    """The keyword arguments a ``from_pretrained`` folder's config.json gives the constructor (those it
    takes); Pi3X always with its multimodal branch, whose parameters its checkpoint holds."""
    import inspect

    config = path.parent / "config.json"
    options = read_json(config) if config.is_file() else {}
    if variant == "pi3x":
        options.update(ckpt=None, use_multimodal=True)
    accepted = inspect.signature(cls).parameters
    return {key: value for key, value in options.items() if key in accepted}


class Pi3Reconstruction:
    """The ReconstructionModel adapter for Pi3 / Pi3X.

    Args:
        weights: ``model.safetensors`` (or a .pt state dict), or the folder holding it.
        variant: "pi3" or "pi3x"; None reads it from the weights.
        pixel_limit: at most this many pixels per processed view (upstream's 255,000).
        use_priors: pass known K and poses to Pi3X (Pi3 takes none); False frees Pi3X's multimodal branch.
        device: "auto", "cpu", "cuda", ...
    """

    name = "pi3"

    def __init__(
        self,
        weights: str | Path | None = None,
        *,
        device: str | None = "auto",
        variant: Variant | None = None,
        pixel_limit: int = PIXEL_LIMIT,
        use_priors: bool = True,
    ) -> None:
        self.path = find_recon_weights(
            weights, model="Pi3", names=("model.safetensors", "model.pt", "model.pth"), get=WEIGHTS_SOURCE
        )
        if variant is not None and variant not in MODULES:
            raise ValueError(f"Pi3 variant must be 'pi3' or 'pi3x', not {variant!r}")
        import_recon_package("pi3.models.pi3", model="Pi3", install=INSTALL)
        state = read_state(self.path)
        if variant is None:
            variant = "pi3x" if any(key.startswith("metric_") for key in state) else "pi3"
        module, attribute = MODULES[variant]
        cls = getattr(import_recon_package(module, model="Pi3", install=INSTALL), attribute)
        network = cls(**constructor_options(cls, self.path, variant))
        load_state(network, state, model=f"Pi3 ({variant})", path=self.path)
        self.variant: Variant = variant
        self.use_priors = bool(use_priors) and variant == "pi3x"
        if variant == "pi3x" and not self.use_priors:
            network.disable_multimodal()  # frees the depth encoder and the ray / pose injection blocks
        self.device = select_device(device)
        self.network = network.to(self.device).eval()
        self.pixel_limit = int(pixel_limit)

    def run(self, inputs: dict[str, Any]) -> dict[str, np.ndarray]:
        """The network on the N views: (1, N, 3, h, w) in, per-view local points / conf / poses out."""
        import torch

        images = torch.from_numpy(inputs["images"])[None].to(self.device)
        conditions: dict[str, Any] = {}
        if self.use_priors:
            for name in ("K", "poses"):
                if inputs.get(name) is not None:
                    key = "intrinsics" if name == "K" else "poses"
                    conditions[key] = torch.from_numpy(inputs[name]).float()[None].to(self.device)
        cuda = self.device.type == "cuda"
        dtype = torch.bfloat16 if cuda and torch.cuda.get_device_capability()[0] >= 8 else torch.float16
        with torch.inference_mode(), torch.autocast(device_type=self.device.type, dtype=dtype, enabled=cuda):
            out = self.network(images, **conditions)
        return {
            "local_points": out["local_points"].float().cpu().numpy()[0],
            "conf": out["conf"].float().cpu().numpy()[0, ..., 0],
            "camera_poses": out["camera_poses"].float().cpu().numpy()[0],
        }

    def reconstruct(
        self,
        views: Sequence[np.ndarray],
        *,
        K: np.ndarray | None = None,
        poses: np.ndarray | None = None,
        keys: Sequence[str] | None = None,
    ) -> Reconstruction:
        """The views' reconstruction: in the model's frame, or (Pi3X with poses) in the caller's."""
        views = check_views(views, K, poses)
        if not self.use_priors:  # Pi3 takes no cameras (nor Pi3X with use_priors=False)
            K = poses = None
        inputs, letterbox = preprocess_views(views, K, poses, pixel_limit=self.pixel_limit)
        return postprocess(self.run(inputs), letterbox, metric=self.variant == "pi3x", K=K, poses=poses)
