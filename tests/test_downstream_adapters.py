"""The foundation-model adapters: shared geometry, setup errors, and each adapter end to end.

Each adapter runs here against a stand-in that follows its model's contract as documented in
shared/reference/downstream-apis.md and the upstream source (module names, call signatures, output
keys, shapes, value ranges, resolutions, invalid-pixel markers), injected as the package module so
that the adapter's own loading, call, pre- and post-processing code runs unchanged. Where the real
package is importable (MoGe via ``dlr-moge``, Depth Anything 3 via ``depth-anything-3`` installed
with --no-deps), the real network is built from its own config with random weights and run too;
those tests skip elsewhere.
"""

from __future__ import annotations

import importlib
import json
import math
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from ghost import geometry
from ghost.downstream import get_depth_model
from ghost.downstream.common import (
    Letterbox,
    MissingPackageError,
    MissingWeightsError,
    parse_depth_options,
    resize_depth,
)

H, W = 48, 64
K_INPUT = geometry.intrinsics_matrix(60.0, 60.0, (W - 1) / 2, (H - 1) / 2)


def _rgb(h: int = H, w: int = W, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).random((h, w, 3), dtype=np.float32)


def _install(monkeypatch: pytest.MonkeyPatch, **modules: types.ModuleType) -> None:
    """Put stand-in modules where ``importlib.import_module`` finds them first."""
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name.replace("__", "."), module)


def _module(name: str, **attributes: object) -> types.ModuleType:
    module = types.ModuleType(name)
    for key, value in attributes.items():
        setattr(module, key, value)
    return module


def _check(prediction, *, metric: bool, shape=(H, W)) -> None:
    assert prediction.depth.shape == shape and prediction.depth.dtype == np.float32
    assert np.isfinite(prediction.depth).all() and (prediction.depth >= 0).all()
    assert prediction.metric is metric


# --- shared helpers -----------------------------------------------------------------------------


@pytest.mark.parametrize("offset", [(0, 0), (5, 3), (-4, 0)])
def test_letterbox_K_round_trip_and_principal_point(offset) -> None:
    box = Letterbox(input_size=(H, W), resized=(30, 40), canvas=(28, 50), offset=offset)
    np.testing.assert_allclose(box.K_to_input(box.K_to_canvas(K_INPUT)), K_INPUT, atol=1e-9)
    # The centre of the input image lands at the centre of the resized image, shifted by the offset.
    K = box.K_to_canvas(K_INPUT)
    assert K[0, 2] == pytest.approx((40 - 1) / 2 + offset[1]) and K[1, 2] == pytest.approx((30 - 1) / 2 + offset[0])


def test_letterbox_uncanvas_drops_padding_and_marks_cropped_rows_invalid() -> None:
    padded = Letterbox(input_size=(4, 6), resized=(2, 6), canvas=(6, 6), offset=(2, 0))
    canvas = np.zeros((6, 6), np.float32)
    canvas[2:4] = 7.0
    assert (padded.uncanvas(canvas) == 7.0).all()
    cropped = Letterbox(input_size=(8, 4), resized=(8, 4), canvas=(4, 4), offset=(-2, 0))
    out = cropped.uncanvas(np.full((4, 4), 3.0, np.float32))
    assert (out[2:6] == 3.0).all() and (out[:2] == 0).all() and (out[6:] == 0).all()


def test_resize_depth_never_blends_with_holes() -> None:
    depth = np.full((4, 4), 2.0, np.float32)
    depth[:, :2] = 0.0
    up = resize_depth(depth, (8, 8))
    valid = up > 0
    assert valid[:, 4:].all() and not valid[:, :4].any()
    np.testing.assert_allclose(up[valid], 2.0)  # no value between 0 and 2 invented at the hole's edge


def test_parse_depth_options() -> None:
    assert parse_depth_options(["resolution-level=5", "repo=/opt/m3d", "fp16=false"]) == {
        "resolution_level": 5,
        "repo": "/opt/m3d",
        "fp16": False,
    }
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_depth_options(["oops"])


