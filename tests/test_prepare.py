"""``ghost prepare`` -> depth written elsewhere -> ``--depth file:DIR`` in ``ghost eval``, end to end."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from ghost.checkpoint import init_weights
from ghost.cli import add_prepare_arguments, run_prepare_command
from ghost.data import open_dataset, read_image, read_mask
from ghost.data.io import write_depth
from ghost.downstream import get_depth_model
from ghost.downstream.base import DepthPrediction
from ghost.prepare import predict_prepared, read_manifest

FRAMES = 2


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    return init_weights(tmp_path_factory.mktemp("ghost") / "lite", size="lite")


@pytest.fixture(scope="module")
def prepared(synth_val_dir, weights, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("prepared")
    parser = argparse.ArgumentParser()
    add_prepare_arguments(parser)
    args = parser.parse_args(
        ["--data", str(synth_val_dir), "--out", str(out), "--weights", str(weights), "--limit", str(FRAMES)]
    )
    assert run_prepare_command(args) == 0
    return out


def test_prepare_writes_images_mask_and_manifest(prepared, synth_val_dir) -> None:
    manifest = read_manifest(prepared)
    frames = open_dataset(synth_val_dir)
    assert [f["name"] for f in manifest["frames"]] == list(frames.names[:FRAMES])
    assert not manifest["ghost_trained"]
    for entry in manifest["frames"]:
        sample = frames.load(entry["name"])
        assert (entry["height"], entry["width"]) == sample.size
        np.testing.assert_allclose(entry["K"], sample.K)
        assert set(entry["images"]) == {"raw", "ghost", "opaque"}  # synth-v1 has painted twins: eval asks for them
        for variant, relative in entry["images"].items():
            assert relative == f"{entry['name']}/{variant}.rgb.png"
            assert read_image(prepared / relative).shape == sample.size + (3,)
        np.testing.assert_allclose(read_image(prepared / entry["images"]["raw"]), sample.rgb, atol=0.5 / 255 + 1e-6)
        assert read_mask(prepared / entry["mask"]).shape == sample.size
        assert entry["depth"] == {v: f"{entry['name']}/{v}" for v in entry["images"]}


def test_round_trip_scores_depth_written_beside_the_images(prepared, synth_val_dir, weights, tmp_path) -> None:
    """A remote script's answer in each format: ground truth as .npy, as 16-bit mm .png and as .exr,
    so that every row must come out (near) perfect through ``ghost eval --depth file:DIR``."""
    from ghost.cli import main

    manifest = read_manifest(prepared)
    frames = open_dataset(synth_val_dir)
    suffixes = {"raw": ".npy", "ghost": ".png", "opaque": ".exr"}
    for entry in manifest["frames"]:
        gt = frames.load(entry["name"]).depth
        for variant, stem in entry["depth"].items():
            write_depth(prepared / f"{stem}{suffixes[variant]}", gt)
    (prepared / "model.json").write_text(json.dumps({"name": "oracle", "metric": True}))

    out = tmp_path / "eval"
    code = main(["eval", "--data", str(synth_val_dir), "--depth", f"file:{prepared}", "--weights", str(weights),
                 "--limit", str(FRAMES), "--out", str(out)])  # fmt: skip
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"raw", "ghost", "opaque"}
    assert summary["raw"]["rmse"] < 1e-6 and summary["opaque"]["rmse"] < 1e-3  # float32 .npy, float .exr
    assert summary["ghost"]["rmse"] < 1e-3  # millimetre rounding
    assert "oracle" in (out / "summary.md").read_text()
    assert "skipped" not in (out / "frames.csv").read_text()


class HalfDepth:
    """A relative stand-in for a depth model run on the depth machine."""

    name = "half"

    def predict(self, rgb, *, K=None, key=None) -> DepthPrediction:
        assert K is not None and key is not None
        return DepthPrediction(depth=np.full(rgb.shape[:2], 0.5, np.float32), metric=False)


def test_predict_prepared_writes_maps_the_file_model_reads(prepared, tmp_path) -> None:
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(prepared, copy)
    assert predict_prepared(copy, HalfDepth(), suffix=".npy", progress=False) == 3 * FRAMES
    assert json.loads((copy / "model.json").read_text()) == {"name": "half", "metric": False}
    model = get_depth_model(f"file:{copy}")
    entry = read_manifest(copy)["frames"][0]
    p = model.predict(np.zeros((entry["height"], entry["width"], 3), np.float32), key=f"{entry['name']}/ghost")
    assert not p.metric and (p.depth == 0.5).all()
    with pytest.raises(ValueError, match="metric by definition"):
        predict_prepared(copy, HalfDepth(), suffix=".png", progress=False)


def test_missing_manifest_is_explained(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="ghost prepare"):
        read_manifest(tmp_path)


def test_preparing_again_removes_depth_that_answers_old_images(synth_val_dir, tmp_path) -> None:
    from types import SimpleNamespace

    from ghost.prepare import prepare

    def pipeline(rgb, skip=()):  # GhostPipeline's call signature; the composite is the photo itself
        return SimpleNamespace(composite=rgb, mask=np.zeros(rgb.shape[:2], bool), trained=False)

    manifest = prepare(synth_val_dir, tmp_path, pipeline=pipeline, limit=1, progress=False)
    stem = manifest["frames"][0]["depth"]["ghost"]
    write_depth(tmp_path / f"{stem}.npy", np.ones((4, 4), np.float32))
    prepare(synth_val_dir, tmp_path, pipeline=pipeline, limit=1, progress=False)
    assert not (tmp_path / f"{stem}.npy").exists()
    assert (tmp_path / f"{stem}.rgb.png").is_file()


def test_predict_command_on_the_depth_machine(prepared, tmp_path, monkeypatch) -> None:
    import shutil

    from ghost.cli import main
    from ghost.downstream import registry

    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    registry.register_depth_model("half", lambda **options: HalfDepth())
    copy = tmp_path / "copy"
    shutil.copytree(prepared, copy)
    assert main(["predict", str(copy), "--depth", "half", "--format", "exr"]) == 0
    entry = read_manifest(copy)["frames"][1]
    assert (copy / f"{entry['depth']['raw']}.exr").is_file()
    assert main(["predict", str(copy), "--depth", "moge2"]) == 2  # no weights: one message, no traceback
