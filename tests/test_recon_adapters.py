"""The multi-view reconstruction adapters (ghost.recon.vggt, da3, pi3, mapanything).

As in tests/test_downstream_adapters.py, the packages that are not on PyPI (vggt, pi3, mapanything)
are replaced by stand-ins that follow their upstream contract (module names, call signatures, input
range and sizes, output keys, shapes and camera conventions), injected where the adapter imports
them, so the adapter's own loading, call, pre- and post-processing run unchanged. The stand-ins
see a known scene: a plane at z = 2 in the world, filmed by cameras whose poses the test chose,
each answering with that plane's depth and those cameras in its model's convention. The adapters'
world points must then lie on the plane and coincide across views, with the poses back as
world-to-camera. Depth Anything 3 runs as the real network (random weights), as it installs from
PyPI (tests/real-adapters.txt); that test skips where the package is absent.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torch import nn

from ghost import geometry
from ghost.downstream.common import MissingPackageError, MissingWeightsError
from ghost.geometry import invert_rigid
from ghost.recon import get_recon_model
from ghost.recon.common import (
    camera_spread,
    fit_intrinsics,
    pose_scale,
    to_reconstruction,
    world_points,
)

H, W = 48, 64
PLANE_Z = 2.0
K_INPUT = geometry.intrinsics_matrix(60.0, 60.0, (W - 1) / 2, (H - 1) / 2)


def _rgb(n: int = 2, h: int = H, w: int = W) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.random((h, w, 3), dtype=np.float32) for _ in range(n)]


def _install(monkeypatch: pytest.MonkeyPatch, **modules: types.ModuleType) -> None:
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name.replace("__", "."), module)


def _module(name: str, **attributes: object) -> types.ModuleType:
    module = types.ModuleType(name)
    for key, value in attributes.items():
        setattr(module, key, value)
    return module


def _pose(rotvec_deg: tuple[float, float, float], centre: tuple[float, float, float]) -> np.ndarray:
    """A camera-to-world (4, 4): rotation (axis-angle, degrees), optical centre in the world."""
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    out[:3, 3] = centre
    return out


# The scene's cameras (camera-to-world, OpenCV): view 0 is the world frame, as VGGT's is.
C2W = np.stack(
    [_pose((0, 0, 0), (0, 0, 0)), _pose((3, -8, 2), (0.3, -0.05, 0.1)), _pose((-4, 6, 0), (-0.25, 0.1, 0.2))]
)
W2C = invert_rigid(C2W)


def plane_depth(K: np.ndarray, c2w: np.ndarray, size: tuple[int, int], plane_z: float = PLANE_Z) -> np.ndarray:
    """(h, w) z-depth of the plane z = plane_z (world) seen by a camera K (our pixel convention) at c2w."""
    h, w = size
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T  # camera frame, z = 1
    world = rays @ c2w[:3, :3].T
    return ((plane_z - c2w[2, 3]) / world[..., 2]).astype(np.float32)


def _check_on_plane(rec, w2c: np.ndarray, *, n: int, shape=(H, W), plane_z: float = PLANE_Z, atol: float = 2e-3):
    """The reconstruction's poses are the scene's (world-to-camera), its points lie on the plane and
    the views' points coincide: view 0's points, seen by view i, are view i's points there."""
    assert rec.points.shape == (n, *shape, 3) and rec.points.dtype == np.float32
    assert rec.poses.shape == (n, 4, 4) and rec.K.shape == (n, 3, 3)
    np.testing.assert_allclose(rec.poses, w2c, atol=1e-5)
    for i in range(n):
        valid = rec.valid[i]
        assert valid.mean() > 0.5, f"view {i} has few points"
        np.testing.assert_allclose(rec.points[i][valid][:, 2], plane_z, atol=atol, err_msg=f"view {i}")
    seen = rec.points[0][rec.valid[0]].astype(np.float64)
    for i in range(1, n):
        camera = seen @ w2c[i][:3, :3].T + w2c[i][:3, 3]
        uv, z = geometry.project(camera, rec.K[i])
        u, v = np.round(uv[:, 0]), np.round(uv[:, 1])
        inside = (z > 0) & (u >= 2) & (u < shape[1] - 2) & (v >= 2) & (v < shape[0] - 2)
        inside &= np.abs(uv[:, 0] - u) < 0.05  # points that land (almost) on a pixel centre of view i
        inside &= np.abs(uv[:, 1] - v) < 0.05
        there = rec.points[i][v[inside].astype(int), u[inside].astype(int)]
        assert inside.sum() > 5
        np.testing.assert_allclose(there, seen[inside], atol=5 * atol)


