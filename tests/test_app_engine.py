"""One run (ghost_viz.engine), the clouds it becomes (scene), its exports and its rerun recording."""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ghost import geometry
from ghost.data import Sample
from ghost.downstream import DepthPrediction
from ghost.layers import GhostLayers
from ghost_viz import export, scene
from ghost_viz.engine import Engine
from ghost_viz.rerun_log import TabRecording
from ghost_viz.state import RunOptions, ViewSettings

H, W = 96, 128


class CountingDepth:
    """A depth model that counts its calls: depth = 1 + 0.2 * brightness (optionally relative, with K)."""

    name = "counting"

    def __init__(self, *, metric: bool = True, K: np.ndarray | None = None) -> None:
        self.calls: list[tuple[str, bool]] = []
        self.metric, self.K = metric, K

    def predict(self, rgb, *, K=None, key=None):
        self.calls.append((key, K is not None))
        depth = (1.0 + 0.2 * rgb.mean(axis=2)).astype(np.float32)
        if not self.metric:
            depth = 3.0 * depth + 2.0
        return DepthPrediction(
            depth=depth, K=self.K, confidence=rgb.mean(axis=2).astype(np.float32), metric=self.metric
        )


class StubPipeline:
    """GhostPipeline's contract without the networks (the real one runs in test_app_tab and the e2e test)."""

    trained = False

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, rgb, *, mask=None, normals=None, skip=(), on_stage=None):
        self.calls += 1
        for stage in ("backbone", "transdino", "transdecomp", "dafnet", "geosemtransnet"):
            if on_stage is not None:
                on_stage(stage)
        h, w = rgb.shape[:2]
        overrides = {}
        if mask is None:
            mask = rgb.mean(axis=2) > 0.5
        else:
            overrides["transdino"] = "given"
        zeros = np.zeros((h, w), np.float32)
        alpha = zeros if "transdecomp" in skip else mask.astype(np.float32) * 0.5
        if "transdecomp" in skip:
            overrides["transdecomp"] = "skipped"
        if normals is not None:
            overrides["dafnet"] = "given"
        else:
            normals = np.zeros((h, w, 3), np.float32)
            if "dafnet" in skip:
                overrides["dafnet"] = "skipped"
            else:
                normals[mask] = (0.0, 0.0, -1.0)
        textured = np.full_like(rgb, 0.4)
        return GhostLayers(
            rgb=rgb, mask_prob=mask.astype(np.float32), mask=mask, alpha=alpha, foreground=alpha, normal=normals,
            confidence=np.where(mask, 5.0, 0.0).astype(np.float32), textured=textured,
            composite=np.where(mask[..., None], textured, rgb), input_size=(h, w), model_size=(256, 256),
            timings={"backbone": 0.001, "transdino": 0.001}, overrides=overrides, trained=False,
        )  # fmt: skip


@pytest.fixture
def pipeline():
    return StubPipeline()


@pytest.fixture(scope="module")
def truth_result():
    """One run on a frame with every kind of ground truth, shared by the read-only tests below."""
    return Engine(StubPipeline(), CountingDepth()).compute(_sample(truth=True), RunOptions(), {}, index=1)


def _sample(*, truth: bool) -> Sample:
    rng = np.random.default_rng(1)
    rgb = rng.random((H, W, 3), dtype=np.float32)
    K = geometry.intrinsics_matrix(100.0, 100.0, (W - 1) / 2, (H - 1) / 2)
    if not truth:
        return Sample(name="plain", rgb=rgb)
    mask = np.zeros((H, W), bool)
    mask[30:60, 40:90] = True
    depth = (1.0 + 0.2 * rgb.mean(axis=2)).astype(np.float32)
    depth[mask] += 0.1  # the glass surface sits in front of what the photo shows
    return Sample(name="truth", rgb=rgb, mask=mask, depth=depth, K=K, normals=geometry.normals_from_depth(depth, K))


