"""TransDecomp: alpha and grey foreground of a transparent object (paper Sec. 3.3, Fig. 2).

Under weak refraction a transparent object is approximated by alpha blending its foreground F over
the background B behind it. TransDecomp takes the RGB image concatenated with the object mask and
predicts, per pixel, the opacity alpha and the grey foreground intensity F:

* a gated-convolution encoder, Y = ELU(W_f * X) . sigmoid(W_g * X) (Eq. 6, :class:`GatedConv2d`);
* a ViT bottleneck: multi-head self-attention over the flattened deepest map (:class:`ViTBottleneck`);
* a symmetric gated decoder with skips, and two parallel heads H_alpha and H_f, both squashed to
  [0, 1] and set to exactly 0 outside the mask (the paper's physical constraint);
* :func:`reconstruct` gives I^ = alpha . F + (1 - alpha) . B (Eq. 7), which the reconstruction loss
  compares with the input inside the mask.

Choices the paper leaves open (widths, depths, the stem stride, the heads' form, the positional
encoding, the mask threshold) are :class:`TransDecompConfig` fields, explained there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from ghost.models.blocks import sincos_position_embedding_2d


@dataclass
class TransDecompConfig:
    """Sizes of TransDecomp. Every field is a plain JSON type. TransDecomp does not read DINO features.

    Attributes:
        encoder_channels: width of each encoder level; level 0 is at ``stem_stride``, each later level
            halves the grid. The last level is the ViT bottleneck and its width is the token size
            (divisible by 4 for the 2D position embedding and by ``vit_heads``).
        stem_stride: 1 keeps a full-resolution level (the paper's U-Net); 2 starts at half resolution
            and upsamples the heads' logits bilinearly, which the lite preset needs to stay cheap.
            The full-resolution mask still cuts alpha and F sharply at the object's outline.
        blocks_per_level: gated convs per encoder and decoder level (the first one strides/merges).
        vit_layers: pre-norm transformer encoder layers in the bottleneck.
        vit_heads: attention heads of those layers.
        vit_mlp_ratio: MLP width relative to the token size.
        mask_threshold: the mask is binarised as ``mask > mask_threshold`` before use, so a soft
            mask (TransDINO's probability) gives the same binary support as the pipeline's ``mask``.
    """

    encoder_channels: tuple[int, ...] = (32, 64, 128, 256, 256)
    stem_stride: int = 1
    blocks_per_level: int = 2
    vit_layers: int = 4
    vit_heads: int = 8
    vit_mlp_ratio: float = 4.0
    mask_threshold: float = 0.5

    @classmethod
    def preset(cls, size: Literal["lite", "full"], dino_dim: int) -> TransDecompConfig:
        """``full``: four levels from stride 2 to 16, widths (64, 128, 256, 256), one gated conv per
        level, a 2-layer, 256-wide ViT with 8 heads. The paper gives no widths; a level at full
        resolution (stride 1, two gated convs per level: 44 GFLOPs, 105 ms) alone would spend two
        thirds of the full pipeline's 0.15 s CPU budget (benchmarks/pipeline_speed.py), so the heads'
        logits are upsampled from stride 2 and the full-resolution mask cuts alpha and F at the outline.

        ``lite``: four levels from stride 2 to 16, widths (8, 16, 32, 64), one gated conv per level,
        a 2-layer, 64-wide ViT. ``dino_dim`` is accepted for a uniform preset signature and unused.
        """
        del dino_dim
        if size == "full":
            return cls(encoder_channels=(64, 128, 256, 256), stem_stride=2, blocks_per_level=1, vit_layers=2)
        if size == "lite":
            return cls(
                encoder_channels=(8, 16, 32, 64),
                stem_stride=2,
                blocks_per_level=1,
                vit_layers=2,
                vit_heads=4,
                vit_mlp_ratio=2.0,
            )
        raise ValueError(f"Unknown TransDecomp preset {size!r}; expected 'lite' or 'full'")


class GatedConv2d(nn.Module):
    """Gated convolution (Yu et al. 2019), Sec. 3.3 Eq. 6: Y = ELU(W_f * X) . sigmoid(W_g * X).

    W_f and W_g are the two halves of one convolution's weights (``conv``, twice the output channels),
    applied as two convolutions: each output is then dense in memory, so ELU and the sigmoid run on
    their fast path; the halves of one channels-last output are strided and ran several times slower.
    """

    def __init__(self, c_in: int, c_out: int, kernel_size: int = 3, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        padding = dilation * (kernel_size - 1) // 2
        self.conv = nn.Conv2d(c_in, 2 * c_out, kernel_size, stride=stride, padding=padding, dilation=dilation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        conv, half = self.conv, self.conv.out_channels // 2
        feature, gate = (
            F.conv2d(x, weight, bias, conv.stride, conv.padding, conv.dilation)
            for weight, bias in zip(conv.weight.split(half), conv.bias.split(half), strict=True)
        )
        return F.elu(feature) * torch.sigmoid(gate)


class ViTBottleneck(nn.Module):
    """Self-attention over the flattened bottleneck map ("Global Context Modeling via Transformer").

    A fixed 2D sine-cosine position embedding is added to the tokens, so any grid size works
    (256 x 192 inputs give a 16 x 12 grid) without interpolating a learned table.
    """

    def __init__(self, dim: int, *, layers: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        if dim % heads or dim % 4:
            raise ValueError(f"ViTBottleneck: dim {dim} must be divisible by {heads} heads and by 4")
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(
                dim,
                heads,
                dim_feedforward=int(dim * mlp_ratio),
                dropout=0.0,
                activation="gelu",
                batch_first=True,
                norm_first=True,  # pre-norm: stable without warm-up at these small depths
            )
            for _ in range(layers)
        )
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        tokens = x.flatten(2).transpose(1, 2)
        tokens = tokens + sincos_position_embedding_2d(h, w, c, device=x.device, dtype=tokens.dtype)
        for layer in self.layers:
            tokens = layer(tokens)
        return self.norm(tokens).transpose(1, 2).reshape(b, c, h, w)


def _gated_stack(c_in: int, c_out: int, blocks: int, stride: int = 1) -> nn.Sequential:
    layers = [GatedConv2d(c_in, c_out, 3, stride=stride)]
    layers += [GatedConv2d(c_out, c_out, 3) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class GatedDecoderBlock(nn.Module):
    """Gated 1x1 reduction at the coarse grid, x2 bilinear upsampling, skip concatenation, gated 3x3.

    Reducing before upsampling keeps the 3x3 at the fine grid at 2 c_out input channels.
    """

    def __init__(self, c_in: int, c_out: int, blocks: int) -> None:
        super().__init__()
        self.reduce = GatedConv2d(c_in, c_out, 1)
        self.fuse = _gated_stack(2 * c_out, c_out, blocks)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(self.reduce(x), size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.fuse(torch.cat([x, skip], dim=1))


class TransDecomp(nn.Module):
    """Alpha / grey-foreground decomposition of the masked transparent object (Sec. 3.3).

    ``forward(rgb, mask)``:
        rgb: (B, 3, H, W) in [0, 1], H and W multiples of 32.
        mask: (B, 1, H, W), binary or a probability; binarised at ``config.mask_threshold``.
    Returns ``(alpha, foreground)``, each (B, 1, H, W) float32 in [0, 1] and exactly 0 outside the mask.
    """

    def __init__(self, config: TransDecompConfig) -> None:
        super().__init__()
        self.config = config
        channels = tuple(config.encoder_channels)
        if len(channels) < 2:
            raise ValueError("TransDecomp needs at least two encoder levels")
        blocks = config.blocks_per_level
        self.encoder = nn.ModuleList(
            _gated_stack(c_in, c_out, blocks, stride=config.stem_stride if i == 0 else 2)
            for i, (c_in, c_out) in enumerate(zip((4,) + channels[:-1], channels))
        )
        self.bottleneck = ViTBottleneck(
            channels[-1], layers=config.vit_layers, heads=config.vit_heads, mlp_ratio=config.vit_mlp_ratio
        )
        # Deepest first: level i+1 decodes into level i's resolution with level i's skip.
        self.decoder = nn.ModuleList(
            GatedDecoderBlock(channels[i + 1], channels[i], blocks) for i in reversed(range(len(channels) - 1))
        )
        self.alpha_head = nn.Conv2d(channels[0], 1, 3, padding=1)  # H_alpha
        self.foreground_head = nn.Conv2d(channels[0], 1, 3, padding=1)  # H_f
        self.multiple = config.stem_stride * 2 ** (len(channels) - 1)

    def forward(self, rgb: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h, w = rgb.shape[-2:]
        if h % self.multiple or w % self.multiple:
            raise ValueError(f"TransDecomp needs H and W divisible by {self.multiple}, got {h}x{w}")
        if mask.shape[-2:] != (h, w) or mask.shape[1] != 1:
            raise ValueError(f"TransDecomp mask must be (B, 1, {h}, {w}), got {tuple(mask.shape)}")
        inside = mask > self.config.mask_threshold
        x = torch.cat([rgb * 2.0 - 1.0, inside.to(rgb.dtype)], dim=1)

        skips = []
        for level in self.encoder:
            x = level(x)
            skips.append(x)
        x = self.bottleneck(skips.pop())
        for block in self.decoder:
            x = block(x, skips.pop())

        logits = torch.cat([self.alpha_head(x), self.foreground_head(x)], dim=1)
        if logits.shape[-2:] != (h, w):
            logits = F.interpolate(logits, size=(h, w), mode="bilinear", align_corners=False)
        # float32 before the sigmoid so bf16 autocast still gives clean values in [0, 1]; where()
        # rather than a product makes the outside exactly 0 whatever the logits are.
        values = torch.sigmoid(logits.float())
        values = torch.where(inside, values, torch.zeros((), dtype=values.dtype, device=values.device))
        alpha, foreground = values.split(1, dim=1)
        return alpha, foreground


def reconstruct(alpha: torch.Tensor, foreground: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    """Alpha blending of Sec. 3.3, Eq. 7: I^ = alpha . F + (1 - alpha) . B.

    Args:
        alpha: (B, 1, H, W) opacity in [0, 1].
        foreground: (B, 1, H, W) grey foreground F, broadcast over the colour channels.
        background: (B, C, H, W) background prior B (C = 3 for RGB).

    Returns:
        (B, C, H, W) reconstructed image.
    """
    if alpha.shape[1] != 1 or foreground.shape[1] != 1:
        raise ValueError(
            f"reconstruct expects 1-channel alpha and F, got {tuple(alpha.shape)} and {tuple(foreground.shape)}"
        )
    return alpha * foreground + (1.0 - alpha) * background


__all__ = ["GatedConv2d", "GatedDecoderBlock", "TransDecomp", "TransDecompConfig", "ViTBottleneck", "reconstruct"]
