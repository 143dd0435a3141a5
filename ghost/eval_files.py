"""The files of a ``ghost eval`` run: written frame by frame, resumed, merged, summarised.

``frames.csv`` (one line per frame and row, or one line for a failed frame) and ``stages.csv`` (one line
per frame GHOST ran on) get one ``write`` per frame on a file opened for appending, then an fsync: a run
killed at any moment leaves whole frames on disk, and ``--resume`` scores only the frames that are not
there yet. ``run.json`` records what the run scores (the dataset's frame count, the shard, the depth
model, the options), so that a resume or a merge refuses files of another run.

The summary (``summary.json``, ``summary.md``, ``summary.csv``, ``stages.json``) is always computed from
those two files, sorted by the frame's index in the dataset. A float survives the CSV exactly (Python
writes the shortest repr that reads back to the same number), so one run, a run resumed after a kill,
and the merge of its shards give the same numbers, bit for bit.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ghost import metrics
from ghost.data.io import strict_json

NORMAL_COLUMNS = tuple(f"normal_{k}" for k in metrics.NORMAL_KEYS)
METRIC_COLUMNS = metrics.DEPTH_KEYS + NORMAL_COLUMNS
FRAME_COLUMNS = ("index", "frame", "row", "scale", "shift", *METRIC_COLUMNS, "error")
STAGE_KEYS = {
    "transdino": ("miou", "iou", "precision", "recall", "miou_without_false_blobs", "miou_with_missed_objects"),
    "dafnet": metrics.NORMAL_KEYS,
    "transdecomp": ("l1",),
}
STAGE_COLUMNS = ("index", "frame", *(f"{stage}_{key}" for stage, keys in STAGE_KEYS.items() for key in keys))
RUN_FILE, FRAMES_FILE, STAGES_FILE = "run.json", "frames.csv", "stages.csv"


@dataclass(frozen=True)
class RunInfo:
    """What a run (or one shard of it) scores; two shards of one run differ only in ``shard``."""

    frames: int  # frames in the dataset, after --limit
    shard: tuple[int, int]  # (i, n): every n-th frame from the i-th; (0, 1) for the whole dataset
    model: str  # the depth model's name
    options: dict[str, Any]  # ghost.evaluate.evaluate_frame's keywords
    pipeline: bool  # whether GHOST ran (else only raw and opaque rows)
    untrained: bool  # GHOST's weights are random

    def indices(self) -> range:
        i, n = self.shard
        return range(i, self.frames, n)

    def same_run(self, other: RunInfo) -> bool:
        mine, theirs = asdict(self), asdict(other)
        mine.pop("shard"), theirs.pop("shard")
        return mine == json.loads(json.dumps(theirs))  # tuples and lists compare as JSON does


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` -> (I, N), with 0 <= I < N; ``"env"`` -> (RANK, WORLD_SIZE) that torchrun sets."""
    if text == "env":
        if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
            raise ValueError("--shard env reads RANK and WORLD_SIZE, which torchrun sets: run under torchrun")
        text = f"{os.environ['RANK']}/{os.environ['WORLD_SIZE']}"
    try:
        i, n = (int(part) for part in text.split("/"))
    except ValueError:
        raise ValueError(f"a shard is I/N (e.g. 0/4), not {text!r}") from None
    if not 0 <= i < n:
        raise ValueError(f"shard {text}: I must lie in 0..N-1")
    return i, n


def write_run_info(out: Path, info: RunInfo) -> None:
    (out / RUN_FILE).write_text(strict_json(asdict(info), indent=2) + "\n")


def read_run_info(out: Path) -> RunInfo:
    path = out / RUN_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{out} holds no `ghost eval` run: {RUN_FILE} is missing")
    value = json.loads(path.read_text())
    return RunInfo(**{**value, "shard": tuple(value["shard"])})


def _cell(value: Any) -> Any:
    return "" if isinstance(value, float) and math.isnan(value) else value