# --- shared pure pieces -------------------------------------------------------------------------


def test_world_points_and_fitted_K_of_a_plane() -> None:
    depth = np.stack([plane_depth(K_INPUT, c2w, (H, W)) for c2w in C2W])
    depth[0, :4] = 0.0  # no depth: no point
    points = world_points(depth, np.stack([K_INPUT] * 3), W2C)
    assert (points[0, :4] == 0).all()
    np.testing.assert_allclose(points[:, 4:, :, 2], PLANE_Z, atol=1e-5)
    np.testing.assert_allclose(invert_rigid(W2C), C2W, atol=1e-12)
    local = geometry.backproject(depth[1], K_INPUT)
    np.testing.assert_allclose(fit_intrinsics(local), K_INPUT, atol=1e-6)


def test_pose_scale_is_the_ratio_of_the_camera_layouts() -> None:
    scaled = W2C.copy()
    scaled[:, :3, 3] *= 0.25  # the same cameras in quarter units
    moved = scaled @ invert_rigid(_pose((10, 20, 5), (1, 2, 3))[None])  # in another frame too
    assert pose_scale(moved, W2C) == pytest.approx(4.0)
    assert camera_spread(W2C) > 0 and pose_scale(W2C[:1], W2C[:1]) == 1.0  # nothing fixes the scale


def test_to_reconstruction_with_given_poses_takes_their_frame_and_units() -> None:
    from ghost.downstream.common import Letterbox

    box = Letterbox.identity((H, W))
    model_frame = _pose((5, 0, 10), (0.5, 0, 0))  # the model's world, in ours, at half scale
    model_w2c = W2C @ model_frame
    model_w2c[:, :3, 3] *= 0.5
    depth = np.stack([plane_depth(K_INPUT, c2w, (H, W)) for c2w in C2W]) * 0.5
    rec = to_reconstruction(depth, np.stack([K_INPUT] * 3), model_w2c, box, metric=True, given_poses=W2C)
    _check_on_plane(rec, W2C, n=3)


def test_listing_recon_models_imports_no_adapter_and_no_torch() -> None:
    code = (
        "import sys, ghost.recon as r; names = r.available_recon_models();"
        "assert {'tsdf', 'vggt', 'da3', 'pi3', 'mapanything'} <= set(names), names;"
        "heavy = ('torch', 'vggt', 'depth_anything_3', 'pi3', 'mapanything', 'uniception', 'open3d');"
        "bad = [m for m in sys.modules if m.split('.')[0] in heavy or m.startswith('ghost.recon.')"
        " and m.split('.')[-1] in ('vggt', 'da3', 'pi3', 'mapanything', 'fusion')];"
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])


@pytest.mark.parametrize("name", ["vggt", "da3", "pi3", "mapanything"])
def test_missing_weights_name_the_recon_flag(name: str, tmp_path: Path) -> None:
    with pytest.raises(MissingWeightsError, match="reconstruction model needs its weights: pass --recon-weights"):
        get_recon_model(name)
    with pytest.raises(MissingWeightsError, match="no .* weights at .*--recon-weights"):
        get_recon_model(name, weights=tmp_path / "nope")


@pytest.mark.parametrize(
    ("name", "filename", "module"),
    [
        ("vggt", "model.pt", "vggt.models.vggt"),
        ("da3", "model.safetensors", "depth_anything_3.cfg"),
        ("pi3", "model.safetensors", "pi3.models.pi3"),
        ("mapanything", "config.json", "mapanything.models"),
    ],
)
def test_missing_package_says_how_to_install(name, filename, module, tmp_path, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, module, None)  # makes the import fail even where it is installed
    (tmp_path / filename).write_bytes(b"")
    with pytest.raises(MissingPackageError, match="reconstruction model needs .* Install it with: pip install") as e:
        get_recon_model(name, weights=tmp_path)
    assert isinstance(e.value, ValueError)


