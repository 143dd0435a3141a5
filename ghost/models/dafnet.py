"""DAF-Net: the DINO-Aligned Fusion Network for surface normals and their confidence (paper Sec. 3.4).

The paper's architecture, as built here:

* the frozen DINOv3 branch is *not* run here: its features arrive as :class:`DinoFeatures`, computed
  once per image by the pipeline (without gradients: freezing is the caller's business) and shared
  with TransDINO and GeoSemTransNet;
* :class:`MMSA`, the Multi-Modal Spatial Adapter, a hierarchical CNN over the 6-channel
  ``X_in = [RGB, mask, alpha, foreground]`` giving ``C_1..C_4`` at strides 2, 4, 8, 16, so that ``C_4``
  lies on the DINO patch grid ("aligning spatially with the DINO features at the bottleneck");
* :class:`FidelityAwareFusionBlock`, Eq. (11): ``F_l = A_se(F_conv([Upsample(F_{l+1}), C_l]))``, with
  :class:`SqueezeExcitation` as ``A_se``;
* two dedicated heads (Fig. 1, bottom left): a unit normal and the von Mises-Fisher concentration
  ``kappa > 0`` that the vMF loss of Eq. (13) needs (``- log kappa`` must stay finite).

Choices where the paper is silent (all of them config fields):

* DINO enters at the bottleneck: each of the deepest ``dino_layers`` grids of ``DinoFeatures.layers``
  gets a per-token LayerNorm (DINOv3's intermediate hidden states are un-normalised and carry a few
  very large channels) and a 1x1 projection; the concatenation plays the role of ``F_5`` in Eq. (11),
  so the bottleneck is itself a fusion block ``F_4 = A_se(F_conv([P(F_dino), C_4]))`` without
  upsampling. Using several depths follows the paper's contribution list: deep DINO features for
  structure, shallower ones for local refraction cues.
* Full resolution is reached by a sub-pixel step: ``X_in``'s 2x2 pixel blocks (a 2x2 stride-2 conv,
  i.e. a 1x1 conv after pixel unshuffle) join ``F_1`` at stride 2, and each head, one 3x3 conv,
  predicts the 4 pixels of its block (pixel shuffle). Mask and alpha edges so reach the heads
  pixel-aligned (the MMSA's purpose, Sec. 3.4) while no convolution runs at full size, which on a
  CPU cost more than all the rest of the network together.
* ``separable=True`` (lite) uses depthwise-separable convolutions everywhere past the stems so the
  network fits the CPU budget; ``False`` (full) uses plain 3x3 convs (ResNet basic blocks in MMSA).
* Normalisation is BatchNorm (deterministic in eval mode, fusable at export); activations are ReLU.
* The normal head's bias starts at ``(0, 0, -1)``, a surface facing the camera in the OpenCV frame
  (x right, y down, z forward), and the kappa head's so that ``kappa`` starts near 1: an untrained
  network predicts "facing the camera, unsure" rather than random directions.
* The outputs are defined everywhere; the pipeline zeroes them outside the mask (see ghost/layers.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from ghost.backbones import PATCH_SIZE, DinoFeatures
from ghost.models.blocks import conv_bn_relu, stage_outputs, unit_vectors

# A surface facing the camera in the OpenCV frame; also the answer where the raw normal vanishes.
FACING_CAMERA = (0.0, 0.0, -1.0)


@dataclass
class DAFNetConfig:
    """DAF-Net sizes. Tuples are indexed by level ``l - 1`` (``C_1``/``F_1`` first, stride 2)."""

    dino_dim: int = 64
    dino_layers: int = 4  # how many of the deepest DinoFeatures.layers enter the bottleneck
    dino_proj_dim: int = 16  # width of each projected DINO layer
    # The backbone's layer widths (DinoFeatures.layer_dims) where they differ (EfficientNetLiteBackbone);
    # None: every layer is dino_dim wide (DINOv3, LiteBackbone).
    dino_layer_dims: tuple[int, ...] | None = None
    mmsa_widths: tuple[int, ...] = (16, 24, 48, 64)  # C_1..C_4 at strides 2, 4, 8, 16
    mmsa_blocks: tuple[int, ...] = (0, 1, 2, 2)  # residual blocks after each strided stem
    decoder_widths: tuple[int, ...] = (16, 24, 48, 64)  # F_1..F_4
    head_width: int = 16  # the stride-2 features both heads read
    se_reduction: int = 4
    separable: bool = True
    kappa_min: float = 1e-2  # kappa = softplus(raw) + kappa_min keeps log(kappa) finite

    @classmethod
    def preset(cls, size: Literal["lite", "full"], dino_dim: int | None = None) -> DAFNetConfig:
        """``lite``: CPU-sized, for the LiteBackbone (dim 64). ``full``: for DINOv3 ViT-S/16 (dim 384);
        the paper gives no DAF-Net widths, so MMSA takes the widths of the ResNet-34 it uses in
        TransDINO (64..512) with one residual block per stage, and the decoder stops widening at 128:
        sized for the full pipeline's 0.15 s budget on a 2-core CPU (bf16;
        benchmarks/pipeline_speed.py). The deeper (2, 2, 2, 2) MMSA with a 256-wide F_4 costs 9 ms more."""
        if size == "lite":
            return cls(dino_dim=64 if dino_dim is None else dino_dim)
        if size == "full":
            return cls(
                dino_dim=384 if dino_dim is None else dino_dim,
                dino_proj_dim=128,
                mmsa_widths=(64, 128, 256, 512),
                mmsa_blocks=(1, 1, 1, 1),
                decoder_widths=(32, 64, 128, 128),
                head_width=32,
                se_reduction=16,  # the SE paper's default ratio
                separable=False,
            )
        raise ValueError(f"unknown DAF-Net preset {size!r}; expected 'lite' or 'full'")


class _ResidualBlock(nn.Module):
    """A ResNet basic block, or its depthwise-separable cousin (MobileNet style) when ``separable``."""

    def __init__(self, channels: int, *, separable: bool) -> None:
        super().__init__()
        if separable:
            self.body = nn.Sequential(
                conv_bn_relu(channels, channels, 3, groups=channels),
                nn.Conv2d(channels, channels, 1, bias=False),
                nn.BatchNorm2d(channels),
            )
        else:
            self.body = nn.Sequential(
                conv_bn_relu(channels, channels, 3),
                nn.Conv2d(channels, channels, 3, padding=1, bias=False),
                nn.BatchNorm2d(channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.body(x))


def _fusion_conv(c_in: int, c_out: int, *, separable: bool) -> nn.Sequential:
    """``F_conv`` of Eq. (11): mixes the concatenated semantic and spatial channels."""
    if separable:
        return nn.Sequential(
            conv_bn_relu(c_in, c_out, 1),
            conv_bn_relu(c_out, c_out, 3, groups=c_out),
            conv_bn_relu(c_out, c_out, 1),
        )
    return nn.Sequential(conv_bn_relu(c_in, c_out, 3), conv_bn_relu(c_out, c_out, 3))


class SqueezeExcitation(nn.Module):
    """``A_se`` of Eq. (11): channel weights in (0, 1) from global average pooling and a bottleneck MLP.

    The paper uses it "to adaptively suppress noise from transparent regions" by re-weighting the
    semantic (DINO) against the geometric (MMSA) channels, per image.
    """

    def __init__(self, channels: int, *, reduction: int = 4, min_hidden: int = 4) -> None:
        super().__init__()
        hidden = max(channels // reduction, min_hidden)
        self.fc1 = nn.Linear(channels, hidden)
        self.fc2 = nn.Linear(hidden, channels)

    def weights(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, C, 1, 1) channel weights, each in (0, 1)."""
        squeezed = x.mean(dim=(2, 3))
        return torch.sigmoid(self.fc2(F.relu(self.fc1(squeezed))))[:, :, None, None]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.weights(x).to(x.dtype)


