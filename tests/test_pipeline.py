"""GhostPipeline on random weights: every layer at the input resolution, overrides, the real ClearGrasp frame."""

import numpy as np
import pytest

from ghost.checkpoint import init_weights
from ghost.pipeline import GhostPipeline


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    return GhostPipeline.from_pretrained(init_weights(tmp_path_factory.mktemp("w") / "lite", size="lite"))


def _check_layers(layers, h, w):
    assert layers.input_size == (h, w)
    assert layers.model_size == (256, 256)
    for name, array in layers.arrays().items():
        assert array.shape[:2] == (h, w), name
        assert np.isfinite(array).all(), name
    outside = ~layers.mask
    # TransDecomp's outputs, the normals and the confidence are exactly 0 outside the mask.
    for name in ("alpha", "foreground", "confidence"):
        assert np.all(getattr(layers, name)[outside] == 0), name
    assert np.all(layers.normal[outside] == 0)
    assert np.allclose(np.linalg.norm(layers.normal[layers.mask], axis=-1), 1, atol=1e-4)
    assert layers.alpha.min() >= 0 and layers.alpha.max() <= 1
    assert np.array_equal(layers.composite[outside], layers.rgb[outside])
    assert np.array_equal(layers.composite[layers.mask], layers.textured[layers.mask])


