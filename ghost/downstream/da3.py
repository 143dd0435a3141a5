"""Depth Anything 3 (ByteDance-Seed/Depth-Anything-3): depth, confidence and cameras from one image.

``--depth da3 --depth-weights DIR`` where DIR is a Hugging Face snapshot (``config.json`` naming the
``model_name`` + ``model.safetensors``); a bare ``.safetensors`` file needs ``variant=NAME``.

* Install: ``pip install depth-anything-3``. Its declared dependencies pin ``numpy<2`` and pull
  xformers, open3d, pycolmap, moviepy 1.0.3 and a CUDA torch, so put it in its own environment, or
  (what this adapter needs, and all it imports) ``pip install --no-deps depth-anything-3 addict
  omegaconf einops`` beside an existing torch.
* We build the network from the package's own YAML preset (``depth_anything_3.cfg``) and call it
  directly, not through ``depth_anything_3.api``, whose import pulls pycolmap, moviepy, evo and
  torchvision for export code we never use. The preprocessing below reproduces the API's
  ``upper_bound_resize`` (longest side to ``process_res`` = 504, each side to the nearest multiple
  of 14, ImageNet mean/std); outputs come at that processed size and are resized back here.
* Variants (``model_name``) and what their depth means:
  ``da3-small``, ``da3-base``, ``da3-large``, ``da3-giant`` (any-view): relative depth, confidence
  and an estimated K -> metric=False. ``da3metric-large``: canonical depth, metric as
  ``focal_px * depth / 300`` with the focal length at the processed size, so it needs the image's
  K (without one it is returned as relative depth, metric=False); no K, no confidence.
  ``da3mono-large``: relative depth only. ``da3nested-giant-large``: metres, with K and confidence.
  Pixels the sky head marks (sky >= 0.5, the API's threshold) have a placeholder depth: 0 here.
* Licences: small, base, metric-large and mono-large weights Apache-2.0; large, giant and nested
  CC BY-NC 4.0.
"""

from __future__ import annotations

import warnings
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
    focal_from_K,
    import_package,
    load_state,
    read_json,
    resize_image,
    select_device,
    to_chw,
)

INSTALL = (
    "pip install --no-deps depth-anything-3 addict omegaconf einops  "
    "(the full `pip install depth-anything-3` pins numpy<2)"
)
WEIGHTS_SOURCE = (
    "the Hugging Face repos depth-anything/DA3-SMALL, DA3-BASE, DA3-LARGE, DA3-GIANT, DA3METRIC-LARGE, "
    "DA3MONO-LARGE or DA3NESTED-GIANT-LARGE (the folder with config.json and model.safetensors)"
)
PATCH = 14
# ImageNet statistics as DA3 normalises with them (ghost.backbones has them too, behind torch).
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
METRIC_SCALE = 300.0  # da3metric: metres = focal_px * depth / 300 (depth_anything_3.utils.alignment)
SKY_THRESHOLD = 0.5

Kind = Literal["anyview", "metric", "mono", "nested"]
VARIANTS: dict[str, Kind] = {
    "da3-small": "anyview",
    "da3-base": "anyview",
    "da3-large": "anyview",
    "da3-giant": "anyview",
    "da3metric-large": "metric",
    "da3mono-large": "mono",
    "da3nested-giant-large": "nested",
}


def variant_kind(variant: str) -> Kind:
    if variant not in VARIANTS:
        raise ValueError(f"unknown Depth Anything 3 variant {variant!r}; known: {', '.join(VARIANTS)}")
    return VARIANTS[variant]


