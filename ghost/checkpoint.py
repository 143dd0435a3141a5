"""GHOST weights directories: ``manifest.json`` plus one safetensors file per stage. Nothing is unpickled.

Layout::

    DIR/manifest.json               format version, size, backbone, each stage's config, provenance,
                                    the SHA-256 of every weights file, and optionally "model_size"
                                    [H, W], the resolution the networks were trained at (default 256x256);
                                    optionally "mask_size" [H, W], TransDINO's own, and "mirror_mask"
                                    (true: average TransDINO with its mirrored run), "mask_threshold"
                                    (default 0.5) and "grey_texture" (true: paste GeoSemTransNet's
                                    texture as its luma), all read by GhostPipeline
    DIR/backbone.safetensors        the lite or EfficientNet-Lite backbone (absent for DINOv3, which
                                    lives in its own HF folder)
    DIR/transdino.safetensors  DIR/transdecomp.safetensors  DIR/dafnet.safetensors  DIR/geosemtransnet.safetensors

The backbone entry is ``{"kind": "lite", "dim": ..., "widths": [...]}``, ``{"kind": "efficientnet-lite",
"variant": "efficientnet-lite0"}`` (ImageNet's weights, frozen, stored in DIR) or ``{"kind": "dinov3", "path":
"dinov3"}`` (a transformers directory; relative paths are resolved against DIR). Provenance records
whether the weights were trained, on what, for how many steps, with which seed: every output made from
untrained weights says so.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import warnings
from pathlib import Path
from typing import Any, Literal

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from ghost.backbones import EfficientNetLiteBackbone, LiteBackbone, load_dinov3
from ghost.models.registry import NETWORKS, build_network, preset_config

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
BACKBONE_FILE = "backbone.safetensors"
LITE_BACKBONE_DIM = 64
INIT_ONLY_FIELDS = ("resnet_weights", "rgb_encoder_weights")
# The embedded default, trained on synth-v1 (see its model card).
DEFAULT_WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "assets" / "weights" / "ghost-lite"


class CheckpointError(ValueError):
    """A weights directory that cannot be used; the message names the file (and tensor) at fault."""


def default_weights_dir() -> Path:
    return DEFAULT_WEIGHTS_DIR


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def save_module(module: nn.Module, path: Path, *, dtype: torch.dtype | None = None) -> str:
    """Write a module's state dict to safetensors (optionally cast, e.g. fp16 to ship); returns its SHA-256."""
    tensors = {}
    for key, value in module.state_dict().items():
        value = value.detach().cpu().contiguous()
        if dtype is not None and value.is_floating_point():
            value = value.to(dtype)
        tensors[key] = value.clone()  # safetensors refuses tensors that share storage
    save_file(tensors, str(path), metadata={"format_version": str(FORMAT_VERSION)})
    return _sha256(path)


