"""Two GHOST weight folders timed against each other in one process, rounds interleaved.

This machine's speed moves by up to 2x within minutes (a shared host), so two runs of
pipeline_speed.py minutes apart cannot compare two versions; alternating them in one process can.
Each round times ``--calls`` whole pipeline calls of each folder (median) on a fresh image of the model
size, the stage cache cleared before each call; the table gives every round and the ratio.

    python benchmarks/pipeline_ab.py OLD_DIR [NEW_DIR] [--rounds 6] [--calls 20] [--threads 2]

NEW_DIR defaults to the embedded GHOST-lite in assets/. An older version's folder comes from git:
``git archive 3811c49 assets/weights/ghost-lite | tar -x -C /tmp/v33``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ghost.pipeline import GhostPipeline  # noqa: E402


def median_call_s(pipeline: GhostPipeline, rgb: np.ndarray, calls: int) -> float:
    times = []
    for i in range(calls):
        pipeline.clear_cache()
        image = np.clip(rgb + 1e-4 * i, 0, 1)  # a distinct image: nothing may come from a cache
        start = time.perf_counter()
        pipeline(image)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("old", type=Path, help="GHOST weights folder A")
    parser.add_argument("new", type=Path, nargs="?", default=None, help="folder B (default: the embedded GHOST-lite)")
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--calls", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    pipelines = {"A": GhostPipeline.from_pretrained(args.old), "B": GhostPipeline.from_pretrained(args.new)}
    height, width = pipelines["B"].model_size
    rgb = np.random.default_rng(0).random((height, width, 3), dtype=np.float32)
    for pipeline in pipelines.values():  # warm-up
        median_call_s(pipeline, rgb, 3)
    print(f"A = {args.old}, B = {args.new or 'embedded'}; {width}x{height}, fp32 eager, {args.threads} threads")
    print("| round | A ms | B ms | B / A |\n|---|---:|---:|---:|")
    ratios = []
    for round_ in range(1, args.rounds + 1):
        a, b = (median_call_s(pipelines[k], rgb, args.calls) for k in ("A", "B"))
        ratios.append(b / a)
        print(f"| {round_} | {a * 1000:.1f} | {b * 1000:.1f} | {b / a:.2f} |")
    print(f"median B / A over {args.rounds} rounds: {statistics.median(ratios):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
