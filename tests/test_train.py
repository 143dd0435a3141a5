"""A few training steps on 4 synth-v1 frames: the loss goes down, and --resume continues bit-exactly."""

from __future__ import annotations

import copy
import json
import math
import shutil

import numpy as np
import pytest
import torch
from conftest import REQUIRE_SHARED_DATA, SHARED_DATA

from ghost.data import open_dataset
from ghost.train.cache import decode, encode_samples
from ghost.train.loop import TrainConfig, cosine_lr, train
from ghost.train.stages import TransDecompTask

DATA = SHARED_DATA / "synth-v1" / "train"
SIZE = (32, 32)

pytestmark = pytest.mark.skipif(not DATA.is_dir() and not REQUIRE_SHARED_DATA, reason=f"needs synth-v1 at {DATA}")


@pytest.fixture(scope="module")
def frames() -> dict[str, torch.Tensor]:
    return encode_samples(open_dataset(DATA)[:4], SIZE)


def _task(frames, seed: int = 0) -> TransDecompTask:
    torch.manual_seed(seed)
    return TransDecompTask(frames, frames, SIZE, upstream={}, min_crop=0.9)


def _config(**changes) -> TrainConfig:
    base = dict(epochs=6, batch_size=2, bf16=False, checkpoint_every=2, lr=3e-3, lr_min=3e-4)
    return TrainConfig(**{**base, **changes})


def test_cosine_schedule_runs_from_lr_to_lr_min():
    assert cosine_lr(0, 100, 1e-3, 1e-4) == pytest.approx(1e-3)
    assert cosine_lr(50, 100, 1e-3, 1e-4) == pytest.approx(5.5e-4)
    assert cosine_lr(100, 100, 1e-3, 1e-4) == pytest.approx(1e-4)


def test_training_lowers_the_validation_loss(frames, tmp_path):
    task = _task(frames)
    task.net.eval()
    with torch.inference_mode():
        before = task.validate()["val_rec_l1"]
    train(task, _config(), tmp_path, progress=False, log=lambda _: None)
    task.net.eval()
    with torch.inference_mode():
        after = task.validate()["val_rec_l1"]
    assert after < before * 0.9
    lines = (tmp_path / "metrics.csv").read_text().splitlines()
    assert lines[0].startswith("epoch,step,lr,train_loss") and len(lines) == 1 + 6


def test_resume_continues_bit_exactly(frames, tmp_path):
    straight = _task(frames)
    train(straight, _config(max_steps=4), tmp_path / "a", progress=False, log=lambda _: None)

    first = _task(frames)
    train(first, _config(max_steps=2), tmp_path / "b", progress=False, log=lambda _: None)
    resumed = _task(frames, seed=123)  # a different init: everything must come from the checkpoint
    summary = train(resumed, _config(max_steps=4), tmp_path / "b", resume=True, progress=False, log=lambda _: None)

    assert summary["step"] == 4
    a, b = straight.net.state_dict(), resumed.net.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_mono_lite_loads_the_shipped_weights_and_scales_with_the_focal_length():
    import numpy as np

    from ghost.downstream import get_depth_model
    from ghost.downstream.mono import DEFAULT_WEIGHTS_DIR

    if not (DEFAULT_WEIGHTS_DIR / "model.safetensors").is_file():
        pytest.skip(f"no mono-lite weights at {DEFAULT_WEIGHTS_DIR}")
    model = get_depth_model("mono-lite")
    rgb = np.random.default_rng(0).random((90, 160, 3), dtype=np.float32)  # 16:9, height not a multiple of 32
    K = np.array([[140.0, 0, 80], [0, 140.0, 45], [0, 0, 1]])
    near = model.predict(rgb, K=K)
    far = model.predict(rgb, K=np.diag([2.0, 2.0, 1.0]) @ K)
    assert near.metric and near.depth.shape == (90, 160)
    assert np.all(np.isfinite(near.depth)) and np.all(near.depth > 0)
    # The canonical camera: the same picture taken with twice the focal length is twice as far away.
    np.testing.assert_allclose(far.depth, 2 * near.depth, rtol=1e-5)


