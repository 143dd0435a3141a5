"""GhostPipeline: run the backbone and the four stages on one image and return GhostLayers.

The order is the paper's (Sec. 3.1): TransDINO gives the mask; TransDecomp, on RGB and mask, gives
alpha and the grey foreground F; DAF-Net, on RGB, mask, alpha and F plus the DINO features, gives unit
normals and their vMF concentration; GeoSemTransNet repaints the object from RGB, F and alpha,
conditioned on normals, mask and F x alpha. The backbone runs once and its features feed TransDINO,
DAF-Net and GeoSemTransNet (TransDINO gets its own pass where it has its own size, below).

Networks run at ``model_size`` (256x256, the paper's size, whatever the input's aspect ratio, unless the
manifest records another training size); every output is resized back to the input resolution.
TransDINO may run at its own ``mask_size`` (the backbone then runs a second time, at that size, for
it), may average its probability with that of the mirrored image (``mirror_mask``), and may cut it at
its own ``mask_threshold``; all three are read from the manifest, which records how its weights are
meant to run. So is ``grey_texture``: the composite takes GeoSemTransNet's texture as its BT.601 luma
on all three channels (``GhostPipeline``'s docstring says why). Overrides reproduce the paper's
ablations (Table 5): a given mask skips TransDINO, given normals skip DAF-Net, and ``skip`` drops
TransDecomp (alpha = F = 0) or DAF-Net (normals = 0). Stages that did not run have confidence 0,
which means "no estimate".
"""

from __future__ import annotations

import functools
import hashlib
import time
from collections import OrderedDict
from collections.abc import Callable, Collection, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ghost.checkpoint import Manifest, default_weights_dir, load_stages
from ghost.data.io import to_unit_float
from ghost.inference import compile_for_inference, prepare_for_inference
from ghost.layers import GhostLayers, Override
from ghost.losses import t_gray
from ghost.models.blocks import unit_vectors

MODEL_SIZE = (256, 256)
SKIPPABLE = frozenset({"transdecomp", "dafnet"})
MASK_THRESHOLD = 0.5
CACHED_RUNS = 8  # stage outputs kept per stage, so an ablation switch re-runs only what it changes


def _digest(array: np.ndarray | None) -> str | None:
    if array is None:
        return None
    array = np.ascontiguousarray(array)
    return hashlib.blake2b(array.tobytes(), digest_size=16).hexdigest() + str(array.shape)


def _to_tensor(image: np.ndarray) -> torch.Tensor:
    """(H, W) or (H, W, C) float array -> (1, C, H, W) float32 tensor."""
    array = np.asarray(image, dtype=np.float32)
    if array.ndim == 2:
        array = array[..., None]
    return torch.from_numpy(np.ascontiguousarray(array.transpose(2, 0, 1)))[None]


def _to_numpy(tensor: torch.Tensor) -> np.ndarray:
    """(1, C, H, W) tensor -> (H, W) when C == 1, else (H, W, C), float32."""
    array = tensor[0].float().permute(1, 2, 0).cpu().numpy()
    return array[..., 0] if array.shape[-1] == 1 else array


def _resize(tensor: torch.Tensor, size: tuple[int, int], mode: str = "bilinear") -> torch.Tensor:
    if tuple(tensor.shape[-2:]) == tuple(size):
        return tensor
    if mode == "nearest":
        return F.interpolate(tensor, size=size, mode="nearest-exact")
    # Antialias when shrinking so a 40-megapixel photo does not alias into the 256x256 input.
    return F.interpolate(tensor.float(), size=size, mode=mode, align_corners=False, antialias=True)


def _unit(normals: torch.Tensor) -> torch.Tensor:
    """(1, 3, H, W) -> unit vectors, zeros staying zero."""
    return unit_vectors(normals.float(), eps=1e-12)


@dataclass
class StageLog:
    """What one pipeline call records: each stage's seconds and the stages taken from the cache."""

    on_stage: Callable[[str], None] | None = None  # called with a stage's name just before it runs
    timings: dict[str, float] = field(default_factory=dict)
    reused: list[str] = field(default_factory=list)