@pytest.mark.parametrize("module", ["moge2", "da3", "depth_pro", "metric3d", "vggt"])
def test_an_8_bit_photo_reaches_each_model_on_the_unit_scale(module: str) -> None:
    # A photo from imageio or PIL is uint8: read as floats up to 255, it would be clipped to white
    # (or normalised by ImageNet statistics into nonsense), silently.
    preprocess = importlib.import_module(f"ghost.downstream.{module}").preprocess
    photo = np.random.default_rng(5).integers(0, 256, (H, W, 3)).astype(np.uint8)
    as_int, _ = preprocess(photo, K_INPUT)
    as_float, _ = preprocess(photo.astype(np.float32) / 255, K_INPUT)
    assert as_int.keys() == as_float.keys()
    images = [key for key, value in as_float.items() if isinstance(value, np.ndarray) and value.ndim >= 3]
    assert images, f"{module}.preprocess returned no image array: {sorted(as_float)}"
    for key, value in as_float.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_allclose(as_int[key], value, atol=1e-6, err_msg=key)
        else:
            assert as_int[key] == value, key
    # Not clipped to white: the model sees the photo's spread of values, not a constant image.
    assert all(np.ptp(as_float[key]) > 0.5 for key in images), module


def test_mono_lite_reads_an_8_bit_photo_on_the_unit_scale() -> None:
    model = get_depth_model("mono-lite")
    photo = np.random.default_rng(6).integers(0, 256, (H, W, 3)).astype(np.uint8)
    np.testing.assert_allclose(
        model.predict(photo).depth, model.predict(photo.astype(np.float32) / 255).depth, rtol=1e-6
    )


def test_listing_models_imports_no_adapter_and_no_torch() -> None:
    code = (
        "import sys, ghost.downstream as d; names = d.available_depth_models();"
        "assert {'moge2', 'da3', 'depth-pro', 'metric3d-v2', 'vggt', 'file'} <= set(names), names;"
        "heavy = ('torch', 'moge', 'depth_anything_3', 'vggt', 'depth_pro', "
        "'ghost.downstream.moge2', 'ghost.downstream.da3');"
        "bad = [m for m in sys.modules if m.split('.')[0] in heavy or m in heavy];"
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])


@pytest.mark.parametrize("name", ["moge2", "da3", "depth-pro", "metric3d-v2", "vggt"])
def test_missing_weights_say_what_and_which_flag(name: str, tmp_path: Path) -> None:
    with pytest.raises(MissingWeightsError, match="--depth-weights"):
        get_depth_model(name)
    with pytest.raises(MissingWeightsError, match="no .* weights at"):
        get_depth_model(name, weights=tmp_path / "nope.pt")


@pytest.mark.parametrize(
    ("name", "filename", "module"),
    [
        ("moge2", "model.pt", "moge.model.v2"),
        ("depth-pro", "depth_pro.pt", "depth_pro.depth_pro"),
        ("vggt", "model.pt", "vggt.models.vggt"),
    ],
)
def test_missing_package_says_how_to_install(name, filename, module, tmp_path, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, module, None)  # makes the import fail even where it is installed
    (tmp_path / filename).write_bytes(b"")
    with pytest.raises(MissingPackageError, match="pip install") as caught:
        get_depth_model(name, weights=tmp_path)
    assert isinstance(caught.value, ValueError)  # what the CLIs report as a setup error


# --- MoGe-2 -------------------------------------------------------------------------------------


