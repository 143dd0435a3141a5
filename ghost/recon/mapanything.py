"""MapAnything (facebookresearch/map-anything) as a reconstruction model: N views, metric, cameras optional.

``--recon mapanything --recon-weights DIR`` where DIR is a Hugging Face snapshot (``config.json`` +
``model.safetensors``).

* Install: ``pip install git+https://github.com/facebookresearch/map-anything.git`` (package
  ``mapanything``, not on PyPI; it pulls UniCeption, hydra and the rest; code Apache-2.0).
* Weights: the Hugging Face repos ``facebook/map-anything`` (CC BY-NC 4.0) or
  ``facebook/map-anything-apache`` (Apache-2.0), the folder with ``config.json`` and
  ``model.safetensors``. We build ``MapAnything(**config)`` ourselves and load the safetensors file
  with every parameter accounted for; nothing is unpickled.
* Offline loading, applied here automatically: ``MapAnything.from_pretrained`` builds its image
  encoder with UniCeption's ``DINOv2Encoder``, which calls ``torch.hub.load("facebookresearch/dinov2",
  ...)`` and so downloads the DINOv2 weights (issues #56, #149), weights the MapAnything checkpoint
  holds anyway. We set ``encoder_config.uses_torch_hub = false`` (the reference notes' fix, as
  ``scripts/demo_local_weight.py`` overrides it), make every ``pretrained_checkpoint_path`` None
  (they would be ``torch.load``-ed without ``weights_only``), and build the model with DINOv2's
  hub entry points called ``pretrained=False`` (what UniCeption's later ``torch_hub_pretrained=False``
  does). ``torch.hub.load`` still reads the DINOv2 *code* from the torch hub cache; where it is not
  there the adapter stops and says the one command that puts it there.
* Input: as ``mapanything.utils.image.load_images`` (``resize_mode="fixed_mapping"``, 518): the
  views' aspect ratio picks a size from its table (e.g. 518 x 392 for 4:3), the view is resized
  to cover it (we use area averaging when shrinking, bicubic when growing; upstream Lanczos) and
  centre-cropped to it (cropped pixels come back as 0 = no point); normalised with the encoder's
  ``data_norm_type`` (DINOv2: ImageNet mean/std).
* Output: ``model.infer(views)`` -> per view ``depth_z`` (1, h, w, 1), ``intrinsics`` (1, 3, 3)
  (pixel centres at integers, as ours), ``camera_poses`` (1, 4, 4) camera-to-world OpenCV ("cam2world
  poses in world frame", the README), inverted here to world-to-camera, ``conf`` (1, h, w) our
  confidence, ``mask`` (1, h, w, 1) (non-ambiguous and, with ``mask_edges``, not an edge): masked
  pixels have no point.
* Scale: metres (metric=True).
* Known K and poses are MapAnything inputs: K goes in as each view's ``intrinsics`` (at the
  processed size), poses as ``camera_poses`` (camera-to-world) with ``is_metric_scale`` =
  ``metric_inputs``. With poses, the result comes back in the caller's frame and units (the given
  poses, the depth rescaled by the ratio of the given and predicted camera layouts); given K
  replace the predicted ones.
"""

from __future__ import annotations

import contextlib
import copy
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ghost.downstream.common import (
    Letterbox,
    MissingWeightsError,
    clean_depth,
    load_state,
    read_json,
    resize_image,
    select_device,
    to_chw,
)
from ghost.geometry import invert_rigid
from ghost.recon.base import Reconstruction, check_views
from ghost.recon.common import find_recon_weights, import_recon_package, to_reconstruction

INSTALL = "pip install git+https://github.com/facebookresearch/map-anything.git"
WEIGHTS_SOURCE = (
    "the Hugging Face repos facebook/map-anything (CC BY-NC 4.0) or facebook/map-anything-apache "
    "(Apache-2.0): the folder with config.json and model.safetensors"
)
MODEL = "MapAnything"
# mapanything.utils.image.RESOLUTION_MAPPINGS[518]: aspect ratio (W / H) -> (W, H), multiples of 14.
SIZES_518 = {
    1.000: (518, 518),
    1.321: (518, 392),
    1.542: (518, 336),
    1.762: (518, 294),
    2.056: (518, 252),
    3.083: (518, 168),
    0.757: (392, 518),
    0.649: (336, 518),
    0.567: (294, 518),
    0.486: (252, 518),
}
# UniCeption's IMAGE_NORMALIZATION_DICT for the encoders MapAnything checkpoints use: (mean, std).
IMAGENET = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
NORMALISATIONS = {"dinov2": IMAGENET, "dinov3": IMAGENET, "identity": ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))}