@pytest.mark.parametrize("h, w", [(256, 256), (192, 256), (301, 177), (720, 1280)])
def test_layers_at_input_resolution(pipeline, h, w):
    rgb = np.random.default_rng(0).random((h, w, 3), dtype=np.float32)
    mask = np.zeros((h, w), bool)
    mask[h // 4 : 3 * h // 4, w // 3 : 2 * w // 3] = True
    layers = pipeline(rgb, mask=mask)
    _check_layers(layers, h, w)
    assert np.array_equal(layers.mask, mask)
    assert layers.overrides == {"transdino": "given"}
    assert set(layers.timings) == {"backbone", "transdecomp", "dafnet", "geosemtransnet"}
    assert layers.trained is False


def test_predicted_mask_path_and_determinism(pipeline):
    rgb = np.random.default_rng(1).random((200, 300, 3), dtype=np.float32)
    a = pipeline(rgb)
    pipeline.clear_cache()
    b = pipeline(rgb)
    _check_layers(a, 200, 300)
    assert "transdino" in a.timings and not a.overrides
    for name, array in a.arrays().items():
        assert np.array_equal(array, b.arrays()[name]), name


def test_ablation_overrides(pipeline):
    rgb = np.random.default_rng(2).random((128, 160, 3), dtype=np.float32)
    mask = np.zeros((128, 160), bool)
    mask[30:90, 40:120] = True
    skipped = pipeline(rgb, mask=mask, skip=("transdecomp", "dafnet"))
    assert skipped.overrides == {"transdino": "given", "transdecomp": "skipped", "dafnet": "skipped"}
    assert not skipped.alpha.any() and not skipped.foreground.any() and not skipped.normal.any()
    assert not skipped.confidence.any()

    normals = np.zeros((128, 160, 3), np.float32)
    normals[..., 2] = -1.0  # facing the camera
    given = pipeline(rgb, mask=mask, normals=normals)
    assert given.overrides["dafnet"] == "given"
    np.testing.assert_allclose(given.normal[mask], normals[mask], atol=1e-6)
    assert not given.normal[~mask].any()


def test_bad_inputs_are_refused_clearly(pipeline):
    rgb = np.zeros((64, 64, 3), np.float32)
    with pytest.raises(ValueError, match="mask has size"):
        pipeline(rgb, mask=np.zeros((32, 64), bool))
    with pytest.raises(ValueError, match="cannot skip"):
        pipeline(rgb, skip=("transdino",))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        pipeline(np.zeros((64, 64), np.float32))
    with pytest.raises(ValueError, match="unsupported pixel type int64"):
        pipeline(np.zeros((64, 64, 3), np.int64))


@pytest.mark.parametrize("dtype, scale", [(np.uint8, 255), (np.uint16, 65535)])
def test_an_integer_photo_is_brought_to_the_unit_scale(pipeline, dtype, scale):
    # A photo straight from imageio or PIL is uint8: read as floats up to 255, it would be clipped
    # to a white image and every layer would be nonsense, silently.
    photo = np.random.default_rng(3).integers(0, scale + 1, (96, 128, 3)).astype(dtype)
    as_int = pipeline(photo)
    as_float = pipeline(photo.astype(np.float32) / scale)
    np.testing.assert_allclose(as_int.rgb, photo / scale, atol=1e-6)
    for name, array in as_int.arrays().items():
        np.testing.assert_allclose(array, as_float.arrays()[name], atol=1e-6, err_msg=name)


def test_real_cleargrasp_frame(pipeline, cleargrasp_real_dir):
    from ghost.data.io import read_image

    rgb = read_image(cleargrasp_real_dir / "000000080-transparent-rgb-img.jpg")
    assert rgb.shape == (720, 1280, 3)
    layers = pipeline(rgb)
    _check_layers(layers, 720, 1280)


def test_bf16_autocast_runs(tmp_path):
    pipeline = GhostPipeline.from_pretrained(init_weights(tmp_path / "w", size="lite"), bf16=True)
    layers = pipeline(np.random.default_rng(3).random((96, 128, 3), dtype=np.float32))
    _check_layers(layers, 96, 128)


def _random_weights_with(tmp_path, name: str, **run_settings):
    """Random lite weights re-saved with the manifest's run-time settings (model_size, mask_size, ...)."""
    from ghost.checkpoint import load_stages, save_stages

    backbone, networks, manifest = load_stages(init_weights(tmp_path / "w", size="lite"))
    return save_stages(
        tmp_path / name,
        size="lite",
        backbone_spec=manifest.backbone,
        backbone=backbone,
        networks=networks,
        provenance=manifest.provenance,
        **run_settings,
    )


def test_manifest_model_size_is_used(tmp_path):
    root = _random_weights_with(tmp_path, "w128", model_size=(128, 160))
    layers = GhostPipeline.from_pretrained(root)(np.random.default_rng(4).random((90, 120, 3), dtype=np.float32))
    assert layers.model_size == (128, 160)
    assert layers.composite.shape == (90, 120, 3)


def test_manifest_grey_texture_pastes_the_textures_luma_inside_the_mask_only(tmp_path):
    rgb = np.random.default_rng(8).random((90, 120, 3), dtype=np.float32)
    mask = np.zeros((90, 120), bool)
    mask[20:60, 30:90] = True
    colour = GhostPipeline.from_pretrained(_random_weights_with(tmp_path, "colour"))(rgb, mask=mask)
    grey = GhostPipeline.from_pretrained(_random_weights_with(tmp_path, "grey", grey_texture=True))(rgb, mask=mask)
    np.testing.assert_array_equal(grey.textured, colour.textured)  # the network's own layer is kept
    luma = colour.textured @ np.array([0.299, 0.587, 0.114], np.float32)
    np.testing.assert_allclose(grey.composite[mask], np.repeat(luma[mask, None], 3, axis=1), atol=1e-6)
    np.testing.assert_array_equal(grey.composite[~mask], rgb[~mask])
    assert np.ptp(colour.composite[mask], axis=1).mean() > 0.01  # random weights do paint in colour


def test_manifest_mask_size_mirror_and_threshold_reach_transdino(tmp_path):
    root = _random_weights_with(
        tmp_path, "wm", model_size=(128, 160), mask_size=(192, 224), mirror_mask=True, mask_threshold=0.9
    )
    pipeline = GhostPipeline.from_pretrained(root)
    seen = []
    pipeline.networks["transdino"].register_forward_hook(
        lambda module, args, out: seen.append(tuple(args[0].shape[-2:]))
    )
    rgb = np.random.default_rng(6).random((90, 120, 3), dtype=np.float32)
    layers = pipeline(rgb)
    assert seen == [(192, 224), (192, 224)]  # its own size, the image and its mirror
    assert layers.model_size == (128, 160) and layers.mask_prob.shape == (90, 120)
    # Random weights give probabilities a little over 0.5: the manifest's 0.9 leaves no glass.
    assert np.any(layers.mask_prob > 0.5) and not layers.mask.any()
    # Averaged with its mirror, the mask of the mirrored photo is the mirrored mask.
    mirrored = pipeline(np.ascontiguousarray(rgb[:, ::-1]))
    assert np.allclose(mirrored.mask_prob, layers.mask_prob[:, ::-1], atol=1e-5)

    # A manifest with a threshold that cannot cut a probability is refused when it loads.
    bad = _random_weights_with(tmp_path, "bad", mask_threshold=1.5)
    with pytest.raises(ValueError, match="mask_threshold must lie strictly between 0 and 1"):
        GhostPipeline.from_pretrained(bad)


def test_unchanged_stages_are_reused(tmp_path):
    pipeline = GhostPipeline.from_pretrained(init_weights(tmp_path / "w", size="lite"))
    rgb = np.random.default_rng(5).random((120, 160, 3), dtype=np.float32)
    started = []
    first = pipeline(rgb, on_stage=started.append)
    assert started == ["backbone", "transdino", "transdecomp", "dafnet", "geosemtransnet"]
    assert first.reused == ()

    started.clear()
    dropped = pipeline(rgb, skip=("dafnet",), on_stage=started.append)
    assert started == ["geosemtransnet"]  # only what the switch changes runs again
    assert dropped.reused == ("backbone", "transdino", "transdecomp")
    assert set(dropped.timings) == {"geosemtransnet"}

    started.clear()
    again = pipeline(rgb, on_stage=started.append)
    assert started == [] and len(again.reused) == 5
    for name, array in first.arrays().items():
        assert np.array_equal(array, again.arrays()[name]), name

    mask = np.zeros((120, 160), bool)
    mask[40:80, 50:110] = True
    started.clear()
    pipeline(rgb, mask=mask, on_stage=started.append)
    assert started == ["transdecomp", "dafnet", "geosemtransnet"]
