"""DAF-Net (paper Sec. 3.4): shapes, the heads' ranges, SE and fusion blocks, presets."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from ghost.backbones import DinoFeatures
from ghost.models.dafnet import (
    FACING_CAMERA,
    MMSA,
    DAFNet,
    DAFNetConfig,
    FidelityAwareFusionBlock,
    SqueezeExcitation,
    unit_normal,
)


def _inputs(b: int, h: int, w: int, dim: int, *, seed: int = 0) -> tuple:
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(b, 3, h, w, generator=g)
    mask = (torch.rand(b, 1, h, w, generator=g) > 0.5).float()
    alpha = torch.rand(b, 1, h, w, generator=g) * mask
    foreground = torch.rand(b, 1, h, w, generator=g) * mask
    grids = tuple(torch.randn(b, dim, h // 16, w // 16, generator=g) * 3 for _ in range(4))
    return rgb, mask, alpha, foreground, DinoFeatures(patch=grids[-1], layers=grids)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def lite() -> DAFNet:
    torch.manual_seed(0)
    return DAFNet(DAFNetConfig.preset("lite")).eval()


@pytest.mark.parametrize("hw", [(64, 64), (64, 96), (128, 128), (96, 64)])
def test_shapes_and_ranges(lite: DAFNet, hw: tuple[int, int]) -> None:
    h, w = hw
    with torch.inference_mode():
        normal, kappa = lite(*_inputs(2, h, w, 64))
    assert normal.shape == (2, 3, h, w) and kappa.shape == (2, 1, h, w)
    assert normal.dtype == kappa.dtype == torch.float32
    torch.testing.assert_close(normal.norm(dim=1), torch.ones(2, h, w), atol=1e-5, rtol=0)
    assert (kappa >= lite.config.kappa_min).all() and torch.isfinite(kappa.log()).all()


def test_unit_normal_guards_zero_norm() -> None:
    raw = torch.zeros(1, 3, 2, 2)
    raw[0, :, 0, 0] = torch.tensor([3.0, 0.0, 4.0])
    n = unit_normal(raw)
    torch.testing.assert_close(n[0, :, 0, 0], torch.tensor([0.6, 0.0, 0.8]))
    torch.testing.assert_close(n[0, :, 1, 1], torch.tensor(FACING_CAMERA))
    torch.testing.assert_close(n.norm(dim=1), torch.ones(1, 2, 2))


def test_untrained_heads_start_facing_camera_with_kappa_one() -> None:
    net = DAFNet(DAFNetConfig.preset("lite")).eval()
    with torch.no_grad():
        net.normal_head.weight.zero_()
        net.kappa_head.weight.zero_()
        normal, kappa = net(*_inputs(1, 64, 64, 64))
    # Only the biases remain: every pixel, every pixel-shuffle phase, gets them.
    torch.testing.assert_close(normal, torch.tensor(FACING_CAMERA).view(1, 3, 1, 1).expand(1, 3, 64, 64))
    torch.testing.assert_close(kappa, torch.full((1, 1, 64, 64), 1.0 + net.config.kappa_min))


def test_squeeze_excitation_is_input_times_weights_in_unit_interval() -> None:
    se = SqueezeExcitation(8, reduction=2)
    x = torch.randn(3, 8, 5, 7)
    w = se.weights(x)
    assert w.shape == (3, 8, 1, 1)
    assert ((w > 0) & (w < 1)).all()
    torch.testing.assert_close(se(x), x * w)
    # The weights depend on global statistics only: a spatial shuffle leaves them unchanged.
    perm = torch.randperm(35)
    shuffled = x.flatten(2)[:, :, perm].view_as(x)
    torch.testing.assert_close(se.weights(shuffled), w)


def test_fidelity_aware_fusion_block_follows_its_equation() -> None:
    block = FidelityAwareFusionBlock(6, 4, 5, se_reduction=2).eval()
    coarse, skip = torch.randn(2, 6, 4, 6), torch.randn(2, 4, 8, 12)
    up = torch.nn.functional.interpolate(coarse, size=(8, 12), mode="bilinear", align_corners=False)
    expected = block.se(block.conv(torch.cat([up, skip], dim=1)))
    torch.testing.assert_close(block(coarse, skip), expected)
    assert expected.shape == (2, 5, 8, 12)


def test_mmsa_levels_have_strides_2_to_16() -> None:
    mmsa = MMSA((4, 6, 8, 10), (0, 1, 1, 1))
    feats = mmsa(torch.rand(1, 6, 64, 96))
    assert [f.shape for f in feats] == [
        (1, 4, 32, 48),
        (1, 6, 16, 24),
        (1, 8, 8, 12),
        (1, 10, 4, 6),  # the DINO grid of a 64x96 image
    ]


def test_backward_gives_finite_gradients_everywhere() -> None:
    net = DAFNet(DAFNetConfig.preset("lite")).train()
    normal, kappa = net(*_inputs(2, 64, 64, 64))
    target = torch.nn.functional.normalize(torch.randn_like(normal), dim=1)
    # The sign-agnostic vMF NLL of Eq. (13), enough to drive both heads.
    loss = (kappa * (1 - (normal * target).sum(1, keepdim=True).abs()) - kappa.log()).mean()
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert net.dino_proj.projs[0].weight.grad.abs().sum() > 0
    assert net.mmsa.stages[0][0][0].weight.grad.abs().sum() > 0


def test_eval_is_deterministic_and_uses_dino(lite: DAFNet) -> None:
    args = _inputs(1, 64, 64, 64)
    with torch.inference_mode():
        a, b = lite(*args), lite(*args)
        rgb, mask, alpha, fg, dino = args
        other = DinoFeatures(patch=-dino.patch, layers=tuple(-g for g in dino.layers))
        c = lite(rgb, mask, alpha, fg, other)
    torch.testing.assert_close(a[0], b[0], rtol=0, atol=0)
    torch.testing.assert_close(a[1], b[1], rtol=0, atol=0)
    assert not torch.allclose(a[0], c[0])


def test_bf16_autocast(lite: DAFNet) -> None:
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        normal, kappa = lite(*_inputs(1, 64, 96, 64))
    assert torch.isfinite(normal).all() and torch.isfinite(kappa).all()
    torch.testing.assert_close(normal.float().norm(dim=1), torch.ones(1, 64, 96), atol=1e-3, rtol=0)
    assert (kappa > 0).all()


def test_rejects_mismatched_inputs(lite: DAFNet) -> None:
    rgb, mask, alpha, fg, dino = _inputs(1, 64, 64, 32)
    with pytest.raises(ValueError, match=r"widths \(64, 64, 64, 64\); got widths \(32, 32, 32, 32\)"):
        lite(rgb, mask, alpha, fg, dino)
    with pytest.raises(ValueError, match="divisible by 16"):
        lite(*_inputs(1, 72, 64, 64)[:4], dino)


@pytest.mark.parametrize("size", ["lite", "full"])
def test_config_round_trips_through_json(size: str) -> None:
    cfg = DAFNetConfig.preset(size)  # type: ignore[arg-type]
    back = DAFNetConfig(**json.loads(json.dumps(dataclasses.asdict(cfg))))
    net = DAFNet(back)  # lists where tuples were must not matter
    assert net.config == back
    assert sum(p.numel() for p in net.parameters()) == sum(p.numel() for p in DAFNet(cfg).parameters())


def test_full_preset_runs_at_64() -> None:
    cfg = DAFNetConfig.preset("full")
    assert cfg.dino_dim == 384
    net = DAFNet(cfg).eval()
    with torch.inference_mode():
        normal, kappa = net(*_inputs(1, 64, 64, 384))
    assert normal.shape == (1, 3, 64, 64) and kappa.shape == (1, 1, 64, 64)
    torch.testing.assert_close(normal.norm(dim=1), torch.ones(1, 64, 64), atol=1e-5, rtol=0)
    assert (kappa > 0).all()


def test_lite_is_small() -> None:
    assert sum(p.numel() for p in DAFNet(DAFNetConfig.preset("lite")).parameters()) < 500_000
