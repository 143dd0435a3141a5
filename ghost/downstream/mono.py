"""mono-lite: the embedded monocular metric-depth model, a stand-in for Depth Anything 3 / MoGe-2.

Trained here only on opaque worlds (synth-v1's painted twins and glass-free backgrounds, see
``assets/weights/mono-lite/README.md``): like the real foundation models it has never seen glass, so
on a raw photo it reports roughly the depth *behind* the glass, the failure GHOST exists to fix.

Scale handling follows Metric3D's canonical camera: the network predicts depth as seen by a camera
with a canonical focal length (``canonical_fx`` in image widths, 0.866 = 60 degrees horizontal field
of view). An object of size S at depth d imaged with focal f looks like one at d * f_c / f imaged with
f_c, so the metric depth is ``canonical * (fx / W) / canonical_fx``. Without that, a monocular model
cannot tell a wide-angle near view from a narrow far one, and a 2-core-CPU-sized model wastes most of
its capacity guessing the focal length. When K is unknown the canonical camera itself is assumed.

Weights directory (``assets/weights/mono-lite`` by default)::

    config.json          {"format_version": 1, "config": MonoLiteConfig fields, "provenance": {...}}
    model.safetensors    the network (fp16 or fp32; loaded into fp32)
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ghost.backbones import IMAGENET_MEAN, IMAGENET_STD, efficientnet_lite_encoder, efficientnet_lite_pyramid_channels
from ghost.downstream.base import DepthPrediction
from ghost.downstream.common import check_rgb

FORMAT_VERSION = 1
DEFAULT_WEIGHTS_DIR = Path(__file__).resolve().parent.parent.parent / "assets" / "weights" / "mono-lite"


@dataclass
class MonoLiteConfig:
    """Network and camera settings.

    widths: channels per encoder level (strides 2, 4, 8, 16, 32). Five levels so the /32 bottleneck
        sees the whole table at 128 px input; residual blocks rather than plain convs so a ~3 M
        network trains in minutes.
    blocks: residual blocks per encoder level.
    input_width: the image width the network runs at (height follows the image's aspect ratio,
        padded to a multiple of 32).
    canonical_fx: the canonical focal length in image widths.
    depth_offset: log of the depth the head predicts at zero output (metres, canonical camera);
        centred on synth-v1's distances so training starts near the answer.
    encoder: "conv" (the residual encoder sized by ``widths`` and ``blocks``) or an ImageNet
        EfficientNet-Lite ("efficientnet-lite0", ...), whose outputs at strides 2-32 replace the five
        levels: a prior for scale and shape learned from real photos, which renders alone lack.
    encoder_weights: a ``ghost convert``-ed EfficientNet-Lite file loaded at construction (the
        ImageNet start of training); None when the weights come with a mono-lite directory.
    encoder_frozen_stride: the EfficientNet-Lite's stem and blocks up to this stride keep their
        ImageNet weights and BatchNorm statistics while training.
    """

    widths: tuple[int, ...] = (32, 48, 96, 160, 224)
    blocks: tuple[int, ...] = (1, 2, 2, 2, 2)
    decoder_widths: tuple[int, ...] = (160, 96, 64, 32, 24)
    input_width: int = 128
    canonical_fx: float = 0.866
    depth_offset: float = math.log(0.6)
    encoder: str = "conv"
    encoder_weights: str | None = None
    encoder_frozen_stride: int = 8


class ResidualBlock(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(channels),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.body(x))


def _down(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)
    )


class UpBlock(nn.Module):
    def __init__(self, c_in: int, c_skip: int, c_out: int) -> None:
        super().__init__()
        self.fuse = nn.Sequential(
            nn.Conv2d(c_in + c_skip, c_out, 3, padding=1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
            nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None) -> torch.Tensor:
        size = skip.shape[-2:] if skip is not None else (x.shape[-2] * 2, x.shape[-1] * 2)
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
        return self.fuse(torch.cat([x, skip], 1) if skip is not None else x)


class MonoLite(nn.Module):
    """U-Net from RGB (B, 3, H, W) in [0, 1] to canonical-camera log depth (B, 1, H, W); H, W multiples of 32.

    A global-context vector (mean of the bottleneck, broadcast back) is added at the bottleneck:
    absolute scale is a whole-image property (table size, texture scale) that local features miss.
    """

    def __init__(self, config: MonoLiteConfig) -> None:
        super().__init__()
        self.config = config
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if config.encoder == "conv":
            widths, blocks = tuple(config.widths), tuple(config.blocks)
            levels, c_in = [], 3
            for width, n in zip(widths, blocks):
                levels.append(nn.Sequential(_down(c_in, width), *(ResidualBlock(width) for _ in range(n))))
                c_in = width
            self.encoder = nn.ModuleList(levels)
        else:
            widths = efficientnet_lite_pyramid_channels(config.encoder, self.ENCODER_STRIDES)
            self.efficientnet = efficientnet_lite_encoder(
                config.encoder, config.encoder_weights, config.encoder_frozen_stride
            )
        self.context = nn.Sequential(
            nn.Linear(widths[-1], widths[-1]), nn.ReLU(inplace=True), nn.Linear(widths[-1], widths[-1])
        )
        ups, c = [], widths[-1]
        skips = list(widths[:-1][::-1]) + [0]  # the last up-step returns to full resolution without a skip
        for skip, out in zip(skips, config.decoder_widths):
            ups.append(UpBlock(c, skip, out))
            c = out
        self.decoder = nn.ModuleList(ups)
        self.head = nn.Conv2d(c, 1, 3, padding=1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    ENCODER_STRIDES = (2, 4, 8, 16, 32)

    def encode(self, rgb: torch.Tensor) -> list[torch.Tensor]:
        """The encoder's maps at strides 2, 4, 8, 16 and 32, finest first."""
        if self.config.encoder != "conv":
            return list(self.efficientnet.pyramid(rgb, self.ENCODER_STRIDES))
        x = (rgb - self.mean) / self.std
        feats = []
        for level in self.encoder:
            x = level(x)
            feats.append(x)
        return feats

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """Log of the canonical-camera depth in metres."""
        feats = self.encode(rgb)
        x = feats[-1]
        x = x + self.context(x.mean(dim=(2, 3)))[:, :, None, None]
        skips = feats[:-1][::-1] + [None]
        for up, skip in zip(self.decoder, skips):
            x = up(x, skip)
        return self.head(x).float() + self.config.depth_offset


