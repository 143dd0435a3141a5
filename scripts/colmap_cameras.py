"""How well COLMAP places rendered sequences' photos without their poses: a table per sequence.

For each sequence folder (``ghost.data.sequence`` layout, with cameras.json), COLMAP estimates every
view's camera from the photos alone, as for photos uploaded to the app (no K, no poses;
``ghost.recon.colmap.estimate_cameras``). The table gives, per mapper, how many views were placed,
the camera centres' mean distance to the true ones after a Sim(3) (Umeyama), the focal length against
the true one, and the seconds.

    python scripts/colmap_cameras.py SEQUENCES... [--mapper auto incremental global]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ghost import geometry  # noqa: E402
from ghost.data.sequence import open_sequences  # noqa: E402
from ghost.recon.colmap import MAPPERS, estimate_cameras  # noqa: E402


def place(sequence, mapper: str) -> str:
    start = time.perf_counter()
    try:
        estimate = estimate_cameras([view.rgb for view in sequence.views], mapper=mapper)
    except ValueError as error:
        return f"{str(error).split(';')[0]} | – | – | {time.perf_counter() - start:.1f}"
    found, true = geometry.camera_centres(estimate.poses), sequence.camera_centres()
    error = np.linalg.norm(geometry.umeyama(found, true).apply(found) - true, axis=1).mean()
    focal = estimate.K[0, 0, 0] / sequence.K[0, 0, 0]
    return f"all {len(sequence)} | {error * 1000:.1f} | {focal:.2f} | {time.perf_counter() - start:.1f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path, help="sequence folders, or folders of them")
    parser.add_argument("--mapper", nargs="+", choices=MAPPERS, default=["incremental", "auto"])
    args = parser.parse_args()
    print("| sequence | mapper | views placed | centre error (mm) | focal / true | s |")
    print("|---|---|---|---:|---:|---:|")
    for folder in args.folders:
        for sequence in open_sequences(folder):
            for mapper in args.mapper:
                print(f"| {folder.name}/{sequence.name} | {mapper} | {place(sequence, mapper)} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