# --- VGGT ---------------------------------------------------------------------------------------


def _vggt_modules() -> dict[str, types.ModuleType]:
    class VGGT(nn.Module):
        """``model(images (B, S, 3, h, w) in [0, 1])`` -> depth (B, S, h, w, 1), depth_conf (B, S, h, w),
        pose_enc (B, S, 9) = [T, quaternion xyzw of the world-to-camera rotation, fov_h, fov_w]."""

        fx_fraction = 0.8  # fx = 0.8 w

        def __init__(self, **kwargs) -> None:
            super().__init__()
            self.camera_head = nn.Linear(1, 1)

        def forward(self, images):
            b, s, _, h, w = images.shape
            assert b == 1 and s == len(C2W) and h % 14 == 0 and w % 14 == 0 and max(h, w) == 518
            assert 0 <= images.min() and images.max() <= 1
            fov_w = 2 * math.atan(0.5 / self.fx_fraction)
            fov_h = 2 * math.atan((h / 2) / (self.fx_fraction * w))
            K = geometry.intrinsics_matrix(self.fx_fraction * w, self.fx_fraction * w, w / 2 - 0.5, h / 2 - 0.5)
            depth = np.stack([plane_depth(K, c2w, (h, w)) for c2w in C2W])
            quats = Rotation.from_matrix(W2C[:, :3, :3]).as_quat()  # xyzw, scalar last, as VGGT's
            enc = np.concatenate([W2C[:, :3, 3], quats, np.full((s, 1), fov_h), np.full((s, 1), fov_w)], axis=1)
            return {
                "depth": torch.from_numpy(depth)[None, ..., None],
                "depth_conf": torch.full((1, s, h, w), 1.5),
                "pose_enc": torch.from_numpy(enc).float()[None],
            }

    def pose_encoding_to_extri_intri(pose_encoding, image_size_hw):
        h, w = image_size_hw
        enc = pose_encoding.double().numpy()[0]
        R = torch.from_numpy(Rotation.from_quat(enc[:, 3:7]).as_matrix())
        extrinsic = torch.cat([R, torch.from_numpy(enc[:, :3])[..., None]], dim=-1)[None].float()
        fy = (h / 2.0) / torch.tan(pose_encoding[..., 7] / 2.0)
        fx = (w / 2.0) / torch.tan(pose_encoding[..., 8] / 2.0)
        K = torch.zeros(pose_encoding.shape[:2] + (3, 3))
        K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = fx, fy, w / 2, h / 2, 1.0
        return extrinsic, K

    return {
        "vggt__models__vggt": _module("vggt.models.vggt", VGGT=VGGT),
        "vggt__utils__pose_enc": _module(
            "vggt.utils.pose_enc", pose_encoding_to_extri_intri=pose_encoding_to_extri_intri
        ),
    }


@pytest.mark.parametrize("mode", ["crop", "pad"])
def test_vggt_against_stand_in_round_trips_a_plane(mode, tmp_path, monkeypatch) -> None:
    modules = _vggt_modules()
    _install(monkeypatch, **modules)
    torch.save(modules["vggt__models__vggt"].VGGT().state_dict(), tmp_path / "model.pt")
    model = get_recon_model("vggt", weights=tmp_path, device="cpu", mode=mode)
    assert model.name == "vggt"
    rec = model.reconstruct(_rgb(3), K=np.stack([K_INPUT] * 3))  # K is no VGGT input: ignored
    _check_on_plane(rec, W2C, n=3)
    assert not rec.metric and rec.confidence.shape == (3, H, W) and np.allclose(rec.confidence, 1.5)
    np.testing.assert_allclose(rec.K[:, 0, 0], 0.8 * W, rtol=1e-4)
    np.testing.assert_allclose(rec.K[:, :2, 2], np.broadcast_to([(W - 1) / 2, (H - 1) / 2], (3, 2)), atol=1e-4)

    tall = model.reconstruct(_rgb(3, 96, 40))  # portrait: crop mode loses the top and bottom rows
    assert tall.points.shape == (3, 96, 40, 3)
    assert (~tall.valid[0][:5]).all() == (mode == "crop") and tall.valid[0][40:56].all()