def processed_layout(size: tuple[int, int]) -> Letterbox:
    """The Letterbox ``load_images(resize_mode="fixed_mapping")`` produces for (H, W) views."""
    h, w = size
    target_w, target_h = SIZES_518[min(SIZES_518, key=lambda ratio: abs(ratio - w / h))]
    scale = max(target_w / w, target_h / h) + 1e-8
    rh, rw = math.floor(h * scale), math.floor(w * scale)
    top, left = (rh - target_h) // 2, (rw - target_w) // 2
    return Letterbox(input_size=(h, w), resized=(rh, rw), canvas=(target_h, target_w), offset=(-top, -left))


def preprocess_views(
    views: Sequence[np.ndarray],
    K: np.ndarray | None = None,
    poses: np.ndarray | None = None,
    *,
    norm: str = "dinov2",
) -> tuple[dict[str, Any], Letterbox]:
    """Our N views -> {"images": (N, 3, h, w) normalised, "K": (N, 3, 3) at (h, w) or None, "poses":
    camera-to-world (N, 4, 4) or None} and the Letterbox."""
    if norm not in NORMALISATIONS:
        raise ValueError(f"unknown MapAnything image normalisation {norm!r}; known: {', '.join(NORMALISATIONS)}")
    mean, std = (np.array(v, dtype=np.float32) for v in NORMALISATIONS[norm])
    letterbox = processed_layout(views[0].shape[:2])
    (ch, cw), (top, left) = letterbox.canvas, (-letterbox.offset[0], -letterbox.offset[1])  # the crop's corner
    images = []
    for view in views:
        resized = resize_image(view, letterbox.resized)
        images.append(to_chw((resized[top : top + ch, left : left + cw] - mean) / std))
    K_canvas = None if K is None else np.stack([letterbox.K_to_canvas(k) for k in K])
    return {
        "images": np.stack(images),
        "K": K_canvas,
        "poses": None if poses is None else invert_rigid(poses),
    }, letterbox


def postprocess(
    outputs: dict[str, np.ndarray],
    letterbox: Letterbox,
    *,
    K: np.ndarray | None = None,
    poses: np.ndarray | None = None,
) -> Reconstruction:
    """``depth_z`` (N, h, w), ``intrinsics`` (N, 3, 3), ``camera_poses`` (N, 4, 4) camera-to-world,
    ``conf`` (N, h, w), ``mask`` (N, h, w) -> Reconstruction; ``K``, ``poses``: the caller's, when given."""
    depth = np.stack([clean_depth(d) for d in np.asarray(outputs["depth_z"])])
    if outputs.get("mask") is not None:
        depth[~np.asarray(outputs["mask"], dtype=bool)] = 0.0
    return to_reconstruction(
        depth,
        outputs["intrinsics"],
        invert_rigid(outputs["camera_poses"]),
        letterbox,
        metric=True,
        confidence=outputs.get("conf"),
        given_K=K,
        given_poses=poses,
    )


def offline_config(config: dict[str, Any]) -> dict[str, Any]:
    """A copy of the snapshot's config.json that builds without torch.hub downloads or unpickling."""
    config = copy.deepcopy(config.get("model_config", config))  # a training config nests it
    encoder = config.get("encoder_config")
    if not isinstance(encoder, dict):
        raise ValueError("the MapAnything config.json has no encoder_config: is this a MapAnything snapshot?")
    encoder["uses_torch_hub"] = False
    if "pretrained_checkpoint_path" in encoder:
        encoder["pretrained_checkpoint_path"] = None
    config["pretrained_checkpoint_path"] = None
    config["torch_hub_force_reload"] = False
    return config


def check_dinov2_code(config: dict[str, Any]) -> None:
    """Stop with the command to run when the encoder's DINOv2 code is not in the torch hub cache."""
    import torch

    if not str(config["encoder_config"].get("encoder_str", "")).startswith("dinov2"):
        return
    hub = Path(torch.hub.get_dir())
    if any((hub / f"facebookresearch_dinov2_{ref}").is_dir() for ref in ("main", "master")):
        return
    raise MissingWeightsError(
        "MapAnything's image encoder (UniCeption's DINOv2Encoder) is built by "
        "torch.hub.load('facebookresearch/dinov2', ...), which reads the DINOv2 code from the torch hub "
        f"cache, and it is not in {hub}. Put it there once: git clone https://github.com/facebookresearch/dinov2 "
        f"{hub / 'facebookresearch_dinov2_main'}  (only the code: the weights come from the MapAnything "
        "checkpoint; this adapter builds DINOv2 with pretrained=False and downloads nothing)."
    )


