"""The multi-view mode's records and checks: views in, one result out, and the Table-4 metrics as text.

Pure functions and frozen records; ``ghost_viz.multiview`` (the tab's controller) calls them. The input is
a ``ghost.data.sequence.Sequence``: either photos the person uploaded (no poses, no ground truth) or a
sequence folder picked from ``--data`` or the bundled ``assets/sequences``. Every check raises an
``UploadError`` whose message is meant for the person, and leaves what was loaded as it was.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from collections.abc import Sequence as ListLike
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ghost import metrics as paper_metrics
from ghost.data import Sample
from ghost.data.sequence import Sequence, open_sequences
from ghost.recon.base import Reconstruction
from ghost_viz.inputs import UploadError

log = logging.getLogger(__name__)

BUNDLED_SEQUENCES = Path(__file__).resolve().parent.parent / "assets" / "sequences"
MAX_VIEWS = 24  # a reconstruction's cost grows with every view; 24 at 512 px take minutes on two cores
MAX_VIEW_SIDE = 512  # uploaded photos are shrunk to this longer side for the reconstruction
ROWS = ("raw", "ghost")
ROW_TITLES = {"raw": "raw views", "ghost": "GHOST views", "gt": "ground truth"}
REGION_TITLES = {"objects": "Objects (inside the masks, the paper's Table 4)", "scene": "Whole scene"}
# Lower is better for every column but the F-score; "change" is GHOST against raw, in % of raw.
COLUMNS = (("acc", "Acc (cm) ↓"), ("comp", "Comp (cm) ↓"), ("cd", "CD (cm) ↓"), ("nd", "ND (°/10) ↓"),
           ("fscore", "F-Score (%) ↑"))  # fmt: skip


@dataclass(frozen=True)
class UploadedView:
    """One uploaded photo: its view (name and RGB at the working size) and what identifies it."""

    view: Sample
    original_size: tuple[int, int]  # (H, W) as uploaded
    file_digest: str  # of the bytes
    pixel_digest: str  # of the decoded pixels (at the working size)


@dataclass(frozen=True)
class MultiViewInput:
    """What a reconstruction runs on: a sequence, and where it came from ("upload" or "sequence")."""

    sequence: Sequence
    source: str
    uploads: tuple[UploadedView, ...] = ()  # the photos, when source == "upload"

    @property
    def has_truth(self) -> bool:
        """Poses, depth and K for every view: the ground-truth cloud can be drawn."""
        s = self.sequence
        return s.poses is not None and all(v.depth is not None and v.K is not None for v in s.views)

    @property
    def scorable(self) -> bool:
        """Ground truth and every view's mask: Table 4's two regions can be scored."""
        return self.has_truth and all(v.mask is not None for v in self.sequence.views)

    def describe(self) -> str:
        s = self.sequence
        h, w = s.size
        what = f"{len(s)} view{'s' if len(s) != 1 else ''}, {w}x{h}"
        if self.source == "upload":
            return f"**{what}** uploaded: {', '.join(v.name for v in s.views)}"
        truth = "poses, depth and masks" if self.scorable else ("poses and depth" if self.has_truth else "poses")
        return f"**Sequence {s.name}**: {what}, with {truth if s.poses is not None else 'no poses'}"


@dataclass(frozen=True)
class MultiViewResult:
    """One reconstruction of one input: the GHOST views, both reconstructions and, with ground truth,
    their alignments onto it and the Table-4 metrics."""

    index: int
    input: MultiViewInput
    composites: tuple[np.ndarray, ...]  # (H, W, 3) float32 GHOST image per view
    reconstructions: dict[str, Reconstruction]  # "raw", "ghost"
    model: str
    masks: tuple[np.ndarray, ...] | None = None  # (H, W) bool: TransDINO's mask of each view
    alignments: dict[str, object] | None = None  # row -> geometry.Similarity onto the ground truth
    metrics: dict[str, dict[str, float]] | None = None  # row -> score_reconstruction's metrics
    timings: dict[str, float] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    @property
    def sequence(self) -> Sequence:
        return self.input.sequence

    def images(self, row: str) -> tuple[np.ndarray, ...]:
        """The views a row reconstructed: the photos ("raw") or GHOST's images ("ghost")."""
        return tuple(v.rgb for v in self.sequence.views) if row == "raw" else self.composites


