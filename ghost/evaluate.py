"""``ghost eval``: score a depth model on raw photos and on their GHOST composites (the paper's Table 2).

For each frame the depth model sees the raw image (row ``raw``), the GHOST composite (``ghost``),
the painted ground-truth image where the dataset has one (``opaque``, an upper bound) and, with
``ablate``, the composites of the paper's Table 5 configurations. A relative (non-metric) prediction
is aligned to the ground-truth depth by the same fit for every row (``geometry.align_depth`` over all
pixels with valid ground truth). Depth metrics, and normal metrics of the point cloud back-projected
with the frame's K, are computed inside the ground-truth mask (``ghost.metrics``).

Each row's metric dict holds the depth keys as ``depth_metrics`` names them (``rmse``, ``rel``, ``mae``,
``delta_1.01`` ...) and the normal keys prefixed with ``normal_`` (``normal_mean`` ... ``normal_within_30``).
The summary is the mean over frames of the per-frame metrics (each frame weighs the same; a frame
whose region is empty is left out of that mean). A frame that fails in any row is reported and left
out of every row, so that the rows compare the same frames.

Files written to ``out``: frames.csv (one line per frame and row, with the frame's index in the dataset
and the alignment's scale and shift, and one line with the error for a failed frame) and stages.csv
(per-stage scores of the pipeline against the ground truth: TransDINO mIoU, DAF-Net normals,
TransDecomp reconstruction L1), both written as each frame is scored; run.json (what the run scores);
then summary.json (row -> metrics; NaN as null), summary.md (Table 2's layout), summary.csv and
stages.json, computed from the two CSV files. ``shard=(i, n)`` scores every n-th frame from the i-th,
``merge`` combines the n folders into the files one run writes, and ``resume`` continues a killed run
(``ghost.eval_files``). ``ghost compare`` pairs two such folders frame by frame (ghost.compare).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ghost import geometry, metrics, photo_changes
from ghost.data import Sample, open_dataset
from ghost.data.io import strict_json
from ghost.downstream.base import DepthModel, DepthPrediction
from ghost.eval_files import (
    FRAMES_FILE,
    METRIC_COLUMNS,
    RUN_FILE,
    STAGES_FILE,
    FrameLog,
    RunInfo,
    csv_text,
    done_frames,
    read_lines,
    read_run_info,
    rewrite_sorted,
    summarise,
    write_run_info,
)

# Table 5: which stages each ablation row leaves out.
ABLATIONS: dict[str, tuple[str, ...]] = {
    "tdino+gstnet": ("transdecomp", "dafnet"),
    "tdino+daf+gstnet": ("transdecomp",),
    "tdino+tdecomp+gstnet": ("dafnet",),
}
ROW_ORDER = ("raw", *ABLATIONS, "ghost", "opaque")
GT_NORMALS = ("stored", "depth")
LABELS = {
    "raw": "{model}",
    "tdino+gstnet": "{model} w/ TDINO + GSTNet",
    "tdino+daf+gstnet": "{model} w/ TDINO + DAF + GSTNet",
    "tdino+tdecomp+gstnet": "{model} w/ TDINO + TDecomp + GSTNet",
    "ghost": "{model} + GHOST",
    "opaque": "{model} on the painted objects (upper bound)",
}
# align name -> (align_depth mode, robust); None = use the prediction as it is.
ALIGNMENTS: dict[str, tuple[str, bool] | None] = {
    "scale_shift": ("scale_shift", False),
    "scale": ("scale", False),
    "scale_shift_median": ("scale_shift", True),
    "scale_median": ("scale", True),
    "none": None,
}
TABLE_HEADER = ("RMSE ↓", "REL ↓", "MAE ↓", "δ1.01 ↑", "δ1.03 ↑", "δ1.05 ↑", "δ1.10 ↑", "δ1.25 ↑",
                "Mean ↓", "Median ↓", "RMSE ↓", "11.25° ↑", "22.5° ↑", "30° ↑")  # fmt: skip

Pipeline = Callable[..., Any]  # GhostPipeline or anything called as pipeline(rgb, skip=...) -> GhostLayers


def evaluate(
    data: str | Path | Sequence[Sample],
    depth_model: DepthModel,
    pipeline: Pipeline | None,
    out: str | Path,
    *,
    ablate: bool = False,
    limit: int | None = None,
    align: str = "scale_shift",
    normal_baseline: int | None = None,
    gt_normals: str = "stored",
    gt_mask: bool = False,
    input_blur: float = 0.0,
    input_change: str | None = None,
    shard: tuple[int, int] = (0, 1),
    resume: bool = False,
    progress: bool = True,
) -> dict[str, dict[str, float]]:
    """Score ``depth_model`` on each frame's raw and GHOST images; write the files; return the summary.

    Args:
        data: a dataset folder (``open_dataset``) or a sequence of Samples with rgb, depth, mask and K.
        pipeline: ``GhostPipeline`` or a callable with its signature; None scores only raw and opaque.
        align: how a non-metric prediction is fitted to the ground truth, one of ``ALIGNMENTS``.
        normal_baseline: pixels between neighbours for normals from depth; default
            ``geometry.normal_baseline`` of each frame's size.
        gt_normals: the reference normals: ``"stored"`` (the dataset's, as the paper scores them) or
            ``"depth"`` (derived from the ground-truth depth by the same point-cloud protocol as the
            predictions). synth-v1 stores Mitsuba's interpolated shading normals, which round off the
            faces of boxes and bottles (the true depth scores a median of about 21 degrees against them
            inside the glass, 5 degrees outside); ``"depth"`` removes that floor.
        gt_mask: give the pipeline each frame's ground-truth mask (TransDINO replaced by the truth),
            to see how much of the result the segmentation costs.
        input_blur: blur every photo by a Gaussian of this many pixels before anything sees it (raw
            and GHOST rows alike; the opaque row is left sharp): how much of the result rests on the
            fine grain of the frames, such as a render's Monte Carlo noise, that a real photo lacks.
        input_change: a change of ``ghost.photo_changes.CHANGES`` (another exposure, white balance,
            JPEG...) made to every photo first, the painted twin's included: the same scene taken with
            other camera settings. A change of size scores at the new size, the truth resized with it.
        shard: (i, n) scores every n-th frame from the i-th; ``merge`` combines the n outputs.
        resume: keep the frames ``out`` already has (a run that was killed) and score the rest.
        progress: show a progress bar on stderr.
    """
    if align not in ALIGNMENTS:
        raise ValueError(f"unknown alignment {align!r}; choose one of {', '.join(ALIGNMENTS)}")
    if gt_normals not in GT_NORMALS:
        raise ValueError(f"unknown gt_normals {gt_normals!r}; choose one of {', '.join(GT_NORMALS)}")
    if input_change is not None and input_change not in photo_changes.CHANGES:
        raise ValueError(f"unknown change {input_change!r}; choose one of {', '.join(photo_changes.CHANGES)}")
    frames = open_dataset(data) if isinstance(data, (str, Path)) else data
    frames = frames[:limit] if limit is not None else frames
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    frame_options = dict(ablate=ablate, align=align, normal_baseline=normal_baseline, gt_normals=gt_normals,
                         gt_mask=gt_mask, input_blur=input_blur, input_change=input_change)  # fmt: skip
    info = RunInfo(
        frames=len(frames), shard=(int(shard[0]), int(shard[1])),
        model=getattr(depth_model, "name", type(depth_model).__name__), options=frame_options,
        pipeline=pipeline is not None, untrained=pipeline is not None and not getattr(pipeline, "trained", True),
    )  # fmt: skip
    done = _start(out, info, resume=resume)
    todo = [index for index in info.indices() if index not in done]
    with FrameLog(out) as log:
        score_frames(frames, todo, depth_model, pipeline, log, progress=progress, **frame_options)
    return finish(out, info)


def _start(out: Path, info: RunInfo, *, resume: bool) -> set[int]:
    """The frames already scored in ``out`` when resuming the same run there; else clear the old files."""
    if resume and (out / RUN_FILE).is_file():
        previous = read_run_info(out)
        if not previous.same_run(info) or previous.shard != info.shard:
            raise ValueError(
                f"{out} holds another run (run.json: {previous.frames} frames, shard {previous.shard}, "
                f"{previous.model}, {previous.options}): drop --resume to start afresh, or choose another --out"
            )
        return done_frames(out)
    for name in (FRAMES_FILE, STAGES_FILE):
        (out / name).unlink(missing_ok=True)
    write_run_info(out, info)
    return set()


def finish(out: Path, info: RunInfo) -> dict[str, dict[str, float]]:
    """The summary files of what ``out`` holds (see ``ghost.eval_files``); returns the summary."""
    frames, stages = read_lines(out)
    summary, stage_summary, failures = summarise(frames, stages, ROW_ORDER)
    write_summary(out, summary, info.model, summary_notes(info, failures))
    if stage_summary:
        write_json(out / "stages.json", stage_summary)
    else:
        (out / STAGES_FILE).unlink(missing_ok=True)
        (out / "stages.json").unlink(missing_ok=True)
    return summary


def merge(shards: Sequence[str | Path], out: str | Path) -> dict[str, dict[str, float]]:
    """Combine the outputs of ``ghost eval --shard I/N`` for every I into ``out``, as one run writes it."""
    shards, out = [Path(s) for s in shards], Path(out)
    if not shards:
        raise ValueError("nothing to merge: give the shards' output folders")
    infos = [read_run_info(s) for s in shards]
    first = infos[0]
    for folder, info in zip(shards, infos):
        if not info.same_run(first) or info.shard[1] != first.shard[1]:
            raise ValueError(f"{folder} scored another run than {shards[0]} (see their run.json)")
        missing = set(info.indices()) - done_frames(folder)
        if missing:
            raise ValueError(
                f"{folder} (shard {info.shard[0]}/{info.shard[1]}) is unfinished: {len(missing)} frames to go; "
                "finish it with --resume"
            )
    have = sorted(info.shard[0] for info in infos)
    if have != list(range(first.shard[1])):
        raise ValueError(f"merging needs shards 0..{first.shard[1] - 1} once each; got {have}")
    frames, stages = [], []
    for folder in shards:
        f, s = read_lines(folder)
        frames, stages = frames + f, stages + s
    out.mkdir(parents=True, exist_ok=True)
    merged = dataclasses.replace(first, shard=(0, 1))
    write_run_info(out, merged)
    rewrite_sorted(out, frames, stages)
    return finish(out, merged)


@dataclass(frozen=True)
class RowScore:
    """One image's depth scored against a frame's ground truth: the metrics, after the fit of a
    relative prediction (``depth = scale * prediction + shift``; 1 and 0 for a metric one)."""

    metrics: dict[str, float]
    scale: float = 1.0
    shift: float = 0.0


def score_frames(
    frames: Sequence[Sample],
    indices: Sequence[int],
    depth_model: DepthModel,
    pipeline: Pipeline | None,
    log: FrameLog,
    *,
    progress: bool = True,
    **options,
) -> None:
    """``evaluate_frame`` on each of ``frames[indices]`` (``options`` are its keywords), each written to
    ``log`` as soon as it is scored; a failed frame is recorded, not raised."""
    from tqdm import tqdm

    bar = tqdm(indices, desc="ghost eval", unit="frame", disable=not progress, file=sys.stderr)
    for index in bar:
        name = f"#{index}"
        try:
            sample = frames[index]
            name = sample.name
            scored, stage_scores = evaluate_frame(sample, depth_model, pipeline, **options)
        except Exception as error:  # one bad frame must not end a long evaluation
            reason = f"{type(error).__name__}: {error}"
            bar.write(f"ghost eval: skipped frame {name}: {reason}", file=sys.stderr)
            log.failure(index, name, reason)
            continue
        log.frame(index, name, scored, stage_scores)


def summary_notes(info: RunInfo, failures: Sequence[tuple[str, str]]) -> list[str]:
    """The lines under summary.md's table: what was scored, how, and what was skipped."""
    options = info.options
    total = len(info.indices())
    part = "" if info.shard == (0, 1) else f" (shard {info.shard[0]}/{info.shard[1]} of {info.frames})"
    notes = [
        f"{total - len(failures)} of {total} frames scored{part}; alignment: {options['align']} "
        f"(non-metric models only); reference normals: {options['gt_normals']}."
    ]
    if options["gt_mask"]:
        notes.append("GHOST was given each frame's ground-truth mask (TransDINO replaced by the truth).")
    if options["input_blur"] > 0:
        notes.append(f"Every input photo was blurred by a Gaussian of sigma {options['input_blur']:g} px first.")
    if options.get("input_change"):
        notes.append(f"Every photo, the painted twin's too, was changed by `{options['input_change']}` first.")
    notes += [f"Skipped {name}: {reason}" for name, reason in failures]
    if info.untrained:
        notes.append("The GHOST weights are untrained (random): the GHOST rows are meaningless.")
    return notes


def evaluate_frame(
    sample: Sample,
    depth_model: DepthModel,
    pipeline: Pipeline | None,
    *,
    ablate: bool = False,
    align: str = "scale_shift",
    normal_baseline: int | None = None,
    gt_normals: str = "stored",
    gt_mask: bool = False,
    input_blur: float = 0.0,
    input_change: str | None = None,
) -> tuple[dict[str, RowScore], dict[str, dict[str, float]]]:
    """One frame: {row: its RowScore} and {stage: metrics} (see ``evaluate``)."""
    missing = [f for f in ("rgb", "depth", "mask", "K") if getattr(sample, f) is None]
    if missing:
        raise ValueError(f"frame {sample.name!r} has no {', '.join(missing)}: ghost eval needs ground truth")
    if input_blur > 0:
        from scipy import ndimage

        sample = sample.replace(rgb=ndimage.gaussian_filter(sample.rgb, (input_blur, input_blur, 0), mode="reflect"))
    if input_change is not None:
        sample = changed_sample(sample, input_change)
    h, w = sample.size
    baseline = normal_baseline or geometry.normal_baseline(h, w)
    if gt_normals == "depth":
        reference = geometry.normals_from_depth(sample.depth, sample.K, baseline=baseline)
        sample = sample.replace(normals=reference.astype(np.float32))
    images = {"raw": sample.rgb}
    layers = None
    if pipeline is not None:
        mask = sample.mask if gt_mask else None
        layers = pipeline(sample.rgb, mask=mask)
        images["ghost"] = layers.composite
        if ablate:
            images.update(
                {row: pipeline(sample.rgb, mask=mask, skip=skip).composite for row, skip in ABLATIONS.items()}
            )
    if sample.opaque_rgb is not None:
        images["opaque"] = sample.opaque_rgb
    scored = {}
    for row, image in images.items():
        prediction = depth_model.predict(image, K=sample.K, key=f"{sample.name}/{row}")
        scored[row] = score_prediction(prediction, sample, align=align, normal_baseline=baseline)
    return scored, ({} if layers is None else stage_metrics(layers, sample))


def changed_sample(sample: Sample, change: str) -> Sample:
    """``sample`` taken with other camera settings: its photo and painted twin changed alike by
    ``change``; when the change resizes them, the truth is resized to match, K with it."""
    changed = {"rgb": photo_changes.apply(change, sample.rgb)[0]}
    if sample.opaque_rgb is not None:
        changed["opaque_rgb"] = photo_changes.apply(change, sample.opaque_rgb)[0]
    size = changed["rgb"].shape[:2]
    if size != sample.size:
        sample = sample.resized(*size)
    return sample.replace(**changed)


def score_prediction(
    prediction: DepthPrediction, sample: Sample, *, align: str = "scale_shift", normal_baseline: int = 1
) -> RowScore:
    """One prediction against the sample's ground truth inside its mask."""
    depth = prediction.depth
    if depth.shape != sample.depth.shape:
        raise ValueError(f"depth model returned {depth.shape} for a {sample.depth.shape} image")
    scale, shift = 1.0, 0.0
    fit = ALIGNMENTS[align]
    if not prediction.metric and fit is not None:
        mode, robust = fit
        depth, scale, shift = geometry.align_depth(depth, sample.depth, sample.depth > 0, mode=mode, robust=robust)
    values = metrics.depth_metrics(depth, sample.depth, sample.mask)
    if sample.normals is not None:
        normals = metrics.normal_metrics_from_depth(
            depth, sample.K, sample.normals, sample.mask, baseline=normal_baseline
        )
    else:
        normals = dict.fromkeys(metrics.NORMAL_KEYS, float("nan"))
    values.update({f"normal_{k}": v for k, v in normals.items()})
    return RowScore(values, scale, shift)


def stage_metrics(layers: Any, sample: Sample) -> dict[str, dict[str, float]]:
    """Each GHOST stage against the ground truth the sample has.

    transdino: ``miou``, ``iou``, ``precision`` and ``recall`` of layers.mask vs the gt mask, and
    the two mIoUs of :func:`ghost.metrics.mask_error_breakdown` (where its errors lie); dafnet:
    ``normal_metrics`` of layers.normal inside the gt mask; transdecomp: ``l1`` = mean over the gt
    mask and the three channels of |alpha F + (1 - alpha) B - I| with the true background B (frames
    that have one).
    """
    precision, recall = metrics.mask_precision_recall(layers.mask, sample.mask)
    segmentation = {
        "miou": metrics.miou(layers.mask, sample.mask),
        "iou": metrics.mask_iou(layers.mask, sample.mask),
        "precision": precision,
        "recall": recall,
        **metrics.mask_error_breakdown(layers.mask, sample.mask),
    }
    out = {"transdino": segmentation}
    if sample.normals is not None:
        out["dafnet"] = metrics.normal_metrics(layers.normal, sample.normals, sample.mask)
    if sample.background is not None:
        alpha = layers.alpha[..., None]
        recon = alpha * layers.foreground[..., None] + (1 - alpha) * sample.background
        error = np.abs(recon - sample.rgb)[sample.mask]
        out["transdecomp"] = {"l1": float(error.mean()) if error.size else float("nan")}
    return out


# --- writing ----------------------------------------------------------------------------------


def write_json(path: Path, value: Any) -> None:
    path.write_text(strict_json(value, indent=2) + "\n")


def write_summary(out: Path, summary: dict[str, dict[str, float]], model: str, notes: Sequence[str]) -> None:
    """summary.json, summary.md and summary.csv."""
    write_json(out / "summary.json", summary)
    (out / "summary.md").write_text(markdown_table(summary, model, notes))
    summary_lines = [{"row": row, **values} for row, values in summary.items()]
    (out / "summary.csv").write_text(csv_text(summary_lines, ("row", *METRIC_COLUMNS)))


def markdown_table(summary: dict[str, dict[str, float]], model: str, notes: Sequence[str] = ()) -> str:
    """The summary as a Markdown table with Table 2's fourteen columns (depth in m, normals in degrees)."""

    def cell(row: dict[str, float], key: str) -> str:
        value = row.get(key, float("nan"))
        return "–" if math.isnan(value) else f"{value:.3f}" if key in metrics.DEPTH_KEYS else f"{value:.2f}"

    lines = [
        f"# Depth model: {model}",
        "",
        "| Method | " + " | ".join(TABLE_HEADER) + " |",
        "|---|" + "---:|" * len(TABLE_HEADER),
    ]
    for name, row in summary.items():
        label = LABELS.get(name, name).format(model=model)
        lines.append(f"| {label} | " + " | ".join(cell(row, k) for k in METRIC_COLUMNS) + " |")
    lines += ["", "Depth metrics inside the ground-truth mask (RMSE, MAE in metres); normal metrics in degrees and %."]
    lines += [f"- {note}" for note in notes]
    return "\n".join(lines) + "\n"
