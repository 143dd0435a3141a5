"""The ``file`` depth model: depth maps computed elsewhere (e.g. on a GPU machine), read by frame.

Directory layout (``get_depth_model("file:DIR")``)::

    DIR/model.json                   optional: {"name": "moge-2", "metric": true}
    DIR/<frame>/<variant>.npy        float (H, W): metres, or relative depth when not metric;
                                     0, inf and NaN mark invalid pixels
    DIR/<frame>/<variant>.exr        first channel, metres (or relative)
    DIR/<frame>/<variant>.png        16-bit, millimetres (always metric)

``<frame>`` is the Sample's name (it may hold a "/" for datasets made of sub-folders, giving
nested folders) and ``<variant>`` the image the depth was predicted from: ``raw`` (the photo),
``ghost`` (the GHOST composite), ``opaque`` (the painted ground-truth image), or an ablation row
(``tdino+gstnet``, ``tdino+daf+gstnet``, ``tdino+tdecomp+gstnet``). ``predict`` is called with
``key="<frame>/<variant>"``. A map whose size differs from the image is resized to it (nearest
neighbour, so that no depth is invented across edges or holes).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from ghost.data.io import DEPTH_SUFFIXES, read_depth
from ghost.downstream.base import DepthPrediction


class FileDepthModel:
    """Reads ``DIR/<frame>/<variant>.{npy,exr,png}`` (see the module docstring).

    Args:
        root: the directory.
        metric: whether the maps are in metres; default: ``model.json``'s "metric", else True.
        name: a label for tables; default: ``model.json``'s "name", else "file:<root>".
    """

    def __init__(self, root: str | Path, *, metric: bool | None = None, name: str | None = None) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"no such depth directory: {self.root}")
        info = self._read_info()
        self.metric = bool(info.get("metric", True)) if metric is None else metric
        self.name = name or str(info.get("name", f"file:{self.root}"))

    def _read_info(self) -> dict:
        path = self.root / "model.json"
        if not path.is_file():
            return {}
        try:
            info = json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise ValueError(f"cannot parse {path}: {error}") from error
        if not isinstance(info, dict):
            raise ValueError(f"{path} must hold a JSON object")
        return info

    def path_for(self, key: str) -> Path:
        """The file holding ``key`` ("<frame>/<variant>"): the first of .npy, .exr, .png that exists."""
        candidates = [self.root / f"{key}{suffix}" for suffix in DEPTH_SUFFIXES]
        for path in candidates:
            if path.is_file():
                return path
        raise FileNotFoundError(f"no depth map for {key!r}: tried {', '.join(str(p) for p in candidates)}")

    def predict(self, rgb: np.ndarray, *, K: np.ndarray | None = None, key: str | None = None) -> DepthPrediction:
        if key is None:
            raise ValueError("the file depth model needs key='<frame>/<variant>' to find its depth map")
        path = self.path_for(key)
        depth = read_depth(path)
        h, w = np.shape(rgb)[:2]
        if depth.shape != (h, w):
            depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        metric = self.metric or path.suffix == ".png"  # millimetre PNGs are metric by definition
        return DepthPrediction(depth=depth, K=None, confidence=None, metric=metric)