# --- where sequences come from ------------------------------------------------------------------


def sequence_folders(data: str | Path | None, *, bundled: Path = BUNDLED_SEQUENCES) -> dict[str, Path]:
    """The sequences a tab can pick, label -> folder: those under ``data`` (when it holds any), then the
    bundled ones (a label already taken gets " (bundled)")."""
    folders: dict[str, Path] = {}
    for root, suffix in ((data, ""), (bundled, " (bundled)")):
        if root is None or not Path(root).is_dir():
            continue
        try:
            found = open_sequences(root).folders
        except (FileNotFoundError, ValueError):  # --data holds frames, not sequences
            found = []
        for folder in found:
            label = folder.name if folder.name not in folders else folder.name + suffix
            if label not in folders and folder.resolve() not in {f.resolve() for f in folders.values()}:
                folders[label] = folder
    return folders


def read_picked(folder: Path) -> Sequence:
    """A picked sequence, read and checked against its own folder (``check_sequence``)."""
    from ghost.data.layout import open_dataset
    from ghost.data.sequence import read_sequence

    name = folder.name
    try:
        sequence = read_sequence(folder)
        frames = len(open_dataset(folder).names)
    except (FileNotFoundError, ValueError) as error:
        raise UploadError(f"sequence {name}: {error}") from error
    check_sequence(sequence, frames=frames, cameras=_cameras_record(folder))
    return sequence


def _cameras_record(folder: Path) -> dict:
    try:
        return json.loads((folder / "cameras.json").read_text())
    except (OSError, ValueError):
        return {}


def check_sequence(sequence: Sequence, *, frames: int, cameras: dict) -> None:
    """Refuse a sequence whose cameras disagree with its views: fewer views listed than frames in the
    folder, an image size other than the frames', or a principal point outside the image."""
    name, (h, w) = sequence.name, sequence.size
    if len(sequence) < 2:
        raise UploadError(f"sequence {name} has {len(sequence)} view; a reconstruction needs at least 2")
    if sequence.poses is not None and len(sequence) != frames:
        raise UploadError(
            f"sequence {name}: cameras.json lists {len(sequence)} views but the folder holds {frames} frames; "
            "every frame needs its camera"
        )
    size = cameras.get("generator", {}) if isinstance(cameras.get("generator"), dict) else {}
    if "width" in size and "height" in size and (int(size["height"]), int(size["width"])) != (h, w):
        raise UploadError(
            f"sequence {name}: cameras.json describes {size['width']}x{size['height']} views, but the images "
            f"are {w}x{h}"
        )
    for view in sequence.views:
        if view.K is None:
            continue
        cx, cy = float(view.K[0, 2]), float(view.K[1, 2])
        if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
            raise UploadError(
                f"sequence {name}: view {view.name}'s K puts the image centre at ({cx:g}, {cy:g}), outside its "
                f"{w}x{h} image: cameras.json was written for other images"
            )


# --- uploads ------------------------------------------------------------------------------------


def digest(data: bytes | np.ndarray) -> str:
    raw = data if isinstance(data, bytes) else np.ascontiguousarray(data).tobytes()
    return hashlib.sha256(raw).hexdigest()


def check_new_view(views: ListLike[UploadedView], new: UploadedView) -> None:
    """Refuse a photo that cannot join ``views``: too many, another size, or one already loaded."""
    name = new.view.name
    if len(views) >= MAX_VIEWS:
        raise UploadError(f"{name}: {MAX_VIEWS} views are loaded already, the most one reconstruction takes")
    for i, old in enumerate(views, start=1):
        same = "is the same file" if old.file_digest == new.file_digest else None
        same = same or ("has the same pixels" if old.pixel_digest == new.pixel_digest else None)
        if same:
            raise UploadError(f"{name} {same} as view {i} ({old.view.name}): each view must be another photo")
    if views and new.original_size != views[0].original_size:
        (h, w), (h0, w0) = new.original_size, views[0].original_size
        raise UploadError(f"{name} is {w}x{h}, but the views loaded are {w0}x{h0}: every view must have one size")


