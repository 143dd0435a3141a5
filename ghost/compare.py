"""``ghost compare A B``: two ``ghost eval`` folders on the same frames, paired frame by frame.

One frame's depth error can move by centimetres between two masks that differ by a few pixels
(a monocular model's scale is a whole-image guess), so the difference of two means says little; the
mean of the per-frame differences and its standard error say how far apart two methods really are.
Rows come from frames.csv (per frame and row), stage scores from stages.csv (per frame).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

DEFAULT_METRICS = ("rmse", "normal_mean", "transdino_miou", "transdino_precision", "transdino_recall")


def paired_difference(a: dict[str, float], b: dict[str, float]) -> dict[str, float]:
    """Mean of ``b - a`` over the keys both have finite values for, with its standard error.

    Returns {"n", "mean_a", "mean_b", "diff", "se"}; NaN where fewer than one (two for ``se``) pairs.
    """
    keys = [k for k in a if k in b and math.isfinite(a[k]) and math.isfinite(b[k])]
    x = np.array([a[k] for k in keys], dtype=np.float64)
    y = np.array([b[k] for k in keys], dtype=np.float64)
    n = len(keys)
    nan = float("nan")
    if n == 0:
        return {"n": 0, "mean_a": nan, "mean_b": nan, "diff": nan, "se": nan}
    d = y - x
    se = float(d.std(ddof=1) / math.sqrt(n)) if n > 1 else nan
    return {"n": n, "mean_a": float(x.mean()), "mean_b": float(y.mean()), "diff": float(d.mean()), "se": se}


def read_scores(folder: Path) -> dict[tuple[str, str], dict[str, float]]:
    """{(row, metric): {frame: value}} from a ``ghost eval`` folder; stage scores under row "stages"."""
    frames_csv = folder / "frames.csv"
    if not frames_csv.is_file():
        raise FileNotFoundError(f"{folder} is not a `ghost eval` output folder: {frames_csv} is missing")
    scores: dict[tuple[str, str], dict[str, float]] = {}

    def add(row: str, line: dict[str, str], skip: tuple[str, ...]) -> None:
        for metric, text in line.items():
            if metric in skip or text in ("", None):
                continue
            try:
                scores.setdefault((row, metric), {})[line["frame"]] = float(text)
            except ValueError:
                continue  # a non-numeric cell (an error message) is not a score

    with frames_csv.open(newline="") as handle:
        for line in csv.DictReader(handle):
            if line.get("row"):
                add(line["row"], line, ("index", "frame", "row", "scale", "shift", "error"))
    stages_csv = folder / "stages.csv"
    if stages_csv.is_file():
        with stages_csv.open(newline="") as handle:
            for line in csv.DictReader(handle):
                add("stages", line, ("index", "frame"))
    return scores


def compare(a: Path, b: Path, metrics: tuple[str, ...] = DEFAULT_METRICS) -> list[dict[str, object]]:
    """One line per (row, metric) that both folders scored: the paired difference B - A."""
    scores_a, scores_b = read_scores(a), read_scores(b)
    lines = []
    for (row, metric), values_a in scores_a.items():
        if metric in metrics and (row, metric) in scores_b:
            lines.append({"row": row, "metric": metric, **paired_difference(values_a, scores_b[(row, metric)])})
    order = {m: i for i, m in enumerate(metrics)}
    return sorted(lines, key=lambda line: (line["row"] == "stages", str(line["row"]), order[line["metric"]]))


def markdown(lines: list[dict[str, object]], a: Path, b: Path) -> str:
    out = [
        f"A = {a}, B = {b}; paired over the frames both scored (difference B - A, ± one standard error)",
        "",
        "| row | metric | frames | A | B | B - A |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for line in lines:
        out.append(
            f"| {line['row']} | {line['metric']} | {line['n']} | {line['mean_a']:.4f} | {line['mean_b']:.4f} "
            f"| {line['diff']:+.4f} ± {line['se']:.4f} |"
        )
    return "\n".join(out) + "\n"