class MoGeStandIn(nn.Module):
    """``moge.model.v2.MoGeModel``'s contract: infer((3, H, W) [0, 1], fov_x=deg) -> points, depth
    (inf where the mask is False), mask, intrinsics normalised by the image size."""

    def __init__(self, **config) -> None:
        super().__init__()
        self.scale_head = nn.Linear(1, 1)

    def infer(
        self,
        image,
        num_tokens=None,
        resolution_level=9,
        force_projection=True,
        apply_mask=True,
        fov_x=None,
        use_fp16=True,
    ):
        assert image.ndim == 3 and image.shape[0] == 3 and 0 <= image.min() and image.max() <= 1
        h, w = image.shape[1:]
        fx = 0.6 if fov_x is None else 0.5 / math.tan(math.radians(fov_x) / 2)
        mask = torch.ones(h, w, dtype=torch.bool)
        mask[:5, :7] = False
        depth = torch.where(mask, torch.full((h, w), 2.0), torch.inf)
        K = torch.tensor([[fx, 0, 0.5], [0, fx * w / h, 0.5], [0, 0, 1]])
        return {"points": torch.zeros(h, w, 3), "depth": depth, "mask": mask, "intrinsics": K}


def test_moge2_against_stand_in(tmp_path, monkeypatch) -> None:
    _install(monkeypatch, moge__model__v2=_module("moge.model.v2", MoGeModel=MoGeStandIn))
    torch.save({"model_config": {}, "model": MoGeStandIn().state_dict()}, tmp_path / "model.pt")
    model = get_depth_model("moge2", weights=tmp_path, device="cpu")
    p = model.predict(_rgb())
    _check(p, metric=True)
    assert (p.depth[:5, :7] == 0).all() and (p.depth[5:] == 2.0).all() and p.confidence is None
    np.testing.assert_allclose(p.K, geometry.intrinsics_matrix(0.6 * W, 0.6 * W, (W - 1) / 2, (H - 1) / 2))
    np.testing.assert_allclose(model.predict(_rgb(), K=K_INPUT).K, K_INPUT, atol=1e-6)  # the known focal is kept

    with pytest.raises(ValueError, match="moge2 takes no variant"):  # the checkpoint says which one it is
        get_depth_model("moge2", weights=tmp_path, device="cpu", variant="vitl")

    torch.save({"model_config": {}, "model": {}}, tmp_path / "model.pt")
    with pytest.raises(ValueError, match="missing keys"):
        get_depth_model("moge2", weights=tmp_path, device="cpu")


def _tiny_moge_config() -> dict:
    def stack(dim_in, dim_out):
        return {
            "dim_in": dim_in, "dim_out": dim_out,
            "dim_res_blocks": [64, 32, 32, 16, 16], "num_res_blocks": [0, 1, 1, 1, 0],
            "res_block_in_norm": "none", "res_block_hidden_norm": "none",
            "resamplers": ["conv_transpose"] * 3 + ["bilinear"],
        }  # fmt: skip

    heads = [64, 32, 32, 16, 16]
    return {
        "encoder": {"backbone": "dinov2_vits14", "intermediate_layers": [2, 5, 8, 11], "dim_out": 64},
        "neck": stack([66, 2, 2, 2, 2], None),
        "points_head": stack(heads, [None, None, None, None, 3]),
        "mask_head": stack(heads, [None, None, None, None, 1]),
        "scale_head": {"dims": [384, 64, 1]},
        "remap_output": "exp",
        "num_tokens_range": [64, 256],
    }


def test_moge2_real_network_random_weights(tmp_path) -> None:
    v2 = pytest.importorskip("moge.model.v2")
    torch.manual_seed(0)
    config = _tiny_moge_config()  # the v2.json layout with a ViT-S/14 backbone and narrow heads
    torch.save({"model_config": config, "model": v2.MoGeModel(**config).state_dict()}, tmp_path / "model.pt")
    model = get_depth_model("moge2", weights=tmp_path / "model.pt", device="cpu", resolution_level=0)
    p = model.predict(_rgb(45, 60))
    _check(p, metric=True, shape=(45, 60))
    assert p.K[0, 2] == pytest.approx(29.5) and p.K[1, 2] == pytest.approx(22.0) and p.K[0, 0] > 0
    K = geometry.intrinsics_matrix(50.0, 50.0, 29.5, 22.0)
    np.testing.assert_allclose(model.predict(_rgb(45, 60), K=K).K, K, rtol=1e-4)


