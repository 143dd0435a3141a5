"""What one browser tab holds: its input, the switches it chose, its latest run, and what can be reused.

Records are frozen: a run reads one ``TabState.sample`` and one ``RunOptions`` and returns one
``RunResult``, so a tab that changes a switch while its run waits in the queue never sees a half-updated
result. Only ``TabState`` changes, always under its lock.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ghost.data import Sample
from ghost.layers import GhostLayers

IntrinsicsMode = Literal["auto", "frame", "model", "fov"]
# Depth alignment shown in the app: fitted outside the glass mask, to the ground truth where there is
# some, else GHOST's depth to the raw photo's (so that only the glass region differs).
AlignChoice = Literal["none", "scale", "scale and shift"]
ALIGN_CHOICES: tuple[AlignChoice, ...] = ("none", "scale", "scale and shift")
ColorBy = Literal["RGB", "depth error", "mask"]
CLOUDS = ("raw", "ghost", "gt")
CLOUD_TITLES = {"raw": "raw photo", "ghost": "GHOST image", "gt": "ground truth"}


@dataclass(frozen=True)
class RunOptions:
    """The Debugging switches (the paper's ablations, Tables 5-6) and the intrinsics choice."""

    gt_mask: bool = False  # TransDINO replaced by the ground-truth mask
    gt_normals: bool = False  # DAF-Net replaced by the ground-truth normals
    drop_transdecomp: bool = False  # alpha = F = 0
    drop_dafnet: bool = False  # normals = 0
    intrinsics: IntrinsicsMode = "auto"
    fov_deg: float = 60.0  # horizontal, used when no other source of K is chosen
    align: AlignChoice = "none"  # see ALIGN_CHOICES

    def skip(self) -> tuple[str, ...]:
        return tuple(s for s, on in (("transdecomp", self.drop_transdecomp), ("dafnet", self.drop_dafnet)) if on)


@dataclass(frozen=True)
class DepthResult:
    """One depth map as shown: ``depth`` in metres (aligned to the ground truth when the model is relative)."""

    depth: np.ndarray  # (H, W) float32, 0 = invalid
    confidence: np.ndarray | None  # (H, W) from the depth model, or None
    metric: bool  # the model's own depth was metric
    scale: float = 1.0  # depth = scale * prediction + shift
    shift: float = 0.0
    K: np.ndarray | None = None  # what the model estimated, if anything


@dataclass(frozen=True)
class RunResult:
    """One run of one tab: the GHOST layers, both depth maps and what was measured."""

    index: int
    sample: Sample  # the input at the working size (ground truth included where there is some)
    layers: GhostLayers
    K: np.ndarray  # (3, 3): one K for the raw, the GHOST and the ground-truth clouds
    K_source: str  # "frame", "model" or "fov"
    depths: dict[str, DepthResult]  # "raw", "ghost"
    metrics: dict[str, dict[str, float]] | None  # row ("raw", "ghost") -> metric -> value
    metrics_mask: str  # "ground truth" or "GHOST" (which mask the metrics were computed inside)
    timings: dict[str, float]  # stage -> seconds, in the order they ran
    recomputed: tuple[str, ...]  # the stages that ran (the rest came from the cache)
    notes: tuple[str, ...] = ()
    alignment: str = "none"  # what the shown depths (and so the clouds and metrics) were aligned to

    @property
    def gt_depth(self) -> np.ndarray | None:
        return self.sample.depth


@dataclass
class ViewSettings:
    """The 3D panel's controls; a change redraws the clouds without any model call."""

    point_size: float = 0.003  # metres
    color_by: ColorBy = "RGB"
    mask_only: bool = False
    min_confidence: float = 0.0  # percentile of points dropped by confidence, 0..100
    gap: float | None = None  # metres between neighbouring clouds; None: a fifth of the widest (framing.auto_gap)
    # What the browser is sent per cloud: 80 k points are 1.2 MB, drawn in a second by a software
    # renderer; exports and recordings do not depend on it.
    shown_points: int = 80_000
    show: dict[str, bool] = field(default_factory=lambda: dict.fromkeys(CLOUDS, True))
    frustums: bool = True


@dataclass
class TabState:
    """Everything one tab owns. Guard ``sample``/``options``/``result``/``cache`` with ``lock``."""

    tab_id: int
    sample: Sample | None = None
    source: str = ""  # where the input came from, for the status line
    input_notes: list[str] = field(default_factory=list)
    original_size: tuple[int, int] | None = None  # (H, W) of the upload before shrinking
    options: RunOptions = field(default_factory=RunOptions)
    view: ViewSettings = field(default_factory=ViewSettings)
    result: RunResult | None = None
    cache: dict[str, tuple[tuple[Any, ...], Any]] = field(default_factory=dict)
    runs: int = 0
    closed: bool = False
    lock: threading.RLock = field(default_factory=threading.RLock)

    def set_input(self, sample: Sample, *, source: str, notes: list[str], original_size: tuple[int, int]) -> None:
        with self.lock:
            self.sample, self.source = sample, source
            self.input_notes, self.original_size = list(notes), original_size
            self.cache = {}  # a new dict: a run still using the old one must not see it emptied

    def free(self) -> None:
        """Drop every array (the tab closed): the server's memory goes back to what other tabs hold."""
        with self.lock:
            self.closed = True
            self.sample = None
            self.result = None
            self.cache.clear()