# --- Pi3 / Pi3X ---------------------------------------------------------------------------------

# Pi3 has no reference view: its world is none of the cameras'.
PI3_FRAME = _pose((5, -3, 20), (0.1, 0.2, -0.3))  # Pi3's world -> ours


def _pi3_modules(record: dict) -> dict[str, types.ModuleType]:
    def answer(imgs, c2w_model, scale=1.0, Ks=None):
        """local_points / conf / camera_poses of the scene seen with K = 0.7 w (our pixel convention),
        or with the given Ks."""
        b, n, _, h, w = imgs.shape
        assert b == 1 and h % 14 == 0 and w % 14 == 0 and h * w <= record["pixel_limit"]
        assert 0 <= imgs.min() and imgs.max() <= 1
        if Ks is None:
            Ks = [geometry.intrinsics_matrix(0.7 * w, 0.7 * w, (w - 1) / 2, (h - 1) / 2)] * n
        local = np.stack([geometry.backproject(plane_depth(K, c2w, (h, w)), K) for K, c2w in zip(Ks, C2W)]) * scale
        conf = np.full((1, n, h, w, 1), 2.0, np.float32)
        return {
            "local_points": torch.from_numpy(local)[None],
            "conf": torch.from_numpy(conf),
            "camera_poses": torch.from_numpy(c2w_model).float()[None],
            "points": torch.zeros(1, n, h, w, 3),
        }

    class Pi3(nn.Module):
        """``model(imgs (B, N, 3, H, W) in [0, 1])`` -> points, local_points, conf (logits), camera_poses (c2w)."""

        def __init__(self, pos_type="rope100", decoder_size="large") -> None:
            super().__init__()
            self.camera_head = nn.Linear(1, 1)

        def forward(self, imgs):
            return answer(imgs, np.linalg.inv(PI3_FRAME) @ C2W)

    class Pi3X(nn.Module):
        """Pi3's contract plus ``intrinsics`` (B, N, 3, 3) pixels and ``poses`` (B, N, 4, 4) c2w as
        conditions; answers in its own normalised frame (first camera, half scale) and ``metric``."""

        def __init__(self, ckpt=None, use_multimodal=True) -> None:
            super().__init__()
            assert use_multimodal  # the checkpoint holds the multimodal branch
            self.camera_head = nn.Linear(1, 1)
            self.metric_token = nn.Parameter(torch.zeros(1, 1, 4))
            self.depth_emb = nn.Parameter(torch.zeros(1, 1, 4))

        def disable_multimodal(self):
            del self.depth_emb

        def forward(self, imgs, depths=None, intrinsics=None, rays=None, poses=None, with_prior=True):
            record.update(intrinsics=intrinsics, poses=poses)
            frame = np.linalg.inv(C2W[0])  # the normalised frame: first camera, half the scale
            c2w = frame @ C2W
            c2w[:, :3, 3] *= 0.5
            Ks = None
            if intrinsics is not None:  # a conditioned model sees with the given cameras
                Ks = intrinsics[0].double().numpy().copy()
                Ks[:, :2, 2] -= 0.5  # pixel u's centre at u + 0.5 (pi3.utils.geometry.get_pixel)
            return answer(imgs, c2w, scale=0.5, Ks=Ks) | {"metric": torch.ones(1)}

    return {
        "pi3": _module("pi3"),
        "pi3__models": _module("pi3.models"),
        "pi3__models__pi3": _module("pi3.models.pi3", Pi3=Pi3),
        "pi3__models__pi3x": _module("pi3.models.pi3x", Pi3X=Pi3X),
    }


def test_pi3_processed_size_matches_load_images_as_tensor() -> None:
    from ghost.recon.pi3 import processed_size

    assert processed_size((480, 640)) == (434, 574)  # 588 x 434 would be 255,192 pixels
    assert processed_size((H, W), 10_000) == (84, 112)
    assert all(side % 14 == 0 for side in processed_size((1080, 1920)))


