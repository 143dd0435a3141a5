"""The depth protocol, the registry and the ``file`` model on depth maps written here."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from ghost.data.io import write_depth
from ghost.downstream import (
    DepthModel,
    DepthPrediction,
    available_depth_models,
    get_depth_model,
    register_depth_model,
    registry,
)
from ghost.downstream.file import FileDepthModel

RGB = np.zeros((4, 6, 3), np.float32)


@pytest.fixture()
def depth_dir(tmp_path):
    depth = np.linspace(0.5, 1.0, 24, dtype=np.float32).reshape(4, 6)
    write_depth(tmp_path / "000000080" / "raw.npy", depth)
    write_depth(tmp_path / "000000080" / "ghost.exr", depth + 0.1)
    write_depth(tmp_path / "d435" / "000000123" / "opaque.png", depth)  # a frame name with a folder
    write_depth(tmp_path / "small" / "raw.npy", depth[::2, ::2])
    return tmp_path, depth


def test_reads_each_format_by_key(depth_dir):
    root, depth = depth_dir
    model = get_depth_model(f"file:{root}")
    assert isinstance(model, FileDepthModel) and isinstance(model, DepthModel)
    raw = model.predict(RGB, key="000000080/raw")
    assert raw.metric and raw.K is None and raw.confidence is None
    np.testing.assert_array_equal(raw.depth, depth)
    np.testing.assert_allclose(model.predict(RGB, key="000000080/ghost").depth, depth + 0.1, rtol=1e-6)
    np.testing.assert_allclose(model.predict(RGB, key="d435/000000123/opaque").depth, depth, atol=5e-4)


def test_resizes_to_the_image(depth_dir):
    root, depth = depth_dir
    prediction = get_depth_model(f"file:{root}").predict(RGB, key="small/raw")
    assert prediction.depth.shape == (4, 6)
    assert prediction.depth[1, 1] == depth[0, 0]  # nearest neighbour: no new values


def test_metric_flag_from_model_json_or_option(depth_dir):
    root, _ = depth_dir
    (root / "model.json").write_text(json.dumps({"name": "moge-2", "metric": False}))
    model = get_depth_model(f"file:{root}")
    assert model.name == "moge-2" and not model.predict(RGB, key="000000080/raw").metric
    assert model.predict(RGB, key="d435/000000123/opaque").metric  # millimetre PNGs are metric
    assert get_depth_model(f"file:{root}", metric=True).predict(RGB, key="000000080/raw").metric


def test_missing_map_names_the_files_tried(depth_dir):
    root, _ = depth_dir
    model = get_depth_model(f"file:{root}")
    with pytest.raises(FileNotFoundError, match=r"000000080/opaque\.npy"):
        model.predict(RGB, key="000000080/opaque")
    with pytest.raises(ValueError, match="key"):
        model.predict(RGB)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        get_depth_model(f"file:{root / 'nowhere'}")


def test_registry(monkeypatch):
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))  # leave the real one as it was
    assert "file" in available_depth_models()
    with pytest.raises(ValueError, match="unknown depth model 'nope'.*file"):
        get_depth_model("nope")

    class Constant:
        name = "constant"

        def __init__(self, value: str = "1.5", *, metric: bool = True) -> None:
            self.value, self.metric = float(value), metric

        def predict(self, rgb, *, K=None, key=None) -> DepthPrediction:
            return DepthPrediction(np.full(rgb.shape[:2], self.value, np.float32), metric=self.metric)

    register_depth_model("test-constant", Constant)
    assert get_depth_model("test-constant").predict(RGB).depth[0, 0] == 1.5
    assert get_depth_model("test-constant:2", metric=False).predict(RGB).depth[0, 0] == 2.0
    with pytest.raises(ValueError, match="already registered"):
        register_depth_model("test-constant", FileDepthModel)
    register_depth_model("test-lazy", "ghost.downstream.file:FileDepthModel")  # imported only when used
    with pytest.raises(ValueError, match="no ':'"):
        register_depth_model("a:b", Constant)


def test_depth_prediction_is_frozen_and_checked():
    prediction = DepthPrediction(np.ones((2, 3), np.float32), metric=False)
    with pytest.raises(dataclasses.FrozenInstanceError):
        prediction.metric = True
    with pytest.raises(ValueError, match="depth"):
        DepthPrediction(np.ones((2, 3, 1), np.float32))
    with pytest.raises(ValueError, match="confidence"):
        DepthPrediction(np.ones((2, 3), np.float32), confidence=np.ones((3, 2), np.float32))
