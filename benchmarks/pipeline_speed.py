"""Per-stage latency of the GHOST pipeline at 256x256, batch 1, for lite and full, fp32 and bf16
(and the embedded weights at the size they were trained at).

Each stage's FLOPs (torch's FlopCounterMode) and this machine's measured matmul throughput are printed
beside its time, so the table shows how far each stage is from the floor (FLOPs / throughput). The peak
memory of a 1280x720 photo through the full pipeline is measured in a fresh subprocess.

    python benchmarks/pipeline_speed.py [--repeats 20] [--threads N] [--no-compile] [--json PATH]

Each size runs four ways: fp32 and bf16 (AMX), each eager and ``torch.compile``d (``GhostPipeline(...,
compile=True)``); a compiled row also gives its first call, which includes the compilation. Full-size
weights are random (a DINOv3 ViT-S/16 and ResNet-34 of the real shapes): speed does not depend on the
values.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from ghost.checkpoint import default_weights_dir, init_weights
from ghost.pipeline import GhostPipeline

STAGES = ("backbone", "transdino", "transdecomp", "dafnet", "geosemtransnet")


def matmul_gflops(dtype: torch.dtype, n: int = 2048, repeats: int = 10) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(2):
        a @ b
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * n**3 * repeats / (time.perf_counter() - start) / 1e9


def stage_calls(pipeline: GhostPipeline):
    """Each stage as a zero-argument callable on fixed inputs at the pipeline's model size (call them
    under bf16 autocast when ``pipeline.bf16``: its weights are bf16 then)."""
    h, w = pipeline.model_size
    image = torch.rand(1, 3, h, w)
    mask = (torch.rand(1, 1, h, w) > 0.5).float()
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=pipeline.bf16):
        features = pipeline.backbone(image)
        alpha, foreground = pipeline.networks["transdecomp"](image, mask)
        normal, _ = pipeline.networks["dafnet"](image, mask, alpha, foreground, features)
    nets = pipeline.networks
    return {
        "backbone": lambda: pipeline.backbone(image),
        # As the pipeline runs it: at its mask size (with its own backbone pass) and mirrored, where
        # the manifest says so.
        "transdino": lambda: pipeline.segment(image, image, features),
        "transdecomp": lambda: nets["transdecomp"](image, mask),
        "dafnet": lambda: nets["dafnet"](image, mask, alpha, foreground, features),
        "geosemtransnet": lambda: nets["geosemtransnet"](image, foreground, alpha, normal, mask, features),
    }


def time_call(call, bf16: bool, repeats: int) -> float:
    context = torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16)
    with torch.inference_mode(), context:
        for _ in range(3):
            call()
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            call()
            times.append(time.perf_counter() - start)
    return float(np.median(times))


def count_flops(call) -> int:
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        call()
    return counter.get_total_flops()


def first_call(pipeline: GhostPipeline) -> float:
    """Seconds of the first pipeline call (for a compiled pipeline: the compilation)."""
    start = time.perf_counter()
    pipeline(np.random.default_rng(1).random((*pipeline.model_size, 3), dtype=np.float32))
    return time.perf_counter() - start


def end_to_end(pipeline: GhostPipeline, repeats: int) -> float:
    """The whole pipeline call on an image of the model size (includes resizing and NumPy conversion)."""
    rgb = np.random.default_rng(0).random((*pipeline.model_size, 3), dtype=np.float32)
    times = []
    for i in range(repeats + 3):
        pipeline.clear_cache()  # time the networks, not the reuse of an identical earlier run
        start = time.perf_counter()
        pipeline(rgb)
        if i >= 3:
            times.append(time.perf_counter() - start)
    return float(np.median(times))


def peak_memory_child(weights: str) -> None:
    """Run in a subprocess: one 1280x720 photo through the pipeline; print peak RSS in MiB."""
    pipeline = GhostPipeline.from_pretrained(weights)
    pipeline(np.random.default_rng(0).random((720, 1280, 3), dtype=np.float32))
    # VmHWM, not getrusage: Linux carries ru_maxrss across exec, so a child would report its parent's peak.
    status = Path("/proc/self/status").read_text()
    peak_kib = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmHWM:"))
    print(peak_kib / 1024)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's, one per core)")
    sizes = ["lite", "full", "embedded"]
    parser.add_argument(
        "--sizes", nargs="+", default=sizes, choices=sizes,
        help="random lite and full weights, and the shipped GHOST-lite (when assets/ has it)",
    )  # fmt: skip
    parser.add_argument(
        "--no-compile", action="store_true", help="skip the torch.compile rows (each compiles for a minute)"
    )
    parser.add_argument("--json", type=Path, help="write the numbers as JSON")
    parser.add_argument("--peak-memory-child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.peak_memory_child:
        peak_memory_child(args.peak_memory_child)
        return

    torch.manual_seed(0)
    throughput = {"fp32": matmul_gflops(torch.float32), "bf16": matmul_gflops(torch.bfloat16)}
    load = os.getloadavg()[0]
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} CPUs, "
        f"load average {load:.1f} at start"
    )
    print(f"matmul throughput (2048^3): fp32 {throughput['fp32']:.0f} GFLOP/s, bf16 {throughput['bf16']:.0f} GFLOP/s\n")
    results: dict = {"matmul_gflops": throughput, "threads": torch.get_num_threads(), "load_average": load}
    header = f"| weights | mode | {' | '.join(STAGES)} | total (sum) | pipeline call | first call |"
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    with tempfile.TemporaryDirectory() as tmp:
        random_sizes = [size for size in args.sizes if size != "embedded"]
        runs = {size: init_weights(Path(tmp) / size, size=size) for size in random_sizes}
        labels = {size: f"{size} @ 256x256" for size in random_sizes}
        if "embedded" in args.sizes and (default_weights_dir() / "manifest.json").is_file():
            h, w = GhostPipeline.from_pretrained().model_size
            runs["embedded"], labels["embedded"] = default_weights_dir(), f"embedded GHOST-lite @ {w}x{h}"
        compile_choices = (False,) if args.no_compile else (False, True)
        modes = [(dtype, compiled) for compiled in compile_choices for dtype in ("fp32", "bf16")]
        for size, weights in runs.items():
            flops = None
            for dtype, compiled in modes:
                bf16 = dtype == "bf16"
                mode = f"{dtype} + compile" if compiled else dtype
                if compiled:  # Dynamo's graphs are per class: drop the previous pipeline's (8 at most)
                    torch._dynamo.reset()
                pipeline = GhostPipeline.from_pretrained(weights, bf16=bf16, compile=compiled)
                first = first_call(pipeline)
                calls = stage_calls(pipeline)
                if flops is None:  # counted on the eager modules: a compiled graph hides its operations
                    flops = {name: count_flops(call) for name, call in calls.items()}
                times = {name: time_call(call, bf16, args.repeats) for name, call in calls.items()}
                total_call = end_to_end(pipeline, args.repeats)
                cells = [
                    f"{times[s] * 1000:.1f} ms ({flops[s] / 1e9:.2f} GF, "
                    f"floor {flops[s] / throughput[dtype] / 1e6:.1f} ms)"
                    for s in STAGES
                ]
                total = sum(times.values())
                print(
                    f"| {labels[size]} | {mode} | {' | '.join(cells)} | {total * 1000:.1f} ms "
                    f"| {total_call * 1000:.1f} ms | {first:.1f} s |",
                    flush=True,
                )
                results.setdefault(size, {})[mode] = {
                    "total_s": total_call,
                    "first_call_s": first,
                    "stages_s": times,
                    "stage_gflops": {k: v / 1e9 for k, v in flops.items()},
                }
        peaks = {}
        for size in random_sizes:
            threads = ["--threads", str(args.threads)] if args.threads else []
            out = subprocess.run(
                [sys.executable, __file__, "--peak-memory-child", str(Path(tmp) / size), *threads],
                capture_output=True,
                text=True,
                check=True,
            )
            peaks[size] = float(out.stdout.strip().splitlines()[-1])
            results[size]["peak_rss_mib_1280x720"] = peaks[size]
    sizes = ", ".join(f"{size} {peak:.0f} MiB" for size, peak in peaks.items())
    if peaks:
        print(f"\npeak RSS of one 1280x720 photo through the pipeline (whole process, fp32): {sizes}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
