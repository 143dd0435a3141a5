"""Reader for our synthetic layout (shared/data/synth-v1): ClearGrasp's synthetic layout plus three folders.

    background-imgs/NNNNNNNNN-background.jpg              background        the view without the glass
    opaque-rgb-imgs/NNNNNNNNN-opaque-rgb.jpg              opaque_rgb        the glass painted diffuse
    background-depth-imgs/NNNNNNNNN-background-depth.exr  background_depth  depth of that background

A split may lack any of the three folders; a folder that is there must hold every frame's file.
"""

from __future__ import annotations

from pathlib import Path

from ghost.data.cleargrasp import ClearGraspSynthetic
from ghost.data.io import read_depth, read_image
from ghost.data.sample import Sample

EXTRA = {
    "background": ("background-imgs", "background.jpg", read_image),
    "opaque_rgb": ("opaque-rgb-imgs", "opaque-rgb.jpg", read_image),
    "background_depth": ("background-depth-imgs", "background-depth.exr", read_depth),
}


class SynthV1(ClearGraspSynthetic):
    """A split of synth-v1 (train, val or train-env)."""

    layout = "synth-v1"

    @staticmethod
    def detect(root: Path) -> bool:
        return (root / "rgb-imgs").is_dir() and any((root / folder).is_dir() for folder, _, _ in EXTRA.values())

    def load(self, name: str) -> Sample:
        extra = {
            field: read(self.root / folder / f"{name}-{suffix}")
            for field, (folder, suffix, read) in EXTRA.items()
            if (self.root / folder).is_dir()
        }
        return super().load(name).replace(**extra)