@contextlib.contextmanager
def dinov2_without_weights() -> Iterator[None]:
    """While building the model, DINOv2's torch.hub entry points are called with pretrained=False."""
    import torch.hub

    original = torch.hub.load

    def load(repo_or_dir: str, model: str, *args: Any, **kwargs: Any) -> Any:
        if "dinov2" in str(repo_or_dir):
            kwargs["pretrained"] = False
        return original(repo_or_dir, model, *args, **kwargs)

    torch.hub.load = load
    try:
        yield
    finally:
        torch.hub.load = original


def load_model(path: Path, device: Any) -> Any:
    """MapAnything from a snapshot folder (config.json + model.safetensors), all weights accounted for."""
    from safetensors.torch import load_file

    folder = path if path.is_dir() else path.parent
    weights = folder / "model.safetensors" if path.is_dir() else path
    if not (folder / "config.json").is_file() or not weights.is_file():
        raise MissingWeightsError(f"{folder} needs config.json and model.safetensors; get them from {WEIGHTS_SOURCE}")
    models = import_recon_package("mapanything.models", model=MODEL, install=INSTALL)
    config = offline_config(read_json(folder / "config.json"))
    check_dinov2_code(config)
    with dinov2_without_weights():
        model = models.MapAnything(**config)
    load_state(model, load_file(str(weights)), model=MODEL, path=weights)
    return model.to(device).eval()


class MapAnythingReconstruction:
    """The ReconstructionModel adapter for MapAnything.

    Args:
        weights: the snapshot folder (config.json + model.safetensors), or its model.safetensors.
        use_cameras: pass known K and poses to the model (``infer`` takes them per view).
        metric_inputs: whether known poses are in metres (MapAnything's ``is_metric_scale``).
        mask_edges: drop the pixels ``infer`` marks as depth or normal edges (upstream's default).
        device: "auto", "cpu", "cuda", ...
    """

    name = "mapanything"

    def __init__(
        self,
        weights: str | Path | None = None,
        *,
        device: str | None = "auto",
        use_cameras: bool = True,
        metric_inputs: bool = True,
        mask_edges: bool = True,
    ) -> None:
        self.path = find_recon_weights(weights, model=MODEL, names=("config.json/",), get=WEIGHTS_SOURCE)
        import_recon_package("mapanything.models", model=MODEL, install=INSTALL)
        self.device = select_device(device)
        self.model = load_model(self.path, self.device)
        self.norm = str(getattr(self.model.encoder, "data_norm_type", "dinov2"))
        self.use_cameras = bool(use_cameras)
        self.metric_inputs = bool(metric_inputs)
        self.mask_edges = bool(mask_edges)

    def run(self, inputs: dict[str, Any]) -> dict[str, np.ndarray]:
        """``model.infer`` on the N views: one dict per view in, per-view NumPy arrays out."""
        import torch

        h, w = inputs["images"].shape[-2:]
        views = []
        for i, image in enumerate(inputs["images"]):
            view: dict[str, Any] = {
                "img": torch.from_numpy(image)[None],
                "data_norm_type": [self.norm],
                "true_shape": np.int32([[h, w]]),
                "idx": i,
                "instance": str(i),
            }
            if inputs.get("K") is not None:
                view["intrinsics"] = torch.from_numpy(inputs["K"][i]).float()[None]
            if inputs.get("poses") is not None:
                view["camera_poses"] = torch.from_numpy(inputs["poses"][i]).float()[None]
                view["is_metric_scale"] = torch.tensor([self.metric_inputs])
            views.append(view)
        cuda = self.device.type == "cuda"
        out = self.model.infer(
            views,
            memory_efficient_inference=False,
            use_amp=cuda,
            amp_dtype="bf16",
            apply_mask=True,
            mask_edges=self.mask_edges,
            apply_confidence_mask=False,
        )

        def stack(name: str) -> np.ndarray | None:
            if name not in out[0]:
                return None
            return np.concatenate([view[name].float().cpu().numpy() for view in out])

        mask = stack("mask")  # absent when the model has no non-ambiguity head
        return {
            "depth_z": stack("depth_z")[..., 0],
            "intrinsics": stack("intrinsics"),
            "camera_poses": stack("camera_poses"),
            "conf": stack("conf"),
            "mask": None if mask is None else mask[..., 0] > 0.5,
        }

    def reconstruct(
        self,
        views: Sequence[np.ndarray],
        *,
        K: np.ndarray | None = None,
        poses: np.ndarray | None = None,
        keys: Sequence[str] | None = None,
    ) -> Reconstruction:
        """The views' reconstruction, in metres: MapAnything's frame, or the caller's with ``poses``."""
        views = check_views(views, K, poses)
        if not self.use_cameras:
            K = poses = None
        inputs, letterbox = preprocess_views(views, K, poses, norm=self.norm)
        return postprocess(self.run(inputs), letterbox, K=K, poses=poses)