def unique_name(stem: str, taken: ListLike[str]) -> str:
    """``stem``, or ``stem-2``, ``stem-3``... when a loaded view has that name already."""
    name, n = stem, 1
    while name in taken:
        n += 1
        name = f"{stem}-{n}"
    return name


def uploads_input(uploads: ListLike[UploadedView]) -> MultiViewInput:
    """The uploaded photos as a sequence without poses."""
    return MultiViewInput(Sequence("uploads", tuple(u.view for u in uploads)), "upload", tuple(uploads))


def check_runnable(run_input: MultiViewInput | None) -> None:
    """Refuse, before any model runs, an input a reconstruction cannot take."""
    if run_input is None:
        raise UploadError("no views yet: add at least 2 photos or load a sequence")
    if len(run_input.sequence) < 2:
        raise UploadError(f"a reconstruction needs at least 2 views; {len(run_input.sequence)} is loaded: add another")


def needs_colmap(model: object, run_input: MultiViewInput) -> bool:
    """Whether ``model`` takes these views' cameras from COLMAP: the default fusion, photos without poses."""
    from ghost.recon.fusion import DepthFusion

    return run_input.sequence.poses is None and isinstance(model, DepthFusion) and model.poses != "given"


def colmap_missing(model: object, run_input: MultiViewInput) -> str | None:
    """Why ``model`` cannot place these views, when it needs COLMAP for photos without poses and
    pycolmap is not installed; else None."""
    if not needs_colmap(model, run_input):
        return None
    try:
        import pycolmap  # noqa: F401
    except ImportError:
        from ghost.recon.colmap import INSTALL

        return f"photos without poses need COLMAP for their cameras: {INSTALL} (or pick a sequence with poses)"
    return None


# --- metrics ------------------------------------------------------------------------------------


def change_percent(raw: float, ghost: float) -> float:
    """GHOST's value against raw's, in % of raw's (NaN where raw's is 0 or either is missing)."""
    if not (math.isfinite(raw) and math.isfinite(ghost)) or raw == 0:
        return math.nan
    return 100.0 * (ghost - raw) / abs(raw)


def metrics_markdown(result: MultiViewResult | None) -> str:
    """Table 4 for one reconstruction: per region, raw and GHOST as the paper prints them, and the change."""
    if result is None:
        return "No reconstruction yet."
    if result.metrics is None:
        if not result.input.has_truth:
            return (
                "**No ground truth** for these views (no poses and depth): the reconstructions are shown in "
                "their own frames and cannot be scored. Pick a sequence with cameras.json and depth for Table 4."
            )
        if not result.input.scorable:
            return "**No masks** for these views: Table 4's objects region cannot be scored."
        return "Scoring against the ground truth…"
    lines = [f"Reconstruction model: **{result.model}**; aligned to the ground truth (Sim(3), then ICP)."]
    for region, title in REGION_TITLES.items():
        lines += ["", f"**{title}**", "", "| | " + " | ".join(t for _, t in COLUMNS) + " |", "|---|" + "---:|" * 5]
        scaled = {
            row: paper_metrics.paper_scale({k: result.metrics[row].get(f"{region}_{k}", math.nan) for k, _ in COLUMNS})
            for row in ROWS
        }
        for row in ROWS:
            lines.append(f"| {ROW_TITLES[row]} | " + " | ".join(_cell(scaled[row][k]) for k, _ in COLUMNS) + " |")
        changes = [change_percent(scaled["raw"][k], scaled["ghost"][k]) for k, _ in COLUMNS]
        lines.append("| change (%) | " + " | ".join(_cell(c, signed=True) for c in changes) + " |")
    scales = ", ".join(f"{ROW_TITLES[r]} {result.metrics[r].get('scale', math.nan):.3f}" for r in ROWS)
    lines += ["", f"Alignment scale: {scales}. F-score at 1 cm."]
    return "\n".join(lines)


def _cell(value: float, *, signed: bool = False) -> str:
    if not math.isfinite(value):
        return "–"
    return f"{value:+.1f}" if signed else f"{value:.3f}"
