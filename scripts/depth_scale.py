"""How far a depth model's metric scale is off: median predicted / true depth, per frame and per dataset.

    python scripts/depth_scale.py --depth mono-lite DATA [DATA ...]

Per frame, the ratio of the medians over the pixels with ground-truth depth outside the glass mask
(where the raw photo shows the true surface); per dataset, the median of the frames' ratios. 1 is a
right scale; mono-lite's target on real photos is 0.8-1.25.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ghost.data import open_dataset
from ghost.downstream import get_depth_model


def scale_ratios(data: Path, model) -> list[float]:
    ratios = []
    for sample in open_dataset(data):
        predicted = model.predict(sample.rgb, K=sample.K).depth
        valid = (sample.depth > 0) & ~sample.mask
        ratios.append(float(np.median(predicted[valid]) / np.median(sample.depth[valid])))
    return ratios


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data", type=Path, nargs="+", help="datasets open_dataset reads, with depth and masks")
    parser.add_argument("--depth", default="mono-lite", help="depth model name (as for ghost eval)")
    args = parser.parse_args()
    model = get_depth_model(args.depth)
    print("| data | frames | median predicted / true depth | per frame (first 6) |\n|---|---:|---:|---|")
    for data in args.data:
        ratios = scale_ratios(data, model)
        print(f"| {data} | {len(ratios)} | {np.median(ratios):.2f} | {', '.join(f'{r:.2f}' for r in ratios[:6])} |")


if __name__ == "__main__":
    main()
