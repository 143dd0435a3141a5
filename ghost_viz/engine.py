"""Engine: one run for one tab, GHOST layers -> both depth maps -> metrics, reusing what did not change.

A run has three model calls: the GHOST pipeline, the depth model on the raw photo, and the depth model
on the GHOST composite. Each is cached in the tab's ``TabState.cache`` under the inputs it depends on
(the arrays by identity, the rest by value): flipping an ablation switch re-runs GHOST and the GHOST
depth, but not the raw depth; uploading a ground-truth depth map re-runs neither, only the metrics.

``compute`` is called on the model queue's thread only (``worker.ModelQueue``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ghost import geometry
from ghost.data import Sample
from ghost.downstream import DepthModel, DepthPrediction, get_depth_model
from ghost.evaluate import score_prediction
from ghost.layers import GhostLayers
from ghost.pipeline import GhostPipeline
from ghost_viz.state import AlignChoice, DepthResult, RunOptions, RunResult

log = logging.getLogger(__name__)

Progress = Callable[[str, dict[str, float]], None]
STAGE_LABELS = {
    "ghost": "GHOST pipeline",
    "backbone": "Backbone",
    "transdino": "TransDINO",
    "transdecomp": "TransDecomp",
    "dafnet": "DAF-Net",
    "geosemtransnet": "GeoSemTransNet",
    "depth_raw": "Depth (raw)",
    "depth_ghost": "Depth (GHOST)",
    "metrics": "Metrics",
}


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray) or isinstance(a, GhostLayers):
        return a is b
    return a == b


def cached(cache: dict, stage: str, key: tuple, make: Callable[[], Any]) -> tuple[Any, bool]:
    """(value, recomputed): ``cache[stage]`` when its key matches ``key`` element by element, else ``make()``."""
    hit = cache.get(stage)
    if hit is not None and len(hit[0]) == len(key) and all(_same(a, b) for a, b in zip(hit[0], key, strict=True)):
        return hit[1], False
    value = make()
    cache[stage] = (key, value)
    return value, True


def _k_key(K: np.ndarray | None) -> tuple | None:
    return None if K is None else tuple(np.round(np.asarray(K, dtype=np.float64).ravel(), 6))


def align_shown(
    depths: dict[str, DepthResult], gt: np.ndarray | None, mask: np.ndarray, choice: AlignChoice, notes: list[str]
) -> tuple[dict[str, DepthResult], str]:
    """The shown depths aligned as ``choice`` says, fitted outside ``mask`` (the glass, where the two
    inputs differ): each to the ground truth ``gt`` when there is one, else GHOST's to the raw's.
    ``ghost eval``'s fit (``geometry.align_depth``). Returns the depths and what they were aligned to."""
    if choice == "none":
        return depths, "none"
    mode = "scale" if choice == "scale" else "scale_shift"
    targets = {"raw": gt, "ghost": gt} if gt is not None else {"ghost": depths["raw"].depth}
    out = dict(depths)
    for name, target in targets.items():
        shown = depths[name]
        try:
            aligned, s, t = geometry.align_depth(shown.depth, target, ~mask, mode=mode)  # skips depth 0 itself
        except ValueError as error:
            notes.append(f"{name} depth not aligned: {error}")
            return depths, "none"
        out[name] = dataclasses.replace(
            shown, depth=aligned.astype(np.float32), scale=s * shown.scale, shift=s * shown.shift + t
        )
    what = "the ground truth" if gt is not None else "the raw photo's depth (GHOST's only)"
    alignment = f"{choice}, to {what}, fitted outside the mask"
    notes.append(f"depth aligned ({alignment})")
    return out, alignment


@dataclasses.dataclass
class _Run:
    """What one ``Engine.compute`` call gathers as its steps run."""

    cache: dict
    tell: Progress
    notes: list[str] = dataclasses.field(default_factory=list)
    timings: dict[str, float] = dataclasses.field(default_factory=dict)
    recomputed: list[str] = dataclasses.field(default_factory=list)

    def cached(self, stage: str, key: tuple, make: Callable[[], Any]) -> Any:
        value, fresh = cached(self.cache, stage, key, make)
        if fresh:
            self.recomputed.append(stage)
        return value