def test_pi3_against_stand_in_round_trips_a_plane(tmp_path, monkeypatch) -> None:
    from safetensors.torch import save_file

    record = {"pixel_limit": 10_000}
    modules = _pi3_modules(record)
    _install(monkeypatch, **modules)
    save_file(modules["pi3__models__pi3"].Pi3().state_dict(), str(tmp_path / "model.safetensors"))
    model = get_recon_model("pi3", weights=tmp_path, device="cpu", pixel_limit=10_000)
    assert model.name == "pi3" and model.variant == "pi3"
    rec = model.reconstruct(_rgb(3), K=np.stack([K_INPUT] * 3), poses=W2C)  # Pi3 takes neither
    assert not rec.metric and np.allclose(rec.confidence, 1 / (1 + math.exp(-2.0)))
    np.testing.assert_allclose(rec.K[:, 0, 0], 0.7 * W, rtol=1e-3)  # fitted to the local points
    np.testing.assert_allclose(rec.K[:, :2, 2], np.broadcast_to([(W - 1) / 2, (H - 1) / 2], (3, 2)), atol=1e-3)
    # In Pi3's own world (PI3_FRAME^-1 of ours): back in ours, the plane and the scene's poses.
    to_ours = type(rec)(
        points=(
            (rec.points.reshape(-1, 3) @ PI3_FRAME[:3, :3].T + PI3_FRAME[:3, 3]).reshape(rec.points.shape)
            * rec.valid[..., None]
        ).astype(np.float32),
        poses=rec.poses @ np.linalg.inv(PI3_FRAME),
        K=rec.K,
    )
    _check_on_plane(to_ours, W2C, n=3, atol=5e-3)


def test_pi3x_takes_known_cameras_and_answers_in_the_callers_frame(tmp_path, monkeypatch) -> None:
    from safetensors.torch import save_file

    record = {"pixel_limit": 10_000}
    modules = _pi3_modules(record)
    _install(monkeypatch, **modules)
    save_file(modules["pi3__models__pi3x"].Pi3X().state_dict(), str(tmp_path / "model.safetensors"))
    model = get_recon_model("pi3", weights=tmp_path / "model.safetensors", device="cpu", pixel_limit=10_000)
    assert model.variant == "pi3x"  # read from the weights (the metric head)
    Ks = np.stack([K_INPUT] * 3)
    rec = model.reconstruct(_rgb(3), K=Ks, poses=W2C)
    assert rec.metric
    np.testing.assert_allclose(record["poses"][0].numpy(), C2W, atol=1e-6)  # camera-to-world in
    K_model = record["intrinsics"][0, 0].numpy()
    assert K_model[0, 2] == pytest.approx(112 / 2) and K_model[1, 2] == pytest.approx(84 / 2)  # edge units
    assert K_model[0, 0] == pytest.approx(60.0 * 112 / W, rel=1e-3)
    np.testing.assert_allclose(rec.K, Ks)
    _check_on_plane(rec, W2C, n=3, atol=5e-3)  # given poses: in our frame and units

    with pytest.raises(ValueError, match="missing keys"):
        get_recon_model("pi3", weights=tmp_path, device="cpu", variant="pi3")  # Pi3X weights for Pi3


# --- MapAnything ----------------------------------------------------------------------------------


