"""The mono stage: mono-lite trained on opaque worlds only (painted twins and glass-free backgrounds).

Loss on the log of the canonical-camera depth (see ``ghost.downstream.mono``), over valid pixels:
an L1 term that pins the absolute scale, a scale-invariant term (the standard deviation of the log
error, Eigen et al.'s SILog with lambda = 1) for the shape, and MiDaS's multi-scale gradient matching
of the log error, which sharpens depth edges such as an object's silhouette against the table.

An optional normal term (``normal_weight``, off by default) compares the surface normals of the
predicted and the true depth, each back-projected with the frame's K: 1 - cos of their angle. The
terms above see the log error pixel by pixel or between neighbours a few pixels apart, so a smooth
curvature across the frame (a table that bulges or dishes) costs them little; normals see it at
every pixel, and they do not depend on the depth's scale. The eval's normal error is the same
quantity, measured on the output.

An optional scale term (``scale_weight``, off by default) is each frame's mean log error, in absolute
value, averaged over the batch: the frame's own log scale error. The L1 term pins the scale too, but
pixel by pixel, so its pull on the one global direction can be small beside a shape term's; the
scale term gives that direction a gradient of its own.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from ghost.downstream.mono import MonoLite, MonoLiteConfig, focal_scale
from ghost.train.augment import CameraModel, TrainBatch, augment_batch, resize_batch, simulate_camera
from ghost.train.cache import decode


def gradient_matching(error: torch.Tensor, valid: torch.Tensor, scales: int = 4) -> torch.Tensor:
    """``valid`` may be a weight map (object pixels weigh more); pairs weigh the product of their two weights."""
    total = error.new_zeros(())
    for s in range(scales):
        step = 2**s
        e, v = error[..., ::step, ::step], valid[..., ::step, ::step]
        gx = (e[..., :, 1:] - e[..., :, :-1]).abs() * (v[..., :, 1:] * v[..., :, :-1]).sqrt()
        gy = (e[..., 1:, :] - e[..., :-1, :]).abs() * (v[..., 1:, :] * v[..., :-1, :]).sqrt()
        total = total + (gx.sum() + gy.sum()) / v.sum().clamp(min=1)
    return total / scales


# Neighbours whose true depths differ by more than this fraction lie across an occlusion edge: no
# surface joins them, so the true depth gives no normal there. A table seen at 25 degrees changes by
# about 1 % per pixel at the training size.
EDGE_JUMP = 0.05


def depth_normals(depth: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit normals (B, 3, H, W) of depth (B, 1, H, W) back-projected with K (B, 3, 3), from central
    differences one pixel apart, and where they are defined (B, 1, H, W): the five depths positive
    and within ``EDGE_JUMP`` of each other. Zero on the border. Any global scale of the depth leaves
    them unchanged."""
    b, _, h, w = depth.shape
    v, u = torch.meshgrid(
        torch.arange(h, dtype=depth.dtype, device=depth.device),
        torch.arange(w, dtype=depth.dtype, device=depth.device),
        indexing="ij",
    )
    fx, fy = K[:, 0, 0].view(b, 1, 1, 1), K[:, 1, 1].view(b, 1, 1, 1)
    cx, cy = K[:, 0, 2].view(b, 1, 1, 1), K[:, 1, 2].view(b, 1, 1, 1)
    points = torch.cat([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], dim=1)
    du = points[..., 1:-1, 2:] - points[..., 1:-1, :-2]
    dv = points[..., 2:, 1:-1] - points[..., :-2, 1:-1]
    normals = torch.nn.functional.normalize(torch.linalg.cross(dv, du, dim=1), dim=1, eps=1e-12)
    centre = depth[..., 1:-1, 1:-1]
    neighbours = (depth[..., 1:-1, 2:], depth[..., 1:-1, :-2], depth[..., 2:, 1:-1], depth[..., :-2, 1:-1])
    ok = centre > 1e-3
    for n in neighbours:
        ok = ok & (n > 1e-3) & ((n - centre).abs() <= EDGE_JUMP * centre)
    pad = (1, 1, 1, 1)
    return torch.nn.functional.pad(normals, pad), torch.nn.functional.pad(ok.float(), pad)


