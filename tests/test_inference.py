"""prepare_for_inference: folded BatchNorms and channels-last change no output; bf16 stays close."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from ghost.checkpoint import LITE_BACKBONE_DIM, default_weights_dir
from ghost.inference import fold_batch_norms, prepare_for_inference
from ghost.models.registry import NETWORKS, build_network, preset_config
from ghost.pipeline import GhostPipeline

pytestmark = pytest.mark.usefixtures("one_thread")


def _inputs(seed: int = 0):
    from ghost.backbones import LiteBackbone

    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(1, 3, 64, 96, generator=g)
    mask = (torch.rand(1, 1, 64, 96, generator=g) > 0.5).float()
    alpha, fg = torch.rand(1, 1, 64, 96, generator=g), torch.rand(1, 1, 64, 96, generator=g)
    normal = torch.nn.functional.normalize(torch.randn(1, 3, 64, 96, generator=g), dim=1)
    feats = LiteBackbone(dim=LITE_BACKBONE_DIM).eval()(rgb)
    return {
        "transdino": (rgb, feats),
        "transdecomp": (rgb, mask),
        "dafnet": (rgb, mask, alpha, fg, feats),
        "geosemtransnet": (rgb, fg, alpha, normal, mask, feats),
    }


def _with_trained_statistics(net: nn.Module, seed: int) -> nn.Module:
    """Random running statistics and affine parameters, so folding has something to get wrong."""
    g = torch.Generator().manual_seed(seed)
    for bn in net.modules():
        if isinstance(bn, nn.BatchNorm2d) and bn.track_running_stats:
            bn.running_mean.copy_(torch.randn(bn.num_features, generator=g) * 0.5)
            bn.running_var.copy_(torch.rand(bn.num_features, generator=g) + 0.5)
            if bn.affine:
                bn.weight.data.copy_(torch.rand(bn.num_features, generator=g) + 0.5)
                bn.bias.data.copy_(torch.randn(bn.num_features, generator=g) * 0.1)
    return net.eval()


def _outputs(net, args):
    with torch.inference_mode():
        out = net(*args)
    return [o.float() for o in (out if isinstance(out, tuple) else (out,))]


@pytest.mark.parametrize("name", NETWORKS)
def test_prepared_lite_networks_give_the_same_outputs(name):
    torch.manual_seed(0)
    args = _inputs()[name]
    net = _with_trained_statistics(build_network(name, preset_config(name, "lite", LITE_BACKBONE_DIM)), seed=1)
    before = _outputs(net, args)
    norms_before = sum(isinstance(m, nn.BatchNorm2d) for m in net.modules())
    prepare_for_inference(net, bf16=False)
    norms_after = sum(isinstance(m, nn.BatchNorm2d) for m in net.modules())
    for a, b in zip(before, _outputs(net, args)):
        torch.testing.assert_close(b, a, atol=2e-4, rtol=1e-4)
    if name != "transdecomp":  # TransDecomp has no BatchNorm; the others' conv + BN pairs are folded
        assert norms_after < norms_before
    if name == "transdino":  # every BatchNorm of transformers' ResNet follows its conv
        assert not any(isinstance(m, nn.BatchNorm2d) for m in net.resnet.modules())


def test_fold_batch_norms_refuses_a_training_module():
    with pytest.raises(ValueError, match="eval mode"):
        fold_batch_norms(nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4)))


def _first_bundled_sample() -> np.ndarray:
    from ghost.data.io import read_image

    return read_image(sorted((default_weights_dir().parents[1] / "samples").glob("rgb-imgs/*-rgb.jpg"))[0])


def test_bf16_pipeline_agrees_with_fp32_on_the_embedded_weights():
    """Every layer within a stated tolerance of fp32: bf16's 8-bit mantissa moves a mask's outline by
    a pixel here and there, and the rest of the cascade by no more than that."""
    rgb = _first_bundled_sample()
    fp32 = GhostPipeline.from_pretrained()(rgb)
    bf16 = GhostPipeline.from_pretrained(bf16=True)(rgb)
    assert (fp32.mask == bf16.mask).mean() > 0.98
    both = fp32.mask & bf16.mask
    assert np.abs(fp32.alpha - bf16.alpha)[both].mean() < 0.02
    assert np.abs(fp32.foreground - bf16.foreground)[both].mean() < 0.02
    cos = np.clip((fp32.normal[both] * bf16.normal[both]).sum(-1), -1, 1)
    assert np.degrees(np.arccos(cos)).mean() < 8.0  # mean angle between the two normal maps
    assert np.abs(fp32.composite - bf16.composite).mean() < 0.01


def test_compiled_pipeline_gives_the_eager_layers():
    """``compile=True`` (Inductor with frozen weights) changes speed, not results. bf16 because that is
    where compiling met a float32 weight beside bf16 activations (MultiheadAttention's input
    projection, now cast at load)."""
    rgb = _first_bundled_sample()
    compiled = GhostPipeline.from_pretrained(bf16=True, compile=True)
    assert compiled.compiled and not GhostPipeline.from_pretrained().compiled
    eager = GhostPipeline.from_pretrained(bf16=True)(rgb)
    once, twice = compiled(rgb), compiled(rgb[::-1].copy())  # the second call reuses the compiled graphs
    assert (once.mask == eager.mask).mean() > 0.995
    assert np.abs(once.composite - eager.composite).mean() < 2e-3
    assert twice.composite.shape == rgb.shape