def _mapanything_modules(record: dict) -> dict[str, types.ModuleType]:
    class MapAnything(nn.Module):
        """``MapAnything(**config)``; ``infer(views)`` -> one dict per view: depth_z (1, h, w, 1),
        intrinsics (1, 3, 3), camera_poses (1, 4, 4) c2w in the first view's frame, conf, mask."""

        def __init__(self, name, encoder_config, pretrained_checkpoint_path=None, torch_hub_force_reload=False, **kw):
            super().__init__()
            record["config"] = dict(
                encoder_config=encoder_config, pretrained_checkpoint_path=pretrained_checkpoint_path
            )
            torch.hub.load("facebookresearch/dinov2", "dinov2_vitg14", pretrained=True)  # as UniCeption does
            self.encoder = nn.Linear(1, 1)
            self.encoder.data_norm_type = "dinov2"

        def infer(self, views, **kwargs):
            record["views"], record["kwargs"] = views, kwargs
            h, w = views[0]["img"].shape[-2:]
            assert (w, h) in {(518, 392), (392, 518), (518, 518)} and views[0]["img"].min() < 0  # normalised
            frame = np.linalg.inv(C2W[0])
            out = []
            for view, c2w in zip(views, C2W):
                K = geometry.intrinsics_matrix(0.9 * w, 0.9 * w, (w - 1) / 2, (h - 1) / 2)
                if "intrinsics" in view:  # a conditioned model sees with the given camera
                    K = view["intrinsics"][0].double().numpy()
                mask = np.ones((1, h, w, 1), bool)
                mask[:, :12] = False  # an edge
                out.append(
                    {
                        "depth_z": torch.from_numpy(plane_depth(K, c2w, (h, w)))[None, ..., None],
                        "intrinsics": torch.from_numpy(K)[None].float(),
                        "camera_poses": torch.from_numpy(frame @ c2w)[None].float(),
                        "conf": torch.full((1, h, w), 3.0),
                        "mask": torch.from_numpy(mask),
                    }
                )
            return out

    return {
        "mapanything": _module("mapanything"),
        "mapanything__models": _module("mapanything.models", MapAnything=MapAnything),
    }


def _mapanything_weights(tmp_path: Path, modules, monkeypatch, record) -> Path:
    from safetensors.torch import save_file

    hub_loads = []
    monkeypatch.setattr(torch.hub, "load", lambda repo, model, *a, **kw: hub_loads.append((repo, kw)))
    record["hub_loads"] = hub_loads
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    (tmp_path / "hub" / "facebookresearch_dinov2_main").mkdir(parents=True)
    folder = tmp_path / "map-anything"
    folder.mkdir()
    config = {
        "name": "mapanything",
        "encoder_config": {"encoder_str": "dinov2", "uses_torch_hub": True, "pretrained_checkpoint_path": "/x.pth"},
        "pretrained_checkpoint_path": "/y.pth",
    }
    (folder / "config.json").write_text(json.dumps(config))
    saved = modules["mapanything__models"].MapAnything(**config).state_dict()
    hub_loads.clear()
    save_file(saved, str(folder / "model.safetensors"))
    return folder


def test_mapanything_against_stand_in_loads_offline_and_round_trips_a_plane(tmp_path, monkeypatch) -> None:
    record: dict = {}
    modules = _mapanything_modules(record)
    _install(monkeypatch, **modules)
    folder = _mapanything_weights(tmp_path, modules, monkeypatch, record)
    model = get_recon_model("mapanything", weights=folder, device="cpu")
    assert model.name == "mapanything"
    encoder = record["config"]["encoder_config"]
    assert encoder["uses_torch_hub"] is False and encoder["pretrained_checkpoint_path"] is None
    assert record["config"]["pretrained_checkpoint_path"] is None  # nothing is torch.load-ed
    assert record["hub_loads"] == [("facebookresearch/dinov2", {"pretrained": False})]  # no DINOv2 download
    assert torch.hub.load.__name__ == "<lambda>"  # the override ended with the build

    rec = model.reconstruct(_rgb(3))
    assert rec.metric and np.allclose(rec.confidence, 3.0)
    assert "intrinsics" not in record["views"][0] and "camera_poses" not in record["views"][0]
    _check_on_plane(rec, W2C, n=3)
    assert not rec.valid[:, 0].any()  # the masked rows (and the rows the crop took) have no point

    Ks = np.stack([K_INPUT] * 3)
    given = W2C.copy()
    given[:, :3, 3] *= 3.0  # the caller's units: MapAnything's answer is rescaled to them
    rec = model.reconstruct(_rgb(3), K=Ks, poses=given)
    view = record["views"][1]
    np.testing.assert_allclose(view["camera_poses"][0].numpy(), np.linalg.inv(given[1]), atol=1e-5)
    assert view["is_metric_scale"].tolist() == [True] and view["intrinsics"].shape == (1, 3, 3)
    np.testing.assert_allclose(rec.K, Ks)
    _check_on_plane(rec, given, n=3, plane_z=3 * PLANE_Z, atol=1e-2)