def test_config_overrides_reach_the_network_and_survive_export(frames, tmp_path):
    import argparse

    from ghost.train.cli import cmd_export

    torch.manual_seed(0)
    task = TransDecompTask(frames, frames, SIZE, upstream={}, config_overrides={"encoder_channels": [4, 8, 16, 32]})
    assert task.net.config.encoder_channels == (4, 8, 16, 32)
    train(task, _config(max_steps=2), tmp_path, progress=False, log=lambda _: None)

    # An interrupted run is exported from its checkpoint with the overridden shapes, not the preset's.
    cmd_export(argparse.Namespace(stage="transdecomp", run=tmp_path, resolution=SIZE))
    saved = json.loads((tmp_path / "transdecomp.json").read_text())
    assert saved["config"]["encoder_channels"] == [4, 8, 16, 32]

    with pytest.raises(ValueError, match="no field encoder_widths"):
        TransDecompTask(frames, frames, SIZE, upstream={}, config_overrides={"encoder_widths": [4]})


def test_mono_export_rebuilds_the_trained_input_width(frames, tmp_path):
    import argparse

    from ghost.train.cli import cmd_export
    from ghost.train.mono_task import MonoTask

    torch.manual_seed(0)
    task = MonoTask(frames, frames, SIZE)  # input width 32, not the export flag's default 128
    train(task, _config(max_steps=1, checkpoint_every=1), tmp_path, progress=False, log=lambda _: None)
    cmd_export(argparse.Namespace(stage="mono", run=tmp_path, resolution=(96, 128)))
    assert json.loads((tmp_path / "mono-lite" / "config.json").read_text())["config"]["input_width"] == SIZE[1]


def test_mono_lite_on_an_imagenet_efficientnet_trains_and_reloads_without_the_imagenet_file(frames, tmp_path):
    import argparse

    from safetensors.torch import save_file

    from ghost.backbones import EfficientNetLite
    from ghost.downstream.mono import MonoLiteConfig, load_mono
    from ghost.train.cli import cmd_export
    from ghost.train.mono_task import MonoTask

    imagenet = tmp_path / "lite0.safetensors"
    torch.manual_seed(0)
    save_file(EfficientNetLite(classifier=True).state_dict(), str(imagenet), metadata={"variant": "efficientnet-lite0"})
    config = MonoLiteConfig(input_width=SIZE[1], encoder="efficientnet-lite0", encoder_weights=str(imagenet))
    task = MonoTask(frames, frames, SIZE, config)
    stem = task.model.efficientnet._conv_stem.weight.clone()
    train(task, _config(max_steps=2, checkpoint_every=2), tmp_path, progress=False, log=lambda _: None)
    assert torch.equal(task.model.efficientnet._conv_stem.weight, stem)  # frozen up to stride 8

    cmd_export(argparse.Namespace(stage="mono", run=tmp_path, resolution=(96, 128)))
    saved = json.loads((tmp_path / "mono-lite" / "config.json").read_text())["config"]
    assert saved["encoder"] == "efficientnet-lite0" and saved["encoder_weights"] is None
    imagenet.unlink()  # the mono-lite directory alone must be enough
    model, _ = load_mono(tmp_path / "mono-lite")
    task.model.eval()
    rgb = torch.rand(1, 3, *SIZE)
    with torch.no_grad():
        torch.testing.assert_close(model(rgb), task.model(rgb), atol=2e-2, rtol=1e-2)  # the file is float16


