"""Blocks shared by more than one GHOST network.

Only what two networks genuinely share lives here; a block that one network names in the paper
lives in that network's file.
"""

from __future__ import annotations

import torch
from torch import nn


def sincos_position_embedding_2d(
    height: int,
    width: int,
    dim: int,
    *,
    temperature: float = 10000.0,
    device: torch.device | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Fixed 2D sine-cosine position embedding for a ``height x width`` token grid (row-major).

    A quarter of the channels encode the row with sines, a quarter with cosines, and the same
    for the column (the MAE / ViT-22B recipe). Being a function of the grid size rather than a
    learned table, it needs no interpolation when the image is not 256 x 256 (e.g. 256 x 192).

    Args:
        height: rows of the token grid.
        width: columns of the token grid.
        dim: embedding size; must be divisible by 4.

    Returns:
        (height * width, dim) tensor, token ``i * width + j`` encodes position (i, j).
    """
    if dim % 4:
        raise ValueError(f"sincos_position_embedding_2d needs dim divisible by 4, got {dim}")
    quarter = dim // 4
    omega = torch.arange(quarter, device=device, dtype=torch.float32) / quarter
    omega = 1.0 / temperature**omega  # (quarter,)
    rows = torch.arange(height, device=device, dtype=torch.float32)
    cols = torch.arange(width, device=device, dtype=torch.float32)
    grid_y, grid_x = torch.meshgrid(rows, cols, indexing="ij")
    angle_y = grid_y.reshape(-1, 1) * omega  # (h*w, quarter)
    angle_x = grid_x.reshape(-1, 1) * omega
    embedding = torch.cat([angle_y.sin(), angle_y.cos(), angle_x.sin(), angle_x.cos()], dim=1)
    return embedding.to(dtype)


def conv_bn_relu(c_in: int, c_out: int, kernel: int = 3, stride: int = 1, groups: int = 1) -> nn.Sequential:
    """A same-padded convolution (no bias), BatchNorm and ReLU."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, groups=groups, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


def unit_vectors(raw: torch.Tensor, *, eps: float, fallback: tuple[float, float, float] | None = None) -> torch.Tensor:
    """(B, 3, H, W) -> unit vectors along the channel axis, ``raw / max(|raw|, eps)``; where
    ``|raw| <= eps`` the ``fallback`` direction when one is given (else the tiny vector stays tiny).

    Written out: torch's ``normalize``, a reduction over a 3-element channel axis, is several times
    slower on CPU at photo sizes.
    """
    x, y, z = raw.unbind(dim=1)
    norm = (x * x + y * y + z * z).sqrt().unsqueeze(1)
    unit = raw / norm.clamp_min(eps)
    if fallback is None:
        return unit
    return torch.where(norm > eps, unit, raw.new_tensor(fallback).view(1, 3, 1, 1).expand_as(raw))


def stage_outputs(stages: nn.ModuleList, x: torch.Tensor) -> list[torch.Tensor]:
    """Run an encoder's stages in turn and keep each one's output (its skip features), finest first."""
    features = []
    for stage in stages:
        x = stage(x)
        features.append(x)
    return features