def mean_state_dict(states: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """The weight-by-weight mean of state dicts of one architecture (a "model soup"), computed in
    float64; integer entries (BatchNorm's batch counters) are the first's."""
    return {
        key: (sum(state[key].double() for state in states) / len(states)).to(value.dtype)
        if value.is_floating_point()
        else value
        for key, value in states[0].items()
    }


def mean_provenance(provenances: list[dict[str, Any]], runs: list[Path]) -> dict[str, Any]:
    """The provenance of a model soup of ``runs``: the first run's, with the runs it averages and the
    steps and training time of all of them."""
    return {
        **provenances[0],
        "averaged": [str(run) for run in runs],
        "steps": sum(p.get("steps", 0) for p in provenances),
        "wall_time_s": round(sum(p.get("wall_time_s", 0.0) for p in provenances), 1),
    }


def load_module(
    module: nn.Module, path: Path, expected_sha256: str | None = None, *, keep_init: tuple[str, ...] = ()
) -> nn.Module:
    """Load safetensors weights into ``module``, checking the hash, every key and every shape.

    ``keep_init`` names submodules that keep their initialisation when fine-tuning: blocks added to
    the saved network (which the file lacks), or the blocks that read a backbone other than the one
    the file was trained on (whose tensors in the file are ignored). Every other tensor must be in
    the file, with its shape.
    """
    if not path.is_file():
        raise CheckpointError(f"missing weights file {path}")
    if expected_sha256 is not None and _sha256(path) != expected_sha256:
        raise CheckpointError(
            f"{path} does not match the SHA-256 recorded in {path.parent / MANIFEST}: the file was "
            "modified or corrupted after it was saved"
        )
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError) as error:
        raise CheckpointError(f"{path} is not a readable safetensors file: {error}") from error
    own = module.state_dict()
    kept = tuple(f"{name}." for name in keep_init)
    tensors = {k: v for k, v in tensors.items() if not k.startswith(kept)}
    missing = sorted(k for k in set(own) - set(tensors) if not k.startswith(kept))
    unexpected = sorted(set(tensors) - set(own))
    if missing or unexpected:
        raise CheckpointError(
            f"{path} does not fit {type(module).__name__}: missing tensors {missing[:5]}, "
            f"unexpected tensors {unexpected[:5]}"
        )
    for key, value in tensors.items():
        if value.shape != own[key].shape:
            raise CheckpointError(
                f"{path}: tensor {key!r} has shape {tuple(value.shape)}, the network expects "
                f"{tuple(own[key].shape)} (was the manifest's config edited?)"
            )
    module.load_state_dict({k: v.to(own[k].dtype) for k, v in tensors.items()}, strict=not keep_init)
    return module


def stores_backbone(spec: dict[str, Any]) -> bool:
    """Whether the backbone's weights live in the weights directory (all but DINOv3's)."""
    return spec["kind"] != "dinov3"


def build_backbone(spec: dict[str, Any], root: Path) -> nn.Module:
    """The backbone a manifest entry describes; the lite and EfficientNet-Lite ones with empty weights."""
    if spec["kind"] == "lite":
        return LiteBackbone(dim=spec["dim"], widths=tuple(spec["widths"]))
    if spec["kind"] == "efficientnet-lite":
        return EfficientNetLiteBackbone.empty(spec["variant"])
    if spec["kind"] == "dinov3":
        path = Path(spec["path"])
        return load_dinov3(path if path.is_absolute() else root / path)
    raise CheckpointError(f"{root / MANIFEST}: unknown backbone kind {spec['kind']!r}")


@dataclasses.dataclass
class Manifest:
    """``manifest.json`` as a record (the module docstring describes each entry).

    ``model_size``, ``mask_size`` and ``mask_threshold`` are None where the manifest leaves them out:
    the pipeline then uses the paper's 256x256, ``model_size`` and 0.5.
    """

    size: str
    backbone: dict[str, Any]
    stages: dict[str, dict[str, Any]]
    provenance: dict[str, Any]
    sha256: dict[str, str] = dataclasses.field(default_factory=dict)
    model_size: tuple[int, int] | None = None
    mask_size: tuple[int, int] | None = None
    mirror_mask: bool = False
    mask_threshold: float | None = None
    grey_texture: bool = False

    REQUIRED = ("size", "backbone", "stages", "provenance")

    @property
    def trained(self) -> bool:
        return bool(self.provenance.get("trained", False))

    @classmethod
    def from_json(cls, data: dict[str, Any], source: Path | str = MANIFEST) -> Manifest:
        """The record of a parsed manifest; unknown entries are ignored with a warning.

        Raises:
            CheckpointError: another format version, or a required entry missing.
        """
        version = data.get("format_version")
        if version != FORMAT_VERSION:
            raise CheckpointError(f"{source} has format_version {version!r}; this GHOST reads version {FORMAT_VERSION}")
        for key in cls.REQUIRED:
            if key not in data:
                raise CheckpointError(f"{source} lacks the {key!r} entry")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - fields - {"format_version"})
        if unknown:
            warnings.warn(f"{source}: ignoring unknown entries {unknown}", stacklevel=2)
        values = {key: data[key] for key in fields if key in data}
        for key in ("model_size", "mask_size"):
            if values.get(key) is not None:
                values[key] = (int(values[key][0]), int(values[key][1]))
        return cls(**values)

    def to_json(self) -> dict[str, Any]:
        """The manifest's JSON object; the optional entries only where they are set."""
        data = {"format_version": FORMAT_VERSION, "size": self.size, "backbone": self.backbone,
                "stages": self.stages, "provenance": self.provenance, "sha256": self.sha256}  # fmt: skip
        if self.model_size is not None:
            data["model_size"] = list(self.model_size)
        if self.mask_size is not None:
            data["mask_size"] = list(self.mask_size)
        if self.mirror_mask:
            data["mirror_mask"] = True
        if self.mask_threshold is not None:
            data["mask_threshold"] = float(self.mask_threshold)
        if self.grey_texture:
            data["grey_texture"] = True
        return data


