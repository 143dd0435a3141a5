"""``ghost prepare``: write every image a depth model must see, for depth computed on another machine.

Heavy depth models (MoGe-2, Depth Anything 3, Metric3D v2, ...) usually run on a GPU box. ``prepare``
runs GHOST here and writes, per frame, the raw photo and the GHOST composite (plus the painted
ground truth and the ablation composites when ``ghost eval`` will ask for them) in a layout that any
script can walk. The remote script writes one depth map beside each image; ``--depth file:OUT``
then reads them back, in ``ghost eval`` and in the app (``ghost.downstream.file``).

Layout of ``OUT`` (``<frame>`` may contain "/" for nested datasets)::

    OUT/manifest.json                  frames, sizes, K, the files below (see ``write_manifest``)
    OUT/<frame>/raw.rgb.png            the photo, 8-bit RGB
    OUT/<frame>/ghost.rgb.png          the GHOST composite
    OUT/<frame>/opaque.rgb.png         the painted objects (datasets that have them)
    OUT/<frame>/<ablation>.rgb.png     with --ablate: tdino+gstnet, tdino+daf+gstnet, tdino+tdecomp+gstnet
    OUT/<frame>/mask.png               GHOST's object mask, 0 / 255
    -- written back by the depth machine --
    OUT/model.json                     {"name": "moge-2", "metric": true}
    OUT/<frame>/<variant>.npy          float32 (H, W) depth (or .exr, or 16-bit .png in millimetres)

Images are called ``<variant>.rgb.png``, not ``<variant>.png``, because the ``file`` model reads
``<variant>.png`` as a 16-bit millimetre depth map: the depth written back beside an image must
never overwrite it.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ghost.cli import add_pipeline_arguments
from ghost.data.io import DEPTH_SUFFIXES

MANIFEST = "manifest.json"
IMAGE_SUFFIX = ".rgb.png"
MASK_NAME = "mask.png"
FORMAT = "ghost-prepare"
FORMAT_VERSION = 1


def image_path(out: Path, frame: str, variant: str) -> Path:
    return out / frame / f"{variant}{IMAGE_SUFFIX}"


def depth_stem(frame: str, variant: str) -> str:
    """Where the depth for (frame, variant) goes, relative to OUT, without its suffix: the file model's key."""
    return f"{frame}/{variant}"


def _write_rgb(path: Path, rgb: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    image = np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")


def _write_mask(path: Path, mask: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), np.where(mask, 255, 0).astype(np.uint8)):
        raise OSError(f"could not write {path}")


