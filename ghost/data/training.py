"""TrainingDataset: Samples as torch tensors at a fixed size, with geometry-consistent augmentation.

Each item is a dict of the fields the sample has, plus ``name``:
    rgb, opaque_rgb, background   (3, H, W) float32 in [0, 1]
    normals                       (3, H, W) float32, OpenCV camera frame, 0 = invalid
    mask                          (1, H, W) float32 in {0, 1}
    depth, background_depth, raw_depth   (1, H, W) float32 metres, 0 = invalid
    K                             (3, 3) float32 for the (H, W) output
Augmentations move K and the normals with the pixels: a random crop shifts (cx, cy), the resize to
``size`` rescales K, a horizontal flip negates normal x and sets cx to W - 1 - cx. Colour jitter
(brightness, contrast) is applied identically to rgb, opaque_rgb and background, so that the
compositing relation I = alpha F + (1 - alpha) B still holds between them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ghost.data.sample import COLOUR_FIELDS, Sample


class TrainingDataset(torch.utils.data.Dataset):
    """Wraps a sequence of Samples (e.g. ``open_dataset(...)``) for a torch DataLoader.

    Args:
        samples: the frames; each is read when its item is requested.
        size: (H, W) of every item.
        augment: random crop, flip and colour jitter; False gives a plain resize (for validation).
        min_crop: smallest crop side as a fraction of the image side (1.0 = no cropping).
        flip_p: probability of a horizontal flip.
        jitter: maximum relative brightness and contrast change.
        seed: base seed; item i of epoch e uses the generator seeded with (seed, e, i) via ``set_epoch``.
    """

    def __init__(
        self,
        samples: Sequence[Sample],
        *,
        size: tuple[int, int] = (256, 256),
        augment: bool = True,
        min_crop: float = 0.7,
        flip_p: float = 0.5,
        jitter: float = 0.2,
        seed: int = 0,
    ) -> None:
        self.samples = samples
        self.size = size
        self.augment = augment
        self.min_crop = min_crop
        self.flip_p = flip_p
        self.jitter = jitter
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Draw different augmentations each epoch, reproducibly (DataLoader workers included)."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor | str]:
        sample = self.samples[index]
        if self.augment:
            sample = self._augment(sample, np.random.default_rng((self.seed, self.epoch, index)))
        else:
            sample = sample.resized(*self.size)
        return to_tensors(sample)

    def _augment(self, sample: Sample, rng: np.random.Generator) -> Sample:
        h, w = sample.size
        # Crop with the output's aspect ratio, so that the resize scales x and y alike.
        out_h, out_w = self.size
        side = rng.uniform(self.min_crop, 1.0)
        ch = int(round(min(h, w * out_h / out_w) * side))
        cw = int(round(min(w, h * out_w / out_h) * side))
        top, left = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        sample = sample.cropped(top, left, ch, cw).resized(out_h, out_w)
        if rng.random() < self.flip_p:
            sample = sample.flipped()
        if self.jitter > 0:
            gain, contrast = 1 + rng.uniform(-self.jitter, self.jitter, size=2)
            jittered = {
                f: np.clip(((getattr(sample, f) - 0.5) * contrast + 0.5) * gain, 0, 1).astype(np.float32)
                for f in COLOUR_FIELDS
                if getattr(sample, f) is not None
            }
            sample = sample.replace(**jittered)
        return sample


def to_tensors(sample: Sample) -> dict[str, torch.Tensor | str]:
    """A Sample's arrays as channel-first float32 tensors (see the module docstring)."""
    item: dict[str, torch.Tensor | str] = {"name": sample.name}
    for field, array in sample.fields().items():
        array = np.asarray(array, dtype=np.float32)
        if field != "K":
            array = array[None] if array.ndim == 2 else array.transpose(2, 0, 1)
        item[field] = torch.from_numpy(np.ascontiguousarray(array))
    return item
