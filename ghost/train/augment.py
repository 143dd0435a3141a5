"""Batch augmentation on cached tensors: random crop + resize, flip, colour jitter, K kept consistent;
and the render-to-photo steps (denoising the renders once, grain and a camera model on every pixel).

Works on a dict of (B, C, H, W) tensors already decoded to float. Colours are resized bilinearly,
depth, masks and normals by nearest neighbour (no depth is invented across an edge). K follows the
pixels: a crop moves (cx, cy), the resize scales the focal lengths, a flip negates normal x.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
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


def pad_rows(batch: dict[str, torch.Tensor], height: int) -> dict[str, torch.Tensor]:
    """Every field filled at the bottom up to ``height`` rows: the colour fields repeat their last
    row (as mono-lite's adapter pads a photo), the others get zeros (depth 0 is invalid, so no loss
    falls there). ``K`` is unchanged: the image keeps its top-left corner."""
    out = {}
    for key, value in batch.items():
        pad = height - value.shape[-2] if key != "K" else 0
        if pad <= 0:
            out[key] = value
        elif key in COLOUR_FIELDS:
            out[key] = F.pad(value, (0, 0, 0, pad), mode="replicate")
        else:
            out[key] = F.pad(value, (0, 0, 0, pad))
    return out


@dataclass
class TrainBatch:
    """A batch of training frames as (B, C, h, w) tensors at the training size (``K`` (B, 3, 3)), the
    record every task's loss and validation read; a field the data does not have is None."""

    rgb: torch.Tensor | None = None
    mask: torch.Tensor | None = None
    normals: torch.Tensor | None = None
    background: torch.Tensor | None = None
    opaque_rgb: torch.Tensor | None = None
    depth: torch.Tensor | None = None
    K: torch.Tensor | None = None

    @classmethod
    def of(cls, fields: dict[str, torch.Tensor]) -> TrainBatch:
        """The record of :func:`augment_batch`'s (or :func:`resize_batch`'s) fields."""
        return cls(**{f.name: fields[f.name] for f in dataclasses.fields(cls) if f.name in fields})

    def __getitem__(self, items: slice) -> TrainBatch:
        """The frames ``items`` of every field (a batch of validation frames)."""
        return self._map(lambda tensor: tensor[items])

    def to(self, device: torch.device) -> TrainBatch:
        """Every field on ``device`` (where the networks train)."""
        return self._map(lambda tensor: tensor.to(device))

    def _map(self, change) -> TrainBatch:
        """A batch with ``change`` applied to every field the data has."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return TrainBatch(**{name: None if v is None else change(v) for name, v in values.items()})


def augment_batch(
    batch: dict[str, torch.Tensor],
    size: tuple[int, int],
    generator: torch.Generator,
    *,
    min_crop: float = 1.0,
    flip: bool = True,
    jitter: float = 0.15,
    max_aspect: float | None = None,
    letterbox: bool = False,
) -> dict[str, torch.Tensor]:
    """Each item cropped to a random window (side in [min_crop, 1] of the image, same aspect as
    ``size``), resized to ``size``, flipped with probability 1/2 and colour-jittered alike across
    the colour fields (so I = alpha F + (1 - alpha) B still holds between rgb and background).

    ``max_aspect`` (width / height, e.g. 16 / 9) draws each crop's aspect uniformly between
    ``size``'s and it, so the resize squeezes the crop horizontally: what a 1280x720 photo goes
    through when the pipeline resizes it to its 4:3 model size.

    ``letterbox`` keeps each crop's aspect instead: it is resized to ``size``'s width and its
    bottom rows are filled up to ``size``'s height (:func:`pad_rows`), which is how mono-lite's
    adapter runs a photo wider than 4:3."""
    n = next(v for k, v in batch.items() if k != "K").shape[0]
    h, w = next(v for k, v in batch.items() if k != "K").shape[-2:]
    items = []
    for i in range(n):
        item = {k: v[i : i + 1] for k, v in batch.items()}
        r = torch.rand(7, generator=generator).tolist()
        aspect = size[1] / size[0]
        if max_aspect is not None:
            aspect += (max_aspect - aspect) * r[6]
        if min_crop < 1.0 or max_aspect is not None:
            side = min_crop + (1 - min_crop) * r[0]
            ch = int(round(min(h, w / aspect) * side))
            cw = int(round(min(w, h * aspect) * side))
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
        if letterbox:
            item_h, item_w = next(v for k, v in item.items() if k != "K").shape[-2:]
            rows = min(size[0], max(1, int(round(item_h * size[1] / item_w))))
            item = pad_rows(resize_batch(item, (rows, size[1])), size[0])
        else:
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


def denoise_renders(colours: torch.Tensor, strength: float) -> torch.Tensor:
    """(N, 3, H, W) uint8 renders with their Monte Carlo grain removed by non-local means.

    Path-traced glass is noisier than the diffuse surfaces around it; OpenCV's
    ``fastNlMeansDenoisingColored`` (filter strength ``strength`` in 8-bit levels, for luminance
    and colour alike) takes most of that grain out before :func:`simulate_camera` adds noise that is
    the same on every pixel. About 0.1 s a 256x192 frame, so it is done once per training run.
    """
    import cv2

    h = float(strength)
    frames = colours.permute(0, 2, 3, 1).contiguous().numpy()
    out = np.stack([cv2.fastNlMeansDenoisingColored(np.ascontiguousarray(f), None, h, h, 5, 15) for f in frames])
    return torch.from_numpy(out).permute(0, 3, 1, 2).contiguous()


def grain_bank(
    raw: torch.Tensor, denoised: torch.Tensor, masks: torch.Tensor, generator: torch.Generator, size: int = 1 << 20
) -> torch.Tensor:
    """(size, 3) int16 samples of the Monte Carlo grain the denoiser took out of the glass.

    ``raw`` and ``denoised`` are (N, 3, H, W) uint8 renders, ``masks`` (N, 1, H, W) their glass. The
    grain is ``raw - denoised`` at glass pixels, where path tracing is noisiest; at most ``size``
    pixels are drawn, uniformly over the frames' glass.
    """
    residual = raw.to(torch.int16) - denoised.to(torch.int16)
    glass = residual.permute(0, 2, 3, 1)[masks[:, 0] > 0]
    if glass.shape[0] == 0:
        raise ValueError("no glass pixels to take Monte Carlo grain from")
    return glass[torch.randint(glass.shape[0], (min(size, glass.shape[0]),), generator=generator)]


def add_render_grain(images: torch.Tensor, generator: torch.Generator, bank: torch.Tensor, p: float) -> torch.Tensor:
    """(B, 3, H, W) images in [0, 1], each with probability ``p`` given Monte Carlo grain on every pixel.

    Why: denoising takes the grain out of the training frames, but renders that were not denoised
    (synth-v1 val, anyone's Mitsuba frames) have it, strongest on the glass, and a network that never
    saw grain reads it as texture (false blobs on a grainy table, glass missed behind grain). Grain
    drawn at random from the glass's own (:func:`grain_bank`) and added to every pixel alike, at a
    strength drawn from [0, 1] per frame, teaches the network that grain is no cue either way.
    """
    out = []
    for image in images:
        if torch.rand((), generator=generator).item() >= p:
            out.append(image[None])
            continue
        h, w = image.shape[-2:]
        picks = torch.randint(bank.shape[0], (h * w,), generator=generator)
        grain = bank[picks].T.reshape(3, h, w).float() / 255
        strength = torch.rand((), generator=generator).item()
        out.append((image + strength * grain).clamp(0, 1)[None])
    return torch.cat(out)


@dataclass(frozen=True)
class CameraModel:
    """What a real camera does to every pixel of a photo, drawn per frame (none of it in the paper).

    Each frame is blurred by a Gaussian of sigma in [0, ``max_blur``] px (optics, demosaicing), gets
    Poisson-Gaussian sensor noise of variance ``shot * x + read`` with ``shot`` in [0, ``max_shot``]
    and ``read`` in [0, ``max_read``] (x in [0, 1]), and is JPEG-compressed at a quality drawn from
    ``jpeg_quality``. Each step happens with probability ``p``. The defaults bracket an Intel
    RealSense D435's colour stream: about 1-4 grey levels of noise at mid-grey, quality 70-95 JPEGs.

    Auto white balance and auto exposure leave each photo's colours and brightness off by a gain that
    depends on the scene. With ``max_white_balance`` w > 0, every frame's red and blue channels are
    scaled by gains drawn in [1 - w, 1 + w] (green kept); with ``max_exposure`` e > 0, the whole frame
    by 2**u, u drawn in [-e, e] stops. Both come before the other steps. They are off by default, and
    off they draw no random numbers, so that the recipes in docs/experiments.md still reproduce.
    """

    max_blur: float = 1.0
    max_shot: float = 4e-4
    max_read: float = 1e-4
    jpeg_quality: tuple[int, int] = (60, 95)
    p: float = 0.8
    max_white_balance: float = 0.0
    max_exposure: float = 0.0


def simulate_camera(images: torch.Tensor, generator: torch.Generator, camera: CameraModel) -> torch.Tensor:
    """(B, 3, H, W) images in [0, 1], each passed through its own draw of ``camera``."""
    import cv2

    out = []
    for image in images:
        r = torch.rand(6, generator=generator).tolist()
        x = image[None]
        if camera.max_white_balance > 0 or camera.max_exposure > 0:
            x = _camera_gains(x, generator, camera)
        if r[0] < camera.p:
            x = gaussian_blur(x, r[1] * camera.max_blur)
        if r[2] < camera.p:
            variance = r[3] * camera.max_shot * x + torch.rand((), generator=generator) * camera.max_read
            x = (x + variance.sqrt() * torch.randn(x.shape, generator=generator)).clamp(0, 1)
        if r[4] < camera.p:
            lo, hi = camera.jpeg_quality
            bgr = np.ascontiguousarray((x[0].permute(1, 2, 0) * 255).round().to(torch.uint8).numpy()[..., ::-1])
            _, encoded = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(lo + (hi - lo) * r[5])])
            rgb = np.ascontiguousarray(cv2.imdecode(encoded, cv2.IMREAD_COLOR)[..., ::-1])
            x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255
        out.append(x)
    return torch.cat(out)


def _camera_gains(image: torch.Tensor, generator: torch.Generator, camera: CameraModel) -> torch.Tensor:
    """(1, 3, H, W) ``image`` times one draw of ``camera``'s white-balance and exposure gains."""
    red, blue, stops = (2 * torch.rand(3, generator=generator) - 1).tolist()
    w = camera.max_white_balance
    gains = torch.tensor([1 + w * red, 1.0, 1 + w * blue]) * 2 ** (camera.max_exposure * stops)
    return (image * gains.view(1, 3, 1, 1)).clamp(0, 1)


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