class StageCache:
    """The outputs of each stage's last ``CACHED_RUNS`` runs, by the key of their inputs.

    The networks are deterministic in eval mode, so equal inputs give equal outputs.
    """

    def __init__(self, runs: int = CACHED_RUNS) -> None:
        self.runs = runs
        self._stages: dict[str, OrderedDict] = {}  # stage -> {key: outputs}, least recent first

    def clear(self) -> None:
        self._stages.clear()

    def get(self, name: str, key: tuple, run: Callable[[], object], *, log: StageLog):
        """Stage ``name``'s outputs for ``key``: the cached ones, else ``run()``'s (timed, then cached)."""
        cache = self._stages.setdefault(name, OrderedDict())
        if key in cache:
            cache.move_to_end(key)
            log.reused.append(name)
            return cache[key]
        if log.on_stage is not None:
            log.on_stage(name)
        start = time.perf_counter()
        outputs = run()
        log.timings[name] = time.perf_counter() - start
        cache[key] = outputs
        if len(cache) > self.runs:
            cache.popitem(last=False)
        return outputs


@dataclass
class ModelSizeLayers:
    """The stages' outputs at the model size, (1, C, h, w) tensors, before they go back to the photo's."""

    mask_prob: torch.Tensor | None  # TransDINO's probability at its mask size; None when the mask was given
    mask: torch.Tensor  # binary
    alpha: torch.Tensor
    foreground: torch.Tensor
    normal: torch.Tensor
    kappa: torch.Tensor
    textured: torch.Tensor
    overrides: dict[str, Override]


def _check_inputs(rgb: np.ndarray, mask, normals, skip: Collection[str]) -> None:
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3), got shape {rgb.shape}")
    size = rgb.shape[:2]
    for name, given in (("mask", mask), ("normals", normals)):
        if given is not None and tuple(np.shape(given)[:2]) != size:
            raise ValueError(f"{name} has size {np.shape(given)[:2]}, the image is {size}: they must match")
    unknown = set(skip) - SKIPPABLE
    if unknown:
        raise ValueError(f"cannot skip {sorted(unknown)}; skippable stages are {sorted(SKIPPABLE)}")


