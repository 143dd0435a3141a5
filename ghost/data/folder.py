"""Reader for a plain folder of images (no ground truth): every image file directly inside it."""

from __future__ import annotations

from pathlib import Path

from ghost.data.base import FrameDataset
from ghost.data.io import IMAGE_SUFFIXES, read_image
from ghost.data.sample import Sample


class ImageFolder(FrameDataset):
    """Images in a folder (or one image file), named by their file stem; only ``rgb`` is set."""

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
        return Sample(name=name, rgb=read_image(self._files[name]))


def is_image(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES and not path.name.startswith(".")
