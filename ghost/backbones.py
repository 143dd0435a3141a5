"""Shared semantic backbones, computed once per image and handed to TransDINO, DAF-Net and GeoSemTransNet.

Two backbones honour the same contract (``rgb (B, 3, H, W) in [0, 1] -> DinoFeatures``):

* ``DINOv3Backbone``: the paper's frozen DINOv3 ViT-S/16, loaded only from a local directory in
  Hugging Face transformers format (``config.json`` + ``model.safetensors``). It applies its own
  ImageNet normalisation, drops the CLS and register tokens, and reshapes patch tokens to a grid.
* ``LiteBackbone``: a small convolutional stand-in with the same output stride (16) for the embedded
  default. Its weights live in the GHOST checkpoint (``backbone.safetensors``); it is trained jointly
  with TransDINO, the first stage, and frozen for the later stages, so it plays the role DINOv3 plays.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

PATCH_SIZE = 16
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class DinoFeatures:
    """Backbone output for a batch.

    Attributes:
        patch: (B, C, H/16, W/16) last-layer patch tokens as a grid.
        layers: four (B, C, H/16, W/16) grids from evenly spaced depths, the last equal to ``patch``
            (the ``FOUR_EVEN_INTERVALS`` layer set of DINOv3's dense heads).
    """

    patch: torch.Tensor
    layers: tuple[torch.Tensor, ...]

    @property
    def dim(self) -> int:
        return self.patch.shape[1]


def _pad_to_patch_multiple(rgb: torch.Tensor) -> torch.Tensor:
    h, w = rgb.shape[-2:]
    pad_h, pad_w = (-h) % PATCH_SIZE, (-w) % PATCH_SIZE
    if pad_h or pad_w:
        rgb = nn.functional.pad(rgb, (0, pad_w, 0, pad_h), mode="replicate")
    return rgb


class _Normalise(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        return (rgb - self.mean) / self.std


class DINOv3Backbone(nn.Module):
    """Frozen DINOv3 ViT from transformers; see :func:`load_dinov3`."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model.eval().requires_grad_(False)
        self.normalise = _Normalise()
        config = model.config
        self.dim = config.hidden_size
        self.num_prefix_tokens = 1 + config.num_register_tokens  # CLS + registers come first
        depth = config.num_hidden_layers
        # Hidden state 0 is the embedding output; pick four evenly spaced block outputs ending at the last.
        self.layer_indices = tuple(round(depth * k / 4) for k in range(1, 5))

    def train(self, mode: bool = True) -> DINOv3Backbone:
        super().train(mode)
        self.model.eval()  # frozen: dropout and friends stay off whatever the caller does
        return self

    @torch.no_grad()
    def forward(self, rgb: torch.Tensor) -> DinoFeatures:
        rgb = _pad_to_patch_multiple(rgb)
        gh, gw = rgb.shape[-2] // PATCH_SIZE, rgb.shape[-1] // PATCH_SIZE
        out = self.model(pixel_values=self.normalise(rgb), output_hidden_states=True)
        # transformers applies the final layer norm only to last_hidden_state; DINOv3's own dense heads
        # normalise every intermediate layer they read (get_intermediate_layers(norm=True)), so do we.
        def to_grid(tokens: torch.Tensor) -> torch.Tensor:
            patches = self.model.norm(tokens[:, self.num_prefix_tokens :])
            return patches.transpose(1, 2).reshape(tokens.shape[0], self.dim, gh, gw)

        layers = tuple(to_grid(out.hidden_states[i]) for i in self.layer_indices)
        return DinoFeatures(patch=layers[-1], layers=layers)


def load_dinov3(path: str | Path) -> DINOv3Backbone:
    """Load DINOv3 (e.g. ``facebook/dinov3-vits16-pretrain-lvd1689m``) from a local directory only.

    Raises:
        FileNotFoundError: with what to download and where to put it, when ``path`` holds no model.
    """
    from transformers import DINOv3ViTModel

    path = Path(path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(
            f"No DINOv3 model at {path} (looked for {path / 'config.json'}). Download "
            "facebook/dinov3-vits16-pretrain-lvd1689m on a machine with hub access "
            "(`hf download facebook/dinov3-vits16-pretrain-lvd1689m --local-dir DIR`), copy DIR here "
            "and pass it with --dinov3 DIR. Nothing is downloaded at run time."
        )
    model = DINOv3ViTModel.from_pretrained(path, local_files_only=True)
    return DINOv3Backbone(model)


def _conv_bn_act(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.GELU(),
    )


class LiteBackbone(nn.Module):
    """Four stride-2 conv stages (stride 16 overall, like a /16 ViT), one output per stage.

    The four ``layers`` are the stage outputs brought to the /16 grid by average pooling and a 1x1
    projection to ``dim``, so consumers see exactly DINOv3's shapes.
    """

    def __init__(self, dim: int = 64, widths: tuple[int, ...] = (16, 32, 48, 64)) -> None:
        super().__init__()
        self.dim = dim
        self.widths = tuple(widths)
        self.normalise = _Normalise()
        stages, c_in = [], 3
        for width in widths:
            stages.append(nn.Sequential(_conv_bn_act(c_in, width, 2), _conv_bn_act(width, width, 1)))
            c_in = width
        self.stages = nn.ModuleList(stages)
        self.heads = nn.ModuleList(nn.Conv2d(width, dim, 1) for width in widths)

    def forward(self, rgb: torch.Tensor) -> DinoFeatures:
        x = self.normalise(_pad_to_patch_multiple(rgb))
        gh, gw = x.shape[-2] // PATCH_SIZE, x.shape[-1] // PATCH_SIZE
        layers = []
        for stage, head in zip(self.stages, self.heads):
            x = stage(x)
            layers.append(head(nn.functional.adaptive_avg_pool2d(x, (gh, gw))))
        return DinoFeatures(patch=layers[-1], layers=tuple(layers))
