"""Decode a dataset once into compact in-memory tensors, kept on disk as one safetensors file.

Training on a 2-core CPU cannot afford to decode JPEGs and EXRs every step: a split is decoded once
(colours as uint8, depth and normals as float16, masks as uint8, K as float32) at one size, stored at
``CACHE/<name>-<H>x<W>.safetensors``, and loaded whole for every later run.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from ghost.data import open_dataset
from ghost.data.sample import COLOUR_FIELDS, DEPTH_FIELDS, Sample

FIELDS = COLOUR_FIELDS + ("mask", "normals") + DEPTH_FIELDS


def _encode(field: str, array: np.ndarray) -> torch.Tensor:
    if field in COLOUR_FIELDS:
        return torch.from_numpy(np.clip(np.round(array * 255), 0, 255).astype(np.uint8).transpose(2, 0, 1).copy())
    if field == "mask":
        return torch.from_numpy(array.astype(np.uint8)[None].copy())
    if field == "normals":
        return torch.from_numpy(array.astype(np.float16).transpose(2, 0, 1).copy())
    return torch.from_numpy(array.astype(np.float16)[None].copy())


def decode(field: str, tensor: torch.Tensor) -> torch.Tensor:
    """A cached field as float32 in the library's units (colours in [0, 1], mask in {0, 1})."""
    if field in COLOUR_FIELDS:
        return tensor.float() / 255.0
    return tensor.float()


def build_cache(
    data: str | Path, size: tuple[int, int], cache_dir: str | Path, *, every: int = 1
) -> dict[str, torch.Tensor]:
    """Stacked fields of every frame under ``data`` at ``size`` (H, W), plus ``K`` (N, 3, 3).

    A field appears only if every frame has it. ``every``: ClearPose's frame sampling (``open_dataset``).
    Reuses ``cache_dir``'s file when present.
    """
    data = Path(data).resolve()
    tag = hashlib.sha1(str(data).encode()).hexdigest()[:8]
    sampled = "" if every == 1 else f"-every{every}"
    path = Path(cache_dir) / f"{data.name}-{tag}{sampled}-{size[0]}x{size[1]}.safetensors"
    if path.is_file():
        return load_file(str(path))
    tensors = encode_samples(open_dataset(data, every=every), size)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    save_file(tensors, str(tmp))
    tmp.rename(path)
    return tensors


def encode_samples(samples: Sequence[Sample], size: tuple[int, int]) -> dict[str, torch.Tensor]:
    """Stack the frames' fields at ``size`` (H, W); a field appears only if every frame has it."""
    columns: dict[str, list[torch.Tensor]] = {f: [] for f in FIELDS + ("K",)}
    for i in range(len(samples)):
        sample = samples[i].resized(*size)
        for field in FIELDS:
            value = getattr(sample, field)
            if value is not None:
                columns[field].append(_encode(field, value))
        if sample.K is not None:
            columns["K"].append(torch.from_numpy(np.asarray(sample.K, dtype=np.float32)))
    return {f: torch.stack(v) for f, v in columns.items() if len(v) == len(samples)}


def concat_caches(caches: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Frames of several caches together, keeping only the fields all of them have."""
    keys = set.intersection(*(set(c) for c in caches))
    return {k: torch.cat([c[k] for c in caches]) for k in sorted(keys)}
