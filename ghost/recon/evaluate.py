"""``ghost eval-recon``: score a reconstruction model on raw sequences and on their GHOST composites (Table 4).

For each sequence (``ghost.data.sequence``) the model reconstructs the raw views (row ``raw``), the
views GHOST repainted (``ghost``) and, where the sequence has them, the painted twins (``opaque``, an
upper bound). Each reconstruction is aligned to the ground truth as the paper does: the Sim(3) of its
camera centres onto the true ones (Umeyama), then rigid ICP of its scene points onto the true scene
(``geometry.align_reconstruction``). Then accuracy, completeness, Chamfer distance, normal
distance and F-score (``metrics.reconstruction_metrics``) are computed in two regions:

* ``objects``: the points of the pixels inside the ground-truth masks, against the true surface those
  pixels see, as the paper scores Table 4 ("computed exclusively within the masked regions");
* ``scene``: every pixel with ground-truth depth.

Both clouds are thinned to one point per ``sample_voxel`` (2 mm) first, so that a surface counts by its
area and not by how many views saw it. Distances are in metres; summary.md prints them as the paper
does (Acc, Comp and CD x 100, ND / 10). The summary is the mean over sequences.

With ``cameras="colmap"`` the sequences' poses are used for scoring only: the photos are placed by
COLMAP, as photos uploaded to the app are, and every row is fused at those cameras.

Files written to ``out``: sequences.csv (one line per sequence and row, with the alignment's scale,
or one line with the error of a failed sequence), summary.json (row -> metrics; NaN as null),
summary.md (Table 4's layout, one table per region), summary.csv, and figure.png (the first
sequence's reconstructions, coloured by their distance to the truth).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ghost import geometry, metrics
from ghost.data.io import strict_json
from ghost.data.sequence import Sequence as ViewSequence
from ghost.data.sequence import open_sequences, view_region
from ghost.eval_files import csv_text, mean_metrics
from ghost.recon.base import Reconstruction, ReconstructionModel
from ghost.recon.colmap import estimate_cameras
from ghost.recon.fusion import DepthFusion

ROW_ORDER = ("raw", "ghost", "opaque")
CAMERA_SOURCES = ("given", "colmap")
LABELS = {"raw": "{model}", "ghost": "{model} + GHOST", "opaque": "{model} on the painted objects (upper bound)"}
REGIONS = ("objects", "scene")
METRIC_COLUMNS = tuple(f"{region}_{key}" for region in REGIONS for key in metrics.RECONSTRUCTION_KEYS)
SEQUENCE_COLUMNS = ("index", "sequence", "row", "scale", *METRIC_COLUMNS, "error")
TABLE_HEADER = ("Acc ↓", "Comp ↓", "CD ↓", "ND ↓", "F-Score ↑")

Pipeline = Callable[..., Any]  # GhostPipeline, or anything called as pipeline(rgb) -> GhostLayers


def evaluate_reconstruction(
    data: str | Path | Sequence[ViewSequence],
    model: ReconstructionModel,
    pipeline: Pipeline | None,
    out: str | Path,
    *,
    threshold: float = 0.01,
    icp_threshold: float = 0.02,
    sample_voxel: float = 0.002,
    limit: int | None = None,
    cameras: str = "given",
    figure: bool = True,
    progress: bool = True,
) -> dict[str, dict[str, float]]:
    """Score ``model`` on each sequence's raw and GHOST views; write the files; return the summary.

    Args:
        data: a folder of sequences (``open_sequences``) or a list of Sequence records with poses,
            depth, masks and K.
        pipeline: ``GhostPipeline`` or a callable with its signature; None scores raw and opaque only.
        threshold: the F-score's distance in metres (the paper does not state its own; 1 cm suits
            table-top objects of 5-20 cm).
        icp_threshold: ICP pairs points closer than this once aligned (metres).
        sample_voxel: both clouds keep one point per voxel of this edge before scoring (metres).
        limit: score only the first ``limit`` sequences.
        cameras: "given" (each sequence's K and poses) or "colmap": the views of uploaded photos in the app,
            COLMAP's cameras of the raw photos, estimated once without K, and every row fused at them
            (``DepthFusion`` only: GHOST's and the painted views keep the photos' cameras).
    """
    if cameras not in CAMERA_SOURCES:
        raise ValueError(f"cameras must be one of {', '.join(CAMERA_SOURCES)}, not {cameras!r}")
    if cameras == "colmap" and not isinstance(model, DepthFusion):
        raise ValueError(f"cameras 'colmap' fuses views at COLMAP's cameras: it needs tsdf, not {model.name}")
    from tqdm import tqdm

    sequences = open_sequences(data) if isinstance(data, (str, Path)) else data
    count = len(sequences) if limit is None else min(limit, len(sequences))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    name = getattr(model, "name", type(model).__name__)
    options = dict(threshold=threshold, icp_threshold=icp_threshold, sample_voxel=sample_voxel, cameras=cameras)
    lines: list[dict[str, Any]] = []
    drawn = False
    for index in tqdm(range(count), desc="ghost eval-recon", unit="sequence", disable=not progress, file=sys.stderr):
        label = f"#{index}"
        try:
            sequence = sequences[index]
            label = sequence.name
            scored, reconstructions = evaluate_sequence(sequence, model, pipeline, **options)
        except Exception as error:  # one bad sequence must not end the evaluation
            reason = f"{type(error).__name__}: {error}"
            print(f"ghost eval-recon: skipped sequence {label}: {reason}", file=sys.stderr)
            lines.append({"index": index, "sequence": label, "row": "", "error": reason})
            continue
        lines += [{"index": index, "sequence": label, "row": row, **v, "error": ""} for row, v in scored.items()]
        if figure and not drawn:
            from ghost.recon.figure import write_reconstruction_figure

            write_reconstruction_figure(out / "figure.png", sequence, reconstructions, name, threshold=threshold)
            drawn = True
    (out / "sequences.csv").write_text(csv_text(lines, SEQUENCE_COLUMNS))
    summary = {
        row: mean_metrics([{k: line[k] for k in METRIC_COLUMNS} for line in lines if line["row"] == row])
        for row in ROW_ORDER
        if any(line["row"] == row for line in lines)
    }
    failures = [(line["sequence"], line["error"]) for line in lines if not line["row"]]
    notes = [
        f"{count - len(failures)} of {count} sequences scored; F-score at {threshold * 100:g} cm; "
        f"ICP pairs within {icp_threshold * 100:g} cm; clouds thinned to one point per {sample_voxel * 1000:g} mm."
    ]
    notes += [f"Skipped {label}: {reason}" for label, reason in failures]
    if pipeline is not None and not getattr(pipeline, "trained", True):
        notes.append("The GHOST weights are untrained (random): the GHOST rows are meaningless.")
    write_summary(out, summary, name, notes)
    return summary


def evaluate_sequence(
    sequence: ViewSequence,
    model: ReconstructionModel,
    pipeline: Pipeline | None,
    *,
    cameras: str = "given",
    **options: float,
) -> tuple[dict[str, dict[str, float]], dict[str, tuple[Reconstruction, geometry.Similarity]]]:
    """One sequence: {row: its metrics} and {row: (its reconstruction, the alignment onto the truth)};
    ``cameras`` as for ``evaluate_reconstruction``."""
    missing = [f for f in ("rgb", "depth", "mask", "K") if any(getattr(v, f) is None for v in sequence.views)]
    if missing or sequence.poses is None:
        what = ", ".join(missing + ([] if sequence.poses is not None else ["poses"]))
        raise ValueError(f"sequence {sequence.name!r} has no {what}: ghost eval-recon needs ground truth")
    inputs = {"raw": [view.rgb for view in sequence.views]}
    if pipeline is not None:
        inputs["ghost"] = [pipeline(view.rgb).composite for view in sequence.views]
    if all(view.opaque_rgb is not None for view in sequence.views):
        inputs["opaque"] = [view.opaque_rgb for view in sequence.views]
    truth = {region: sequence.world_points(region=region) for region in REGIONS}
    scored, reconstructions = {}, {}
    at = {"K": sequence.K, "poses": sequence.poses}
    if cameras == "colmap":
        at = {"cameras": estimate_cameras(inputs["raw"], mapper=model.mapper)}
    for row, views in inputs.items():
        keys = [f"{view.name}/{row}" for view in sequence.views]
        reconstruction = model.reconstruct(views, keys=keys, **at)
        if cameras == "colmap":  # the photos' cameras, in the metres the raw fusion gave them
            at = {"K": reconstruction.K, "poses": reconstruction.poses}
        if reconstruction.points.shape[1:3] != sequence.size:
            raise ValueError(f"{model.name} returned {reconstruction.points.shape[1:3]} views for {sequence.size}")
        scored[row], alignment = score_reconstruction(reconstruction, sequence, truth, **options)
        reconstructions[row] = (reconstruction, alignment)
    return scored, reconstructions


def score_reconstruction(
    reconstruction: Reconstruction,
    sequence: ViewSequence,
    truth: dict[str, np.ndarray],
    *,
    threshold: float = 0.01,
    icp_threshold: float = 0.02,
    sample_voxel: float = 0.002,
) -> tuple[dict[str, float], geometry.Similarity]:
    """One reconstruction aligned onto the truth and scored in each region (see the module docstring)."""
    alignment = geometry.align_reconstruction(
        thin(reconstruction.cloud(), sample_voxel * 2),
        thin(truth["scene"], sample_voxel * 2),
        reconstruction.camera_centres(),
        sequence.camera_centres(),
        icp_threshold=icp_threshold,
    )
    values: dict[str, float] = {"scale": alignment.scale}
    for region in REGIONS:
        pixels = np.stack([view_region(view, region) & (view.depth > 0) for view in sequence.views])
        predicted = thin(alignment.apply(reconstruction.cloud(pixels)), sample_voxel)
        scores = metrics.reconstruction_metrics(predicted, thin(truth[region], sample_voxel), threshold=threshold)
        values.update({f"{region}_{key}": value for key, value in scores.items()})
    return values, alignment


def thin(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the mean) per occupied voxel of edge ``voxel``: a cloud's density no longer counts."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0 or voxel <= 0:
        return points
    cells = np.floor(points / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    keys = np.ravel_multi_index(cells.T, tuple(cells.max(axis=0) + 1))  # one integer per voxel: a 1-D unique
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inverse, weights=points[:, k], minlength=len(counts)) for k in range(3)], axis=1)
    return sums / counts[:, None]


# --- writing ----------------------------------------------------------------------------------


def write_summary(out: Path, summary: dict[str, dict[str, float]], model: str, notes: Sequence[str]) -> None:
    """summary.json, summary.md and summary.csv."""
    (out / "summary.json").write_text(strict_json(summary, indent=2) + "\n")
    (out / "summary.md").write_text(markdown_table(summary, model, notes))
    lines = [{"row": row, **values} for row, values in summary.items()]
    (out / "summary.csv").write_text(csv_text(lines, ("row", "scale", *METRIC_COLUMNS)))


def markdown_table(summary: dict[str, dict[str, float]], model: str, notes: Sequence[str] = ()) -> str:
    """The summary as Table 4: Acc, Comp and CD x 100 (cm), ND / 10, F-score in %; one table per region."""
    lines = [f"# Reconstruction model: {model}", ""]
    for region in REGIONS:
        title = "inside the objects' masks (the paper's Table 4)" if region == "objects" else "the whole scene"
        lines += [f"## {title}", "", "| Method | " + " | ".join(TABLE_HEADER) + " |", "|---|" + "---:|" * 5]
        for row, values in summary.items():
            keys = metrics.RECONSTRUCTION_KEYS
            scaled = metrics.paper_scale({k: values.get(f"{region}_{k}", math.nan) for k in keys})
            cells = ["–" if math.isnan(scaled[k]) else f"{scaled[k]:.3f}" for k in metrics.RECONSTRUCTION_KEYS]
            lines.append(f"| {LABELS.get(row, row).format(model=model)} | " + " | ".join(cells) + " |")
        lines.append("")
    lines.append("Acc, Comp, CD: metres x 100; ND: degrees / 10; F-Score: %. Lower is better but for F-Score.")
    lines += [f"- {note}" for note in notes]
    return "\n".join(lines) + "\n"
