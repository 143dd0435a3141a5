"""FrameDataset: a lazy sequence of Samples; frame names are listed up front, pixels read on access."""

from __future__ import annotations

import copy
from collections.abc import Sequence
from pathlib import Path
from typing import overload

from ghost.data.sample import Sample


class FrameDataset(Sequence[Sample]):
    """Base of every reader: ``names`` is the frame list, ``load(name)`` reads one frame from disk.

    Indexing with an int loads that frame; slicing returns a dataset over fewer frames without
    loading any. ``layout`` names the on-disk layout ("cleargrasp-real", "synth-v1", ...).
    """

    layout: str = "frames"

    def __init__(self, root: str | Path, names: Sequence[str]) -> None:
        self.root = Path(root)
        self.names = list(names)

    def load(self, name: str) -> Sample:
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self.names)

    @overload
    def __getitem__(self, index: int) -> Sample: ...
    @overload
    def __getitem__(self, index: slice) -> FrameDataset: ...
    def __getitem__(self, index: int | slice) -> Sample | FrameDataset:
        if isinstance(index, slice):
            view = copy.copy(self)
            view.names = self.names[index]
            return view
        return self.load(self.names[index])

    def by_name(self, name: str) -> Sample:
        if name not in self.names:
            raise KeyError(f"no frame {name!r} in {self.root}")
        return self.load(name)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.root)!r}, {len(self)} frames)"