def test_a_run_with_ground_truth_has_layers_depths_and_metrics(pipeline):
    model = CountingDepth()
    engine = Engine(pipeline, model)
    stages = []
    result = engine.compute(_sample(truth=True), RunOptions(), {}, index=1, progress=lambda s, d: stages.append(s))
    assert result.layers.input_size == (H, W)
    assert result.K_source == "frame" and set(result.depths) == {"raw", "ghost"}
    assert result.metrics is not None and result.metrics_mask == "ground truth"
    assert math.isclose(result.metrics["raw"]["rmse"], 0.1, rel_tol=1e-4)  # off by the glass's 0.1 m
    assert "normal_mean" in result.metrics["ghost"]
    assert set(result.recomputed) == {"ghost", "depth_raw", "depth_ghost"}
    assert {"backbone", "transdino", "depth_raw", "depth_ghost", "metrics"} <= set(result.timings)
    assert stages[0] == "GHOST pipeline" and "Depth (raw)" in stages
    assert [k for k, _ in model.calls] == ["truth/raw", "truth/ghost"]


def test_switches_rerun_only_what_changed(pipeline):
    model = CountingDepth()
    engine, cache, sample = Engine(pipeline, model), {}, _sample(truth=True)
    engine.compute(sample, RunOptions(), cache, index=1)
    dropped = engine.compute(sample, RunOptions(drop_dafnet=True), cache, index=2)
    assert dropped.recomputed == ("ghost", "depth_ghost") and dropped.layers.overrides == {"dafnet": "skipped"}
    assert pipeline.calls == 2
    given = engine.compute(sample, RunOptions(gt_mask=True, gt_normals=True), cache, index=3)
    assert given.layers.overrides == {"transdino": "given", "dafnet": "given"}
    np.testing.assert_array_equal(given.layers.mask, sample.mask)
    again = engine.compute(sample, RunOptions(gt_mask=True, gt_normals=True), cache, index=4)
    assert again.recomputed == ()  # nothing changed: every stage from the cache
    # New ground truth (no new pixels) re-scores without any model call.
    calls = len(model.calls)
    deeper = sample.replace(depth=sample.depth + 0.05)
    rescored = engine.compute(deeper, RunOptions(gt_mask=True, gt_normals=True), cache, index=5)
    assert rescored.recomputed == () and len(model.calls) == calls
    assert rescored.metrics["raw"]["rmse"] > again.metrics["raw"]["rmse"]


def test_intrinsics_from_the_model_then_the_fov_slider(pipeline):
    model_K = geometry.intrinsics_matrix(80.0, 80.0, 63.5, 47.5)
    with_k = Engine(pipeline, CountingDepth(K=model_K))
    result = with_k.compute(_sample(truth=False), RunOptions(), {}, index=1)
    assert result.K_source == "model"
    np.testing.assert_allclose(result.K, model_K)
    without = CountingDepth()
    engine = Engine(pipeline, without)
    result = engine.compute(_sample(truth=False), RunOptions(fov_deg=90.0), {}, index=1)
    assert result.K_source == "fov" and engine.model_predicts_K is False
    np.testing.assert_allclose(result.K[0, 0], (W / 2) / math.tan(math.radians(45)))
    assert without.calls[-1][1], "the depth model must get the K the clouds use"
    forced = engine.compute(_sample(truth=True), RunOptions(intrinsics="fov", fov_deg=60.0), {}, index=2)
    assert forced.K_source == "fov"


def test_relative_depth_is_aligned_to_the_ground_truth(pipeline):
    engine = Engine(pipeline, CountingDepth(metric=False))
    result = engine.compute(_sample(truth=True), RunOptions(), {}, index=1)
    raw = result.depths["raw"]
    assert not raw.metric and math.isclose(raw.scale, 1 / 3, rel_tol=0.05)
    assert result.metrics["raw"]["rmse"] < 0.1
    plain = engine.compute(_sample(truth=False), RunOptions(), {}, index=2)
    d = plain.depths["raw"].depth
    assert math.isclose(float(np.median(d[d > 0])), 1.0, rel_tol=1e-3) and plain.metrics is None