def test_mono_fine_tuning_takes_the_architecture_of_the_weights_it_starts_from(frames):
    from ghost.cli import build_parser
    from ghost.downstream.mono import DEFAULT_WEIGHTS_DIR, load_mono
    from ghost.train.cli import _make_task

    shipped, _ = load_mono(DEFAULT_WEIGHTS_DIR)
    # the command's own parser, so that every option the command has gets its default
    command = "train mono --data unused --out unused --resolution 32x32 --init".split()
    args = build_parser().parse_args([*command, str(DEFAULT_WEIGHTS_DIR)])
    task = _make_task(args, frames, frames)
    assert task.model.config.encoder == shipped.config.encoder == "efficientnet-lite0"
    assert task.model.config.input_width == 32  # it runs at the width it is trained at
    for name, tensor in shipped.state_dict().items():
        assert torch.equal(task.model.state_dict()[name], tensor), name


def test_mono_normal_term_sees_a_bowl_but_not_the_depth_scale():
    from ghost import geometry
    from ghost.train.mono_task import depth_normals, normal_loss

    h, w = 24, 32
    K = torch.tensor([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    v, u = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    x, y = (u - 16) / 30, (v - 12) / 30
    table = (1 / (0.3 * x - 0.5 * y + 2.0))[None, None]  # a tilted plane, 0.4-0.6 m away
    # The same normals as the eval's (numpy, one-pixel baseline), up to their orientation.
    normals, valid = depth_normals(table, K[None])
    expected = geometry.normals_from_depth(table[0, 0].numpy(), K.numpy())
    inner = valid[0, 0].bool()
    cos = (normals[0].permute(1, 2, 0)[inner] * torch.from_numpy(expected)[inner]).sum(-1).abs()
    torch.testing.assert_close(cos, torch.ones_like(cos))

    assert float(normal_loss(torch.log(3 * table), table, K[None])) < 1e-6  # any scale: no cost
    bowl = table * (1 + 0.3 * (x**2 + y**2))
    assert float(normal_loss(torch.log(bowl), table, K[None])) > 1e-3
    # Across an occlusion edge the true depth has no normal: a step costs nothing there.
    step = table.clone()
    step[..., :, 16:] *= 1.5
    assert float(normal_loss(torch.log(step), step, K[None])) < 1e-6
    assert not depth_normals(step, K[None])[1][0, 0, 5, 15:17].any()


@pytest.mark.parametrize(("option", "term"), [("--normal-weight", "normal"), ("--scale-weight", "scale")])
def test_mono_term_weights_reach_the_loss_and_the_weights_provenance(option, term, frames, tmp_path):
    from ghost.cli import build_parser
    from ghost.train.cli import _make_task, _provenance

    command = f"train mono --data unused --out unused --resolution 32x32 {option} 2".split()
    args = build_parser().parse_args(command)
    task = _make_task(args, frames, frames)
    weight = f"{term}_weight"
    assert getattr(task, weight) == 2.0
    loss, terms = task.loss(torch.arange(2), torch.Generator().manual_seed(0))
    assert torch.isfinite(loss) and terms[term] > 0
    assert _provenance(args, {"step": 1, "wall_time_s": 1.0}, tmp_path)[weight] == 2.0
    off = _make_task(build_parser().parse_args(command[:-2]), frames, frames)
    assert term not in off.loss(torch.arange(2), torch.Generator().manual_seed(0))[1]


def test_mono_scale_term_is_each_frames_log_scale_error_and_blind_to_shape():
    from ghost.train.mono_task import mono_loss

    depth = torch.full((2, 1, 8, 8), 0.5)
    ones = torch.ones(2)
    # Frame 0 predicted 2x too far, frame 1 exactly: the term is the mean of |log 2| and 0.
    log_pred = torch.log(depth).clone()
    log_pred[0] += math.log(2)
    _, terms = mono_loss(log_pred, depth, ones, scale_weight=1)
    assert terms["scale"] == pytest.approx(math.log(2) / 2, rel=1e-5)
    # A shape error whose log mean is zero in every frame costs the term nothing.
    wave = torch.log(depth) + 0.2 * torch.sign(torch.arange(8.0) - 3.5).view(1, 1, 1, 8)
    total, terms = mono_loss(wave, depth, ones, scale_weight=1)
    assert terms["scale"] < 1e-6
    assert float(total) == pytest.approx(float(mono_loss(wave, depth, ones)[0]), abs=1e-6)


def _train_args(stage, size, *options, backbone=None):
    """`ghost train STAGE --backbone B --init W OPTIONS` as the command's own parser reads it, so that
    every other option has its default; W is the shipped weights directory, and B too unless given."""
    from ghost.checkpoint import DEFAULT_WEIGHTS_DIR
    from ghost.cli import build_parser

    shipped = str(DEFAULT_WEIGHTS_DIR)
    command = ["train", stage, "--data", "unused", "--out", "unused", "--resolution", f"{size[1]}x{size[0]}"]
    command += ["--backbone", str(backbone or shipped), "--init", shipped, *options]
    return build_parser().parse_args(command)


def _fine_tune_shipped_transdino_args(size, *options):
    """The TransDINO fine-tunes of docs/experiments.md: the shipped network, crops down to half the frame."""
    return _train_args("transdino", size, "--min-crop", "0.5", "--bce-weight", "1", *options)


def test_transdino_fine_tunes_from_the_shipped_weights_directory():
    """`ghost train transdino --backbone assets/weights/ghost-lite --init assets/weights/ghost-lite`
    starts from the shipped network, with its (wider than preset) architecture and frozen backbone."""
    import dataclasses

    from ghost.checkpoint import DEFAULT_WEIGHTS_DIR, load_stages
    from ghost.train.stages import make_task

    size = (192, 256)
    val = encode_samples(open_dataset(SHARED_DATA / "synth-v1" / "val")[:4], size)
    task = make_task(_fine_tune_shipped_transdino_args(size), val, val)
    backbone, networks, _ = load_stages(DEFAULT_WEIGHTS_DIR)

    assert task.frozen_backbone and list(task.trainable) == ["transdino"]

    def as_json(config):  # tuples and lists alike
        return json.loads(json.dumps(dataclasses.asdict(config)))

    assert as_json(task.net.config) == as_json(networks["transdino"].config)
    shipped = networks["transdino"].state_dict()
    for key, value in task.net.state_dict().items():
        assert torch.equal(value, shipped[key]), key
    for key, value in task.backbone.state_dict().items():
        assert torch.equal(value, backbone.state_dict()[key]), key
    task.net.eval()
    with torch.inference_mode():
        assert task.validate()["val_miou"] > 0.75  # the shipped network segments these frames, not a fresh one


def test_render_grain_needs_the_grain_that_denoising_removes():
    """`--render-grain` puts back the grain `--denoise` took out; alone it has none to give, and it is
    a probability."""
    from ghost.train.stages import make_task

    size = (192, 256)
    val = encode_samples(open_dataset(SHARED_DATA / "synth-v1" / "val")[:2], size)
    with pytest.raises(ValueError, match="give --denoise too"):
        make_task(_fine_tune_shipped_transdino_args(size, "--render-grain", "0.5"), val, val)
    with pytest.raises(ValueError, match="probability"):
        make_task(_fine_tune_shipped_transdino_args(size, "--render-grain", "1.5", "--denoise", "5"), val, val)
    task = make_task(_fine_tune_shipped_transdino_args(size, "--render-grain", "0.5", "--denoise", "5"), val, val)
    assert task.grain_bank is not None and task.grain_bank.shape[1] == 3


def test_camera_gains_are_options_of_the_camera_model():
    """`--camera-white-balance` and `--camera-exposure` set the camera model's gains, and without
    `--camera` they are refused rather than silently dropped."""
    from ghost.train.cli import camera_model

    size = (192, 256)
    gains = ["--camera-white-balance", "0.2", "--camera-exposure", "0.6"]
    camera = camera_model(_fine_tune_shipped_transdino_args(size, "--camera", *gains))
    assert (camera.max_white_balance, camera.max_exposure) == (0.2, 0.6)
    assert camera_model(_fine_tune_shipped_transdino_args(size, "--camera")).max_exposure == 0.0
    assert camera_model(_fine_tune_shipped_transdino_args(size)) is None
    with pytest.raises(SystemExit, match="give --camera too"):
        camera_model(_fine_tune_shipped_transdino_args(size, *gains))


def test_transdino_grows_an_image_guided_refinement_from_the_shipped_weights():
    """`--init assets/weights/ghost-lite --config image_skip_channels=8` fine-tunes the shipped
    TransDINO with the refinement block added: every shipped tensor is loaded, the new block starts
    as the identity, so the grown network predicts what the shipped one predicts, and it trains."""
    from ghost.checkpoint import DEFAULT_WEIGHTS_DIR, load_stages
    from ghost.train.stages import make_task

    size = (192, 256)
    val = encode_samples(open_dataset(SHARED_DATA / "synth-v1" / "val")[:2], size)
    task = make_task(_fine_tune_shipped_transdino_args(size, "--config", "image_skip_channels=8"), val, val)
    backbone, networks, _ = load_stages(DEFAULT_WEIGHTS_DIR)
    shipped = networks["transdino"].eval()

    assert task.net.config.image_skip_channels == 8 and task.net.refine is not None
    rgb = decode("rgb", val["rgb"][:2])
    with torch.inference_mode():
        features = backbone.eval()(rgb)
        torch.testing.assert_close(task.net.eval()(rgb, features), shipped(rgb, features), atol=1e-4, rtol=0)
    task.net.train()
    loss, _ = task.loss(torch.arange(2), torch.Generator().manual_seed(0))
    loss.backward()
    assert task.net.refine.residual[-1].weight.grad.abs().sum() > 0  # the zero-initialised scale learns


def test_background_negatives_show_some_frames_as_their_empty_background(frames):
    """`--background-negatives 0.5`: about half the frames of a batch become their glass-free
    background, cropped and coloured exactly like the frame, with an empty mask; the rest are untouched."""
    from ghost.train.stages import TransDINOTask

    task = TransDINOTask(frames, frames, SIZE, upstream={}, min_crop=0.8, background_negatives=0.5)
    indices = torch.tensor([0, 1, 2, 3] * 4)
    without = TransDINOTask(frames, frames, SIZE, upstream={}, min_crop=0.8)
    plain = without.batch(indices, torch.Generator().manual_seed(3))  # the same crops and colours
    shown = task.batch(indices, torch.Generator().manual_seed(3))

    empty = shown.mask.flatten(1).amax(1) == 0
    assert plain.mask.flatten(1).amax(1).min() > 0  # every frame of the four has glass
    assert 0 < int(empty.sum()) < len(indices)
    torch.testing.assert_close(shown.rgb[empty], plain.background[empty], rtol=0, atol=0)
    torch.testing.assert_close(shown.rgb[~empty], plain.rgb[~empty], rtol=0, atol=0)
    torch.testing.assert_close(shown.mask[~empty], plain.mask[~empty], rtol=0, atol=0)
    assert not torch.equal(plain.background[empty], plain.rgb[empty])  # the glass is gone, not the frame shown twice


def test_blur_sigma_blurs_the_image_and_not_the_mask(frames):
    """`--blur-sigma 2`: each frame TransDINO sees is blurred by its own sigma; the mask stays sharp."""
    from ghost.train.stages import TransDINOTask

    plain = TransDINOTask(frames, frames, SIZE, upstream={}, min_crop=0.8).batch(
        torch.arange(4), torch.Generator().manual_seed(5)
    )
    blurred = TransDINOTask(frames, frames, SIZE, upstream={}, min_crop=0.8, blur_sigma=2.0).batch(
        torch.arange(4), torch.Generator().manual_seed(5)
    )
    assert torch.equal(blurred.mask, plain.mask)
    assert not torch.equal(blurred.rgb, plain.rgb)

    def edges(rgb):
        return (rgb[..., 1:] - rgb[..., :-1]).abs().mean()

    assert edges(blurred.rgb) < edges(plain.rgb)


def test_background_negatives_need_backgrounds(frames):
    from ghost.train.stages import TransDINOTask

    without = {k: v for k, v in frames.items() if k != "background"}
    with pytest.raises(ValueError, match="background-imgs"):
        TransDINOTask(without, frames, SIZE, upstream={}, background_negatives=0.25)


def test_assembling_the_shipped_weights_directory_reproduces_it(tmp_path):
    """Every stage read from a weights directory (not a run folder) keeps its weights, config,
    provenance and run-time settings: the same four files, hash for hash, and the same manifest."""

    from ghost.checkpoint import DEFAULT_WEIGHTS_DIR
    from ghost.train.stages import assemble

    shipped = json.loads((DEFAULT_WEIGHTS_DIR / "manifest.json").read_text())
    stages = dict.fromkeys(("transdino", "transdecomp", "dafnet", "geosemtransnet"), DEFAULT_WEIGHTS_DIR)
    assemble(
        stages,
        tmp_path,
        fp16=True,
        mask_size=tuple(shipped["mask_size"]),
        mirror_mask=shipped.get("mirror_mask", False),
        mask_threshold=shipped["mask_threshold"],
        grey_texture=shipped.get("grey_texture", False),
    )
    assert json.loads((tmp_path / "manifest.json").read_text()) == shipped


def test_average_runs_is_the_mean_of_their_weights(frames, tmp_path):
    from ghost.checkpoint import DEFAULT_WEIGHTS_DIR
    from ghost.train.stages import average_runs, load_run_stage

    for seed in (0, 1):
        (tmp_path / f"run{seed}").mkdir()
        _task(frames, seed=seed).export(tmp_path / f"run{seed}", {"trained": True, "steps": 10 + seed})
    average_runs([tmp_path / "run0", tmp_path / "run1"], "transdecomp", tmp_path / "mean")
    (a, _), (b, _), (mean, info) = (load_run_stage(tmp_path / r, "transdecomp") for r in ("run0", "run1", "mean"))
    for key, value in mean.state_dict().items():
        if value.is_floating_point():
            torch.testing.assert_close(value, (a.state_dict()[key] + b.state_dict()[key]) / 2)
    assert info["provenance"]["steps"] == 21 and len(info["provenance"]["averaged"]) == 2

    # TransDINO from weights directories: the frozen backbone comes along, unchanged.
    average_runs([DEFAULT_WEIGHTS_DIR, DEFAULT_WEIGHTS_DIR], "transdino", tmp_path / "td")
    shipped, _ = load_run_stage(DEFAULT_WEIGHTS_DIR, "backbone")
    kept, _ = load_run_stage(tmp_path / "td", "backbone")
    assert all(torch.equal(v, shipped.state_dict()[k]) for k, v in kept.state_dict().items())

    # Runs that differ only in how they were trained (here, what of the encoder was frozen) average too.
    unfrozen = tmp_path / "unfrozen"
    shutil.copytree(DEFAULT_WEIGHTS_DIR, unfrozen)
    manifest = json.loads((unfrozen / "manifest.json").read_text())
    manifest["stages"]["transdino"]["config"]["rgb_encoder_frozen_stride"] = 0
    (unfrozen / "manifest.json").write_text(json.dumps(manifest))
    average_runs([DEFAULT_WEIGHTS_DIR, unfrozen], "transdino", tmp_path / "td-unfrozen")
    _, info = load_run_stage(tmp_path / "td-unfrozen", "transdino")
    assert info["config"]["rgb_encoder_frozen_stride"] == 8  # the first run's

    torch.manual_seed(0)
    narrow = TransDecompTask(frames, frames, SIZE, upstream={}, config_overrides={"encoder_channels": [4, 8, 16, 32]})
    (tmp_path / "narrow").mkdir()
    narrow.export(tmp_path / "narrow", {"trained": True})
    with pytest.raises(ValueError, match="differ in architecture"):
        average_runs([tmp_path / "run0", tmp_path / "narrow"], "transdecomp", tmp_path / "bad")


def _stage_on_imagenet_backbone_args(stage, backbone_file, size):
    """`ghost train STAGE --backbone FILE --init W --transdecomp-run W` with W the shipped weights."""
    from ghost.checkpoint import DEFAULT_WEIGHTS_DIR

    options = ["--transdecomp-run", str(DEFAULT_WEIGHTS_DIR), "--min-crop", "0.75"]
    if stage == "geosemtransnet":
        options += ["--opaque-weight", "30"]
    return _train_args(stage, size, *options, backbone=backbone_file)


@pytest.fixture(scope="module")
def random_efficientnet_file(tmp_path_factory):
    """A `ghost convert`-shaped EfficientNet-Lite0 file (random weights: the plumbing is under test)."""
    from safetensors.torch import save_file

    from ghost.backbones import EfficientNetLite

    path = tmp_path_factory.mktemp("imagenet") / "lite0.safetensors"
    torch.manual_seed(0)
    save_file(EfficientNetLite(classifier=True).state_dict(), str(path), metadata={"variant": "efficientnet-lite0"})
    return path


def test_stages_fine_tune_onto_the_imagenet_backbone_with_fresh_readers_of_it(frames, random_efficientnet_file):
    """`--backbone lite0.safetensors --init assets/weights/ghost-lite`: each stage keeps every shipped
    tensor but those of the blocks that read the backbone, which are rebuilt for its widths, and the
    frozen backbone gets no gradient."""
    from ghost.checkpoint import DEFAULT_WEIGHTS_DIR, load_stages
    from ghost.models.registry import DINO_READERS
    from ghost.train.stages import make_task

    _, networks, _ = load_stages(DEFAULT_WEIGHTS_DIR)
    size = (64, 64)
    for stage in ("transdino", "dafnet", "geosemtransnet"):
        task = make_task(_stage_on_imagenet_backbone_args(stage, random_efficientnet_file, size), frames, frames)
        assert task.net.config.dino_dim == 320
        if stage == "dafnet":
            assert tuple(task.net.config.dino_layer_dims) == (80, 112, 192, 320)
        shipped = networks[stage].state_dict()
        readers = tuple(f"{block}." for block in DINO_READERS[stage])
        for key, value in task.net.state_dict().items():
            if key.startswith(readers):
                continue
            assert torch.equal(value, shipped[key]), (stage, key)
        assert any(shipped[k].shape != v.shape for k, v in task.net.state_dict().items() if k.startswith(readers))
        loss, _ = task.loss(torch.arange(2), torch.Generator().manual_seed(0))
        loss.backward()
        backbone = task.upstream.get("backbone", getattr(task, "backbone", None))
        assert all(p.grad is None and not p.requires_grad for p in backbone.parameters())


def test_a_pipeline_assembles_on_the_imagenet_backbone_and_refuses_mixed_backbones(
    frames, random_efficientnet_file, tmp_path
):
    """TransDINO, DAF-Net and GeoSemTransNet runs on the EfficientNet backbone assemble into a weights
    directory that stores the backbone and runs; a DAF-Net of the lite backbone beside them is refused."""
    import numpy as np

    from ghost.checkpoint import DEFAULT_WEIGHTS_DIR, read_manifest
    from ghost.pipeline import GhostPipeline
    from ghost.train.stages import assemble, make_task

    runs = {}
    for stage in ("transdino", "dafnet", "geosemtransnet"):
        runs[stage] = tmp_path / stage
        runs[stage].mkdir()
        make_task(_stage_on_imagenet_backbone_args(stage, random_efficientnet_file, (64, 64)), frames, frames).export(
            runs[stage], {"trained": True, "steps": 0, "resolution": [192, 256]}
        )
    runs["transdecomp"] = DEFAULT_WEIGHTS_DIR
    out = assemble(runs, tmp_path / "weights", fp16=True)
    assert read_manifest(out).backbone == {"kind": "efficientnet-lite", "variant": "efficientnet-lite0"}
    pipeline = GhostPipeline.from_pretrained(out)
    layers = pipeline(np.random.default_rng(0).random((96, 128, 3), dtype=np.float32))
    assert layers.mask.shape == (96, 128) and np.isfinite(layers.normal).all() and np.isfinite(layers.composite).all()

    with pytest.raises(ValueError, match="dafnet .* another backbone"):
        assemble({**runs, "dafnet": DEFAULT_WEIGHTS_DIR}, tmp_path / "mixed")


def test_mono_runs_average_into_a_weights_directory_the_adapter_loads(tmp_path, capsys):
    """`ghost train average --stage mono W RUN`: the mean of the shipped mono-lite and a run folder
    (its mono-lite/), weight by weight, in the layout `--depth mono-lite:DIR` reads."""
    from ghost.cli import main
    from ghost.downstream import get_depth_model
    from ghost.downstream.mono import DEFAULT_WEIGHTS_DIR, load_mono, save_mono

    shipped, info = load_mono(DEFAULT_WEIGHTS_DIR)
    nudged = copy.deepcopy(shipped)
    with torch.no_grad():
        for parameter in nudged.parameters():
            parameter.add_(0.01)
    save_mono(tmp_path / "run" / "mono-lite", nudged, {"steps": 5}, dtype=None)
    out = tmp_path / "soup"
    assert (
        main(
            ["train", "average", "--stage", "mono", str(DEFAULT_WEIGHTS_DIR), str(tmp_path / "run"), "--out", str(out)]
        )
        == 0
    )
    mean, mean_info = load_mono(out / "mono-lite")
    for key, value in mean.state_dict().items():
        if value.is_floating_point():
            expected = (shipped.state_dict()[key] + nudged.state_dict()[key]) / 2
            torch.testing.assert_close(value, expected, atol=2e-3, rtol=1e-3)  # stored as float16
    assert mean_info["provenance"]["averaged"] == [str(DEFAULT_WEIGHTS_DIR), str(tmp_path / "run")]
    assert get_depth_model(f"mono-lite:{out / 'mono-lite'}").predict(np.zeros((48, 64, 3), np.float32)).depth.shape == (
        48,
        64,
    )
    assert (
        main(
            ["train", "average", "--stage", "mono", str(DEFAULT_WEIGHTS_DIR), str(tmp_path / "none"), "--out", str(out)]
        )
        == 2
    )
    assert "no mono-lite weights" in capsys.readouterr().err


def test_average_command_reports_a_setup_error_with_exit_code_2(tmp_path, capsys):
    """The library raises ValueError; `ghost train average` prints it as one line and returns 2."""
    from ghost.cli import main

    assert main(["train", "average", "--stage", "transdecomp", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err == "ghost train: ghost train average needs two runs or more\n"
    assert not (tmp_path / "o").exists()


def test_resume_names_the_run_and_refuses_two(tmp_path, capsys):
    from ghost.cli import main

    common = ["train", "transdecomp", "--data", str(tmp_path / "none")]
    assert main([*common, "--resume", str(tmp_path / "a"), "--out", str(tmp_path / "b")]) == 2
    assert "name different runs" in capsys.readouterr().err
    assert main(common) == 2
    assert "--out DIR (or --resume DIR)" in capsys.readouterr().err