class FidelityAwareFusionBlock(nn.Module):
    """Eq. (11): ``F_l = A_se(F_conv([Upsample(F_{l+1}), C_l]))``.

    ``Upsample`` is bilinear to the size of ``C_l`` (a no-op at the bottleneck, where ``F_{l+1}`` is the
    projected DINO grid that already matches ``C_4``).
    """

    def __init__(
        self, up_channels: int, skip_channels: int, out_channels: int, *, se_reduction: int = 4, separable: bool = True
    ) -> None:
        super().__init__()
        self.conv = _fusion_conv(up_channels + skip_channels, out_channels, separable=separable)
        self.se = SqueezeExcitation(out_channels, reduction=se_reduction)

    def forward(self, coarse: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        if coarse.shape[-2:] != skip.shape[-2:]:
            coarse = F.interpolate(coarse, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.se(self.conv(torch.cat([coarse, skip], dim=1)))


class MMSA(nn.Module):
    """Multi-Modal Spatial Adapter: a hierarchical CNN over ``X_in`` (B, 6, H, W) -> ``[C_1..C_4]``.

    Level ``l`` has stride ``2**l``: a strided 3x3 conv followed by residual blocks. ``C_4`` (stride 16)
    is on the DINO patch grid.
    """

    def __init__(
        self, widths: tuple[int, ...], blocks: tuple[int, ...], *, in_channels: int = 6, separable: bool = True
    ) -> None:
        super().__init__()
        if len(widths) != 4 or len(blocks) != 4:
            raise ValueError(f"MMSA has four levels; got widths={widths}, blocks={blocks}")
        stages, c_in = [], in_channels
        for width, depth in zip(widths, blocks):
            layers = [conv_bn_relu(c_in, width, 3, stride=2)]
            layers += [_ResidualBlock(width, separable=separable) for _ in range(depth)]
            stages.append(nn.Sequential(*layers))
            c_in = width
        self.stages = nn.ModuleList(stages)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        return stage_outputs(self.stages, x)


class _DinoProjection(nn.Module):
    """Per-token LayerNorm and 1x1 projection of each DINO layer, concatenated along channels."""

    def __init__(self, layer_dims: tuple[int, ...], out_dim: int) -> None:
        super().__init__()
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for dim in layer_dims)
        self.projs = nn.ModuleList(nn.Conv2d(dim, out_dim, 1) for dim in layer_dims)

    def forward(self, layers: tuple[torch.Tensor, ...]) -> torch.Tensor:
        out = []
        for grid, norm, proj in zip(layers, self.norms, self.projs):
            grid = norm(grid.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
            out.append(proj(grid))
        return torch.cat(out, dim=1)


def unit_normal(raw: torch.Tensor, *, eps: float = 1e-6) -> torch.Tensor:
    """(B, 3, H, W) -> unit vectors; where ``raw`` (nearly) vanishes, :data:`FACING_CAMERA`."""
    return unit_vectors(raw, eps=eps, fallback=FACING_CAMERA)


class DAFNet(nn.Module):
    """DAF-Net (Sec. 3.4): ``(rgb, mask, alpha, foreground, DINO features) -> (normal, kappa)``."""

    def __init__(self, config: DAFNetConfig) -> None:
        super().__init__()
        self.config = config
        widths, dec = tuple(config.mmsa_widths), tuple(config.decoder_widths)
        if len(dec) != 4:
            raise ValueError(f"DAF-Net decodes four levels; got decoder_widths={dec}")
        if config.dino_layers < 1:
            raise ValueError("dino_layers must be at least 1")
        layer_dims = tuple(config.dino_layer_dims or (config.dino_dim,) * config.dino_layers)
        if len(layer_dims) < config.dino_layers:
            raise ValueError(f"dino_layers is {config.dino_layers}, but the backbone has {len(layer_dims)} layers")
        self.dino_layer_dims = layer_dims[-config.dino_layers :]  # the ones read, deepest last
        sep, red = config.separable, config.se_reduction
        self.mmsa = MMSA(widths, tuple(config.mmsa_blocks), in_channels=6, separable=sep)
        self.dino_proj = _DinoProjection(self.dino_layer_dims, config.dino_proj_dim)
        # fusion[0] is the bottleneck (level 4), then levels 3, 2, 1.
        ups = (config.dino_layers * config.dino_proj_dim, dec[3], dec[2], dec[1])
        self.fusion = nn.ModuleList(
            FidelityAwareFusionBlock(up, widths[lvl], dec[lvl], se_reduction=red, separable=sep)
            for up, lvl in zip(ups, (3, 2, 1, 0))
        )
        # Full resolution through space-to-depth: a 2x2 stride-2 conv is a 1x1 conv on X_in's 2x2 pixel
        # blocks (pixel unshuffle, without the copy); it joins F_1 at stride 2 and each head predicts its
        # block's 4 outputs (pixel shuffle), so no convolution runs at full size.
        self.refine_pixels = nn.Conv2d(6, config.head_width, 2, stride=2, bias=False)
        self.refine_features = nn.Conv2d(dec[0], config.head_width, 1, bias=False)
        self.refine_norm = nn.BatchNorm2d(config.head_width)
        self.normal_head = nn.Conv2d(config.head_width, 3 * 4, 3, padding=1)
        self.kappa_head = nn.Conv2d(config.head_width, 1 * 4, 3, padding=1)
        with torch.no_grad():
            # PixelShuffle reads channel c * 4 + k as sub-pixel k of output channel c.
            self.normal_head.bias.copy_(torch.tensor(FACING_CAMERA).repeat_interleave(4))
            self.kappa_head.bias.fill_(math.log(math.expm1(1.0)))  # softplus(b) = 1

    def forward(
        self,
        rgb: torch.Tensor,
        mask: torch.Tensor,
        alpha: torch.Tensor,
        foreground: torch.Tensor,
        dino: DinoFeatures,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Predict normals and their vMF concentration.

        Args:
            rgb: (B, 3, H, W) in [0, 1]; H and W multiples of 16 (the pipeline uses multiples of 32).
            mask: (B, 1, H, W) binary mask from TransDINO.
            alpha: (B, 1, H, W) alpha matte from TransDecomp.
            foreground: (B, 1, H, W) grey foreground F from TransDecomp.
            dino: frozen features of ``rgb``, grids of (B, C_k, H/16, W/16), C_k = ``dino_layer_dims``.

        Returns:
            normal: (B, 3, H, W) float32 unit vectors in the OpenCV camera frame.
            kappa: (B, 1, H, W) float32 concentration, at least ``config.kappa_min``.
        """
        h, w = rgb.shape[-2:]
        if h % PATCH_SIZE or w % PATCH_SIZE:
            raise ValueError(f"DAF-Net needs H and W divisible by {PATCH_SIZE}; got {h}x{w}")
        n = self.config.dino_layers
        if len(dino.layers) < n or dino.layer_dims[-n:] != self.dino_layer_dims:
            raise ValueError(
                f"DAF-Net expects >= {n} DINO layers, the deepest {n} of widths {self.dino_layer_dims}; "
                f"got widths {dino.layer_dims}"
            )
        x_in = torch.cat([rgb, mask, alpha, foreground], dim=1)
        c = self.mmsa(x_in)
        f = self.dino_proj(dino.layers[-n:])
        if f.shape[-2:] != c[3].shape[-2:]:
            raise ValueError(f"DINO grid {tuple(f.shape[-2:])} does not match C_4 {tuple(c[3].shape[-2:])}")
        for block, skip in zip(self.fusion, (c[3], c[2], c[1], c[0])):
            f = block(f, skip)
        f = F.relu(self.refine_norm(self.refine_features(f) + self.refine_pixels(x_in)))
        # The heads' nonlinearities run in float32 so that unit length and kappa_min hold under bf16 autocast.
        normal = unit_normal(F.pixel_shuffle(self.normal_head(f), 2).float())
        kappa = F.softplus(F.pixel_shuffle(self.kappa_head(f), 2).float()) + self.config.kappa_min
        return normal, kappa
