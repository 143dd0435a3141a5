"""Dataset readers: every layout becomes a lazy sequence of ``Sample`` records (see ``sample.py``)."""

from ghost.data.base import FrameDataset
from ghost.data.cleargrasp import ClearGraspReal, ClearGraspSynthetic
from ghost.data.clearpose import ClearPose
from ghost.data.folder import ImageFolder
from ghost.data.io import read_cleargrasp_normals, read_depth, read_exr, read_image, read_mask
from ghost.data.layout import ConcatDataset, open_dataset
from ghost.data.sample import Sample
from ghost.data.synth import SynthV1
from ghost.data.trans10k import Trans10K, read_class_map

__all__ = [
    "ClearGraspReal",
    "ClearGraspSynthetic",
    "ClearPose",
    "ConcatDataset",
    "FrameDataset",
    "ImageFolder",
    "Sample",
    "SynthV1",
    "Trans10K",
    "open_dataset",
    "read_class_map",
    "read_cleargrasp_normals",
    "read_depth",
    "read_exr",
    "read_image",
    "read_mask",
]
