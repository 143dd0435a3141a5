"""TransDecomp (paper Sec. 3.3): shapes, ranges, the mask constraint, Eq. 6 and Eq. 7."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from torch import nn

from ghost.models.blocks import sincos_position_embedding_2d
from ghost.models.transdecomp import GatedConv2d, TransDecomp, TransDecompConfig, ViTBottleneck, reconstruct


def _mask(batch: int, h: int, w: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(batch, 1, h, w, generator=g) > 0.5).float()


@pytest.fixture(scope="module")
def lite() -> TransDecomp:
    torch.manual_seed(0)
    return TransDecomp(TransDecompConfig.preset("lite", 64)).eval()


@pytest.mark.parametrize("size", [(64, 64), (64, 96), (128, 128), (128, 96)])
def test_shapes_and_ranges(lite: TransDecomp, size: tuple[int, int]) -> None:
    h, w = size
    with torch.inference_mode():
        alpha, foreground = lite(torch.rand(2, 3, h, w), _mask(2, h, w))
    for out in (alpha, foreground):
        assert out.shape == (2, 1, h, w)
        assert out.dtype == torch.float32
        assert ((out >= 0) & (out <= 1)).all()


@pytest.mark.parametrize("autocast", [False, True])
def test_exactly_zero_outside_a_random_mask(lite: TransDecomp, autocast: bool) -> None:
    mask = _mask(2, 64, 96, seed=3)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        alpha, foreground = lite(torch.rand(2, 3, 64, 96), mask)
    outside = mask == 0
    for out in (alpha, foreground):
        assert torch.equal(out[outside], torch.zeros_like(out[outside]))
        assert (out[~outside] > 0).any()  # the inside is predicted, not blanked too
        assert torch.isfinite(out).all() and ((out >= 0) & (out <= 1)).all()


def test_soft_mask_is_binarised_at_threshold(lite: TransDecomp) -> None:
    rgb = torch.rand(1, 3, 64, 64)
    soft = torch.rand(1, 1, 64, 64)
    with torch.inference_mode():
        alpha_soft, fg_soft = lite(rgb, soft)
        alpha_bin, fg_bin = lite(rgb, (soft > 0.5).float())
    assert torch.equal(alpha_soft, alpha_bin) and torch.equal(fg_soft, fg_bin)
    assert torch.equal(alpha_soft[soft <= 0.5], torch.zeros_like(alpha_soft[soft <= 0.5]))


def test_empty_mask_gives_zeros(lite: TransDecomp) -> None:
    with torch.inference_mode():
        alpha, foreground = lite(torch.rand(1, 3, 64, 64), torch.zeros(1, 1, 64, 64))
    assert not alpha.any() and not foreground.any()


def test_eval_is_deterministic(lite: TransDecomp) -> None:
    rgb, mask = torch.rand(1, 3, 64, 64), _mask(1, 64, 64)
    with torch.inference_mode():
        a1, f1 = lite(rgb, mask)
        a2, f2 = lite(rgb, mask)
    assert torch.equal(a1, a2) and torch.equal(f1, f2)


def test_reconstruct_matches_hand_value() -> None:
    alpha = torch.full((1, 1, 1, 1), 0.25)
    foreground = torch.full((1, 1, 1, 1), 0.8)
    background = torch.tensor([0.2, 0.4, 1.0]).view(1, 3, 1, 1)
    # 0.25 * 0.8 + 0.75 * B = 0.2 + (0.15, 0.3, 0.75)
    expected = torch.tensor([0.35, 0.5, 0.95]).view(1, 3, 1, 1)
    assert torch.allclose(reconstruct(alpha, foreground, background), expected)


def test_reconstruct_limits() -> None:
    background = torch.rand(2, 3, 4, 5)
    foreground = torch.rand(2, 1, 4, 5)
    assert torch.equal(reconstruct(torch.zeros(2, 1, 4, 5), foreground, background), background)
    assert torch.equal(reconstruct(torch.ones(2, 1, 4, 5), foreground, background), foreground.expand(-1, 3, -1, -1))
    with pytest.raises(ValueError):
        reconstruct(torch.rand(2, 3, 4, 5), foreground, background)


def test_gated_conv_is_eq6() -> None:
    torch.manual_seed(0)
    conv = GatedConv2d(3, 5, 3)
    x = torch.randn(2, 3, 7, 9)
    w_f, w_g = conv.conv.weight.chunk(2, dim=0)
    b_f, b_g = conv.conv.bias.chunk(2, dim=0)
    expected = nn.functional.elu(nn.functional.conv2d(x, w_f, b_f, padding=1)) * torch.sigmoid(
        nn.functional.conv2d(x, w_g, b_g, padding=1)
    )
    assert torch.allclose(conv(x), expected, atol=1e-6)
    assert GatedConv2d(3, 5, 3, stride=2)(x).shape == (2, 5, 4, 5)


def test_encoder_and_decoder_are_gated(lite: TransDecomp) -> None:
    for part in (lite.encoder, lite.decoder):
        convs = [m for m in part.modules() if isinstance(m, nn.Conv2d)]
        gated = [m for m in part.modules() if isinstance(m, GatedConv2d)]
        assert convs and len(convs) == len(gated)  # every conv sits inside a GatedConv2d


def test_vit_bottleneck_any_grid_and_position_aware() -> None:
    torch.manual_seed(0)
    vit = ViTBottleneck(32, layers=2, heads=4, mlp_ratio=2.0).eval()
    x = torch.randn(1, 32, 1, 1).expand(1, 32, 4, 3).contiguous()  # every token identical
    with torch.no_grad():
        y = vit(x)
    assert y.shape == (1, 32, 4, 3)
    assert not torch.allclose(y[..., 0, 0], y[..., 3, 2])  # only the position embedding tells them apart


def test_sincos_position_embedding() -> None:
    pos = sincos_position_embedding_2d(4, 3, 16)
    assert pos.shape == (12, 16)
    origin = torch.cat([torch.zeros(4), torch.ones(4), torch.zeros(4), torch.ones(4)])
    assert torch.equal(pos[0], origin)
    assert torch.allclose(pos[1, 8], torch.sin(torch.tensor(1.0)))  # token (0, 1): column 1, lowest frequency
    assert torch.allclose(pos[3, 0], torch.sin(torch.tensor(1.0)))  # token (1, 0): row 1
    assert len({tuple(p.tolist()) for p in pos}) == 12
    with pytest.raises(ValueError):
        sincos_position_embedding_2d(2, 2, 6)


def test_backward_gives_finite_gradients() -> None:
    torch.manual_seed(0)
    model = TransDecomp(TransDecompConfig.preset("lite", 64)).train()
    rgb, mask, background = torch.rand(2, 3, 64, 64), _mask(2, 64, 64), torch.rand(2, 3, 64, 64)
    alpha, foreground = model(rgb, mask)
    loss = (mask * (reconstruct(alpha, foreground, background) - rgb).abs()).sum() / mask.sum()
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert model.alpha_head.weight.grad.abs().sum() > 0
    assert model.foreground_head.weight.grad.abs().sum() > 0


def test_input_checks(lite: TransDecomp) -> None:
    with pytest.raises(ValueError, match="divisible"):
        lite(torch.rand(1, 3, 40, 64), _mask(1, 40, 64))
    with pytest.raises(ValueError, match="mask"):
        lite(torch.rand(1, 3, 64, 64), _mask(1, 32, 64))


@pytest.mark.parametrize("size", ["lite", "full"])
def test_config_round_trips_through_json(size: str) -> None:
    cfg = TransDecompConfig.preset(size, 64)
    back = TransDecompConfig(**json.loads(json.dumps(dataclasses.asdict(cfg))))
    a, b = TransDecomp(cfg).state_dict(), TransDecomp(back).state_dict()
    assert {k: v.shape for k, v in a.items()} == {k: v.shape for k, v in b.items()}


def test_full_preset_runs() -> None:
    model = TransDecomp(TransDecompConfig.preset("full", 384)).eval()
    mask = _mask(1, 64, 64)
    with torch.inference_mode():
        alpha, foreground = model(torch.rand(1, 3, 64, 64), mask)
    assert alpha.shape == foreground.shape == (1, 1, 64, 64)
    assert not alpha[mask == 0].any() and not foreground[mask == 0].any()