def test_clouds_are_capped_styled_and_drawn(truth_result):
    result = truth_result
    clouds, notes = scene.build_clouds(result, max_points=H * W // 4)
    assert set(clouds) == {"raw", "ghost", "gt"} and notes
    assert all(len(c.points) <= H * W // 4 for c in clouds.values())
    assert clouds["raw"].rgb.shape == (len(clouds["raw"].points), 3) and clouds["raw"].rgb.dtype == np.uint8
    full, _ = scene.build_clouds(result)
    assert len(full["raw"].points) == H * W
    error_max = scene.error_scale(full)
    assert error_max > 0
    points, colours = scene.style_cloud(full["raw"], ViewSettings(mask_only=True), error_max=error_max)
    assert len(points) == result.sample.mask.sum()
    _, by_error = scene.style_cloud(full["raw"], ViewSettings(color_by="depth error"), error_max=error_max)
    assert not np.array_equal(by_error, full["raw"].rgb)
    kept, _ = scene.style_cloud(full["raw"], ViewSettings(min_confidence=50), error_max=error_max)
    assert abs(len(kept) - H * W / 2) < H * W * 0.05
    assert scene.grid_stride((720, 1280), 320_000) == 2 and scene.grid_stride((480, 640), 320_000) == 1
    fov = scene.vertical_fov(result.K, H)
    assert math.isclose(fov, 2 * math.atan2(H / 2, 100.0))

    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        layout = scene.draw_clouds(server.scene, full, ViewSettings(gap=0.5))
        assert set(layout.frames) == {"raw", "ghost", "gt"} and layout.drawn["raw"] == H * W
        boxes = [layout.boxes[n] for n in ("raw", "ghost", "gt")]
        for left, right in zip(boxes, boxes[1:]):  # a row, half a metre apart, whatever each cloud's width
            assert right.lo[0] - left.hi[0] == pytest.approx(0.5)
        assert (boxes[0].lo[0] + boxes[-1].hi[0]) / 2 == pytest.approx(0.0, abs=1e-9)
        assert set(layout.glass) == {"raw", "ghost", "gt"} and np.ptp(layout.glass["raw"][:, 0]) < boxes[0].size[0]
        assert all(len(layout.samples[n]) <= 2000 for n in layout.boxes)
        for name, label in layout.labels.items():  # each title above its own cloud
            box = layout.boxes[name]
            assert box.lo[0] < label[0] < box.hi[0] and label[1] < box.lo[1]
        hidden = scene.draw_clouds(server.scene, full, ViewSettings(show={"raw": True, "ghost": False, "gt": True}))
        assert set(hidden.boxes) == {"raw", "gt"} and not hidden.frames["ghost"].visible
        assert hidden.gap == pytest.approx(round(0.2 * max(b.size[0] for b in hidden.boxes.values()), 2))
        del full["gt"]
        layout = scene.draw_clouds(server.scene, full, ViewSettings(gap=0.5))
        assert set(layout.frames) == {"raw", "ghost"}
    finally:
        server.stop()


def test_the_probability_picture_shows_near_misses_apart_from_unseen_glass(truth_result):
    """The Layers grid's TransDINO probability: a fixed 0-1 scale, so glass missed just under the
    threshold looks unlike glass never seen, with the mask it was cut into outlined."""
    import dataclasses

    import cv2

    from ghost.visualize import OUTLINE_COLOUR, mask_probability

    h, w = truth_result.layers.mask_prob.shape
    prob = np.tile(np.linspace(0.0, 1.0, w, dtype=np.float32), (h, 1))  # 0 at the left, 1 at the right
    layers = dataclasses.replace(truth_result.layers, mask_prob=prob, mask=prob > 0.4)
    picture = mask_probability(layers)
    row, near, sure = h // 2, int(0.3 * (w - 1)), w - 3  # never seen, a near miss under the cut, certain
    levels = np.array([[int(prob[row, x] * 255) for x in (0, near, sure)]], np.uint8)
    expected = cv2.applyColorMap(levels, cv2.COLORMAP_VIRIDIS)[0, :, ::-1].astype(int)
    assert np.abs(picture[row, [0, near, sure]].astype(int) - expected).max() <= 3
    assert np.abs(expected[1] - expected[0]).max() > 40 and np.abs(expected[2] - expected[1]).max() > 40
    # The cut at 0.4 is drawn where the mask begins; nowhere else is the outline's colour.
    cut = int(np.argmax(prob[row] > 0.4))
    magenta = np.abs(picture.astype(int) - OUTLINE_COLOUR).max(axis=-1) < 60  # anti-aliased; viridis has none
    assert magenta[row, cut - 2 : cut + 3].any() and not magenta[:, : cut - 4].any()


def test_the_figure_is_a_paper_figure_at_any_dpi_and_as_a_pdf(truth_result):
    from ghost.visualize import LAYER_STEMS, layer_captions, layer_images
    from ghost_viz.figure import CloudRender, build_figure, figure_bytes

    assert tuple(layer_images(truth_result.layers)) == tuple(layer_captions(truth_result.layers)) == LAYER_STEMS

    view = np.full((48, 64, 3), 255, np.uint8)
    view[8:40, 8:56] = (40, 90, 200)
    renders = {name: CloudRender(view, view[::2, ::2]) for name in ("raw", "ghost", "gt")}
    small, large = (
        Image.open(io.BytesIO(figure_bytes(truth_result, renders, fmt="png", dpi=dpi))) for dpi in (100, 200)
    )
    assert small.width == pytest.approx(1600, abs=2) and large.width == pytest.approx(3200, abs=4)
    assert round(large.info["dpi"][0]) == 200  # the PNG says its resolution
    pdf = figure_bytes(truth_result, renders, fmt="pdf", dpi=150)
    assert pdf[:5] == b"%PDF-" and b"/Font" in pdf  # the text is type, not pixels
    figure = build_figure(truth_result, renders, dpi=100)
    labels = [ax.get_xlabel() for ax in figure.get_axes()]
    assert labels.count("depth (m)") == 3 and labels.count("|depth - ground truth| (m)") == 1  # own bars, one shared
    texts = [t.get_text() for ax in figure.get_axes() for t in ax.texts] + [
        cell.get_text().get_text()
        for ax in figure.get_axes()
        for table in ax.tables
        for cell in table.get_celld().values()
    ]
    assert "GHOST" in texts and any(t.startswith("RMSE") for t in texts)
    insets = [inset for ax in figure.get_axes() for inset in ax.child_axes if inset.get_title() == "glass"]
    assert len(insets) == 3
    with pytest.raises(ValueError, match="DPI"):
        figure_bytes(truth_result, renders, dpi=5000)


def test_exports(truth_result):
    result = truth_result
    ply = export.cloud_bytes(result, "ghost", "ply")
    assert ply.startswith(b"ply") and b"element vertex 12288" in ply[:400]
    assert export.cloud_bytes(result, "gt", "glb")[:4] == b"glTF"
    with np.load(io.BytesIO(export.layers_npz(result)), allow_pickle=False) as npz:
        assert {"rgb", "alpha", "normal", "composite", "depth_raw", "depth_ghost", "depth_gt", "K"} <= set(npz.files)
        info_text = str(npz["info_json"])

    def refuse(constant):
        raise ValueError(f"non-standard JSON constant {constant}")

    info = json.loads(info_text, parse_constant=refuse)  # strict JSON: null, never NaN
    assert info["frame"] == "truth" and info["alignment"] == "none"
    nan_metrics = [k for k, v in result.metrics["raw"].items() if not np.isfinite(v)]
    assert all(info["metrics"]["raw"][k] is None for k in nan_metrics)
    assert export.safe_stem("../../etc/passwd") == "passwd"
    assert export.safe_stem("!!!") == "frame" and len(export.safe_stem("a" * 9000 + ".png")) <= 64


def test_recording_holds_every_run_after_each_flush(truth_result, tmp_path):
    import dataclasses

    recording = TabRecording(tmp_path / "tab.rrd", tab_id=1)
    clouds, _ = scene.build_clouds(truth_result)
    for index in (1, 2):
        recording.log_run(dataclasses.replace(truth_result, index=index), clouds)
    # Not closed: this is what a killed server leaves behind.
    printed = _rrd_print(tmp_path / "tab.rrd")
    for entity in (
        "/layers/composite",
        "/world/raw/camera/depth",
        "/world/ghost/points",
        "/world/gt/camera",
        "/metrics/raw/rmse",
        "/input/rgb",
    ):
        assert entity in printed, entity
    recording.close()


def _rrd_print(path: Path) -> str:
    rerun = Path(sys.executable).with_name("rerun")
    out = subprocess.run([str(rerun), "rrd", "print", "-v", str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_the_app_and_ghost_eval_score_a_frame_alike():
    """One normals baseline (geometry.normal_baseline) for the browser's metrics and the eval table."""
    from ghost.evaluate import evaluate_frame

    h, w = 384, 512  # large enough that min(h, w) / 128 and / 256 round to different baselines
    rng = np.random.default_rng(2)
    rgb = rng.random((h, w, 3), dtype=np.float32)
    K = geometry.intrinsics_matrix(400.0, 400.0, (w - 1) / 2, (h - 1) / 2)
    mask = np.zeros((h, w), bool)
    mask[100:250, 150:350] = True
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    depth = 1.0 + 0.001 * u + 0.0005 * v + 0.05 * np.sin(u / 9.0) * mask
    sample = Sample(
        name="same",
        rgb=rgb,
        mask=mask,
        depth=depth.astype(np.float32),
        K=K,
        normals=geometry.normals_from_depth(depth, K),
    )
    app = Engine(StubPipeline(), CountingDepth()).compute(sample, RunOptions(), {}, index=1).metrics
    table, _ = evaluate_frame(sample, CountingDepth(), StubPipeline(), align="none")
    for row in ("raw", "ghost"):
        assert app[row]["normal_mean"] == pytest.approx(table[row].metrics["normal_mean"], abs=1e-6), row
        assert app[row]["rmse"] == pytest.approx(table[row].metrics["rmse"], abs=1e-6), row


def test_align_depth_fits_both_to_the_ground_truth_outside_the_mask_or_ghost_to_raw(pipeline):
    """ "Align depth": with ground truth, raw and GHOST are each scaled to it outside the mask, and the
    metrics are those of the aligned depths; without, GHOST's depth is scaled to the raw's there."""

    class TooNear(CountingDepth):  # metric, but 2x too near (mono-lite on a far table)
        def predict(self, rgb, *, K=None, key=None):
            p = super().predict(rgb, K=K, key=key)
            scale = 0.5 if key.endswith("raw") else 0.4
            return DepthPrediction(depth=p.depth * scale, K=p.K, confidence=p.confidence, metric=True)

    engine = Engine(pipeline, TooNear())
    sample = _sample(truth=True)
    plain = engine.compute(sample, RunOptions(), {}, index=1)
    fitted = engine.compute(sample, RunOptions(align="scale"), {}, index=2)
    outside = ~sample.mask & ~fitted.layers.mask  # the stub also repaints its own mask
    for name, scale in (("raw", 2.0), ("ghost", 2.5)):
        shown = fitted.depths[name]
        assert math.isclose(shown.scale, scale, rel_tol=0.05), (name, shown.scale)
        ratio = np.median(shown.depth[outside] / sample.depth[outside])
        assert math.isclose(ratio, 1.0, rel_tol=0.03), (name, ratio)
    assert fitted.metrics["raw"]["rmse"] < 0.5 * plain.metrics["raw"]["rmse"]
    assert "to the ground truth" in fitted.alignment and plain.alignment == "none"
    assert any("depth aligned" in note for note in fitted.notes)

    alone = engine.compute(_sample(truth=False), RunOptions(align="scale and shift"), {}, index=3)
    raw, ghost = alone.depths["raw"], alone.depths["ghost"]
    assert raw.scale == 1.0 and "raw photo" in alone.alignment and alone.metrics is None
    away = ~alone.layers.mask
    np.testing.assert_allclose(np.median(ghost.depth[away]), np.median(raw.depth[away]), rtol=0.02)
