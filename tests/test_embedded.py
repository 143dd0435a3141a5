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


def test_embedded_weights_are_trained_and_within_30_mb():
    manifest = json.loads((default_weights_dir() / "manifest.json").read_text())
    assert manifest["provenance"]["trained"] is True
    assert all(stage["trained"] for stage in manifest["provenance"]["stages"].values())
    weights = sorted((ASSETS / "weights").rglob("*.safetensors"))
    assert {path.parent.name for path in weights} == {"ghost-lite", "mono-lite"}
    assert sum(path.stat().st_size for path in weights) <= 30_000_000


def test_embedded_ghost_finds_the_glass_and_lowers_mono_lite_errors(tmp_path):
    """On the four bundled val frames (never trained on): TransDINO finds most of the glass, and
    mono-lite's depth and normal errors inside the mask drop on the GHOST composite. Measured with
    the shipped v3.3 and mono-lite phase 4: mIoU 0.95, depth RMSE -44 %, normal error -29 % (v3.2
    gave 0.95, -22 %, -17 %; v3 0.92, -14 %, -12 %; v2's 0.77 mIoU would fail)."""
    evaluate(ASSETS / "samples", get_depth_model("mono-lite"), GhostPipeline.from_pretrained(), tmp_path)
    summary = json.loads((tmp_path / "summary.json").read_text())
    stages = json.loads((tmp_path / "stages.json").read_text())
    assert stages["transdino"]["miou"] > 0.8
    assert summary["ghost"]["rmse"] < 0.95 * summary["raw"]["rmse"]
    assert summary["ghost"]["normal_mean"] < 0.95 * summary["raw"]["normal_mean"]


def test_embedded_repaint_looks_like_the_painted_coat():
    """Given the true mask, GeoSemTransNet's texture on the bundled frames is near their painted twins
    and as grey as that coat. Measured with v3.3: mean L1 0.13, mean chroma (max - min of R, G, B)
    0.08, the painted twins' 0.04. v3.2's texture (0.19 and 0.27), purple and green where the paper's
    fixed light disagreed with the scene's, would fail."""
    pipeline = GhostPipeline.from_pretrained()
    l1, chroma = [], []
    for sample in open_dataset(ASSETS / "samples"):
        inside = pipeline(sample.rgb, mask=sample.mask).textured[sample.mask]
        l1.append(np.abs(inside - sample.opaque_rgb[sample.mask]).mean())
        chroma.append((inside.max(axis=1) - inside.min(axis=1)).mean())
    assert np.mean(l1) < 0.16
    assert np.mean(chroma) < 0.15
