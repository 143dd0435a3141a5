"""The embedded default in assets/: trained, within its size budget, and doing GHOST's job on the
bundled val frames (a fresh machine shows these results with no flags and no downloads)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ghost.checkpoint import default_weights_dir
from ghost.data import open_dataset
from ghost.downstream import get_depth_model
from ghost.evaluate import evaluate
from ghost.pipeline import GhostPipeline

ASSETS = default_weights_dir().parents[1]

pytestmark = pytest.mark.usefixtures("one_thread")


def test_embedded_weights_are_trained_and_within_40_mb():
    manifest = json.loads((default_weights_dir() / "manifest.json").read_text())
    assert manifest["provenance"]["trained"] is True
    assert all(stage["trained"] for stage in manifest["provenance"]["stages"].values())
    weights = sorted((ASSETS / "weights").rglob("*.safetensors"))
    assert {path.parent.name for path in weights} == {"ghost-lite", "mono-lite"}
    assert sum(path.stat().st_size for path in weights) <= 40_000_000


def test_embedded_ghost_finds_the_glass_and_lowers_mono_lite_normal_error(tmp_path):
    """On the four bundled val frames (never trained on), what the app opens on: TransDINO finds most
    of the glass, and mono-lite's normals inside the mask improve on the GHOST composite."""
    evaluate(ASSETS / "samples", get_depth_model("mono-lite"), GhostPipeline.from_pretrained(), tmp_path)
    summary = json.loads((tmp_path / "summary.json").read_text())
    stages = json.loads((tmp_path / "stages.json").read_text())
    assert stages["transdino"]["miou"] > 0.8
    assert summary["ghost"]["normal_mean"] < 0.9 * summary["raw"]["normal_mean"]


def test_embedded_ghost_lowers_mono_lite_errors_on_val(synth_val_dir, tmp_path):
    """On the first 20 synth-v1 val frames: four frames are too few for depth, where one frame's
    repaint can cost more than three others gain."""
    evaluate(synth_val_dir, get_depth_model("mono-lite"), GhostPipeline.from_pretrained(), tmp_path, limit=20)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["ghost"]["rmse"] < 0.9 * summary["raw"]["rmse"]
    assert summary["ghost"]["normal_mean"] < 0.9 * summary["raw"]["normal_mean"]


def test_embedded_transdino_finds_the_glass_in_real_photos(cleargrasp_real_dir, tmp_path):
    """ClearGrasp's two real D435 frames: photos, not renders, at 16:9. A TransDINO that reads the
    renders' Monte Carlo grain as glass finds too little of it here (mIoU below 0.8)."""
    evaluate(cleargrasp_real_dir, get_depth_model("mono-lite"), GhostPipeline.from_pretrained(), tmp_path)
    transdino = json.loads((tmp_path / "stages.json").read_text())["transdino"]
    assert transdino["miou"] > 0.8
    assert transdino["recall"] > 0.75


def test_embedded_repaint_looks_like_the_painted_coat():
    """Given the true mask, GeoSemTransNet's texture on the bundled frames is near their painted twins
    and as grey as that coat (mean chroma, max - min of R, G, B, below 0.15; the twins' is 0.04)."""
    pipeline = GhostPipeline.from_pretrained()
    l1, chroma = [], []
    for sample in open_dataset(ASSETS / "samples"):
        inside = pipeline(sample.rgb, mask=sample.mask).textured[sample.mask]
        l1.append(np.abs(inside - sample.opaque_rgb[sample.mask]).mean())
        chroma.append((inside.max(axis=1) - inside.min(axis=1)).mean())
    assert np.mean(l1) < 0.16
    assert np.mean(chroma) < 0.15
