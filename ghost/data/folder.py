"""Reader for a plain folder of images (no ground truth): every image file directly inside it.

A photo whose EXIF gives its focal length in 35 mm equivalent gets the K that implies
(``geometry.intrinsics_from_35mm``), so that metric depth models see its camera; others have no K.
"""

from __future__ import annotations

from pathlib import Path

from ghost import geometry
from ghost.data.base import FrameDataset
from ghost.data.io import IMAGE_SUFFIXES, read_exif_focal_35mm, read_image
from ghost.data.sample import Sample


class ImageFolder(FrameDataset):
    """Images in a folder (or one image file), named by their file stem; ``rgb`` is set, and ``K``
    where the file's EXIF gives a focal length."""

    layout = "image-folder"

    def __init__(self, root: str | Path) -> None:
        root = Path(root)
        files = [root] if root.is_file() else sorted(p for p in root.iterdir() if is_image(p))
        stems = [p.stem for p in files]
        if len(set(stems)) < len(stems):  # a.jpg and a.png would share a frame name
            raise ValueError(f"{root} holds several images with the same name stem: {sorted(stems)}")
        super().__init__(root if root.is_dir() else root.parent, stems)
        self._files = {p.stem: p for p in files}

    @staticmethod
    def detect(root: Path) -> bool:
        return is_image(root) or (root.is_dir() and any(is_image(p) for p in root.iterdir()))

    def load(self, name: str) -> Sample:
        rgb = read_image(self._files[name])
        focal = read_exif_focal_35mm(self._files[name])
        K = None if focal is None else geometry.intrinsics_from_35mm(rgb.shape[1], rgb.shape[0], focal)
        return Sample(name=name, rgb=rgb, K=K)


def is_image(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES and not path.name.startswith(".")
