"""GeoSemTransNet: structure-preserving opaque texture synthesis (paper Sec. 3.5).

The paper's architecture, as built here:

* :class:`TextureEncoder` ``E_tex`` over ``I_src = [RGB, F, alpha]`` (5 channels; the "texture inputs"
  of Sec. 3.1), four stride-2 stages down to the DINO grid (stride 16);
* :class:`SemanticAdapter` ``psi``: a 1x1 conv and GroupNorm on the frozen DINO patch features, so the
  fused latent code is ``Z = E_tex(I_src) + psi(F_dino)`` (Sec. 3.5);
* a decoder of :class:`SPADEResBlock` stages conditioned on ``P = {N, M, I_fg}`` through
  :class:`SPADE`, Eq. (15): ``h' = gamma(P) * (h - mu) / sigma + beta(P)``; after each stage the
  features are upsampled x2 and fused with the encoder's skip at that stride, back to full
  resolution, where a 3x3 conv and a sigmoid give the opaque RGB in [0, 1] (Fig. 1, bottom right).
  The last x2 is a sub-pixel step (pixel shuffle), so no convolution runs at full size.

Choices where the paper is silent (config fields where they are sizes or modes):

* ``I_fg = F * alpha``, the composited foreground (Fig. 1, panel 4, "foreground pixels x alpha"):
  it is zero where the object is fully transparent, which the mask alone cannot say.
* SPADE follows Fig. 1's "two-layer MLP ... shared activation map with channel-wise gamma and beta":
  a shared ``spade_kernel`` conv + ReLU on ``P``, then two 1x1 convs for ``gamma`` and ``beta``. The
  modulation is written ``(1 + gamma)``, so that an untrained block starts near plain normalisation
  instead of scaling every feature by a random ``gamma`` near 0 (the same reparametrisation as the
  SPADE authors' code); with ``gamma_eff = 1 + gamma`` it is exactly Eq. (15).
* The parameter-free normalisation is ``BatchNorm2d(affine=False)`` by default: it keeps each image's
  own channel statistics (overall brightness and colour, which the output must reproduce outside
  the glass), which instance normalisation would erase at every stage, and it is what the SPADE
  paper uses. ``param_free_norm="instance"`` is there for training at batch size 1.
* ``P`` is resized to each block's grid with ``cond_resize="area"`` by default: averaging over the
  16x16 pixels of a stride-16 cell, rather than picking one of them, gives the mask as a coverage
  fraction and a mean normal; ``"nearest"`` and ``"bilinear"`` are the alternatives.
* "Fusion" is a concatenation of the upsampled decoder features with ``E_tex``'s skip at the same
  stride, then a 1x1 conv to the next stage's width. The last skip is ``I_src`` itself, as 2x2 pixel
  blocks at stride 2 (a 2x2 stride-2 conv: pixel unshuffle then 1x1), so every input pixel reaches
  the head, which predicts each block's 4 output pixels (pixel shuffle): background can be copied
  exactly without a full-resolution conv, which on a CPU would cost more than the rest together.
* ``P`` is resized once per decoder stage (a pyramid, finest first) and shared by the two SPADEs of
  that stage's block; a :class:`SPADE` used alone resizes ``P`` itself.
* ``separable=True`` (lite) uses depthwise-separable 3x3 convs inside the residual blocks; LeakyReLU
  (0.2) as in SPADE's generator; bilinear upsampling (no checkerboard, no blocky textures).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from ghost.backbones import PATCH_SIZE, DinoFeatures
from ghost.models.blocks import stage_outputs

SRC_CHANNELS = 5  # I_src = RGB, F, alpha
COND_CHANNELS = 5  # P = N (3), M, I_fg


@dataclass
class GeoSemTransNetConfig:
    """GeoSemTransNet sizes. Encoder tuples are strides 2, 4, 8, 16; decoder tuples 16, 8, 4, 2."""

    dino_dim: int = 64
    encoder_widths: tuple[int, ...] = (16, 24, 48, 64)
    encoder_blocks: tuple[int, ...] = (0, 1, 1, 1)  # residual blocks after each strided stem
    psi_groups: int = 8  # GroupNorm groups of the semantic adapter
    decoder_widths: tuple[int, ...] = (64, 48, 24, 16)  # SPADEResBlock outputs at strides 16, 8, 4, 2
    spade_hidden: int = 16  # width of SPADE's shared activation
    spade_kernel: int = 3  # kernel of SPADE's first layer (3: sees normal and mask edges)
    param_free_norm: str = "batch"  # "batch" | "instance"
    cond_resize: str = "area"  # "area" | "nearest" | "bilinear"
    head_width: int = 16
    separable: bool = True

    @classmethod
    def preset(cls, size: Literal["lite", "full"], dino_dim: int | None = None) -> GeoSemTransNetConfig:
        """``lite``: CPU-sized, for the LiteBackbone (dim 64). ``full``: for DINOv3 ViT-S/16 (dim 384);
        the paper gives no widths, so ``E_tex`` takes ResNet widths (64..512) with one residual block
        per stage, and the SPADE decoder halves them on the way up (256..32) with a 64-wide shared
        activation: sized for the full pipeline's 0.15 s budget on a 2-core CPU (bf16;
        benchmarks/pipeline_speed.py). The SPADE paper's 128-wide activation with a 512..64 decoder
        costs 15 ms more."""
        if size == "lite":
            return cls(dino_dim=64 if dino_dim is None else dino_dim)
        if size == "full":
            return cls(
                dino_dim=384 if dino_dim is None else dino_dim,
                encoder_widths=(64, 128, 256, 512),
                encoder_blocks=(1, 1, 1, 1),
                psi_groups=32,
                decoder_widths=(256, 128, 64, 32),
                spade_hidden=64,
                head_width=32,
                separable=False,
            )
        raise ValueError(f"unknown GeoSemTransNet preset {size!r}; expected 'lite' or 'full'")


def _conv3x3(c_in: int, c_out: int, *, separable: bool) -> nn.Module:
    if separable:
        return nn.Sequential(nn.Conv2d(c_in, c_in, 3, padding=1, groups=c_in), nn.Conv2d(c_in, c_out, 1))
    return nn.Conv2d(c_in, c_out, 3, padding=1)


class _EncoderStage(nn.Module):
    """A strided 3x3 conv, then residual blocks; BatchNorm + LeakyReLU."""

    def __init__(self, c_in: int, c_out: int, blocks: int, *, separable: bool) -> None:
        super().__init__()
        self.down = nn.Sequential(
            nn.Conv2d(c_in, c_out, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.LeakyReLU(0.2)
        )
        self.blocks = nn.ModuleList(
            nn.Sequential(_conv3x3(c_out, c_out, separable=separable), nn.BatchNorm2d(c_out)) for _ in range(blocks)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.down(x)
        for block in self.blocks:
            x = F.leaky_relu(x + block(x), 0.2)
        return x


class TextureEncoder(nn.Module):
    """``E_tex``: ``I_src`` (B, 5, H, W) -> features at strides 2, 4, 8, 16 (the last is ``F_tex``)."""

    def __init__(self, widths: tuple[int, ...], blocks: tuple[int, ...], *, separable: bool = True) -> None:
        super().__init__()
        if len(widths) != 4 or len(blocks) != 4:
            raise ValueError(f"E_tex has four stages; got widths={widths}, blocks={blocks}")
        c_ins = (SRC_CHANNELS, *widths[:-1])
        self.stages = nn.ModuleList(
            _EncoderStage(c_in, c_out, depth, separable=separable) for c_in, c_out, depth in zip(c_ins, widths, blocks)
        )

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        return stage_outputs(self.stages, x)


class SemanticAdapter(nn.Module):
    """``psi``: frozen DINO features into the encoder space, a 1x1 conv and GroupNorm (Sec. 3.5)."""

    def __init__(self, dino_dim: int, out_channels: int, *, groups: int = 8) -> None:
        super().__init__()
        self.proj = nn.Conv2d(dino_dim, out_channels, 1)
        self.norm = nn.GroupNorm(groups, out_channels)

    def forward(self, patch: torch.Tensor) -> torch.Tensor:
        return self.norm(self.proj(patch))


def resize_condition(cond: torch.Tensor, size: tuple[int, int], mode: str) -> torch.Tensor:
    """``P`` (B, C, H, W) on a (h, w) grid; a no-op when it is already there."""
    if tuple(cond.shape[-2:]) == tuple(size):
        return cond
    kwargs = {"align_corners": False} if mode == "bilinear" else {}
    return F.interpolate(cond, size=tuple(size), mode=mode, **kwargs)


class SPADE(nn.Module):
    """Spatially-adaptive normalisation, Eq. (15), with ``gamma`` written as ``1 + gamma``:

    ``h' = (1 + gamma(P)) * (h - mu_c) / sigma_c + beta(P)``,

    where ``mu_c, sigma_c`` come from a parameter-free BatchNorm (per channel over batch and space)
    or InstanceNorm (per channel and image), and ``gamma, beta`` from a two-layer MLP on ``P``
    resized to ``h``'s grid: a shared activation, then one 1x1 conv each.
    """

    def __init__(
        self,
        channels: int,
        cond_channels: int = COND_CHANNELS,
        *,
        hidden: int = 16,
        kernel_size: int = 3,
        norm: str = "batch",
        resize: str = "area",
    ) -> None:
        super().__init__()
        if norm == "batch":
            self.norm: nn.Module = nn.BatchNorm2d(channels, affine=False)
        elif norm == "instance":
            self.norm = nn.InstanceNorm2d(channels, affine=False)
        else:
            raise ValueError(f"param_free_norm must be 'batch' or 'instance', got {norm!r}")
        if resize not in ("area", "nearest", "bilinear"):
            raise ValueError(f"cond_resize must be 'area', 'nearest' or 'bilinear', got {resize!r}")
        self.resize = resize
        self.shared = nn.Sequential(nn.Conv2d(cond_channels, hidden, kernel_size, padding=kernel_size // 2), nn.ReLU())
        self.gamma = nn.Conv2d(hidden, channels, 1)
        self.beta = nn.Conv2d(hidden, channels, 1)

    def modulation(self, cond: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """``(gamma, beta)``, each (B, channels, *size), from ``cond`` (B, cond_channels, H, W)."""
        shared = self.shared(resize_condition(cond, size, self.resize))
        return self.gamma(shared), self.beta(shared)

    def forward(self, h: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.modulation(cond, h.shape[-2:])
        return torch.addcmul(beta, self.norm(h), 1 + gamma)


class SPADEResBlock(nn.Module):
    """SPADE's residual block: two (SPADE, LeakyReLU, 3x3 conv) steps and a shortcut.

    The shortcut is a plain 1x1 conv when the width changes (SPADE's own puts a SPADE there too; one
    less modulation per block keeps the lite decoder within the CPU budget).
    """

    def __init__(
        self, c_in: int, c_out: int, *, hidden: int, kernel_size: int, norm: str, resize: str, separable: bool
    ) -> None:
        super().__init__()
        spade = dict(hidden=hidden, kernel_size=kernel_size, norm=norm, resize=resize)
        self.spade1 = SPADE(c_in, **spade)
        self.conv1 = _conv3x3(c_in, c_out, separable=separable)
        self.spade2 = SPADE(c_out, **spade)
        self.conv2 = _conv3x3(c_out, c_out, separable=separable)
        self.shortcut = nn.Identity() if c_in == c_out else nn.Conv2d(c_in, c_out, 1, bias=False)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        dx = self.conv1(F.leaky_relu(self.spade1(x, cond), 0.2))
        dx = self.conv2(F.leaky_relu(self.spade2(dx, cond), 0.2))
        return self.shortcut(x) + dx


class _Fusion(nn.Module):
    """Upsample ``x`` to the skip's grid, concatenate, 1x1 conv, LeakyReLU; the conv is written as one
    conv per input, summed, which is the same map without the concatenated copy.

    With ``skip_stride=2`` the skip stays at twice ``x``'s resolution and is read through a 2x2
    stride-2 conv, i.e. a 1x1 conv on its 2x2 pixel blocks (pixel unshuffle).
    """

    def __init__(self, c_x: int, c_skip: int, c_out: int, *, skip_stride: int = 1) -> None:
        super().__init__()
        self.skip_stride = skip_stride
        self.from_x = nn.Conv2d(c_x, c_out, 1)
        self.from_skip = nn.Conv2d(c_skip, c_out, skip_stride, stride=skip_stride, bias=False)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        size = tuple(n // self.skip_stride for n in skip.shape[-2:])
        if tuple(x.shape[-2:]) != size:
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
        return F.leaky_relu(self.from_x(x) + self.from_skip(skip.to(x.dtype)), 0.2)


class GeoSemTransNet(nn.Module):
    """GeoSemTransNet (Sec. 3.5): texture inputs + geometric priors + DINO features -> opaque RGB."""

    def __init__(self, config: GeoSemTransNetConfig) -> None:
        super().__init__()
        self.config = config
        enc, dec = tuple(config.encoder_widths), tuple(config.decoder_widths)
        if len(dec) != 4:
            raise ValueError(f"GeoSemTransNet decodes four stages; got decoder_widths={dec}")
        self.encoder = TextureEncoder(enc, tuple(config.encoder_blocks), separable=config.separable)
        self.psi = SemanticAdapter(config.dino_dim, enc[3], groups=config.psi_groups)
        spade = dict(
            hidden=config.spade_hidden,
            kernel_size=config.spade_kernel,
            norm=config.param_free_norm,
            resize=config.cond_resize,
            separable=config.separable,
        )
        # Each fusion already maps to the next stage's width, so only the first block changes width.
        c_ins = (enc[3], *dec[1:])
        self.decoder = nn.ModuleList(SPADEResBlock(c_in, c_out, **spade) for c_in, c_out in zip(c_ins, dec))
        # Skips after each x2 upsampling: E_tex at strides 8, 4, 2. The last x2 is a pixel shuffle: I_src's
        # 2x2 pixel blocks join at stride 2 and the head predicts each block's 4 pixels, so no conv runs
        # at full resolution (the CPU budget) while every input pixel still reaches the output.
        skips = (enc[2], enc[1], enc[0], SRC_CHANNELS)
        outs = (*dec[1:], config.head_width)
        strides = (1, 1, 1, 2)
        self.fusion = nn.ModuleList(_Fusion(c, s, o, skip_stride=k) for c, s, o, k in zip(dec, skips, outs, strides))
        self.head = nn.Conv2d(config.head_width, 3 * 4, 3, padding=1)

    def forward(
        self,
        rgb: torch.Tensor,
        foreground: torch.Tensor,
        alpha: torch.Tensor,
        normal: torch.Tensor,
        mask: torch.Tensor,
        dino: DinoFeatures,
    ) -> torch.Tensor:
        """Synthesise the opaque texture.

        Args:
            rgb: (B, 3, H, W) in [0, 1]; H and W multiples of 16 (the pipeline uses multiples of 32).
            foreground: (B, 1, H, W) grey foreground F from TransDecomp.
            alpha: (B, 1, H, W) alpha matte from TransDecomp.
            normal: (B, 3, H, W) unit normals from DAF-Net (OpenCV camera frame; 0 outside the mask).
            mask: (B, 1, H, W) binary mask from TransDINO.
            dino: frozen features of ``rgb``; ``dino.patch`` is (B, dino_dim, H/16, W/16).

        Returns:
            (B, 3, H, W) float32 textured RGB in [0, 1], for the whole image (the pipeline keeps
            the input outside the mask).
        """
        h, w = rgb.shape[-2:]
        if h % PATCH_SIZE or w % PATCH_SIZE:
            raise ValueError(f"GeoSemTransNet needs H and W divisible by {PATCH_SIZE}; got {h}x{w}")
        if dino.dim != self.config.dino_dim:
            raise ValueError(f"GeoSemTransNet expects DINO dim {self.config.dino_dim}, got {dino.dim}")
        src = torch.cat([rgb, foreground, alpha], dim=1)
        cond = torch.cat([normal, mask, foreground * alpha], dim=1)  # P = {N, M, I_fg}
        feats = self.encoder(src)
        sem = self.psi(dino.patch)
        if sem.shape[-2:] != feats[3].shape[-2:]:
            raise ValueError(f"DINO grid {tuple(sem.shape[-2:])} does not match E_tex {tuple(feats[3].shape[-2:])}")
        x = feats[3] + sem  # Z
        skips = (feats[2], feats[1], feats[0], src)
        for block, fuse, skip, cond_l in zip(self.decoder, self.fusion, skips, self._pyramid(cond, feats)):
            x = fuse(block(x, cond_l), skip)
        return torch.sigmoid(F.pixel_shuffle(self.head(x), 2).float())

    def _pyramid(self, cond: torch.Tensor, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        """``P`` on the decoder's grids (strides 16, 8, 4, 2), resized once each, finest first: for
        ``area`` halving the previous level is exact and reads the full-size ``P`` only once."""
        levels, current = [], cond
        for feat in feats:
            current = resize_condition(current, feat.shape[-2:], self.config.cond_resize)
            levels.append(current)
        return levels[::-1]
