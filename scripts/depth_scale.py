"""How far a depth model's metric scale is off: median predicted / true depth, per frame and per dataset.

    python scripts/depth_scale.py --depth mono-lite [--changes] DATA [DATA ...]

Per frame, the ratio of the medians over the pixels with ground-truth depth outside the glass mask
(where the raw photo shows the true surface); per dataset, the median of the frames' ratios. 1 is a
right scale; mono-lite's target on real photos is 0.8-1.25.

The table also gives the range of the frames' true and predicted median depths. A model that reads
the distance from the image spreads its predictions as the truth spreads; one that has learned only
its training set's distances answers within them, whatever the frame.

``--changes`` adds a row per change of `ghost.photo_changes` (exposure, white balance, tone curve,
JPEG, noise, size, blur, greyscale; K follows a resize): a model whose scale moves with them reads
part of the distance from the camera's settings rather than from the scene.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from ghost import photo_changes
from ghost.data import open_dataset
from ghost.downstream import get_depth_model


def median_depths(
    data: Path, model, limit: int | None = None, change: str = photo_changes.AS_IS
) -> tuple[np.ndarray, np.ndarray]:
    """(true, predicted) median depth of each frame, over the valid pixels outside the mask, with each
    photo first changed by ``change`` (one of ``ghost.photo_changes.CHANGES``, or "as-is")."""
    true, predicted = [], []
    dataset = open_dataset(data)
    for index in range(len(dataset) if limit is None else min(limit, len(dataset))):
        sample = dataset[index]
        rgb, K = photo_changes.apply(change, sample.rgb, sample.K)
        depth = model.predict(rgb, K=K).depth
        if depth.shape != sample.depth.shape:
            depth = cv2.resize(depth, sample.depth.shape[::-1], interpolation=cv2.INTER_LINEAR)
        valid = (sample.depth > 0) & ~sample.mask
        true.append(float(np.median(sample.depth[valid])))
        predicted.append(float(np.median(depth[valid])))
    return np.array(true), np.array(predicted)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data", type=Path, nargs="+", help="datasets open_dataset reads, with depth and masks")
    parser.add_argument("--depth", default="mono-lite", help="depth model name (as for ghost eval)")
    parser.add_argument("--limit", type=int, help="the first N frames of each dataset")
    parser.add_argument("--changes", action="store_true", help="also each photo after each camera change")
    args = parser.parse_args()
    model = get_depth_model(args.depth)
    columns = (
        "data | photo | frames | median predicted / true depth | per frame (first 6) | true depth (m) | predicted (m)"
    )
    print(f"| {columns} |\n|---|---|---:|---:|---|---|---|")
    for data in args.data:
        for change in (photo_changes.AS_IS, *(photo_changes.CHANGES if args.changes else ())):
            true, predicted = median_depths(data, model, args.limit, change)
            ratios = predicted / true
            spread = [f"{np.median(d):.2f} ({d.min():.2f}-{d.max():.2f})" for d in (true, predicted)]
            print(
                f"| {data} | {change} | {len(ratios)} | {np.median(ratios):.2f} "
                f"| {', '.join(f'{r:.2f}' for r in ratios[:6])} | {spread[0]} | {spread[1]} |"
            )


if __name__ == "__main__":
    main()