class GhostPipeline:
    """The four GHOST stages behind one call: ``pipeline(rgb) -> GhostLayers``.

    The modules handed in are prepared for inference in place (frozen, BatchNorms folded into their
    convolutions, channels-last, bf16 weights with ``bf16``: :mod:`ghost.inference`), so they are
    not for training afterwards; load a fresh copy for that. With ``compile`` they are also
    ``torch.compile``d: faster per image, but the first call compiles (about a minute for the full
    networks on two cores), so it suits batches of images, not a one-off run.

    ``grey_texture`` pastes GeoSemTransNet's texture as its BT.601 luma (``T_gray`` of Eq. 16) on
    all three channels; the ``textured`` layer stays the network's own output. The paper's
    objective asks for a neutral coat inside the mask: L_sfs and L_grad constrain the luma only, and
    L_fg compares every channel with the grey F. A small network meets that only partly and adds
    tints that are not paint, which a downstream depth model may read as markings on the surface.
    Off by default, which is the paper's 3-channel texture as it comes.
    """

    def __init__(
        self,
        backbone: nn.Module,
        networks: dict[str, nn.Module],
        *,
        model_size: tuple[int, int] = MODEL_SIZE,
        mask_size: tuple[int, int] | None = None,
        mirror_mask: bool = False,
        mask_threshold: float = MASK_THRESHOLD,
        grey_texture: bool = False,
        trained: bool = True,
        manifest: Manifest | None = None,
        bf16: bool = False,
        compile: bool = False,
    ) -> None:
        self._bf16 = bool(bf16)
        self._compiled = bool(compile)
        finish = compile_for_inference if compile else (lambda module: module)
        if "transdino" in networks and hasattr(networks["transdino"], "share_trunk_with"):
            networks["transdino"].share_trunk_with(backbone)  # before BatchNorms are folded: weights compared
        self.backbone = finish(prepare_for_inference(backbone, bf16=self._bf16))
        self.networks = {
            name: finish(prepare_for_inference(network, bf16=self._bf16)) for name, network in networks.items()
        }
        self.model_size = tuple(model_size)
        self.mask_size = tuple(mask_size or model_size)
        self.mirror_mask = bool(mirror_mask)
        self.mask_threshold = float(mask_threshold)
        self.grey_texture = bool(grey_texture)
        if not 0.0 < self.mask_threshold < 1.0:
            raise ValueError(f"mask_threshold must lie strictly between 0 and 1, got {mask_threshold}")
        if len(self.mask_size) != 2 or min(self.mask_size) <= 0:
            raise ValueError(f"mask_size must be (H, W) with positive sides, got {mask_size}")
        self.trained = trained
        self.manifest = manifest
        self._cache = StageCache()

    @classmethod
    def from_pretrained(
        cls,
        weights: str | Path | None = None,
        *,
        dinov3: str | Path | None = None,
        bf16: bool = False,
        compile: bool = False,
    ) -> GhostPipeline:
        """Load a weights directory (default: the embedded GHOST-lite in assets/). ``bf16`` and
        ``compile`` as for the constructor."""
        backbone, networks, manifest = load_stages(weights or default_weights_dir(), dinov3=dinov3)
        return cls(
            backbone,
            networks,
            # Weights trained below the paper's 256x256 (the lite ones, on a CPU) record their resolution.
            model_size=manifest.model_size or MODEL_SIZE,
            mask_size=manifest.mask_size,
            mirror_mask=manifest.mirror_mask,
            mask_threshold=MASK_THRESHOLD if manifest.mask_threshold is None else manifest.mask_threshold,
            grey_texture=manifest.grey_texture,
            trained=manifest.trained,
            manifest=manifest,
            bf16=bf16,
            compile=compile,
        )

    @property
    def bf16(self) -> bool:
        """Whether the stages run under bf16 autocast. Fixed at construction: the conv and linear
        weights were cast to bf16 once then (``ghost.inference.prepare_for_inference``)."""
        return self._bf16

    @property
    def compiled(self) -> bool:
        """Whether the networks are ``torch.compile``d (``ghost.inference.compile_for_inference``)."""
        return self._compiled

    def clear_cache(self) -> None:
        """Forget the stage outputs of earlier runs (the next call runs every stage)."""
        self._cache.clear()

    @contextmanager
    def _precision(self) -> Iterator[None]:
        context = torch.autocast("cpu", dtype=torch.bfloat16) if self.bf16 else nullcontext()
        with torch.inference_mode(), context:
            yield

    def segment(self, rgb_full: torch.Tensor, image: torch.Tensor, features) -> torch.Tensor:
        """TransDINO's probability (1, 1, h, w) at ``mask_size``, from the photo ``rgb_full``
        (1, 3, H, W). ``image`` and ``features`` are the model-size input and its backbone features,
        reused when the two sizes agree. Call it under the pipeline's precision (inference mode, and
        bf16 autocast for a bf16 pipeline)."""
        if self.mask_size != self.model_size:
            image = _resize(rgb_full, self.mask_size).clamp(0, 1)
            features = self.backbone(image)
        prob = torch.sigmoid(self.networks["transdino"](image, features).float())
        if self.mirror_mask:
            # Glass looks the same in a mirror, so TransDINO's two answers are two samples of one
            # prediction; averaging them removes part of its variance, at twice TransDINO's cost
            # (what it gives GHOST-lite: docs/experiments.md).
            mirrored = image.flip(-1)
            prob = (
                prob + torch.sigmoid(self.networks["transdino"](mirrored, self.backbone(mirrored)).float()).flip(-1)
            ) / 2
        return prob

    def __call__(
        self,
        rgb: np.ndarray,
        *,
        mask: np.ndarray | None = None,
        normals: np.ndarray | None = None,
        skip: Collection[str] = (),
        on_stage: Callable[[str], None] | None = None,
    ) -> GhostLayers:
        """Run GHOST on one image.

        A stage whose inputs equal those of one of the last few runs is not run again: its outputs
        are reused and it appears in ``layers.reused`` instead of ``layers.timings``. Toggling an
        ablation therefore costs only the stages downstream of the change.

        Args:
            rgb: (H, W, 3) float in [0, 1] (the networks see it clipped there), or uint8 / uint16
                (a photo straight from imageio or PIL), brought to that scale.
            mask: optional (H, W) bool; replaces TransDINO's mask.
            normals: optional (H, W, 3) unit normals (OpenCV camera frame); replace DAF-Net's.
            skip: stages to drop, a subset of {"transdecomp", "dafnet"} (the paper's ablations).
            on_stage: called with a stage's name just before it runs (for progress reports).
        """
        rgb = to_unit_float(rgb, "rgb")
        _check_inputs(rgb, mask, normals, skip)
        size = rgb.shape[:2]
        log = StageLog(on_stage)
        rgb_full = _to_tensor(rgb)
        # A given mask and given normals at the photo's size, as tensors once for both resolutions.
        given_mask = None if mask is None else _to_tensor(np.asarray(mask, dtype=bool).astype(np.float32)) > 0.5
        given_normals = None if normals is None else _to_tensor(normals)
        with self._precision():
            small = self._run_stages(rgb, rgb_full, mask, normals, skip, log, given_mask, given_normals)

        # Back to the photo's size: the mask and the given normals at their own resolution.
        if given_mask is None:
            full_prob = _resize(small.mask_prob, size)
            full_mask = full_prob > self.mask_threshold
        else:
            full_mask, full_prob = given_mask, given_mask.float()
        inside = full_mask.float()
        normal_full = given_normals if given_normals is not None else _unit(_resize(small.normal.float(), size))
        textured = _resize(small.textured.float(), size).clamp(0, 1)
        pasted = t_gray(textured).expand_as(textured) if self.grey_texture else textured
        composite = torch.where(full_mask, pasted, rgb_full)
        return GhostLayers(
            rgb=rgb,
            mask_prob=_to_numpy(full_prob),
            mask=_to_numpy(full_mask.float()) > 0.5,
            alpha=_to_numpy(_resize(small.alpha.float(), size).clamp(0, 1) * inside),
            foreground=_to_numpy(_resize(small.foreground.float(), size).clamp(0, 1) * inside),
            normal=_to_numpy(normal_full * inside),
            confidence=_to_numpy(_resize(small.kappa.float(), size).clamp(min=0) * inside),
            textured=_to_numpy(textured),
            composite=_to_numpy(composite),
            input_size=(int(size[0]), int(size[1])),
            model_size=(int(self.model_size[0]), int(self.model_size[1])),
            timings=log.timings,
            overrides=small.overrides,
            reused=tuple(log.reused),
            trained=self.trained,
        )

    def _run_stages(
        self,
        rgb: np.ndarray,
        rgb_full: torch.Tensor,
        mask: np.ndarray | None,
        normals: np.ndarray | None,
        skip: Collection[str],
        log: StageLog,
        given_mask: torch.Tensor | None,
        given_normals: torch.Tensor | None,
    ) -> ModelSizeLayers:
        """The backbone and the four stages at the model size, each reused from the stage cache when
        its inputs are those of a recent run; ``mask`` and ``normals`` (the arrays, for the cache keys)
        are ``given_mask`` and ``given_normals``. Call it under the pipeline's precision."""
        # Each key names everything the stage's outputs depend on, upstream choices included (the
        # precision is fixed per pipeline, and so is every cache).
        image_key = (_digest(rgb), self.model_size)
        mask_key = (*image_key, _digest(None if mask is None else np.asarray(mask, dtype=bool)))
        decomp_key = (*mask_key, "transdecomp" in skip)
        normal_key = (*decomp_key, "dafnet" in skip, _digest(None if normals is None else np.asarray(normals)))
        stage = functools.partial(self._cache.get, log=log)
        overrides: dict[str, Override] = {}

        image = _resize(rgb_full, self.model_size).clamp(0, 1)
        features = stage("backbone", image_key, lambda: self.backbone(image))
        prob = None
        if given_mask is None:
            prob = stage("transdino", image_key, lambda: self.segment(rgb_full, image, features))
            mask_small = (_resize(prob, self.model_size) > self.mask_threshold).float()
        else:
            overrides["transdino"] = "given"
            mask_small = (_resize(given_mask.float(), self.model_size) > 0.5).float()

        if "transdecomp" in skip:
            overrides["transdecomp"] = "skipped"
            alpha = foreground = torch.zeros_like(mask_small)
        else:
            alpha, foreground = stage(
                "transdecomp", decomp_key, lambda: self.networks["transdecomp"](image, mask_small)
            )

        if given_normals is not None:
            overrides["dafnet"] = "given"
            normal = _unit(_resize(given_normals, self.model_size))
            kappa = torch.zeros_like(mask_small)
        elif "dafnet" in skip:
            overrides["dafnet"] = "skipped"
            normal, kappa = torch.zeros_like(image), torch.zeros_like(mask_small)
        else:
            normal, kappa = stage(
                "dafnet", decomp_key, lambda: self.networks["dafnet"](image, mask_small, alpha, foreground, features)
            )

        textured = stage(
            "geosemtransnet",
            normal_key,
            lambda: self.networks["geosemtransnet"](image, foreground, alpha, normal, mask_small, features),
        )
        return ModelSizeLayers(prob, mask_small, alpha, foreground, normal, kappa, textured, overrides)
