"""open_dataset: recognise a dataset's layout on disk and return a lazy sequence of its Samples."""

from __future__ import annotations

from pathlib import Path

from ghost.data.base import FrameDataset
from ghost.data.cleargrasp import ClearGraspReal, ClearGraspSynthetic
from ghost.data.clearpose import ClearPose
from ghost.data.folder import ImageFolder
from ghost.data.sample import Sample
from ghost.data.synth import SynthV1
from ghost.data.trans10k import Trans10K

# Most specific first: synth-v1 is ClearGrasp synthetic plus folders, so it is tried before it; a
# ClearPose scene is a folder of images, so it is tried before the plain image folder.
READERS: tuple[type[FrameDataset], ...] = (
    ClearGraspReal,
    SynthV1,
    ClearGraspSynthetic,
    ClearPose,
    Trans10K,
    ImageFolder,
)
SEARCH_DEPTH = 2  # e.g. cleargrasp-sample/synthetic-val/<object>/rgb-imgs


def open_dataset(path: str | Path, *, every: int = 1) -> FrameDataset:
    """The frames under ``path``, in one of these layouts (tried in this order):

    * ClearGrasp real (a folder with ``camera_intrinsics.yaml`` / ``*-transparent-rgb-img.jpg``);
    * synth-v1 (``rgb-imgs/`` plus ``background-imgs/``, ``opaque-rgb-imgs/`` or ``background-depth-imgs/``);
    * ClearGrasp synthetic (``rgb-imgs/`` and its sibling folders);
    * ClearPose (the dataset, a ``set<k>/`` or a ``scene<m>/`` with ``metadata.mat``; see ``clearpose.py``);
    * a Trans10K-v2 split (``images/`` and ``masks_12/``; see ``trans10k.py``);
    * a plain folder of images, or a single image file (no ground truth);
    * a folder whose sub-folders (up to two levels down) are any of these, e.g. ``synth-v1`` with its
      splits or ClearGrasp's ``synthetic-val`` with one folder per object: their frames are
      concatenated and named ``<sub-folder>/<frame>``.

    ``every=n`` keeps, in each ClearPose scene, the frames whose number is a multiple of n (the
    paper's sparse views: 500); the default keeps all. Other layouts have no frame numbers to
    sample, so ``every`` != 1 on a dataset without ClearPose scenes raises ValueError.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such dataset: {path}")
    if not isinstance(every, int) or every < 1:
        raise ValueError(f"every must be a whole number of frames >= 1, got {every!r}")
    dataset = _open(path, SEARCH_DEPTH, every)
    if dataset is None or len(dataset) == 0:
        raise ValueError(
            f"no frames found in {path}: expected a ClearGrasp real or synthetic folder, a synth-v1 split, "
            "ClearPose scenes, a Trans10K-v2 split or a folder of images"
        )
    if every != 1 and not _holds(dataset, ClearPose):
        raise ValueError(f"every={every} samples ClearPose scenes, but {path} holds none ({dataset.layout})")
    return dataset


def _open(path: Path, depth: int, every: int) -> FrameDataset | None:
    for reader in READERS:
        if reader.detect(path):
            return ClearPose(path, every=every) if reader is ClearPose else reader(path)
    if depth == 0 or not path.is_dir():
        return None
    children = {}
    for child in sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith(".")):
        found = _open(child, depth - 1, every)
        if found is not None and len(found):
            children[child.name] = found
    return ConcatDataset(path, children) if children else None


def _holds(dataset: FrameDataset, reader: type[FrameDataset]) -> bool:
    parts = getattr(dataset, "parts", {})
    return isinstance(dataset, reader) or any(_holds(part, reader) for part in parts.values())


class ConcatDataset(FrameDataset):
    """Several datasets under one root; frame ``a/b`` is frame ``b`` of the sub-dataset ``a``."""

    layout = "collection"

    def __init__(self, root: Path, parts: dict[str, FrameDataset]) -> None:
        super().__init__(root, [f"{key}/{name}" for key, part in parts.items() for name in part.names])
        self.parts = parts

    def load(self, name: str) -> Sample:
        key, _, rest = name.partition("/")
        return self.parts[key].load(rest).replace(name=name)