def read_manifest(root: Path) -> Manifest:
    path = root / MANIFEST
    if not root.is_dir():
        raise CheckpointError(
            f"weights directory {root} does not exist; pass --weights DIR (a GHOST weights folder), "
            "or create random ones with `ghost init-weights --out DIR`"
        )
    if not path.is_file():
        raise CheckpointError(f"{root} is not a GHOST weights directory: {path} is missing")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise CheckpointError(f"{path} is not valid JSON: {error}") from error
    if not isinstance(data, dict):
        raise CheckpointError(f"{path} holds {type(data).__name__}, not a JSON object")
    return Manifest.from_json(data, path)


def load_stages(
    root: str | Path, *, dinov3: str | Path | None = None
) -> tuple[nn.Module, dict[str, nn.Module], Manifest]:
    """Load the backbone and the four networks of a weights directory, in eval mode.

    Args:
        dinov3: overrides the manifest's DINOv3 path (full size only).

    Returns:
        (backbone, {stage name: network}, manifest)
    """
    root = Path(root)
    manifest = read_manifest(root)
    backbone_spec = None if dinov3 is None else {"kind": "dinov3", "path": str(Path(dinov3).resolve())}
    backbone = load_backbone(root, manifest, backbone_spec)
    return backbone, {name: load_network(root, manifest, name) for name in NETWORKS}, manifest


def load_backbone(root: Path, manifest: Manifest, spec: dict[str, Any] | None = None) -> nn.Module:
    """The backbone of a weights directory (``spec`` overrides the manifest's), in eval mode."""
    spec = dict(manifest.backbone) if spec is None else spec
    backbone = build_backbone(spec, root)
    if stores_backbone(spec):
        load_module(backbone, root / BACKBONE_FILE, manifest.sha256.get(BACKBONE_FILE))
    return backbone.eval()


def load_network(root: Path, manifest: Manifest, name: str) -> nn.Module:
    """One of the four networks of a weights directory, checked against the manifest, in eval mode."""
    entry = manifest.stages.get(name)
    if entry is None:
        raise CheckpointError(f"{root / MANIFEST} has no entry for stage {name!r}")
    config = {**entry["config"], **{key: None for key in INIT_ONLY_FIELDS if key in entry["config"]}}
    try:
        network = build_network(name, config)
    except TypeError as error:
        raise CheckpointError(f"{root / MANIFEST}: the config of stage {name!r} is invalid: {error}") from error
    load_module(network, root / entry["file"], manifest.sha256.get(entry["file"]))
    return network.eval()


