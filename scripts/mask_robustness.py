"""How TransDINO's mask holds up when the same photo is taken with other camera settings.

    python scripts/mask_robustness.py [--weights DIR] DATA [DATA ...]

Each frame is run as it is and after each change below, which a real camera makes from one scene to
the next: auto exposure and auto white balance, another tone curve, JPEG, sensor noise, a smaller or
softer image. The table gives mIoU, precision and recall per dataset and change, then the mean and
the lowest over the changes. A mask that only the frames' own look lets it find falls on most rows;
what it falls to says what a real upload with other settings would get.
"""

from __future__ import annotations

import argparse
import io
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from ghost import metrics
from ghost.data import open_dataset
from ghost.pipeline import GhostPipeline


def _jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    buffer = io.BytesIO()
    Image.fromarray((image * 255).round().astype(np.uint8)).save(buffer, "JPEG", quality=quality)
    return np.asarray(Image.open(buffer), dtype=np.float32) / 255


def _noise(image: np.ndarray, sigma: float) -> np.ndarray:
    rng = np.random.default_rng(0)  # the same noise for every model compared
    return image + rng.normal(0.0, sigma, image.shape).astype(np.float32)


def _half_size(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    return cv2.resize(image, (w // 2, h // 2), interpolation=cv2.INTER_AREA)


# Each change takes and returns an (H, W, 3) float32 image in [0, 1] (clipped after the change).
CHANGES: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "exposure x0.6": lambda x: x * 0.6,
    "exposure x1.4": lambda x: x * 1.4,
    "gamma 0.7": lambda x: x**0.7,
    "gamma 1.4": lambda x: x**1.4,
    "warm white balance": lambda x: x * np.float32([1.15, 1.0, 0.85]),
    "cool white balance": lambda x: x * np.float32([0.85, 1.0, 1.15]),
    "contrast x0.6": lambda x: 0.5 + (x - 0.5) * 0.6,
    "JPEG quality 30": lambda x: _jpeg(x, 30),
    "sensor noise 6/255": lambda x: _noise(x, 6 / 255),
    "half size": _half_size,
    "blur 1.5 px": lambda x: cv2.GaussianBlur(x, (0, 0), 1.5),
    "greyscale": lambda x: np.repeat(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=-1),
}


def mask_scores(pipeline: GhostPipeline, data: Path) -> dict[str, np.ndarray]:
    """Per change ("as is" first), the (frames, 3) mIoU, precision and recall of the frames with a mask."""
    scores: dict[str, list] = {"as is": [], **{name: [] for name in CHANGES}}
    dataset = open_dataset(data)
    for index in range(len(dataset)):
        sample = dataset[index]
        if sample.mask is None:
            continue
        rgb = sample.rgb.astype(np.float32) / (255 if sample.rgb.dtype == np.uint8 else 1)
        for name, change in [("as is", lambda x: x), *CHANGES.items()]:
            image = np.clip(change(np.ascontiguousarray(rgb)), 0, 1).astype(np.float32)
            prob = pipeline(image).mask_prob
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
        changed = np.array([means[name] for name in CHANGES])
        rows = [*means.items(), ("mean of the changes", changed.mean(axis=0))]
        rows.append(("lowest over the changes", changed.min(axis=0)))
        for name, (miou, precision, recall) in rows:
            print(f"| {data.name} | {name} | {miou:.3f} | {precision:.3f} | {recall:.3f} |")


if __name__ == "__main__":
    main()
