"""Training cost of each stage on this machine: seconds per step and peak memory, alone and under torchrun.

Each stage trains for ``--steps`` steps of ``ghost train`` (the lite preset, the paper's 256x256 and batch
8 by default) on the first ``--frames`` synth-v1 training frames, once in one process and once in
``--processes`` processes under ``torchrun`` (gloo, one thread each, on the CPU; nccl and one GPU
each with ``--device cuda``). Seconds per step come from the
run's own metrics.csv (wall time at the last step, which includes the first, slower step); peak memory
is the largest resident set of any one process (``wait4``'s ``ru_maxrss``). The table ends with what one
epoch of the paper's ClearPose subset (54,454 frames, batch 8: 6,807 steps) would take at that speed.

    python benchmarks/train_speed.py [--steps 10] [--frames 64] [--processes 2] [--stages transdino mono] \
        [--device cuda]
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SHARED = Path(os.environ.get("GHOST_SHARED_DATA", ROOT.parent / "shared" / "data"))
WEIGHTS = ROOT / "assets" / "weights" / "ghost-lite"
CLEARPOSE_FRAMES = 54_454  # the paper's every-500th-frame training subset
UPSTREAM = {  # what each stage trains on top of: the shipped weights' earlier stages
    "transdino": [],
    "transdecomp": [],
    "dafnet": ["--backbone", str(WEIGHTS), "--transdecomp-run", str(WEIGHTS)],
    "geosemtransnet": ["--backbone", str(WEIGHTS), "--transdecomp-run", str(WEIGHTS)],
    "mono": [],
}


def _subset(frames: int, folder: Path) -> tuple[Path, Path]:
    """The first ``frames`` training frames (and 4 validation frames) of synth-v1, copied into ``folder``."""
    for split, count in (("train", frames), ("val", 4)):
        for source in sorted((SHARED / "synth-v1" / split).iterdir()):
            if source.is_dir():
                target = folder / split / source.name
                target.mkdir(parents=True)
                for path in sorted(source.iterdir())[:count]:
                    shutil.copy(path, target / path.name)
    return folder / "train", folder / "val"


def _run(command: list[str], env: dict[str, str]) -> tuple[int, float]:
    """(exit code, peak resident MB of the largest process) of ``command``."""
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    _, status, usage = os.wait4(process.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        print(process.stderr.read().decode()[-2000:], file=sys.stderr)
    return os.waitstatus_to_exitcode(status), usage.ru_maxrss / 1024


def measure(stage: str, processes: int, data: tuple[Path, Path], args, work: Path) -> dict[str, float]:
    out = work / f"{stage}-{processes}"
    ghost = ["-m", "ghost.cli", "train", stage, "--data", str(data[0]), "--val", str(data[1]), "--out", str(out),
             "--epochs", "100", "--max-steps", str(args.steps), "--batch-size", str(args.batch_size),
             "--resolution", args.resolution, "--val-limit", "2", "--cache", str(work / "cache"),
             "--checkpoint-every", str(10 * args.steps), "--device", args.device, *UPSTREAM[stage]]  # fmt: skip
    env = dict(os.environ)
    if processes == 1:
        command = [sys.executable, *ghost]
    else:
        command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(processes),
                   *ghost]  # fmt: skip
        env["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 2) // processes))
    code, peak = _run(command, env)
    if code != 0:
        raise SystemExit(f"ghost train {stage} ({processes} processes) failed with exit code {code}")
    with (out / "metrics.csv").open() as handle:
        last = list(csv.DictReader(handle))[-1]
    seconds = float(last["wall_time_s"]) / int(last["step"])
    return {"step_s": seconds, "peak_mb": peak, "epoch_h": seconds * CLEARPOSE_FRAMES // args.batch_size / 3600}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--resolution", default="256x256")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--stages", nargs="+", default=list(UPSTREAM), choices=list(UPSTREAM))
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="cpu", help="ghost train's --device")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="ghost-train-speed-") as tmp:
        work = Path(tmp)
        data = _subset(args.frames, work / "data")
        print(
            f"lite preset, {args.resolution}, batch {args.batch_size}, {args.steps} steps, {os.cpu_count()} CPUs, "
            f"device {args.device}"
        )
        print("| stage | processes | s / step | peak MB per process | ClearPose epoch (h) |")
        print("|---|---:|---:|---:|---:|")
        for stage in args.stages:
            for processes in sorted({1, args.processes}):
                row = measure(stage, processes, data, args, work)
                print(f"| {stage} | {processes} | {row['step_s']:.2f} | {row['peak_mb']:.0f} | {row['epoch_h']:.1f} |",
                      flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