def prepare(
    data: str | Path,
    out: str | Path,
    *,
    weights: str | Path | None = None,
    pipeline: Any = None,
    dinov3: str | Path | None = None,
    bf16: bool = False,
    compile: bool = False,
    ablate: bool = False,
    limit: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run GHOST on each frame of ``data`` and write the images and ``manifest.json`` to ``out``.

    Args:
        data: a dataset folder (anything ``open_dataset`` reads).
        weights: GHOST weights directory; default the embedded GHOST-lite. Ignored with ``pipeline``.
        pipeline: a ready ``GhostPipeline`` (or a callable with its signature).
        dinov3, bf16, compile: as for ``GhostPipeline.from_pretrained`` (a local DINOv3 folder; bf16
            autocast; torch.compile the networks).
        ablate: also write the Table 5 composites, which ``ghost eval --ablate`` asks for.
        limit: only the first N frames (``ghost eval --limit N`` scores the same ones).

    Returns:
        The manifest (also written to ``out/manifest.json``).
    """
    from tqdm import tqdm

    from ghost.data import open_dataset
    from ghost.evaluate import ABLATIONS

    frames = open_dataset(data)
    count = len(frames) if limit is None else min(limit, len(frames))
    if pipeline is None:
        from ghost.checkpoint import default_weights_dir
        from ghost.pipeline import GhostPipeline

        weights = Path(weights) if weights is not None else default_weights_dir()
        pipeline = GhostPipeline.from_pretrained(weights, dinov3=dinov3, bf16=bf16, compile=compile)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    entries = []
    for index in tqdm(range(count), desc="ghost prepare", unit="frame", disable=not progress, file=sys.stderr):
        sample = frames[index]
        layers = pipeline(sample.rgb)
        images = {"raw": sample.rgb, "ghost": layers.composite}
        if ablate:
            images.update({row: pipeline(sample.rgb, skip=skip).composite for row, skip in ABLATIONS.items()})
        if sample.opaque_rgb is not None:
            images["opaque"] = sample.opaque_rgb
        for variant, image in images.items():
            _write_rgb(image_path(out, sample.name, variant), image)
            # Depth left from an earlier run answers another image now: remove it rather than score it.
            for suffix in DEPTH_SUFFIXES:
                (out / f"{depth_stem(sample.name, variant)}{suffix}").unlink(missing_ok=True)
        _write_mask(out / sample.name / MASK_NAME, layers.mask)
        h, w = sample.rgb.shape[:2]
        entries.append(
            {
                "name": sample.name,
                "height": int(h),
                "width": int(w),
                "K": None if sample.K is None else np.asarray(sample.K, dtype=float).tolist(),
                "images": {v: image_path(out, sample.name, v).relative_to(out).as_posix() for v in images},
                "depth": {v: depth_stem(sample.name, v) for v in images},
                "mask": f"{sample.name}/{MASK_NAME}",
            }
        )
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "data": str(Path(data).resolve()),
        "ghost_weights": str(Path(weights).resolve()) if weights is not None else None,
        "ghost_trained": bool(getattr(pipeline, "trained", True)),
        "ablate": ablate,
        "depth_suffixes": list(DEPTH_SUFFIXES),
        "how_to": (
            "For each frame and each key of 'images', predict depth from that image and write it to "
            "'<depth stem>.npy' (float32 (H, W), 0/inf/NaN = invalid), '.exr' or '.png' (uint16 millimetres) "
            'beside it; write model.json {"name": ..., "metric": true|false} at the top; then run '
            "ghost eval --depth file:<this folder>."
        ),
        "frames": entries,
    }
    write_manifest(out, manifest)
    return manifest


def write_manifest(out: Path, manifest: dict[str, Any]) -> Path:
    """``manifest.json``: format, data, ghost_weights, ablate, depth_suffixes, how_to, and per frame
    name, height, width, K (3x3 lists or null), images {variant: path}, depth {variant: stem}, mask."""
    path = Path(out) / MANIFEST
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def read_manifest(out: str | Path) -> dict[str, Any]:
    path = Path(out) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"no {MANIFEST} in {out}: run `ghost prepare --data DIR --out {out}` first")
    manifest = json.loads(path.read_text())
    if manifest.get("format") != FORMAT:
        raise ValueError(f"{path} is not a ghost prepare manifest")
    return manifest


def predict_prepared(
    out: str | Path,
    depth_model: Any,
    *,
    suffix: str = ".npy",
    name: str | None = None,
    progress: bool = True,
) -> int:
    """The depth machine's side, for machines with ``ghost`` installed: run ``depth_model`` on every
    prepared image and write its depth beside it, and ``model.json``. Returns the maps written.

    Any other script can do the same from manifest.json alone (docs/DOWNSTREAM.md, Round trip).
    """
    from tqdm import tqdm

    from ghost.data.io import read_image, write_depth

    if suffix not in DEPTH_SUFFIXES:
        raise ValueError(f"suffix must be one of {DEPTH_SUFFIXES}, not {suffix!r}")
    out = Path(out)
    manifest = read_manifest(out)
    metric = None
    written = 0
    jobs = [(frame, variant, rel) for frame in manifest["frames"] for variant, rel in frame["images"].items()]
    for frame, variant, rel in tqdm(jobs, desc="predict depth", unit="image", disable=not progress, file=sys.stderr):
        K = None if frame.get("K") is None else np.asarray(frame["K"], dtype=np.float64)
        prediction = depth_model.predict(read_image(out / rel), K=K, key=f"{frame['name']}/{variant}")
        if suffix == ".png" and not prediction.metric:
            raise ValueError("16-bit millimetre PNGs are metric by definition; write relative depth as .npy or .exr")
        metric = prediction.metric if metric is None else metric and prediction.metric
        write_depth(out / f"{frame['depth'][variant]}{suffix}", prediction.depth)
        written += 1
    info = {"name": name or getattr(depth_model, "name", type(depth_model).__name__), "metric": bool(metric)}
    (out / "model.json").write_text(json.dumps(info, indent=2) + "\n")
    return written


# --- command line -----------------------------------------------------------------------------


def add_prepare_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``ghost prepare``."""
    parser.add_argument(
        "--data", type=Path, required=True, help="dataset folder (ClearGrasp, synth-v1, a folder of images)"
    )
    parser.add_argument(
        "--out", type=Path, required=True, help="output folder: <frame>/<variant>.rgb.png + manifest.json"
    )
    add_pipeline_arguments(parser)
    parser.add_argument(
        "--ablate", action="store_true", help="also write the Table 5 composites (for ghost eval --ablate)"
    )
    parser.add_argument("--limit", type=int, help="only the first N frames")


def run_prepare_command(args: argparse.Namespace) -> int:
    """Run ``ghost prepare`` from parsed arguments; 0 on success, 2 on a setup error."""
    try:
        manifest = prepare(
            args.data,
            args.out,
            weights=args.weights,
            dinov3=args.dinov3,
            bf16=args.bf16,
            compile=args.compile,
            ablate=args.ablate,
            limit=args.limit,
        )
    except (FileNotFoundError, ValueError) as error:
        print(f"ghost prepare: {error}", file=sys.stderr)
        return 2
    frames = manifest["frames"]
    variants = sorted({v for f in frames for v in f["images"]})
    print(f"wrote {len(frames)} frames ({', '.join(variants)}) and {MANIFEST} to {args.out}")
    if not manifest["ghost_trained"]:
        print(
            "ghost prepare: warning: the GHOST weights are untrained (random): the composites are meaningless",
            file=sys.stderr,
        )
    print(
        "next: write <frame>/<variant>.npy beside each image, then: "
        f"ghost eval --data {args.data} --depth file:{args.out}"
    )
    return 0


def _main(argv: Sequence[str] | None = None) -> int:
    """``python -m ghost.prepare predict OUT --depth NAME --depth-weights PATH``: the depth machine's side."""
    from ghost.downstream import get_depth_model
    from ghost.downstream.common import depth_model_options

    parser = argparse.ArgumentParser(prog="python -m ghost.prepare", description=_main.__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    predict = commands.add_parser("predict", help="write depth beside every prepared image")
    predict.add_argument("out", type=Path, help="the folder `ghost prepare` wrote")
    predict.add_argument("--depth", required=True, help="depth model spec, e.g. moge2, da3, depth-pro")
    predict.add_argument("--depth-weights", type=Path, help="the depth model's weights (file or folder)")
    predict.add_argument("--depth-variant", help="model variant, where the model has several")
    predict.add_argument("--depth-option", action="append", metavar="KEY=VALUE", help="model option (repeatable)")
    predict.add_argument("--format", choices=[s.lstrip(".") for s in DEPTH_SUFFIXES], default="npy")
    args = parser.parse_args(argv)
    try:
        model = get_depth_model(args.depth, **depth_model_options(args))
        written = predict_prepared(args.out, model, suffix=f".{args.format}")
    except (FileNotFoundError, ValueError) as error:
        print(f"ghost prepare predict: {error}", file=sys.stderr)
        return 2
    print(f"wrote {written} depth maps and model.json to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(_main())
