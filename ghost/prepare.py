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

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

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

    frames = open_dataset(data)
    count = len(frames) if limit is None else min(limit, len(frames))
    if pipeline is None:
        from ghost.checkpoint import default_weights_dir
        from ghost.pipeline import GhostPipeline

        weights = Path(weights) if weights is not None else default_weights_dir()
        pipeline = GhostPipeline.from_pretrained(weights, dinov3=dinov3, bf16=bf16, compile=compile)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    entries = [
        _prepare_frame(frames[index], pipeline, out, ablate)
        for index in tqdm(range(count), desc="ghost prepare", unit="frame", disable=not progress, file=sys.stderr)
    ]
    manifest = _manifest(data, weights, pipeline, ablate, entries)
    write_manifest(out, manifest)
    return manifest


def _manifest(data: str | Path, weights: Path | None, pipeline: Any, ablate: bool, entries: list) -> dict[str, Any]:
    """The prepared folder's manifest.json: where the images came from, and what to write beside them."""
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
    return manifest


def _prepare_frame(sample: Any, pipeline: Any, out: Path, ablate: bool) -> dict[str, Any]:
    """Write one frame's images and GHOST mask; returns its manifest entry."""
    from ghost.evaluate import ABLATIONS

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
    return {
        "name": sample.name,
        "height": int(h),
        "width": int(w),
        "K": None if sample.K is None else np.asarray(sample.K, dtype=float).tolist(),
        "images": {v: image_path(out, sample.name, v).relative_to(out).as_posix() for v in images},
        "depth": {v: depth_stem(sample.name, v) for v in images},
        "mask": f"{sample.name}/{MASK_NAME}",
    }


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