def normal_loss(
    log_pred: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean of 1 - cos between the normals of exp(log_pred) and of the true ``depth`` (metric, 0 =
    invalid), both back-projected with K, over the pixels where the true normal is defined."""
    predicted, _ = depth_normals(log_pred.float().exp(), K)
    true, valid = depth_normals(depth, K)
    if weight is not None:
        valid = valid * weight
    return ((1 - (predicted * true).sum(1, keepdim=True)) * valid).sum() / valid.sum().clamp(min=1)


def mono_loss(
    log_pred: torch.Tensor,
    depth: torch.Tensor,
    scale: torch.Tensor,
    weight: torch.Tensor | None = None,
    *,
    K: torch.Tensor | None = None,
    normal_weight: float = 0.0,
    scale_weight: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """``depth`` metric (0 = invalid); ``scale`` (B,) metric / canonical; ``weight`` optional per-pixel
    weights; ``K`` (B, 3, 3) the frames' intrinsics, needed for ``normal_weight`` > 0."""
    valid = (depth > 1e-3).float()
    if weight is not None:
        valid = valid * weight
    target = torch.log(depth.clamp(min=1e-3) / scale.view(-1, 1, 1, 1))
    error = (log_pred.float() - target) * valid
    n = valid.sum().clamp(min=1)
    l1 = error.abs().sum() / n
    mean = error.sum() / n
    si = torch.sqrt(((error - mean) ** 2 * valid).sum() / n + 1e-8)
    grad = gradient_matching(error, valid)
    terms = {"l1": float(l1.detach()), "si": float(si.detach()), "grad": float(grad.detach())}
    total = l1 + si + grad
    if normal_weight > 0:
        if K is None:
            raise ValueError("the normal term needs the frames' K")
        normal = normal_loss(log_pred, depth, K, weight)
        terms["normal"] = float(normal.detach())
        total = total + normal_weight * normal
    if scale_weight > 0:
        per_frame = error.sum(dim=(1, 2, 3)) / valid.sum(dim=(1, 2, 3)).clamp(min=1)
        scale_error = per_frame.abs().mean()
        terms["scale"] = float(scale_error.detach())
        total = total + scale_weight * scale_error
    return total, terms


class MonoTask:
    def __init__(
        self,
        train: dict[str, torch.Tensor],
        val: dict[str, torch.Tensor],
        size: tuple[int, int],
        config: MonoLiteConfig | None = None,
        *,
        min_crop: float = 0.6,
        val_limit: int | None = None,
        object_weight: float = 1.0,
        max_aspect: float | None = None,
        letterbox: bool = False,
        camera: CameraModel | None = None,
        normal_weight: float = 0.0,
        scale_weight: float = 0.0,
    ) -> None:
        self.config = config or MonoLiteConfig(input_width=size[1])
        self.max_aspect = max_aspect
        self.letterbox = letterbox
        self.camera = camera
        self.normal_weight = normal_weight
        self.scale_weight = scale_weight
        self.model = MonoLite(self.config)
        self.trainable = {"mono": self.model}
        self.size = size
        self.min_crop = min_crop
        # One image list: every painted twin with its depth, every background with its depth.
        self.images = torch.cat([train["opaque_rgb"], train["background"]])
        self.depths = torch.cat([train["depth"], train["background_depth"]])
        self.K = torch.cat([train["K"], train["K"]])
        # Where the painted objects are (none in the backgrounds): object_weight > 1 makes the few
        # object pixels count, so the network learns that an object stands in front of the table
        # instead of spending its capacity on the table and the wall.
        self.object_weight = object_weight
        self.masks = torch.cat([train["mask"], torch.zeros_like(train["mask"])])
        self.num_items = self.images.shape[0]
        n = val["rgb"].shape[0] if val_limit is None else min(val_limit, val["rgb"].shape[0])
        self.val = resize_batch(
            {k: decode(k, v[:n]) for k, v in val.items() if k in ("rgb", "opaque_rgb", "depth", "mask", "K")}, size
        )
        self.device = torch.device("cpu")

    def to(self, device: torch.device) -> None:
        """mono-lite, and from now on every batch, on ``device``; the frames stay on the CPU."""
        self.device = torch.device(device)
        self.model.to(self.device)

    def loss(self, indices, generator):
        batch = {
            "opaque_rgb": decode("opaque_rgb", self.images[indices]),
            "depth": decode("depth", self.depths[indices]),
            "mask": decode("mask", self.masks[indices]),
            "K": self.K[indices],
        }
        b = TrainBatch.of(
            augment_batch(
                batch,
                self.size,
                generator,
                min_crop=self.min_crop,
                max_aspect=self.max_aspect,
                letterbox=self.letterbox,
            )
        )
        if self.camera is not None:
            b.opaque_rgb = simulate_camera(b.opaque_rgb, generator, self.camera)
        b = b.to(self.device)
        scale = focal_scale(b.K, self.size[1], self.config.canonical_fx)
        weight = 1 + (self.object_weight - 1) * b.mask if self.object_weight != 1 else None
        return mono_loss(
            self.model(b.opaque_rgb),
            b.depth,
            scale,
            weight,
            K=b.K,
            normal_weight=self.normal_weight,
            scale_weight=self.scale_weight,
        )

    def predict(self, rgb: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        """Metric depth on the CPU of CPU frames, run on the task's device."""
        rgb, K = rgb.to(self.device), K.to(self.device)
        scale = focal_scale(K, rgb.shape[-1], self.config.canonical_fx)
        return (self.model(rgb).float().exp() * scale.view(-1, 1, 1, 1)).cpu()

    def validate(self) -> dict[str, float]:
        out = {}
        gt, mask = self.val["depth"], self.val["mask"] > 0.5
        valid = gt > 1e-3
        for name in ("opaque_rgb", "rgb"):
            preds = torch.cat(
                [self.predict(self.val[name][i : i + 16], self.val["K"][i : i + 16]) for i in range(0, gt.shape[0], 16)]
            )
            err = preds - gt
            inside = mask & valid
            out[f"{name}_rmse_mask"] = float(torch.sqrt((err[inside] ** 2).mean()))
            out[f"{name}_absrel_all"] = float((err[valid].abs() / gt[valid]).mean())
        out["gap"] = 1 - out["opaque_rgb_rmse_mask"] / out["rgb_rmse_mask"]
        return out

    def export(self, out, provenance: dict) -> None:
        from ghost.downstream.mono import save_mono

        params = sum(p.numel() for p in self.model.parameters())
        save_mono(
            out / "mono-lite",
            self.model,
            {
                **provenance,
                "parameters": params,
                "object_weight": self.object_weight,
                "normal_weight": self.normal_weight,
                "scale_weight": self.scale_weight,
                "loss": "L1 + SI + gradient matching on log canonical depth"
                + (f" + {self.normal_weight} x normal (1 - cos)" if self.normal_weight else "")
                + (f" + {self.scale_weight} x |frame mean log error|" if self.scale_weight else ""),
            },
        )


def average_mono(runs: list[Path], out: Path) -> Path:
    """A run folder whose mono-lite (``out/mono-lite``) is the mean of the runs' weights (a "model soup").

    Each run is a ``ghost train mono`` folder (its ``mono-lite/``) or a weights directory such as
    assets/weights/mono-lite. Meant for runs fine-tuned from one start, which stay close enough in
    weight space for their mean to be a network too; BatchNorm statistics are averaged like the
    weights. Their configs must agree; the mean keeps the first run's provenance, with the runs it
    averages.
    """
    from ghost.checkpoint import mean_provenance, mean_state_dict
    from ghost.downstream.mono import load_mono, save_mono

    if len(runs) < 2:
        raise ValueError("ghost train average needs two runs or more")
    folders = [Path(run) / "mono-lite" if (Path(run) / "mono-lite").is_dir() else Path(run) for run in runs]
    loaded = [load_mono(folder) for folder in folders]
    if len({json.dumps(info["config"], sort_keys=True) for _, info in loaded}) > 1:
        raise ValueError(f"ghost train average: the mono-lite networks of {', '.join(map(str, runs))} differ in config")
    mean = mean_state_dict([model.state_dict() for model, _ in loaded])
    model = loaded[0][0]
    model.load_state_dict(mean)
    provenance = mean_provenance([info.get("provenance", {}) for _, info in loaded], runs)
    save_mono(Path(out) / "mono-lite", model, provenance)
    return Path(out)
