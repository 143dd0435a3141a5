"""Reader for Trans10K-v2 (Xie et al., "Segmenting transparent object in the wild with transformer",
IJCAI 2021): photos of transparent things, each pixel labelled with one of 11 classes or background.

Published layout (https://github.com/xieenze/Trans2Seg, README "Data Preparation"; the data is on the
Google Drive and Baidu links there), one folder per split (train, validation, test):

    <split>/images/<name>.jpg          rgb
    <split>/masks_12/<name>_mask.png   the class of each pixel, 0-11 (``CLASSES``)

The official loader (segmentron/data/dataloader/transparent11.py) pairs the two by name and takes
each mask pixel's value as its class index: the masks are index images (a palette or grey PNG),
so the index is read here, not the palette colour that OpenCV would return. A mask stored as colours
(an RGB PNG) is decoded through the official palette (``PALETTE``, segmentron/utils/visualize.py).

``mask`` is the paper's binary "transparent" mask: every class but background. The 12-class map
stays available as ``Trans10K.class_map(name)`` or ``read_class_map(path)``. There is no depth and
no K. Every image needs its mask: a missing one raises FileNotFoundError with its path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from ghost.data.base import FrameDataset
from ghost.data.io import read_image
from ghost.data.sample import Sample

# The official loader's names, by class index ("Glass Bow" there is the paper's glass bowl).
CLASSES = (
    "Background",
    "Shelf",
    "Jar or Tank",
    "Freezer",
    "Window",
    "Glass Door",
    "Eyeglass",
    "Cup",
    "Floor Glass",
    "Glass Bowl",
    "Water Bottle",
    "Storage Box",
)
# The official visualiser's colour of each class (RGB), by class index.
PALETTE = (
    (0, 0, 0),
    (120, 120, 70),
    (235, 255, 7),
    (6, 230, 230),
    (204, 255, 4),
    (120, 120, 120),
    (140, 140, 140),
    (255, 51, 7),
    (224, 5, 255),
    (204, 5, 255),
    (150, 5, 61),
    (4, 250, 7),
)
MASK_FOLDER = "masks_12"
MASK_SUFFIX = "_mask.png"


class Trans10K(FrameDataset):
    """A split of Trans10K-v2 (see the module docstring): ``rgb`` and ``mask`` only."""

    layout = "trans10k-v2"
    classes = CLASSES

    def __init__(self, root: str | Path) -> None:
        root = Path(root)
        super().__init__(root, sorted(p.stem for p in (root / "images").glob("*.jpg")))

    @staticmethod
    def detect(root: Path) -> bool:
        return (root / "images").is_dir() and (root / MASK_FOLDER).is_dir()

    def load(self, name: str) -> Sample:
        return Sample(name=name, rgb=read_image(self.root / "images" / f"{name}.jpg"), mask=self.class_map(name) > 0)

    def class_map(self, name: str) -> np.ndarray:
        """Frame ``name``'s class index per pixel, uint8 (H, W) in 0-11 (names in ``CLASSES``)."""
        return read_class_map(self.root / MASK_FOLDER / f"{name}{MASK_SUFFIX}")


def read_class_map(path: str | Path) -> np.ndarray:
    """A Trans10K-v2 mask as uint8 (H, W) class indices: the pixel's index in a palette or grey PNG,
    its class in ``PALETTE`` in an RGB one. A value or colour outside the 12 classes raises ValueError."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        with Image.open(path) as image:
            mode, pixels = image.mode, np.asarray(image)
    except Exception as error:  # PIL's errors do not always name the file
        raise ValueError(f"cannot decode mask {path}: {error}") from error
    if mode in ("RGB", "RGBA"):
        return _classes_of_colours(pixels[..., :3], path)
    indices = pixels[..., 0] if pixels.ndim == 3 else pixels  # LA / PA: drop the alpha
    if indices.ndim != 2 or not np.issubdtype(indices.dtype, np.integer):
        raise ValueError(f"mask {path} ({mode}) is not an image of class indices")
    if indices.size and (indices.min() < 0 or indices.max() >= len(CLASSES)):
        bad = np.unique(indices[(indices < 0) | (indices >= len(CLASSES))])
        raise ValueError(f"mask {path} has values {bad.tolist()[:8]} outside the {len(CLASSES)} classes")
    return indices.astype(np.uint8)


def _classes_of_colours(rgb: np.ndarray, path: Path) -> np.ndarray:
    classes = np.full(rgb.shape[:2], 255, np.uint8)
    for index, colour in enumerate(PALETTE):
        classes[np.all(rgb == colour, axis=2)] = index
    if (classes == 255).any():
        bad = np.unique(rgb[classes == 255], axis=0)
        raise ValueError(f"mask {path} has colours {bad.tolist()[:4]} outside the Trans10K-v2 palette")
    return classes