def save_stages(
    root: str | Path,
    *,
    size: Literal["lite", "full"],
    backbone_spec: dict[str, Any],
    backbone: nn.Module | None,
    networks: dict[str, nn.Module],
    provenance: dict[str, Any],
    dtype: torch.dtype | None = None,
    model_size: tuple[int, int] | None = None,
    mask_size: tuple[int, int] | None = None,
    mirror_mask: bool = False,
    mask_threshold: float | None = None,
    grey_texture: bool = False,
) -> Path:
    """Write a weights directory (manifest last, so a half-written directory never looks complete).

    Args:
        model_size: (H, W) the networks were trained at, when not the paper's 256x256.
        mask_size: (H, W) TransDINO runs at, when not ``model_size``.
        mirror_mask: record that TransDINO's probability is to be averaged with the mirrored image's.
        mask_threshold: the probability above which a pixel is glass, when not 0.5.
        grey_texture: record that the composite takes GeoSemTransNet's texture as its luma.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    hashes = {}
    if stores_backbone(backbone_spec):
        assert backbone is not None, f"the {backbone_spec['kind']} backbone's weights belong in the checkpoint"
        hashes[BACKBONE_FILE] = save_module(backbone, root / BACKBONE_FILE, dtype=dtype)
    stages = {}
    for name in NETWORKS:
        file = f"{name}.safetensors"
        hashes[file] = save_module(networks[name], root / file, dtype=dtype)
        config = dataclasses.asdict(networks[name].config)
        # Pretrained-initialisation paths (TransDINO's ResNet) only matter when a network is first
        # built for training; the saved tensors carry those weights, and the path would not exist elsewhere.
        config.update({key: None for key in INIT_ONLY_FIELDS if key in config})
        stages[name] = {"config": config, "file": file}
    manifest = Manifest(
        size=size,
        backbone=backbone_spec,
        stages=stages,
        provenance=provenance,
        sha256=hashes,
        model_size=None if model_size is None else (int(model_size[0]), int(model_size[1])),
        mask_size=None if mask_size is None else (int(mask_size[0]), int(mask_size[1])),
        mirror_mask=bool(mirror_mask),
        mask_threshold=None if mask_threshold is None else float(mask_threshold),
        grey_texture=bool(grey_texture),
    )
    (root / MANIFEST).write_text(json.dumps(manifest.to_json(), indent=2) + "\n")
    return root


def init_weights(
    root: str | Path,
    *,
    size: Literal["lite", "full"] = "lite",
    dinov3: str | Path | None = None,
    seed: int = 0,
) -> Path:
    """Write randomly initialised weights, marked untrained.

    For ``full`` without ``dinov3``, a DINOv3 ViT-S/16 with random weights (the real architecture) is
    saved under ``DIR/dinov3`` so the whole full path runs offline; pass a real DINOv3 folder for
    meaningful features.
    """
    root = Path(root)
    torch.manual_seed(seed)
    if size == "lite":
        backbone: nn.Module | None = LiteBackbone(dim=LITE_BACKBONE_DIM)
        backbone_spec: dict[str, Any] = {"kind": "lite", "dim": backbone.dim, "widths": list(backbone.widths)}
        dino_dim = backbone.dim
    elif size == "full":
        if dinov3 is None:
            from transformers import DINOv3ViTConfig, DINOv3ViTModel

            # ViT-S/16 as released: 384 wide, 12 blocks, 6 heads, 4 register tokens, gated MLP off.
            config = DINOv3ViTConfig(num_register_tokens=4, image_size=256)
            DINOv3ViTModel(config).save_pretrained(root / "dinov3")
            backbone_spec = {"kind": "dinov3", "path": "dinov3"}
        else:
            backbone_spec = {"kind": "dinov3", "path": str(Path(dinov3).resolve())}
        backbone = None
        dino_dim = build_backbone(backbone_spec, root).dim
    else:
        raise ValueError(f"size must be 'lite' or 'full', not {size!r}")
    networks = {name: build_network(name, preset_config(name, size, dino_dim)) for name in NETWORKS}
    provenance = {
        "trained": False,
        "note": "randomly initialised by `ghost init-weights`; outputs are meaningless",
        "seed": seed,
        "steps": 0,
        "data": None,
        "random_dinov3": size == "full" and dinov3 is None,
    }
    return save_stages(
        root, size=size, backbone_spec=backbone_spec, backbone=backbone, networks=networks, provenance=provenance
    )