def csv_text(lines: Sequence[dict[str, Any]], columns: Sequence[str], *, header: bool = True) -> str:
    """CSV lines of ``columns`` (others ignored), NaN as an empty cell; every file of a run is written so."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n")
    if header:
        writer.writeheader()
    for line in lines:
        writer.writerow({k: _cell(v) for k, v in line.items()})
    return buffer.getvalue()


class FrameLog:
    """Appends each scored frame to frames.csv and stages.csv, durably, one write per file and frame."""

    def __init__(self, out: Path) -> None:
        self.files = {}
        for name, columns in ((FRAMES_FILE, FRAME_COLUMNS), (STAGES_FILE, STAGE_COLUMNS)):
            fd = os.open(out / name, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            if os.fstat(fd).st_size == 0:
                self._write(fd, csv_text([], columns, header=True))
            self.files[name] = (fd, columns)

    @staticmethod
    def _write(fd: int, text: str) -> None:
        os.write(fd, text.encode())
        os.fsync(fd)

    def frame(self, index: int, name: str, rows: dict[str, Any], stages: dict[str, dict[str, float]]) -> None:
        """One scored frame: ``rows`` maps a row to its RowScore, ``stages`` a stage to its metrics."""
        if stages:  # before frames.csv: a frame counts as done once frames.csv has it
            flat = {f"{stage}_{key}": value for stage, values in stages.items() for key, value in values.items()}
            self._append(STAGES_FILE, [{"index": index, "frame": name, **flat}])
        lines = [
            {"index": index, "frame": name, "row": row, "scale": s.scale, "shift": s.shift, **s.metrics, "error": ""}
            for row, s in rows.items()
        ]
        self._append(FRAMES_FILE, lines)

    def failure(self, index: int, name: str, reason: str) -> None:
        self._append(FRAMES_FILE, [{"index": index, "frame": name, "row": "", "error": reason}])

    def _append(self, name: str, lines: list[dict[str, Any]]) -> None:
        fd, columns = self.files[name]
        self._write(fd, csv_text(lines, columns, header=False))

    def close(self) -> None:
        for fd, _ in self.files.values():
            os.close(fd)

    def __enter__(self) -> FrameLog:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


def _number(text: str) -> float:
    return float(text) if text != "" else float("nan")


def read_lines(out: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """frames.csv's and stages.csv's lines with numbers as numbers; stage lines of frames that frames.csv
    does not have (a run killed between the two writes) are left out."""
    frames, stages = [], []
    path = out / FRAMES_FILE
    if path.is_file():
        with path.open(newline="") as handle:
            for line in csv.DictReader(handle):
                numeric = {k: _number(v) for k, v in line.items() if k in ("scale", "shift", *METRIC_COLUMNS)}
                frames.append({**line, **numeric, "index": int(line["index"])})
    done = {line["index"] for line in frames}
    path = out / STAGES_FILE
    if path.is_file():
        with path.open(newline="") as handle:
            for line in csv.DictReader(handle):
                if int(line["index"]) in done:
                    values = {k: _number(v) for k, v in line.items() if k not in ("index", "frame")}
                    stages.append({**values, "index": int(line["index"]), "frame": line["frame"]})
    return frames, stages


def done_frames(out: Path) -> set[int]:
    """Indices of the frames a run has written (scored or failed)."""
    return {line["index"] for line in read_lines(out)[0]}


def mean_metrics(values: list[dict[str, float]]) -> dict[str, float]:
    """Key-wise mean over frames, ignoring NaN; NaN where no frame has a value."""
    keys = list(dict.fromkeys(k for v in values for k in v))
    means = {}
    for key in keys:
        column = np.array([v.get(key, np.nan) for v in values], dtype=np.float64)
        finite = column[~np.isnan(column)]
        means[key] = float(finite.mean()) if finite.size else float("nan")
    return means


def summarise(
    frames: list[dict[str, Any]], stages: list[dict[str, Any]], row_order: Sequence[str]
) -> tuple[dict[str, dict[str, float]], dict[str, dict[str, float]], list[tuple[str, str]]]:
    """(row -> mean metrics, stage -> mean metrics, failures) of lines sorted by frame index."""
    frames = sorted(frames, key=lambda line: line["index"])  # stable: a frame's rows keep their order
    stages = sorted(stages, key=lambda line: line["index"])
    per_row: dict[str, list[dict[str, float]]] = {}
    failures = []
    for line in frames:
        if line["row"]:
            per_row.setdefault(line["row"], []).append({k: line[k] for k in METRIC_COLUMNS})
        else:
            failures.append((line["frame"], line["error"]))
    summary = {row: mean_metrics(per_row[row]) for row in row_order if row in per_row}
    stage_summary = {}
    for stage, keys in STAGE_KEYS.items():
        values = [{k: line[f"{stage}_{k}"] for k in keys} for line in stages]
        if any(math.isfinite(v) for value in values for v in value.values()):
            stage_summary[stage] = mean_metrics(values)
    return summary, stage_summary, failures


def rewrite_sorted(out: Path, frames: list[dict[str, Any]], stages: list[dict[str, Any]]) -> None:
    """frames.csv and stages.csv, in dataset order (a merge's, or a resumed run's tidy copy)."""
    frames = sorted(frames, key=lambda line: line["index"])
    stages = sorted(stages, key=lambda line: line["index"])
    (out / FRAMES_FILE).write_text(csv_text(frames, FRAME_COLUMNS))
    if stages:  # else GHOST did not run, and a run writes no stages.csv (``finish``)
        (out / STAGES_FILE).write_text(csv_text(stages, STAGE_COLUMNS))
