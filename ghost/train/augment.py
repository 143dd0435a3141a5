"""Batch augmentation on cached tensors: random crop + resize, flip, colour jitter, K kept consistent.

Works on a dict of (B, C, H, W) tensors already decoded to float. Colours are resized bilinearly,
depth, masks and normals by nearest neighbour (no depth is invented across an edge). K follows the
pixels: a crop moves (cx, cy), the resize scales the focal lengths, a flip negates normal x.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

from ghost.data.sample import COLOUR_FIELDS

NEAREST_FIELDS = ("mask", "normals", "depth", "background_depth", "raw_depth")


def resize_batch(batch: dict[str, torch.Tensor], size: tuple[int, int]) -> dict[str, torch.Tensor]:
    h, w = next(v for k, v in batch.items() if k != "K").shape[-2:]
    out = {}
    for key, value in batch.items():
        if key == "K":
            K = value.clone()
            K[:, 0] *= size[1] / w
            K[:, 1] *= size[0] / h
            out[key] = K
        elif (h, w) == tuple(size):
            out[key] = value
        elif key in COLOUR_FIELDS:
            out[key] = F.interpolate(value, size=size, mode="area" if size[0] < h else "bilinear")
        else:
            out[key] = F.interpolate(value, size=size, mode="nearest")
    return out


def augment_batch(
    batch: dict[str, torch.Tensor],
    size: tuple[int, int],
    generator: torch.Generator,
    *,
    min_crop: float = 1.0,
    flip: bool = True,
    jitter: float = 0.15,
) -> dict[str, torch.Tensor]:
    """Each item cropped to a random window (side in [min_crop, 1] of the image, same aspect as
    ``size``), resized to ``size``, flipped with probability 1/2 and colour-jittered alike across
    the colour fields (so I = alpha F + (1 - alpha) B still holds between rgb and background)."""
    n = next(v for k, v in batch.items() if k != "K").shape[0]
    h, w = next(v for k, v in batch.items() if k != "K").shape[-2:]
    items = []
    for i in range(n):
        item = {k: v[i : i + 1] for k, v in batch.items()}
        r = torch.rand(6, generator=generator).tolist()
        if min_crop < 1.0:
            side = min_crop + (1 - min_crop) * r[0]
            ch = int(round(min(h, w * size[0] / size[1]) * side))
            cw = int(round(min(w, h * size[1] / size[0]) * side))
            top, left = int(r[1] * (h - ch + 1)), int(r[2] * (w - cw + 1))
            top, left = min(top, h - ch), min(left, w - cw)
            for k, v in item.items():
                if k == "K":
                    K = v.clone()
                    K[:, 0, 2] -= left
                    K[:, 1, 2] -= top
                    item[k] = K
                else:
                    item[k] = v[..., top : top + ch, left : left + cw]
        item = resize_batch(item, size)
        if flip and r[3] < 0.5:
            for k, v in item.items():
                if k == "K":
                    K = v.clone()
                    K[:, 0, 2] = size[1] - 1 - K[:, 0, 2]
                    item[k] = K
                else:
                    v = v.flip(-1)
                    if k == "normals":
                        v = v * torch.tensor([-1.0, 1.0, 1.0]).view(1, 3, 1, 1)
                    item[k] = v
        if jitter > 0:
            gain = 1 + jitter * (2 * r[4] - 1)
            contrast = 1 + jitter * (2 * r[5] - 1)
            for k in COLOUR_FIELDS:
                if k in item:
                    item[k] = (((item[k] - 0.5) * contrast + 0.5) * gain).clamp(0, 1)
        items.append(item)
    return {k: torch.cat([it[k] for it in items]) for k in batch}


def gaussian_blur(images: torch.Tensor, sigma: float) -> torch.Tensor:
    """(B, C, H, W) images blurred by a Gaussian of ``sigma`` pixels (separable, reflected borders)."""
    if sigma <= 0:
        return images
    radius = max(1, int(3 * sigma + 0.5))
    taps = torch.arange(-radius, radius + 1, dtype=images.dtype)
    kernel = torch.exp(-0.5 * (taps / sigma) ** 2)
    kernel = kernel / kernel.sum()
    c = images.shape[1]
    x = F.pad(images, (radius, radius, radius, radius), mode="reflect")
    x = F.conv2d(x, kernel.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    return F.conv2d(x, kernel.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)


def random_blur(images: torch.Tensor, generator: torch.Generator, max_sigma: float) -> torch.Tensor:
    """Each image blurred by its own sigma, drawn uniformly from [0, ``max_sigma``] pixels.

    Why: path-traced glass is noisier than the diffuse table at synth-v1's 40 samples per pixel, and
    a network trained on such renders learns to read that noise as glass (the shipped TransDINO finds
    71 % of the glass pixels of 60 val frames, instead of 93 %, once they are blurred by 0.7 px). A real
    photo has no such noise. Blurring each training frame by a random amount takes the cue away.
    """
    if max_sigma <= 0:
        return images
    sigmas = (torch.rand(images.shape[0], generator=generator) * max_sigma).tolist()
    return torch.cat([gaussian_blur(image[None], sigma) for image, sigma in zip(images, sigmas)])
