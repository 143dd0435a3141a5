"""One training task per GHOST stage (batch -> loss, validation metrics, export), and ``assemble``.

Inputs follow the paper's stage-wise training: each stage sees ground truth where synth-v1 has it
(TransDecomp and DAF-Net the true mask, GeoSemTransNet the true mask and normals) and the frozen
outputs of the stages trained before it where it has none (alpha and F from TransDecomp; the lite
backbone from the TransDINO run). ``--inputs predicted`` instead feeds a stage its predecessors'
predictions (TransDINO's mask, DAF-Net's normals), for fine-tuning on what the cascade really gives.

A run folder holds ``<stage>.safetensors`` + ``<stage>.json`` (config and provenance); the TransDINO run
also ``backbone.safetensors`` + ``backbone.json``. Wherever a run folder is read, a GHOST weights
directory (a manifest and its safetensors) also serves. ``average_runs`` writes a run folder whose
network is the mean of several runs' weights. ``assemble`` turns four run folders into a GHOST
weights directory with :func:`ghost.checkpoint.save_stages`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ghost import losses, metrics
from ghost.backbones import EfficientNetLiteBackbone, LiteBackbone
from ghost.checkpoint import (
    INIT_ONLY_FIELDS,
    LITE_BACKBONE_DIM,
    MANIFEST,
    build_backbone,
    load_backbone,
    load_module,
    load_network,
    mean_provenance,
    mean_state_dict,
    read_manifest,
    save_module,
    save_stages,
)
from ghost.models.registry import (
    DINO_READERS,
    NETWORKS,
    backbone_field_names,
    backbone_fields,
    build_network,
    preset_config,
)
from ghost.models.transdecomp import reconstruct
from ghost.pipeline import MASK_THRESHOLD  # validation cuts at the pipeline's default, whatever a manifest ships
from ghost.train.augment import (
    CameraModel,
    TrainBatch,
    add_render_grain,
    augment_batch,
    denoise_renders,
    grain_bank,
    random_blur,
    resize_batch,
    simulate_camera,
)
from ghost.train.cache import decode
from ghost.train.cli import camera_model

FIELDS = ("rgb", "mask", "normals", "background", "opaque_rgb", "K")


# ---------------------------------------------------------------------------------------------
# Run folders


def save_run_stage(out: Path, name: str, module: nn.Module, provenance: dict, config: Any | None = None) -> None:
    """``config``: a network's config dataclass, or a backbone's manifest entry (``backbone.spec()``)."""
    save_module(module, out / f"{name}.safetensors")
    info = {"provenance": provenance}
    if config is not None:
        info["config"] = config if isinstance(config, dict) else dataclasses.asdict(config)
    (out / f"{name}.json").write_text(json.dumps(info, indent=2) + "\n")


def read_run_stage_info(run: Path, name: str) -> dict:
    """``{"provenance", "config"}`` of one stage of a run folder or a GHOST weights directory,
    without reading its weights."""
    if (run / MANIFEST).is_file():
        manifest = read_manifest(run)
        if name == "backbone":
            return {"provenance": manifest.provenance, "config": manifest.backbone}
        provenance = manifest.provenance.get("stages", {}).get(name, manifest.provenance)
        return {"provenance": provenance, "config": manifest.stages[name]["config"]}
    info_path = run / f"{name}.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{run} has no trained {name} ({info_path} is missing); train it first")
    return json.loads(info_path.read_text())


def load_run_stage(run: Path, name: str) -> tuple[nn.Module, dict]:
    """One frozen stage of a run folder, or of a GHOST weights directory such as the shipped
    ``assets/weights/ghost-lite`` (so that its stages can be fine-tuned or trained upon)."""
    info = read_run_stage_info(run, name)
    if (run / MANIFEST).is_file():  # only the one stage asked for is read
        manifest = read_manifest(run)
        module = load_backbone(run, manifest) if name == "backbone" else load_network(run, manifest, name)
        return module.requires_grad_(False), info
    if name == "backbone":
        spec = info["config"] if "kind" in info["config"] else {"kind": "lite", **info["config"]}  # older runs
        module = build_backbone(spec, run)
    else:
        module = build_network(name, info["config"])
    load_module(module, run / f"{name}.safetensors")
    return module.eval().requires_grad_(False), info


def load_backbone_arg(path: Path) -> nn.Module:
    """``--backbone``: a TransDINO run folder or weights directory (its frozen backbone), or a
    ``ghost convert``-ed EfficientNet-Lite file (ImageNet's weights, frozen, in DINOv3's role)."""
    if path.is_file():
        return EfficientNetLiteBackbone.imagenet(path)
    return load_run_stage(path, "backbone")[0]


# ---------------------------------------------------------------------------------------------
# Tasks


class StageTask:
    """Shared plumbing: the cached frames, augmentation, frozen upstream modules, export."""

    stage: str = ""

    def __init__(
        self,
        train: dict[str, torch.Tensor],
        val: dict[str, torch.Tensor],
        size: tuple[int, int],
        *,
        upstream: dict[str, nn.Module],
        inputs: str = "gt",
        min_crop: float = 0.75,
        val_limit: int | None = None,
        net_size: str = "lite",
        config_overrides: dict[str, Any] | None = None,
        max_aspect: float | None = None,
        denoise: float = 0.0,
        render_grain: float = 0.0,
        camera: CameraModel | None = None,
    ) -> None:
        self.train_data = {k: v for k, v in train.items() if k in FIELDS}
        if not 0.0 <= render_grain <= 1.0:
            raise ValueError(f"--render-grain is a probability in [0, 1], not {render_grain}")
        if render_grain > 0 and denoise <= 0:
            raise ValueError("--render-grain takes its grain from what --denoise removes: give --denoise too")
        self.render_grain, self.grain_bank = render_grain, None
        if denoise > 0:
            raw = self.train_data["rgb"]
            self.train_data["rgb"] = denoise_renders(raw, denoise)
            if render_grain > 0:
                bank_seed = torch.Generator().manual_seed(0)
                self.grain_bank = grain_bank(raw, self.train_data["rgb"], self.train_data["mask"], bank_seed)
        self.camera = camera
        n = val["rgb"].shape[0] if val_limit is None else min(val_limit, val["rgb"].shape[0])
        self.val = resize_batch({k: decode(k, v[:n]) for k, v in val.items() if k in FIELDS}, size)
        self.num_items = train["rgb"].shape[0]
        self.size = size
        self.min_crop = min_crop
        self.max_aspect = max_aspect
        self.inputs = inputs
        self.upstream = upstream
        self.net_size = net_size
        self.config_overrides = dict(config_overrides or {})
        self.trainable: dict[str, nn.Module] = {}
        self.device = torch.device("cpu")

    def to(self, device: torch.device) -> None:
        """The networks, trainable and upstream, and from now on every batch, on ``device``; the cached
        frames stay on the CPU, where the augmentation runs."""
        self.device = torch.device(device)
        for module in (*self.trainable.values(), *self.upstream.values()):
            module.to(self.device)

    def network_config(self, backbone: nn.Module | None = None) -> Any:
        """The stage's preset for ``backbone`` with ``--config`` overrides (JSON lists become the
        configs' tuples)."""
        dim, layer_dims = (LITE_BACKBONE_DIM, None) if backbone is None else (backbone.dim, backbone.layer_dims)
        preset = preset_config(self.stage, self.net_size, dim, layer_dims)
        fields = {f.name for f in dataclasses.fields(preset)}
        unknown = sorted(set(self.config_overrides) - fields)
        if unknown:
            raise ValueError(
                f"--config: {self.stage} has no field {', '.join(unknown)}; its fields: {', '.join(sorted(fields))}"
            )
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in self.config_overrides.items()}
        return dataclasses.replace(preset, **values)

    def batch(self, indices: torch.Tensor, generator: torch.Generator) -> TrainBatch:
        """Augmented frames; the camera model, when on, sees the image last, as a camera would."""
        raw = {k: decode(k, v[indices]) for k, v in self.train_data.items()}
        augmented = augment_batch(raw, self.size, generator, min_crop=self.min_crop, max_aspect=self.max_aspect)
        b = self.stage_batch(TrainBatch.of(augmented), generator)
        if self.grain_bank is not None:  # grain is part of the render, so it comes before the camera
            b.rgb = add_render_grain(b.rgb, generator, self.grain_bank, self.render_grain)
        if self.camera is not None:
            b.rgb = simulate_camera(b.rgb, generator, self.camera)
        return b.to(self.device)

    def stage_batch(self, b: TrainBatch, generator: torch.Generator) -> TrainBatch:
        """What a stage changes in a batch before the camera model (none by default)."""
        return b

    def val_batches(self, batch_size: int = 16):
        val = TrainBatch.of(self.val)
        for i in range(0, val.rgb.shape[0], batch_size):
            yield val[i : i + batch_size].to(self.device)

    # Upstream inputs, computed without gradients by frozen modules.
    @torch.no_grad()
    def features(self, rgb: torch.Tensor):
        return self.upstream["backbone"](rgb)

    @torch.no_grad()
    def mask_input(self, b: TrainBatch, feats) -> torch.Tensor:
        if self.inputs == "predicted":
            logits = self.upstream["transdino"](b.rgb, feats)
            return (torch.sigmoid(logits.float()) > MASK_THRESHOLD).float()
        return b.mask

    @torch.no_grad()
    def decomposition(self, b: TrainBatch, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        alpha, fg = self.upstream["transdecomp"](b.rgb, mask)
        return alpha.float(), fg.float()

    def export(self, out: Path, provenance: dict) -> None:
        for name, module in self.trainable.items():
            save_run_stage(
                out,
                name,
                module,
                {**provenance, "parameters": sum(p.numel() for p in module.parameters())},
                module.spec() if name == "backbone" else getattr(module, "config", None),
            )


class TransDINOTask(StageTask):
    """The lite backbone and TransDINO trained together (Dice + IoU, Eq. 4): the backbone learns the
    semantics DINOv3 would bring, then stays frozen for the later stages. Given a trained backbone
    (``--backbone RUN``) only TransDINO trains, on top of the frozen one (a second phase).

    ``bce_weight`` > 0 adds a pixel-wise binary cross-entropy term (not in the paper): from scratch,
    without DINOv3's features, Dice + IoU alone converge slowly.

    ``background_negatives`` > 0 (not in the paper) shows that fraction of each batch's frames as
    their glass-free background (``background-imgs``, cropped and coloured like the frame) with an
    empty mask: the same table, wall and photos with nothing to find, so that the network learns
    that a glass-like texture on the table is not glass (most of its false blobs on val).

    ``blur_sigma`` > 0 (not in the paper) blurs every training frame by a Gaussian of sigma drawn
    uniformly from [0, ``blur_sigma``] pixels, so that the renders' Monte Carlo noise, stronger on
    glass than elsewhere, stops being a cue (:func:`ghost.train.augment.random_blur`).

    ``denoise`` > 0 and ``camera`` (not in the paper, taken by every stage) take that cue away the
    other way round: the training frames are denoised once (:func:`ghost.train.augment.denoise_renders`,
    strength ``denoise``), then every batch passes through a camera model that blurs, adds sensor
    noise to and JPEG-compresses every pixel alike (:func:`ghost.train.augment.simulate_camera`).
    ``render_grain`` > 0 (with ``denoise``) gives that fraction of the frames, before the camera, the
    grain the denoiser took out of the glass, on every pixel alike (:func:`ghost.train.augment.add_render_grain`),
    so that renders which still have their grain are read as well as photos are.
    """

    stage = "transdino"

    def __init__(
        self, *args, bce_weight: float = 0.0, background_negatives: float = 0.0, blur_sigma: float = 0.0, **kwargs
    ) -> None:
        super().__init__(*args, **kwargs)
        if not 0.0 <= background_negatives < 1.0:
            raise ValueError(f"--background-negatives must lie in [0, 1), not {background_negatives}")
        if background_negatives > 0 and "background" not in self.train_data:
            raise ValueError("--background-negatives needs background-imgs in every --data folder")
        self.background_negatives = background_negatives
        self.blur_sigma = blur_sigma
        self.frozen_backbone = "backbone" in self.upstream
        if self.frozen_backbone:
            self.backbone = self.upstream["backbone"]
        else:
            self.backbone = LiteBackbone(dim=LITE_BACKBONE_DIM).train()
        self.net = build_network("transdino", self.network_config(self.backbone))
        self.trainable = (
            {"transdino": self.net} if self.frozen_backbone else {"backbone": self.backbone, "transdino": self.net}
        )
        self.bce_weight = bce_weight

    def _features(self, rgb):
        if self.frozen_backbone:
            with torch.no_grad():
                return self.backbone(rgb)
        return self.backbone(rgb)

    def stage_batch(self, b: TrainBatch, generator: torch.Generator) -> TrainBatch:
        if self.background_negatives > 0:
            shown_empty = (torch.rand(len(b.rgb), generator=generator) < self.background_negatives)[:, None, None, None]
            b.rgb = torch.where(shown_empty, b.background, b.rgb)
            b.mask = b.mask * ~shown_empty
        b.rgb = random_blur(b.rgb, generator, self.blur_sigma)
        return b

    def loss(self, indices, generator):
        b = self.batch(indices, generator)
        logits = self.net(b.rgb, self._features(b.rgb))
        total, terms = losses.transdino_loss(logits, b.mask)
        if self.bce_weight > 0:
            terms["bce"] = F.binary_cross_entropy_with_logits(logits.float(), b.mask)
            total = total + self.bce_weight * terms["bce"]
        return total, {k: float(v.detach()) for k, v in terms.items()}

    def export(self, out: Path, provenance: dict) -> None:
        super().export(out, provenance)
        if self.frozen_backbone:
            note = (
                "frozen, from the first TransDINO phase"
                if isinstance(self.backbone, LiteBackbone)
                else "frozen, ImageNet's"
            )
            save_run_stage(out, "backbone", self.backbone, {**provenance, "note": note}, self.backbone.spec())

    def validate(self) -> dict[str, float]:
        """``ghost eval``'s two mask scores, per frame at the training size: the two-class mIoU and the
        glass class's IoU (frames without glass left out of the latter)."""
        ious, fg = [], []
        for b in self.val_batches():
            pred = torch.sigmoid(self.net(b.rgb, self.backbone(b.rgb)).float()) > MASK_THRESHOLD
            for p, g in zip(pred[:, 0].cpu().numpy(), (b.mask[:, 0] > 0.5).cpu().numpy()):
                ious.append(metrics.miou(p, g))
                fg.append(metrics.mask_iou(p, g))
        return {"val_miou": float(np.mean(ious)), "val_iou_object": float(np.nanmean(fg))}


class TransDecompTask(StageTask):
    """TransDecomp on the true mask with the exact background B (L_rec + L_tv, Eq. 8)."""

    stage = "transdecomp"

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.net = build_network("transdecomp", self.network_config())
        self.trainable = {"transdecomp": self.net}

    def loss(self, indices, generator):
        b = self.batch(indices, generator)
        mask = self.mask_input(b, self.features(b.rgb)) if self.inputs == "predicted" else b.mask
        alpha, fg = self.net(b.rgb, mask)
        total, terms = losses.transdecomp_loss(alpha, fg, b.background, b.rgb, mask)
        return total, {k: float(v.detach()) for k, v in terms.items()}

    def validate(self) -> dict[str, float]:
        rec, alpha_mean = [], []
        for b in self.val_batches():
            alpha, fg = self.net(b.rgb, b.mask)
            rec.append(
                losses.masked_l1_reconstruction(reconstruct(alpha, fg, b.background), b.rgb, b.mask) * len(alpha)
            )
            alpha_mean.append(((alpha * b.mask).flatten(1).sum(1) / b.mask.flatten(1).sum(1).clamp(min=1)).sum())
        n = self.val["rgb"].shape[0]
        return {"val_rec_l1": float(sum(rec) / n), "val_alpha_mean": float(sum(alpha_mean) / n)}


def angular_error_deg(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> tuple[float, float]:
    """(oriented, unoriented) mean angle in degrees over the mask's pixels with valid ground truth."""
    valid = (mask[:, 0] > 0.5) & (gt.norm(dim=1) > 0.5)
    cos = (F.normalize(pred.float(), dim=1) * F.normalize(gt, dim=1)).sum(1)[valid].clamp(-1, 1)
    if cos.numel() == 0:
        return float("nan"), float("nan")
    return float(torch.rad2deg(torch.acos(cos)).mean()), float(torch.rad2deg(torch.acos(cos.abs())).mean())


class DAFNetTask(StageTask):
    """DAF-Net on the true mask and TransDecomp's alpha and F (vMF NLL + edge-aware smoothness, Eq. 12)."""

    stage = "dafnet"

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.net = build_network("dafnet", self.network_config(self.upstream["backbone"]))
        self.trainable = {"dafnet": self.net}

    def _forward(self, b):
        feats = self.features(b.rgb)
        mask = self.mask_input(b, feats)
        alpha, fg = self.decomposition(b, mask)
        normal, kappa = self.net(b.rgb, mask, alpha, fg, feats)
        return normal, kappa, alpha, mask

    def loss(self, indices, generator):
        b = self.batch(indices, generator)
        normal, kappa, alpha, mask = self._forward(b)
        supervised = b.mask * (b.normals.norm(dim=1, keepdim=True) > 0.5).float()
        total, terms = losses.dafnet_loss(normal, kappa, b.normals, alpha, supervised)
        return total, {k: float(v.detach()) for k, v in terms.items()}

    def validate(self) -> dict[str, float]:
        errs, errs_u, weights = [], [], []
        for b in self.val_batches():
            if self.inputs == "predicted":
                normal, _, _, _ = self._forward(b)
            else:
                feats = self.features(b.rgb)
                alpha, fg = self.decomposition(b, b.mask)
                normal, _ = self.net(b.rgb, b.mask, alpha, fg, feats)
            oriented, unoriented = angular_error_deg(normal, b.normals, b.mask)
            errs.append(oriented)
            errs_u.append(unoriented)
            weights.append(float((b.mask > 0.5).sum()))
        total = sum(weights)
        return {
            "val_angle_deg": sum(e * w for e, w in zip(errs, weights)) / total,
            "val_angle_unoriented_deg": sum(e * w for e, w in zip(errs_u, weights)) / total,
        }


class GeoSemTransNetTask(StageTask):
    """GeoSemTransNet on the true mask and normals and TransDecomp's alpha and F (Eq. 18), optionally
    with an extra L1 term towards the painted twin (``opaque_weight``, not in the paper)."""

    stage = "geosemtransnet"

    def __init__(self, *args, opaque_weight: float = 0.0, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.net = build_network("geosemtransnet", self.network_config(self.upstream["backbone"]))
        self.trainable = {"geosemtransnet": self.net}
        self.weights = losses.GeoSemTransNetLossWeights(opaque=opaque_weight)

    @torch.no_grad()
    def _normals(self, b, mask, alpha, fg, feats) -> torch.Tensor:
        if self.inputs == "predicted":
            normal, _ = self.upstream["dafnet"](b.rgb, mask, alpha, fg, feats)
            return normal.float() * mask
        return b.normals * mask

    def _forward(self, b):
        feats = self.features(b.rgb)
        mask = self.mask_input(b, feats)
        alpha, fg = self.decomposition(b, mask)
        normal = self._normals(b, mask, alpha, fg, feats)
        return self.net(b.rgb, fg, alpha, normal, mask, feats), normal, mask, alpha, fg

    def loss(self, indices, generator):
        b = self.batch(indices, generator)
        gen, normal, mask, alpha, fg = self._forward(b)
        total, terms = losses.geosemtransnet_loss(
            gen,
            image=b.rgb,
            normal=normal,
            mask=mask,
            alpha=alpha,
            foreground=fg,
            opaque_rgb=b.opaque_rgb,
            weights=self.weights,
        )
        return total, {k: float(v.detach()) for k, v in terms.items()}

    def validate(self) -> dict[str, float]:
        l1, paper, n = 0.0, 0.0, 0
        paper_weights = dataclasses.replace(self.weights, opaque=0.0)
        for b in self.val_batches():
            gen, normal, mask, alpha, fg = self._forward(b)
            k = len(gen)
            l1 += float(losses.opaque_supervision_loss(gen, b.opaque_rgb, b.mask)) * k
            total, _ = losses.geosemtransnet_loss(
                gen, image=b.rgb, normal=normal, mask=mask, alpha=alpha, foreground=fg, weights=paper_weights
            )
            paper += float(total) * k
            n += k
        return {"val_opaque_l1": l1 / n, "val_paper_loss": paper / n}


# Config fields that add a block which starts as the identity: ``--init`` from a network without
# it (the field 0 there) loads every other tensor and leaves the block at its initialisation.
GROWN_BLOCKS = {"transdino": {"image_skip_channels": "refine"}}
TASKS = {
    "transdino": TransDINOTask,
    "transdecomp": TransDecompTask,
    "dafnet": DAFNetTask,
    "geosemtransnet": GeoSemTransNetTask,
}
# What each stage needs from earlier runs, with ground-truth inputs and with predicted ones. TransDINO
# has no inputs to predict; it takes a frozen backbone only when --backbone names one.
NEEDS = {
    "transdecomp": ((), ("backbone", "transdino")),
    "dafnet": (("backbone", "transdecomp"), ("backbone", "transdino", "transdecomp")),
    "geosemtransnet": (("backbone", "transdecomp"), ("backbone", "transdino", "transdecomp", "dafnet")),
}


def make_task(args, train_cache, val_cache) -> StageTask:
    """The training task ``ghost train STAGE`` describes (``args``: its parsed options), its upstream
    runs loaded and, with ``--init``, its weights."""
    upstream = _load_upstream(args)
    overrides = dict(args.config or [])
    init_config = None
    if args.init is not None:
        # Fine-tuning keeps the architecture it starts from; --config still changes a field on top.
        # The backbone's fields come from the backbone trained on (see _load_init).
        init_config = read_run_stage_info(args.init, args.stage)["config"]
        fixed = backbone_field_names(args.stage)
        kept = {k: v for k, v in init_config.items() if k not in INIT_ONLY_FIELDS and k not in fixed}
        overrides = {**kept, **overrides}
    kwargs = dict(
        upstream=upstream,
        inputs=args.inputs,
        val_limit=args.val_limit,
        net_size=args.size,
        config_overrides=overrides,
        min_crop=args.min_crop,
        max_aspect=args.max_aspect,
        denoise=args.denoise,
        render_grain=args.render_grain,
        camera=camera_model(args),
    )
    if args.stage == "geosemtransnet":
        kwargs["opaque_weight"] = args.opaque_weight
    if args.stage == "transdino":
        kwargs["bce_weight"] = args.bce_weight
        kwargs["background_negatives"] = args.background_negatives
        kwargs["blur_sigma"] = args.blur_sigma
    task = TASKS[args.stage](train_cache, val_cache, args.resolution, **kwargs)
    if init_config is not None:
        _load_init(task, args.stage, args.init, init_config, overrides)
    return task


def _load_upstream(args) -> dict[str, nn.Module]:
    """The frozen modules the stage reads: the backbone and the earlier stages' runs it needs."""
    runs = {
        "backbone": args.backbone,
        "transdino": args.backbone,
        "transdecomp": args.transdecomp_run,
        "dafnet": args.dafnet_run,
    }
    if args.stage == "transdino":
        need = ("backbone",) if args.backbone else ()
    else:
        need = NEEDS[args.stage][1 if args.inputs == "predicted" else 0]
    upstream = {}
    for name in need:
        run = runs[name]
        if run is None:
            flag = "--backbone" if name in ("backbone", "transdino") else f"--{name}-run"
            raise ValueError(f"ghost train {args.stage} needs a trained {name}: pass {flag} RUN_FOLDER")
        upstream[name] = load_backbone_arg(run) if name == "backbone" else load_run_stage(run, name)[0]
    return upstream


def _load_init(task: StageTask, stage: str, init: Path, init_config: dict, overrides: dict) -> None:
    """``--init``: the weights of ``init`` into the task's networks. Blocks added by ``overrides``
    (GROWN_BLOCKS) keep their initialisation, and so do the blocks that read the backbone when the
    task trains on another backbone than ``init`` did (DINO_READERS)."""
    keep_init = [
        block
        for field, block in GROWN_BLOCKS.get(stage, {}).items()
        if overrides.get(field) and not init_config.get(field)
    ]
    new_config = dataclasses.asdict(task.net.config)
    if any(_as_list(init_config.get(k)) != _as_list(new_config[k]) for k in backbone_field_names(stage)):
        keep_init += DINO_READERS[stage]
    for name, module in task.trainable.items():
        load_module(module, init / f"{name}.safetensors", keep_init=tuple(keep_init) if name == stage else ())
    if stage == "transdino" and not task.frozen_backbone and (init / "backbone.safetensors").is_file():
        load_module(task.backbone, init / "backbone.safetensors")


def _as_list(value: Any) -> Any:
    return list(value) if isinstance(value, (list, tuple)) else value


# Config fields that say how a network was trained (what was frozen, where its start was read
# from), not what it computes: runs that differ only in these average like any others.
TRAINING_ONLY_FIELDS = frozenset({"rgb_encoder_frozen_stride", "rgb_encoder_weights"})


def average_runs(runs: list[Path], stage: str, out: Path) -> Path:
    """A run folder whose ``stage`` network is the mean of the runs' weights (a "model soup").

    Meant for runs fine-tuned from one starting point, which stay close enough in weight space for
    their mean to be a network too; BatchNorm statistics are averaged like the weights. The
    TransDINO runs' frozen backbone must be the same in all of them and is kept. The mean keeps
    the first run's config, training-only fields (``TRAINING_ONLY_FIELDS``) included.
    """
    if len(runs) < 2:
        raise ValueError("ghost train average needs two runs or more")
    loaded = [load_run_stage(run, stage) for run in runs]
    configs = [
        json.dumps({k: v for k, v in info["config"].items() if k not in TRAINING_ONLY_FIELDS}, sort_keys=True)
        for _, info in loaded
    ]
    if len(set(configs)) > 1:
        raise ValueError(
            f"ghost train average: the {stage} networks of {', '.join(map(str, runs))} differ in architecture"
        )
    if stage == "transdino":  # checked before anything is written
        (backbone, backbone_info), *others = [load_run_stage(run, "backbone") for run in runs]
        reference = backbone.state_dict()
        if any(
            not torch.equal(other.state_dict()[key], value) for other, _ in others for key, value in reference.items()
        ):
            raise ValueError("ghost train average: the TransDINO runs were trained on different frozen backbones")
    states = [module.state_dict() for module, _ in loaded]
    mean = mean_state_dict(states)
    network = loaded[0][0]
    network.load_state_dict(mean)
    out.mkdir(parents=True, exist_ok=True)
    provenance = mean_provenance([info["provenance"] for _, info in loaded], runs)
    save_run_stage(out, stage, network, provenance, network.config)
    if stage == "transdino":
        save_run_stage(out, "backbone", backbone, backbone_info["provenance"], backbone.spec())
    return out


def assemble(
    runs: dict[str, Path],
    out: Path,
    *,
    fp16: bool = False,
    model_size: tuple[int, int] | None = None,
    mask_size: tuple[int, int] | None = None,
    mirror_mask: bool = False,
    mask_threshold: float | None = None,
    grey_texture: bool = False,
) -> Path:
    """A GHOST weights directory from four run folders (the backbone from the TransDINO run).

    ``model_size`` defaults to the TransDecomp run's resolution and ``mask_size`` to the TransDINO
    run's; the manifest records ``mask_size`` only where the two differ.
    """
    backbone, _ = load_run_stage(runs["transdino"], "backbone")
    networks, provenance = {}, {"trained": True, "stages": {}}
    for name in NETWORKS:
        networks[name], info = load_run_stage(runs[name], name)
        provenance["stages"][name] = info["provenance"]
        expected = backbone_fields(name, backbone.dim, backbone.layer_dims)
        got = {key: getattr(networks[name].config, key) for key in expected}
        if any(_as_list(got[key]) != _as_list(value) for key, value in expected.items()):
            raise ValueError(
                f"ghost train assemble: the {name} of {runs[name]} was trained on another backbone "
                f"({got}) than the TransDINO run's {backbone.spec()} ({expected}); train it with "
                f"--backbone naming the same backbone"
            )
    first = provenance["stages"]["transdino"]
    provenance.update(
        data=first.get("data"),
        steps=sum(p.get("steps", 0) for p in provenance["stages"].values()),
        seed=first.get("seed"),
        wall_time_s=round(sum(p.get("wall_time_s", 0.0) for p in provenance["stages"].values()), 1),
        note="trained on synth-v1 by `ghost train`; see README.md",
    )
    if model_size is None:
        model_size = tuple(provenance["stages"]["transdecomp"].get("resolution", (256, 256)))
    mask_size = tuple(mask_size or first.get("resolution", model_size))
    root = save_stages(
        out,
        size="lite",
        backbone_spec=backbone.spec(),
        backbone=backbone,
        networks=networks,
        provenance=provenance,
        dtype=torch.float16 if fp16 else None,
        model_size=model_size,
        mask_size=mask_size if mask_size != tuple(model_size) else None,
        mirror_mask=mirror_mask,
        mask_threshold=mask_threshold,
        grey_texture=grey_texture,
    )
    return root
