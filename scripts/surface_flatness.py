"""How flat a depth model keeps a flat surface: the table under the glass, in millimetres off its plane.

    python scripts/surface_flatness.py [--depth mono-lite] [--weights DIR] [--limit N] DATA [DATA ...]

Per frame, the table is the largest plane of the true depth outside the glass mask (open3d's RANSAC,
points within ``--inlier`` metres of it). Its pixels are back-projected from the predicted depth,
with the frame's K, and scored by their RMS distance from their own best plane: any scale, shift or
tilt of the prediction costs nothing, a table that bulges or dishes does. The true depth scored the
same way gives the sensor's own noise floor. Rows: the true depth, the model on the raw photo, and on
the GHOST composite (the table is the same photo there; what changes is what the model makes of the
glass standing on it). A monocular model's point cloud of a real photo is only as useful as this is
small.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ghost import geometry
from ghost.data import open_dataset
from ghost.downstream import get_depth_model
from ghost.pipeline import GhostPipeline

MIN_TABLE_PIXELS = 500  # a frame whose plane covers fewer pixels shows no table worth scoring


def plane_rms(points: np.ndarray) -> float:
    """RMS distance (metres) of points (N, 3) from their least-squares plane."""
    centred = points - points.mean(axis=0)
    normal = np.linalg.svd(centred, full_matrices=False)[2][-1]
    return float(np.sqrt(np.mean((centred @ normal) ** 2)))


def table_pixels(points: np.ndarray, depth: np.ndarray, glass: np.ndarray, inlier: float) -> np.ndarray:
    """(H, W) bool: the pixels outside ``glass`` whose true points ((H, W, 3), back-projected from
    ``depth``) lie on their largest plane."""
    import open3d as o3d

    outside = (depth > 0) & ~glass
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[outside]))
    o3d.utility.random.seed(0)  # RANSAC draws its samples: the same table on every run
    _, inliers = cloud.segment_plane(distance_threshold=inlier, ransac_n=3, num_iterations=1000)
    table = np.zeros(depth.size, dtype=bool)
    table[np.flatnonzero(outside)[np.asarray(inliers, dtype=np.int64)]] = True
    return table.reshape(depth.shape)


def flatness(data: Path, model, pipeline: GhostPipeline, *, inlier: float, limit: int | None) -> np.ndarray:
    """(frames, 3) RMS off-plane distance of the table: true depth, raw photo, GHOST composite."""
    dataset = open_dataset(data)
    rows = []
    for index in range(len(dataset) if limit is None else min(limit, len(dataset))):
        sample = dataset[index]
        if sample.depth is None or sample.mask is None or sample.K is None:
            continue
        true_points = geometry.backproject(sample.depth, sample.K)
        table = table_pixels(true_points, sample.depth, sample.mask, inlier)
        if table.sum() < MIN_TABLE_PIXELS:
            continue
        row = [plane_rms(true_points[table])]
        for image in (sample.rgb, pipeline(sample.rgb).composite):
            depth = model.predict(image, K=sample.K).depth
            row.append(plane_rms(geometry.backproject(depth, sample.K)[table & (depth > 0)]))
        rows.append(row)
    return np.array(rows).reshape(-1, 3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data", type=Path, nargs="+", help="datasets open_dataset reads, with depth, K and masks")
    parser.add_argument(
        "--depth", default="mono-lite", help="depth model spec, as for ghost eval (mono-lite:DIR: other weights)"
    )
    parser.add_argument("--weights", type=Path, help="a GHOST weights directory (default: the embedded GHOST-lite)")
    parser.add_argument("--limit", type=int, help="the first N frames of each dataset")
    parser.add_argument("--inlier", type=float, default=0.01, help="RANSAC's plane distance in metres (1 cm)")
    args = parser.parse_args()
    model = get_depth_model(args.depth)
    pipeline = GhostPipeline.from_pretrained(args.weights) if args.weights else GhostPipeline.from_pretrained()
    print("| data | frames | table off its plane, RMS mm: true depth | raw photo | GHOST composite |")
    print("|---|---:|---:|---:|---:|")
    for data in args.data:
        rows = flatness(data, model, pipeline, inlier=args.inlier, limit=args.limit) * 1000
        true, raw, ghost = rows.mean(axis=0) if len(rows) else (np.nan,) * 3
        print(f"| {data.name} | {len(rows)} | {true:.1f} | {raw:.1f} | {ghost:.1f} |")


if __name__ == "__main__":
    main()