def processed_size(size: tuple[int, int], process_res: int = 504) -> tuple[int, int]:
    """(h, w) the API's upper_bound_resize gives: longest side to process_res, then nearest multiples of 14."""
    h, w = size
    scale = process_res / max(h, w)
    h1, w1 = max(1, round(h * scale)), max(1, round(w * scale))

    def nearest_multiple(x: int) -> int:
        down = (x // PATCH) * PATCH
        up = down + PATCH
        return up if abs(up - x) <= abs(x - down) else down

    return max(PATCH, nearest_multiple(h1)), max(PATCH, nearest_multiple(w1))


def preprocess(
    rgb: np.ndarray, K: np.ndarray | None = None, *, process_res: int = 504
) -> tuple[dict[str, Any], Letterbox]:
    """Our image -> {"image": (3, h, w) ImageNet-normalised, "K": K at (h, w) or None} and the Letterbox."""
    rgb = check_rgb(rgb)
    size = processed_size(rgb.shape[:2], process_res)
    letterbox = Letterbox(input_size=rgb.shape[:2], resized=size, canvas=size)
    image = (resize_image(rgb, size) - IMAGENET_MEAN) / IMAGENET_STD
    return {"image": to_chw(image), "K": None if K is None else letterbox.K_to_canvas(K)}, letterbox


def postprocess(
    outputs: dict[str, np.ndarray | None],
    letterbox: Letterbox,
    *,
    kind: Kind,
    K_canvas: np.ndarray | None = None,
) -> DepthPrediction:
    """The network's outputs for one view (NumPy, (h, w) maps, (3, 3) intrinsics) -> DepthPrediction.

    Args:
        outputs: ``depth``, optionally ``depth_conf``, ``intrinsics`` (processed pixels, principal
            point in image-edge units) and ``sky``.
        kind: the variant's kind (``VARIANTS``).
        K_canvas: the image's own K at the processed size (``preprocess``'s "K"), which the metric
            variant needs to convert its canonical depth to metres.
    """
    depth = clean_depth(outputs["depth"])
    if outputs.get("sky") is not None:
        depth[np.asarray(outputs["sky"]) >= SKY_THRESHOLD] = 0.0
    metric = kind == "nested"
    if kind == "metric":
        focal = focal_from_K(K_canvas)
        if focal is None:
            warnings.warn(
                "da3metric-large needs the image's K for metres; returning its depth as relative", stacklevel=2
            )
        else:
            depth = depth * np.float32(focal / METRIC_SCALE)
            metric = True
    K = None
    if kind in ("anyview", "nested") and outputs.get("intrinsics") is not None:
        K = letterbox.K_to_input(edge_to_centre(np.asarray(outputs["intrinsics"], dtype=np.float64)))
    confidence = None
    if outputs.get("depth_conf") is not None:
        confidence = letterbox.map_to_input(outputs["depth_conf"])
    return DepthPrediction(depth=letterbox.depth_to_input(depth), K=K, confidence=confidence, metric=metric)


def build_network(variant: str) -> Any:
    """The network of a variant, from the package's YAML preset, with random weights."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # omegaconf's deprecation notice at import
        cfg = import_package("depth_anything_3.cfg", model="Depth Anything 3", install=INSTALL)
        registry = import_package("depth_anything_3.registry", model="Depth Anything 3", install=INSTALL)
        if variant not in registry.MODEL_REGISTRY:
            raise ValueError(f"depth_anything_3 has no preset {variant!r}; it has {', '.join(registry.MODEL_REGISTRY)}")
        return cfg.create_object(cfg.load_config(registry.MODEL_REGISTRY[variant]))


def load_network(path: Path, variant: str | None) -> tuple[Any, str]:
    """(network, variant) from a snapshot folder or a .safetensors file, all weights accounted for."""
    from safetensors.torch import load_file

    folder = path if path.is_dir() else path.parent
    if variant is None and (folder / "config.json").is_file():
        variant = read_json(folder / "config.json").get("model_name")
    if variant is None:
        raise ValueError(
            f"cannot tell which Depth Anything 3 model {path} is: no config.json with model_name; pass variant=NAME"
        )
    variant_kind(variant)
    weights = path / "model.safetensors" if path.is_dir() else path
    if not weights.is_file():
        raise FileNotFoundError(f"no model.safetensors in {path}; get it from {WEIGHTS_SOURCE}")
    network = build_network(variant)
    state = load_file(str(weights))
    # Snapshots hold the DepthAnything3 wrapper's state dict, whose network sits under "model.".
    if state and all(k.startswith("model.") for k in state):
        state = {k[len("model.") :]: v for k, v in state.items()}
    load_state(network, state, model=f"Depth Anything 3 ({variant})", path=weights)
    return network.eval(), variant


class DA3Depth:
    """The DepthModel adapter for Depth Anything 3.

    Args:
        weights: snapshot folder (config.json + model.safetensors) or a .safetensors file.
        variant: the preset name (``VARIANTS``) when config.json does not say it.
        process_res: longest side of the processed image (the API's default, 504).
        device: "auto", "cpu", "cuda", ...
    """

    name = "da3"

    def __init__(
        self,
        weights: str | Path | None = None,
        *,
        variant: str | None = None,
        process_res: int = 504,
        device: str | None = "auto",
    ) -> None:
        path = find_weights(
            weights, model="Depth Anything 3", names=("config.json/", "model.safetensors"), get=WEIGHTS_SOURCE
        )
        self.device = select_device(device)
        network, self.variant = load_network(path, variant)
        self.network = network.to(self.device)
        self.kind = variant_kind(self.variant)
        self.process_res = int(process_res)
        self.name = self.variant

    def run(self, inputs: dict[str, Any]) -> dict[str, np.ndarray | None]:
        """The network on one view: (1, 1, 3, h, w) in, depth / depth_conf / intrinsics / sky of view 0 out."""
        import torch

        x = torch.from_numpy(inputs["image"])[None, None].to(self.device)
        cuda = self.device.type == "cuda"
        dtype = torch.bfloat16 if cuda and torch.cuda.is_bf16_supported() else torch.float16
        with torch.inference_mode(), torch.autocast(device_type=self.device.type, dtype=dtype, enabled=cuda):
            out = self.network(x, None, None, [], False, False, "first")

        def view0(name: str) -> np.ndarray | None:
            value = out.get(name)
            if value is None:
                return None
            value = value.float().cpu().numpy()
            return value.reshape(value.shape[2:]) if name == "intrinsics" else value.reshape(value.shape[-2:])

        return {name: view0(name) for name in ("depth", "depth_conf", "intrinsics", "sky")}

    def predict(self, rgb: np.ndarray, *, K: np.ndarray | None = None, key: str | None = None) -> DepthPrediction:
        inputs, letterbox = preprocess(rgb, K, process_res=self.process_res)
        return postprocess(self.run(inputs), letterbox, kind=self.kind, K_canvas=inputs["K"])
