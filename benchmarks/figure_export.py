"""The figure export's layout: seconds, file size and the process's peak memory per format and DPI.

Times ``ghost_viz.figure.figure_bytes`` on a 1280x720 run of the embedded default (random weights when
assets/ has none) with two stand-in cloud renders of the browser's size; the browser's own renders are
not included. Peak memory is the process's high-water mark after each row (it only grows).

    python benchmarks/figure_export.py [--dpi 100 200 600]
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ghost_viz.app import demo_sample  # noqa: E402
from ghost_viz.figure import CloudRender, figure_bytes  # noqa: E402
from ghost_viz.state import RunOptions  # noqa: E402
from ghost_viz.tab import GLASS_RENDER_SIZE, RENDER_SIZE  # noqa: E402
from ghost_viz.testing import default_or_random_engine  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dpi", type=int, nargs="+", default=[100, 200, 600])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        engine, models = default_or_random_engine(Path(tmp))
        result = engine.compute(demo_sample(720, 1280), RunOptions(), {}, index=1)
    view = np.full((*RENDER_SIZE, 3), 200, np.uint8)
    glass = np.full((*GLASS_RENDER_SIZE, 3), 180, np.uint8)
    renders = {name: CloudRender(view, glass) for name in ("raw", "ghost")}
    print(f"1280x720 run ({models}), 2 cloud renders")
    print("| format | DPI | seconds | MB | peak RSS MB |")
    print("|---|---:|---:|---:|---:|")
    for fmt in ("png", "pdf"):
        for dpi in args.dpi:
            start = time.perf_counter()
            data = figure_bytes(result, renders, fmt=fmt, dpi=dpi)
            seconds = time.perf_counter() - start
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            print(f"| {fmt} | {dpi} | {seconds:.2f} | {len(data) / 2**20:.1f} | {peak:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