def test_mapanything_without_the_dinov2_code_says_what_to_do(tmp_path, monkeypatch) -> None:
    record: dict = {}
    modules = _mapanything_modules(record)
    _install(monkeypatch, **modules)
    folder = _mapanything_weights(tmp_path, modules, monkeypatch, record)
    (tmp_path / "hub" / "facebookresearch_dinov2_main").rmdir()
    with pytest.raises(MissingWeightsError, match="git clone https://github.com/facebookresearch/dinov2"):
        get_recon_model("mapanything", weights=folder, device="cpu")


def test_mapanything_layout_matches_fixed_mapping() -> None:
    from ghost.recon.mapanything import processed_layout

    box = processed_layout((480, 640))  # 4:3 -> 518 x 392: resized to cover, centre-cropped
    assert box.canvas == (392, 518) and box.resized == (392, 522) and box.offset == (0, -2)
    assert processed_layout((720, 1280)).canvas == (294, 518)


# --- Depth Anything 3 -----------------------------------------------------------------------------


def test_da3_metric_variant_needs_and_uses_the_known_cameras() -> None:
    from ghost.recon.da3 import normalise_extrinsics, postprocess, preprocess_views

    Ks = np.stack([K_INPUT] * 3)
    inputs, box = preprocess_views(_rgb(3), Ks, W2C, process_res=56)
    assert inputs["images"].shape == (3, 3, 42, 56) and inputs["extrinsics"].shape == (3, 4, 4)
    np.testing.assert_allclose(inputs["extrinsics"][0], np.eye(4), atol=1e-12)  # the first camera
    centres = invert_rigid(normalise_extrinsics(W2C))[:, :3, 3]
    assert np.median(np.linalg.norm(centres, axis=1)) == pytest.approx(1.0)
    canonical = np.stack([plane_depth(k, c2w, (42, 56)) for k, c2w in zip(inputs["K"], C2W, strict=True)])
    focal = inputs["K"][:, 0, 0][:, None, None]
    outputs = {"depth": canonical * 300 / focal, "depth_conf": None, "sky": None}
    rec = postprocess(outputs, box, kind="metric", K=Ks, poses=W2C, K_canvas=inputs["K"])
    assert rec.metric
    _check_on_plane(rec, W2C, n=3, atol=5e-3)
    with pytest.raises(ValueError, match="needs the views' K and poses"):
        postprocess(outputs, box, kind="metric")
    with pytest.raises(ValueError, match="cannot reconstruct"):
        postprocess(outputs, box, kind="mono")


def test_da3_real_network_random_weights_multi_view(tmp_path) -> None:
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
    model = get_recon_model("da3", weights=tmp_path, device="cpu", process_res=56)
    assert model.name == "da3" and model.variant == "da3-small"

    views = _rgb(3, 45, 60)
    rec = model.reconstruct(views)
    assert rec.points.shape == (3, 45, 60, 3) and not rec.metric
    assert np.isfinite(rec.points).all() and np.isfinite(rec.K).all() and rec.confidence.shape == (3, 45, 60)
    rotation = rec.poses[:, :3, :3]
    np.testing.assert_allclose(rotation @ rotation.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-4)
    np.testing.assert_allclose(np.linalg.det(rotation), 1.0, atol=1e-4)
    np.testing.assert_allclose(rec.poses[:, 3], np.broadcast_to([0, 0, 0, 1], (3, 4)))
    np.testing.assert_allclose(rec.K[:, 0, 2], 29.5, atol=1e-4)  # the image centre, our convention
    np.testing.assert_allclose(rec.K[:, 1, 2], 22.0, atol=1e-4)
    assert (rec.K[:, 0, 0] > 0).all() and rec.valid.any()

    K = np.stack([geometry.intrinsics_matrix(50.0, 50.0, 29.5, 22.0)] * 3)
    known = model.reconstruct(views, K=K, poses=W2C)  # conditions the network; our frame and units back
    np.testing.assert_allclose(known.poses, W2C, atol=1e-12)
    np.testing.assert_allclose(known.K, K)
    assert np.isfinite(known.points).all() and known.points.shape == (3, 45, 60, 3)
