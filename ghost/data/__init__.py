"""Dataset readers: every layout becomes a lazy sequence of ``Sample`` records (see ``sample.py``)."""

from ghost.data.base import FrameDataset
from ghost.data.cleargrasp import ClearGraspReal, ClearGraspSynthetic
from ghost.data.folder import ImageFolder
from ghost.data.io import read_cleargrasp_normals, read_depth, read_exr, read_image, read_mask
from ghost.data.layout import ConcatDataset, open_dataset
from ghost.data.sample import Sample
from ghost.data.synth import SynthV1

__all__ = [
    "ClearGraspReal",
    "ClearGraspSynthetic",
    "ConcatDataset",
    "FrameDataset",
    "ImageFolder",
    "Sample",
    "SynthV1",
    "open_dataset",
    "read_cleargrasp_normals",
    "read_depth",
    "read_exr",
    "read_image",
    "read_mask",
]