def focal_scale(K: torch.Tensor | np.ndarray | None, width: int, canonical_fx: float) -> float | torch.Tensor:
    """metric depth / canonical depth = (fx / W) / canonical_fx; 1 when K is unknown."""
    if K is None:
        return 1.0
    return K[..., 0, 0] / width / canonical_fx


def save_mono(
    root: str | Path, model: MonoLite, provenance: dict, *, dtype: torch.dtype | None = torch.float16
) -> Path:
    from ghost.checkpoint import save_module

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    save_module(model, root / "model.safetensors", dtype=dtype)
    config = {**dataclasses.asdict(model.config), "encoder_weights": None}  # the weights are in model.safetensors
    info = {"format_version": FORMAT_VERSION, "config": config, "provenance": provenance}
    (root / "config.json").write_text(json.dumps(info, indent=2) + "\n")
    return root


def load_mono(root: str | Path) -> tuple[MonoLite, dict]:
    from ghost.checkpoint import load_module

    root = Path(root)
    config_path, weights_path = root / "config.json", root / "model.safetensors"
    if not config_path.is_file() or not weights_path.is_file():
        raise FileNotFoundError(
            f"no mono-lite weights at {root} (looked for {config_path} and {weights_path}); train them with "
            "`ghost train mono --data shared/data/synth-v1/train --out DIR` and pass "
            "`--depth mono-lite:DIR`, or restore assets/weights/mono-lite from the repository"
        )
    info = json.loads(config_path.read_text())
    if info.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{config_path} has format_version {info.get('format_version')!r}; expected {FORMAT_VERSION}")
    model = MonoLite(MonoLiteConfig(**{**info["config"], "encoder_weights": None}))
    load_module(model, weights_path)  # checks every key and shape, naming the file and tensor at fault
    return model.eval(), info


MAX_INPUT_ASPECT = 4  # the network's input is at most input_width x 4 input_width


class MonoLiteDepth:
    """The DepthModel adapter: ``get_depth_model("mono-lite")`` or ``"mono-lite:DIR"``.

    ``predict`` resizes the image to ``input_width`` wide (keeping the aspect ratio up to
    ``MAX_INPUT_ASPECT`` tall, squeezing a taller one, padding the height to a multiple of 32 by
    replication), runs the network, rescales the canonical depth by the
    focal length, and resizes the depth back (bilinear) to the input's size.
    """

    name = "mono-lite"

    def __init__(self, weights: str | Path | None = None, *, threads: int | None = None, metric: bool = True) -> None:
        self.weights = Path(weights) if weights else DEFAULT_WEIGHTS_DIR
        # metric=False reports the same depth as relative, so that `ghost eval` fits scale and shift
        # to the ground truth: a diagnostic that removes the monocular scale ambiguity.
        self.metric = metric
        self.model, self.info = load_mono(self.weights)
        if threads is not None:
            torch.set_num_threads(threads)

    @torch.inference_mode()
    def predict(self, rgb: np.ndarray, *, K: np.ndarray | None = None, key: str | None = None) -> DepthPrediction:
        rgb = check_rgb(rgb)
        h, w = rgb.shape[:2]
        cfg = self.model.config
        mw = cfg.input_width
        mh = min(max(32, int(round(h * mw / w))), MAX_INPUT_ASPECT * mw)  # its cost must not grow with the aspect
        x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None]
        x = F.interpolate(x, size=(mh, mw), mode="area" if mw < w else "bilinear")
        pad = (-mh) % 32
        if pad:
            x = F.pad(x, (0, 0, 0, pad), mode="replicate")
        log_depth = self.model(x)[:, :, :mh]
        depth = log_depth.exp() * focal_scale(
            None if K is None else np.asarray(K, dtype=np.float64), w, cfg.canonical_fx
        )
        depth = F.interpolate(depth, size=(h, w), mode="bilinear", align_corners=False)[0, 0]
        return DepthPrediction(depth=depth.numpy().astype(np.float32), K=None, confidence=None, metric=self.metric)