# --- Depth Anything 3 ---------------------------------------------------------------------------


def test_da3_processed_size_matches_upper_bound_resize() -> None:
    from ghost.downstream.da3 import processed_size

    assert processed_size((480, 640)) == (378, 504)
    assert processed_size((192, 256)) == (378, 504)
    assert processed_size((720, 1280)) == (280, 504)  # 283.5 -> 284 -> nearest multiple of 14
    assert processed_size((100, 100), 56) == (56, 56)


def _da3_outputs(h: int, w: int, *, sky: bool = True) -> dict:
    depth = np.full((h, w), 3.0, np.float32)
    out = {
        "depth": depth,
        "depth_conf": np.full((h, w), 2.0, np.float32),
        "intrinsics": np.array([[100.0, 0, w / 2], [0, 100.0, h / 2], [0, 0, 1]]),  # edge convention
        "sky": None,
    }
    if sky:
        out["sky"] = np.zeros((h, w), np.float32)
        out["sky"][: h // 4] = 1.0
    return out


def test_da3_postprocess_per_variant_kind() -> None:
    from ghost.downstream.da3 import METRIC_SCALE, postprocess, preprocess

    inputs, box = preprocess(_rgb(), K_INPUT, process_res=56)
    h, w = box.canvas
    assert inputs["image"].shape == (3, h, w) and h % 14 == 0 and w % 14 == 0 and max(h, w) == 56
    assert abs(float(inputs["image"].mean())) < 3  # ImageNet-normalised, not [0, 1]

    p = postprocess(_da3_outputs(h, w), box, kind="anyview")
    _check(p, metric=False)
    assert (p.depth[: H // 4 - 1] == 0).all() and (p.depth[H // 2 :] == 3.0).all()  # sky -> invalid
    assert p.confidence.shape == (H, W) and np.allclose(p.confidence, 2.0)
    assert p.K[0, 2] == pytest.approx((W - 1) / 2) and p.K[1, 2] == pytest.approx((H - 1) / 2)
    assert p.K[0, 0] == pytest.approx(100.0 * W / w)

    metric = postprocess(_da3_outputs(h, w, sky=False), box, kind="metric", K_canvas=inputs["K"])
    focal = (inputs["K"][0, 0] + inputs["K"][1, 1]) / 2
    assert metric.metric and metric.K is None
    np.testing.assert_allclose(metric.depth, 3.0 * focal / METRIC_SCALE, rtol=1e-5)
    with pytest.warns(UserWarning, match="needs the image's K"):
        assert not postprocess(_da3_outputs(h, w), box, kind="metric", K_canvas=None).metric
    assert postprocess(_da3_outputs(h, w), box, kind="nested").metric
    assert not postprocess(_da3_outputs(h, w), box, kind="mono").metric


class DA3NetStandIn(nn.Module):
    """``DepthAnything3Net``'s contract: (B, N, 3, h, w) normalised -> depth / depth_conf (B, N, h, w),
    intrinsics (B, N, 3, 3) in processed pixels."""

    def __init__(self) -> None:
        super().__init__()
        self.head = nn.Linear(1, 1)

    def forward(
        self,
        x,
        extrinsics=None,
        intrinsics=None,
        export_feat_layers=None,
        infer_gs=False,
        use_ray_pose=False,
        ref_view_strategy="saddle_balanced",
    ):
        b, n, _, h, w = x.shape
        assert h % 14 == 0 and w % 14 == 0
        K = torch.tensor([[80.0, 0, w / 2], [0, 80.0, h / 2], [0, 0, 1]]).expand(b, n, 3, 3)
        return {"depth": torch.full((b, n, h, w), 1.5), "depth_conf": torch.full((b, n, h, w), 1.2), "intrinsics": K}


def test_da3_against_stand_in(tmp_path, monkeypatch) -> None:
    from safetensors.torch import save_file

    registry = {"da3-small": "da3-small.yaml"}
    _install(
        monkeypatch,
        depth_anything_3=_module("depth_anything_3"),
        depth_anything_3__cfg=_module(
            "depth_anything_3.cfg", load_config=lambda path: path, create_object=lambda cfg: DA3NetStandIn()
        ),
        depth_anything_3__registry=_module("depth_anything_3.registry", MODEL_REGISTRY=registry),
    )
    save_file({f"model.{k}": v for k, v in DA3NetStandIn().state_dict().items()}, str(tmp_path / "model.safetensors"))
    (tmp_path / "config.json").write_text(json.dumps({"model_name": "da3-small"}))
    model = get_depth_model("da3", weights=tmp_path, device="cpu", process_res=56)
    assert model.variant == "da3-small" and model.name == "da3-small"
    p = model.predict(_rgb(), K=K_INPUT)
    _check(p, metric=False)
    assert (p.depth == 1.5).all() and p.K[0, 2] == pytest.approx((W - 1) / 2)


def test_da3_real_network_random_weights(tmp_path) -> None:
    pytest.importorskip("depth_anything_3.cfg")
    from safetensors.torch import save_file

    from ghost.downstream.da3 import build_network

    torch.manual_seed(0)
    network = build_network("da3-small")  # the package's own YAML preset
    state, seen = {}, set()
    for key, value in network.state_dict().items():  # tied weights once, as save_model writes them
        if value.data_ptr() not in seen:
            seen.add(value.data_ptr())
            state[f"model.{key}"] = value.contiguous()
    save_file(state, str(tmp_path / "model.safetensors"))
    (tmp_path / "config.json").write_text(json.dumps({"model_name": "da3-small"}))
    model = get_depth_model("da3", weights=tmp_path, device="cpu", process_res=56)
    p = model.predict(_rgb(45, 60))
    _check(p, metric=False, shape=(45, 60))
    assert p.confidence.shape == (45, 60) and p.K[0, 2] == pytest.approx(29.5) and p.K[1, 2] == pytest.approx(22.0)


# --- Depth Pro ----------------------------------------------------------------------------------


def _depth_pro_module() -> types.ModuleType:
    from dataclasses import dataclass

    @dataclass
    class DepthProConfig:
        patch_encoder_preset: str = "dinov2l16_384"
        checkpoint_uri: str | None = "./checkpoints/depth_pro.pt"

    class DepthPro(nn.Module):
        """``infer(x (3, H, W) in [-1, 1], f_px tensor)`` -> depth (H, W) metres, focallength_px."""

        def __init__(self) -> None:
            super().__init__()
            self.head = nn.Linear(1, 1)

        def infer(self, x, f_px=None, interpolation_mode="bilinear"):
            assert x.ndim == 3 and x.min() >= -1 and x.max() <= 1 and x.min() < 0
            _, h, w = x.shape
            if f_px is None:
                f_px = 0.5 * w / torch.tan(torch.deg2rad(torch.tensor(30.0)))
            f_px = f_px.squeeze()  # a float here crashes, as upstream does
            depth = torch.full((h, w), 2.0) * (f_px / 100.0)
            depth[0, 0] = 1.0 / 1e-4  # the inverse-depth clamp: no estimate
            return {"depth": depth, "focallength_px": f_px}

    def create_model_and_transforms(config, device=None, precision=torch.float32):
        model = DepthPro()
        model.load_state_dict(torch.load(config.checkpoint_uri, weights_only=True), strict=True)
        return model.to(device or "cpu"), None

    return _module(
        "depth_pro.depth_pro",
        DEFAULT_MONODEPTH_CONFIG_DICT=DepthProConfig(),
        create_model_and_transforms=create_model_and_transforms,
        DepthPro=DepthPro,
    )


def test_depth_pro_against_stand_in(tmp_path, monkeypatch) -> None:
    module = _depth_pro_module()
    _install(monkeypatch, depth_pro__depth_pro=module)
    torch.save(module.DepthPro().state_dict(), tmp_path / "depth_pro.pt")
    model = get_depth_model("depth-pro", weights=tmp_path, device="cpu")
    p = model.predict(_rgb())
    _check(p, metric=True)
    f = 0.5 * W / math.tan(math.radians(30))
    assert p.depth[0, 0] == 0 and p.depth[1, 1] == pytest.approx(2.0 * f / 100)
    np.testing.assert_allclose(p.K, geometry.intrinsics_matrix(f, f, (W - 1) / 2, (H - 1) / 2), rtol=1e-5)
    known = model.predict(_rgb(), K=K_INPUT)
    assert known.K[0, 0] == pytest.approx(60.0) and known.depth[1, 1] == pytest.approx(2.0 * 60 / 100)


# --- Metric3D v2 --------------------------------------------------------------------------------

METRIC3D_HUBCONF = '''
import torch
from torch import nn

dependencies = ["torch"]


class Metric3D(nn.Module):
    """inference({"input": (B, 3, ch, cw) normalised}) -> canonical depth, confidence, extras."""

    def __init__(self, size):
        super().__init__()
        self.size = size
        self.decoder = nn.Linear(1, 1)

    def inference(self, data):
        x = data["input"]
        assert tuple(x.shape[-2:]) == self.size, x.shape
        b, _, h, w = x.shape
        pad = (x.abs().sum(1, keepdim=True) < 1e-4).float()  # mean-coloured padding normalises to 0
        depth = torch.full((b, 1, h, w), 5.0) * (1 - pad)
        return depth, torch.full((b, 1, h, w), 0.7), {"prediction": depth}


def metric3d_convnext_tiny(pretrain=False, **kwargs):
    assert not pretrain
    return Metric3D((544, 1216))


def metric3d_vit_small(pretrain=False, **kwargs):
    return Metric3D((616, 1064))
'''


def test_metric3d_against_stand_in_hub_repo(tmp_path) -> None:
    from ghost.downstream.metric3d import Metric3DDepth, preprocess, variant_from_name

    assert variant_from_name("metric_depth_vit_small_800k.pth") == "vit_small"
    assert variant_from_name("convlarge_hourglass_0.3_150_step750k_v1.1.pth") == "convnext_large"
    repo = tmp_path / "Metric3D"
    repo.mkdir()
    (repo / "hubconf.py").write_text(METRIC3D_HUBCONF)
    weights = tmp_path / "convtiny_hourglass_v1.pth"
    torch.save({"model_state_dict": {"decoder.weight": torch.zeros(1, 1), "decoder.bias": torch.zeros(1)}}, weights)

    inputs, box = preprocess(_rgb(), K_INPUT, variant="convnext_tiny")
    scale = min(544 / H, 1216 / W)
    assert inputs["image"].shape == (3, 544, 1216) and box.resized == (int(H * scale), int(W * scale))
    assert inputs["fx"] == pytest.approx(60.0 * scale)

    model = get_depth_model("metric3d-v2", weights=weights, repo=repo, device="cpu")
    p = model.predict(_rgb(), K=K_INPUT)
    _check(p, metric=True)
    np.testing.assert_allclose(p.depth, 5.0 * 60.0 * scale / 1000.0, rtol=1e-5)  # canonical f = 1000 px
    assert p.K is None and p.confidence.shape == (H, W)
    with pytest.warns(UserWarning, match="without K"):
        assert not model.predict(_rgb()).metric

    vit = tmp_path / "metric_depth_vit_small_800k.pth"
    vit.write_bytes(weights.read_bytes())
    with pytest.raises(ValueError, match="CUDA"):
        Metric3DDepth(vit, repo=repo, device="cpu")
    with pytest.raises(FileNotFoundError, match="git clone"):
        Metric3DDepth(weights, device="cpu")


# --- VGGT ---------------------------------------------------------------------------------------


def _vggt_modules() -> dict[str, types.ModuleType]:
    class VGGT(nn.Module):
        """``model(images (S, 3, h, w) in [0, 1])`` -> depth (1, S, h, w, 1), depth_conf, pose_enc (1, S, 9)."""

        def __init__(self, **kwargs) -> None:
            super().__init__()
            self.camera_head = nn.Linear(1, 1)

        def forward(self, images):
            s, _, h, w = images.shape
            assert h % 14 == 0 and w % 14 == 0 and max(h, w) == 518 and 0 <= images.min() and images.max() <= 1
            fov = 2 * math.atan(0.5 / 0.8)  # fx = 0.8 w
            pose = torch.tensor([0, 0, 0, 0, 0, 0, 1, fov, fov], dtype=torch.float32).expand(1, s, 9)
            return {
                "depth": torch.full((1, s, h, w, 1), 4.0),
                "depth_conf": torch.full((1, s, h, w), 1.5),
                "pose_enc": pose,
            }

    def pose_encoding_to_extri_intri(pose_encoding, image_size_hw):
        h, w = image_size_hw
        fy = (h / 2.0) / torch.tan(pose_encoding[..., 7] / 2.0)
        fx = (w / 2.0) / torch.tan(pose_encoding[..., 8] / 2.0)
        K = torch.zeros(pose_encoding.shape[:2] + (3, 3))
        K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = fx, fy, w / 2, h / 2, 1.0
        return torch.zeros(pose_encoding.shape[:2] + (3, 4)), K

    return {
        "vggt__models__vggt": _module("vggt.models.vggt", VGGT=VGGT),
        "vggt__utils__pose_enc": _module(
            "vggt.utils.pose_enc", pose_encoding_to_extri_intri=pose_encoding_to_extri_intri
        ),
    }


def test_vggt_layouts_match_load_and_preprocess_images() -> None:
    from ghost.downstream.vggt import preprocess, processed_layout

    assert processed_layout((480, 640)).canvas == (392, 518)
    tall = processed_layout((640, 480), "crop")
    assert tall.resized == (686, 518) and tall.canvas == (518, 518) and tall.offset == (-84, 0)
    pad = processed_layout((640, 480), "pad")
    assert pad.resized == (518, 392) and pad.canvas == (518, 518) and pad.offset == (0, 63)
    images, _ = preprocess(_rgb(64, 48), mode="pad")
    assert images["images"].shape == (1, 3, 518, 518) and (images["images"][0, :, :, :60] == 1.0).all()  # white


@pytest.mark.parametrize("mode", ["crop", "pad"])
def test_vggt_against_stand_in(mode, tmp_path, monkeypatch) -> None:
    modules = _vggt_modules()
    _install(monkeypatch, **modules)
    torch.save(modules["vggt__models__vggt"].VGGT().state_dict(), tmp_path / "model.pt")
    model = get_depth_model("vggt", weights=tmp_path / "model.pt", device="cpu", mode=mode)
    p = model.predict(_rgb())
    _check(p, metric=False)
    assert (p.depth == 4.0).all() and np.allclose(p.confidence, 1.5)
    assert p.K[0, 2] == pytest.approx((W - 1) / 2) and p.K[1, 2] == pytest.approx((H - 1) / 2)
    assert p.K[0, 0] == pytest.approx(0.8 * W, rel=1e-4)

    tall = model.predict(_rgb(96, 40))  # portrait: crop mode loses the top and bottom rows
    _check(tall, metric=False, shape=(96, 40))
    assert ((tall.depth == 0).any(axis=1).sum() > 0) == (mode == "crop")