class Engine:
    """The models one server shares: a GhostPipeline and a DepthModel (not thread-safe: use the queue)."""

    def __init__(self, pipeline: GhostPipeline, depth_model: DepthModel, *, depth_name: str = "") -> None:
        self.pipeline = pipeline
        self.depth_model = depth_model
        self.depth_name = depth_name or getattr(depth_model, "name", "depth")
        self.model_predicts_K: bool | None = None  # learnt from the first K-less call

    @classmethod
    def load(cls, weights: str | None, depth: str, **depth_options) -> Engine:
        """Load the GHOST weights (None = the embedded default) and the depth model named ``depth``."""
        pipeline = GhostPipeline.from_pretrained(weights)
        return cls(pipeline, get_depth_model(depth, **depth_options), depth_name=depth)

    def _predict(self, rgb: np.ndarray, K: np.ndarray | None, key: str) -> DepthPrediction:
        prediction = self.depth_model.predict(rgb, K=K, key=key)
        if prediction.depth.shape != rgb.shape[:2]:
            raise ValueError(
                f"depth model {self.depth_name!r} returned {prediction.depth.shape} for a {rgb.shape[:2]} image"
            )
        return prediction

    def compute(
        self,
        sample: Sample,
        options: RunOptions,
        cache: dict,
        *,
        index: int,
        progress: Progress | None = None,
    ) -> RunResult:
        """One run (see the module docstring); ``progress(stage label, timings so far)`` before each stage."""
        run = _Run(cache, progress or (lambda label, done: None))
        layers = self._layers(sample, options, run)
        K, source, raw = self._intrinsics_and_raw_depth(sample, options, run)
        ghost = self._ghost_depth(sample, layers, K, run)
        depths = {
            "raw": self._shown(raw, sample.depth, run.notes),
            "ghost": self._shown(ghost, sample.depth, run.notes),
        }
        region = sample.mask if sample.mask is not None else layers.mask
        depths, alignment = align_shown(depths, sample.depth, region, options.align, run.notes)
        metrics = self._metrics(sample, region, K, depths, run)
        return RunResult(
            index=index,
            sample=sample,
            layers=layers,
            K=K,
            K_source=source,
            depths=depths,
            metrics=metrics,
            metrics_mask="ground truth" if sample.mask is not None else "GHOST",
            timings=run.timings,
            recomputed=tuple(run.recomputed),
            notes=tuple(dict.fromkeys(run.notes)),
            alignment=alignment,
        )

    def _layers(self, sample: Sample, options: RunOptions, run: _Run) -> GhostLayers:
        """The GHOST layers, with the stages the Debug switches replace by ground truth or drop."""
        h, w = sample.size
        mask = sample.mask if options.gt_mask else None
        if options.gt_mask and mask is None:
            run.notes.append("no ground-truth mask: TransDINO ran")
        normals = None
        if options.gt_normals:
            if sample.normals is not None:
                normals = sample.normals
            elif sample.depth is not None and sample.K is not None:
                baseline = geometry.normal_baseline(h, w)
                normals, _ = cached(
                    run.cache,
                    "gt_normals",
                    (sample.depth, _k_key(sample.K)),
                    lambda: geometry.normals_from_depth(sample.depth, sample.K, baseline=baseline),
                )
                run.notes.append("ground-truth normals taken from the ground-truth depth")
            else:
                run.notes.append("no ground-truth normals: DAF-Net ran")
        skip = options.skip()
        if normals is not None and "dafnet" in skip:
            skip = tuple(s for s in skip if s != "dafnet")
            run.notes.append("DAF-Net given ground truth, so 'drop DAF-Net' is ignored")

        run.tell("GHOST pipeline", run.timings)

        def run_ghost():
            # The pipeline names each network as it starts ("Running: DAF-Net", not one long
            # "GHOST pipeline") and re-runs only the stages a switch changes.
            def on_stage(name: str) -> None:
                run.tell(STAGE_LABELS.get(name, name), run.timings)

            return self.pipeline(sample.rgb, mask=mask, normals=normals, skip=skip, on_stage=on_stage)

        layers, fresh = cached(run.cache, "ghost", (sample.rgb, mask, normals, skip), run_ghost)
        if fresh:
            run.recomputed.append("ghost")
            run.timings.update(layers.timings)
        if not layers.trained:
            run.notes.append("GHOST weights are untrained (random initialisation): its layers are meaningless")
        return layers

    def _intrinsics_and_raw_depth(
        self, sample: Sample, options: RunOptions, run: _Run
    ) -> tuple[np.ndarray, str, DepthPrediction]:
        """(K, where it came from, the raw photo's depth): the frame's K, else the depth model's (which
        needs its prediction without K first), else the FOV slider's, as ``options.intrinsics`` says."""
        h, w = sample.size
        K_fov = geometry.intrinsics_from_fov(w, h, math.radians(options.fov_deg))
        raw_key = f"{sample.name}/raw"
        K, source, raw = None, "", None
        if options.intrinsics in ("auto", "frame") and sample.K is not None:
            K, source = np.asarray(sample.K, dtype=np.float64), "frame"
        elif options.intrinsics == "frame":
            run.notes.append("this frame has no intrinsics: asking the depth model, else the FOV slider")
        if options.intrinsics == "fov":
            K, source = K_fov, "fov"
        run.tell(STAGE_LABELS["depth_raw"], run.timings)
        start = time.perf_counter()
        if K is None and (options.intrinsics == "model" or self.model_predicts_K is not False):
            raw = run.cached("depth_raw", (sample.rgb, None), lambda: self._predict(sample.rgb, None, raw_key))
            self.model_predicts_K = raw.K is not None
            if raw.K is not None:
                K, source = np.asarray(raw.K, dtype=np.float64), "model"
            else:
                if options.intrinsics == "model":
                    run.notes.append(f"{self.depth_name} does not predict intrinsics: using the FOV slider")
                raw = None  # predicted without K; predict again with the K the clouds will use
        if K is None:
            K, source = K_fov, "fov"
        if raw is None:
            raw = run.cached("depth_raw", (sample.rgb, _k_key(K)), lambda: self._predict(sample.rgb, K, raw_key))
        if "depth_raw" in run.recomputed:
            run.timings["depth_raw"] = time.perf_counter() - start
        return K, source, raw

    def _ghost_depth(self, sample: Sample, layers: GhostLayers, K: np.ndarray, run: _Run) -> DepthPrediction:
        """The depth model on the GHOST composite, with the K of the raw photo's clouds."""
        run.tell(STAGE_LABELS["depth_ghost"], run.timings)
        start = time.perf_counter()
        ghost = run.cached(
            "depth_ghost", (layers, _k_key(K)), lambda: self._predict(layers.composite, K, f"{sample.name}/ghost")
        )
        if "depth_ghost" in run.recomputed:
            run.timings["depth_ghost"] = time.perf_counter() - start
        return ghost

    @staticmethod
    def _metrics(
        sample: Sample, region: np.ndarray, K: np.ndarray, depths: dict[str, DepthResult], run: _Run
    ) -> dict[str, dict[str, float]] | None:
        """The paper's metrics of each shown depth inside ``region``, or None without ground-truth depth."""
        if sample.depth is None:
            return None
        start = time.perf_counter()
        run.tell(STAGE_LABELS["metrics"], run.timings)
        truth = Sample(name=sample.name, rgb=sample.rgb, mask=region, depth=sample.depth, normals=sample.normals, K=K)
        baseline = geometry.normal_baseline(*sample.size)
        metrics = {}
        for row, shown in depths.items():
            prediction = DepthPrediction(depth=shown.depth, metric=True)
            metrics[row] = score_prediction(prediction, truth, align="none", normal_baseline=baseline).metrics
        if sample.mask is None:
            run.notes.append("no ground-truth mask: metrics inside GHOST's mask")
        run.timings["metrics"] = time.perf_counter() - start
        return metrics

    @staticmethod
    def _shown(prediction: DepthPrediction, gt: np.ndarray | None, notes: list[str]) -> DepthResult:
        """Relative depth -> metres: fitted to the ground truth (the same fit as ``ghost eval``), else median 1 m."""
        depth = prediction.depth.astype(np.float32)
        if prediction.metric:
            return DepthResult(depth, prediction.confidence, True, K=prediction.K)
        valid = np.isfinite(depth) & (depth > 0)
        if gt is not None and np.count_nonzero(valid & (gt > 0)) >= 2:
            aligned, scale, shift = geometry.align_depth(depth, gt, gt > 0, mode="scale_shift")
            notes.append("relative depth aligned to the ground truth (scale and shift, all valid pixels)")
            return DepthResult(aligned, prediction.confidence, False, scale, shift, prediction.K)
        scale = 1.0 / float(np.median(depth[valid])) if valid.any() else 1.0
        notes.append("relative depth without ground truth: shown with its median at 1 m")
        return DepthResult(
            np.where(valid, depth * scale, 0.0).astype(np.float32),
            prediction.confidence,
            False,
            scale,
            0.0,
            prediction.K,
        )
