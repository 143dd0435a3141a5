"""How TransDINO's mask holds up when the same photo is taken with other camera settings.

    python scripts/mask_robustness.py [--weights DIR] DATA [DATA ...]

Each frame is run as it is and after each change of `ghost.photo_changes`, which a real camera makes
from one scene to the next: auto exposure and auto white balance, another tone curve, JPEG, sensor
noise, a smaller or softer image. The table gives mIoU, precision and recall per dataset and change,
then the mean and the lowest over the changes. A mask that only the frames' own look lets it find
falls on most rows; what it falls to says what a real upload with other settings would get.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from ghost import metrics, photo_changes
from ghost.data import open_dataset
from ghost.pipeline import GhostPipeline


def mask_scores(pipeline: GhostPipeline, data: Path) -> dict[str, np.ndarray]:
    """Per change ("as-is" first), the (frames, 3) mIoU, precision and recall of the frames with a mask."""
    scores: dict[str, list] = {name: [] for name in (photo_changes.AS_IS, *photo_changes.CHANGES)}
    dataset = open_dataset(data)
    for index in range(len(dataset)):
        sample = dataset[index]
        if sample.mask is None:
            continue
        for name in scores:
            prob = pipeline(photo_changes.apply(name, sample.rgb)[0]).mask_prob
            mask = cv2.resize(prob, sample.mask.shape[::-1], interpolation=cv2.INTER_LINEAR) > pipeline.mask_threshold
            scores[name].append((metrics.miou(mask, sample.mask), *metrics.mask_precision_recall(mask, sample.mask)))
    return {name: np.array(rows) for name, rows in scores.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data", type=Path, nargs="+", help="datasets open_dataset reads, with glass masks")
    parser.add_argument("--weights", type=Path, help="a GHOST weights directory (default: the embedded GHOST-lite)")
    args = parser.parse_args()
    pipeline = GhostPipeline.from_pretrained(args.weights) if args.weights else GhostPipeline.from_pretrained()
    print("| data | change | mIoU | precision | recall |\n|---|---|---:|---:|---:|")
    for data in args.data:
        scores = mask_scores(pipeline, data)
        means = {name: np.nanmean(rows, axis=0) for name, rows in scores.items()}
        changed = np.array([means[name] for name in photo_changes.CHANGES])
        rows = [*means.items(), ("mean of the changes", changed.mean(axis=0))]
        rows.append(("lowest over the changes", changed.min(axis=0)))
        for name, (miou, precision, recall) in rows:
            print(f"| {data.name} | {name} | {miou:.3f} | {precision:.3f} | {recall:.3f} |")


if __name__ == "__main__":
    main()
