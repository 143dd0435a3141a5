"""GhostLayers: the one record that flows through the pipeline, the app, the logs and the metrics.

Conventions, stated once for the whole project:

* Arrays are NumPy, ``float32``, axis order ``(H, W)`` or ``(H, W, C)``, at the *input* resolution
  (``input_size``); the networks ran at ``model_size`` and the pipeline resized their outputs back.
* Colour images (``rgb``, ``textured``, ``composite``) are RGB in [0, 1].
* ``mask_prob`` is TransDINO's probability in [0, 1]; ``mask`` is the binary mask (bool) used by
  every later stage.
* ``alpha`` (opacity) and ``foreground`` (grey intensity F) are in [0, 1] and exactly 0 outside ``mask``.
* ``normal`` is a unit vector per pixel in the OpenCV camera frame (x right, y down, z forward; a
  surface facing the camera has negative z). Pixels outside the mask are 0.
* ``confidence`` is the vMF concentration kappa (> 0, unitless; larger = more certain) inside the
  mask, 0 outside.
* Sizes are ``(H, W)`` tuples. Timings are seconds per stage that ran, keyed by stage name; stages
  reused from an earlier run with the same inputs are listed in ``reused`` instead.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

StageName = Literal["backbone", "transdino", "transdecomp", "dafnet", "geosemtransnet"]
STAGES: tuple[StageName, ...] = ("backbone", "transdino", "transdecomp", "dafnet", "geosemtransnet")

# How a stage's output was obtained, when not by running its network.
Override = Literal["given", "skipped"]


@dataclass(frozen=True)
class GhostLayers:
    """Every intermediate layer of one GHOST run on one image (see the module docstring for units)."""

    rgb: np.ndarray  # (H, W, 3) input image
    mask_prob: np.ndarray  # (H, W) TransDINO probability
    mask: np.ndarray  # (H, W) bool
    alpha: np.ndarray  # (H, W)
    foreground: np.ndarray  # (H, W) grey F
    normal: np.ndarray  # (H, W, 3) unit, OpenCV camera frame
    confidence: np.ndarray  # (H, W) vMF kappa
    textured: np.ndarray  # (H, W, 3) GeoSemTransNet output, whole image
    composite: np.ndarray  # (H, W, 3) textured (or its luma: grey_texture) inside the mask, the input outside
    input_size: tuple[int, int]  # (H, W) of rgb
    model_size: tuple[int, int]  # (H, W) the networks ran at
    timings: dict[str, float] = field(default_factory=dict)
    overrides: dict[str, Override] = field(default_factory=dict)
    reused: tuple[str, ...] = ()  # stages whose outputs came from an earlier run with the same inputs
    trained: bool = True  # False when the weights were randomly initialised

    def __post_init__(self) -> None:
        h, w = self.input_size
        for name, channels in (
            ("rgb", 3),
            ("mask_prob", None),
            ("mask", None),
            ("alpha", None),
            ("foreground", None),
            ("normal", 3),
            ("confidence", None),
            ("textured", 3),
            ("composite", 3),
        ):
            expected = (h, w) if channels is None else (h, w, channels)
            shape = getattr(self, name).shape
            if shape != expected:
                raise ValueError(f"GhostLayers.{name} has shape {shape}, expected {expected}")
        if self.mask.dtype != np.bool_:
            raise ValueError(f"GhostLayers.mask must be bool, got {self.mask.dtype}")

    @property
    def foreground_times_alpha(self) -> np.ndarray:
        """F x alpha, the "foreground" panel of the paper's Fig. 1."""
        return self.foreground * self.alpha

    @property
    def total_time(self) -> float:
        return float(sum(self.timings.values()))

    def replace(self, **changes: object) -> GhostLayers:
        return dataclasses.replace(self, **changes)

    def arrays(self) -> dict[str, np.ndarray]:
        """The per-pixel layers by name (what ``layers.npz`` holds)."""
        return {
            "rgb": self.rgb,
            "mask_prob": self.mask_prob,
            "mask": self.mask,
            "alpha": self.alpha,
            "foreground": self.foreground,
            "normal": self.normal,
            "confidence": self.confidence,
            "textured": self.textured,
            "composite": self.composite,
        }
