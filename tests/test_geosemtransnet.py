"""GeoSemTransNet (paper Sec. 3.5): shapes, range, the SPADE equation, gradient flow, presets."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from ghost.backbones import DinoFeatures
from ghost.models.geosemtransnet import (
    SPADE,
    GeoSemTransNet,
    GeoSemTransNetConfig,
    SPADEResBlock,
    resize_condition,
)


def _inputs(b: int, h: int, w: int, dim: int, *, seed: int = 0) -> tuple:
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(b, 3, h, w, generator=g)
    mask = (torch.rand(b, 1, h, w, generator=g) > 0.5).float()
    foreground = torch.rand(b, 1, h, w, generator=g) * mask
    alpha = torch.rand(b, 1, h, w, generator=g) * mask
    normal = torch.nn.functional.normalize(torch.randn(b, 3, h, w, generator=g), dim=1) * mask
    grids = tuple(torch.randn(b, dim, h // 16, w // 16, generator=g) * 3 for _ in range(4))
    return rgb, foreground, alpha, normal, mask, DinoFeatures(patch=grids[-1], layers=grids)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def lite() -> GeoSemTransNet:
    torch.manual_seed(0)
    return GeoSemTransNet(GeoSemTransNetConfig.preset("lite")).eval()


@pytest.mark.parametrize("hw", [(64, 64), (64, 96), (128, 128), (96, 64)])
def test_shapes_and_range(lite: GeoSemTransNet, hw: tuple[int, int]) -> None:
    h, w = hw
    with torch.inference_mode():
        out = lite(*_inputs(2, h, w, 64))
    assert out.shape == (2, 3, h, w) and out.dtype == torch.float32
    assert ((out >= 0) & (out <= 1)).all()


def _by_hand_norm(h: torch.Tensor, dims: tuple[int, ...], eps: float = 1e-5) -> torch.Tensor:
    mu = h.mean(dim=dims, keepdim=True)
    var = ((h - mu) ** 2).mean(dim=dims, keepdim=True)  # biased, as the normalisation layers use
    return (h - mu) / torch.sqrt(var + eps)


@pytest.mark.parametrize(("norm", "dims"), [("batch", (0, 2, 3)), ("instance", (2, 3))])
def test_spade_matches_its_equation(norm: str, dims: tuple[int, ...]) -> None:
    """Eq. (15) with gamma_eff = 1 + gamma, computed by hand from the block's own gamma and beta."""
    torch.manual_seed(0)
    spade = SPADE(2, cond_channels=5, hidden=4, norm=norm).train()
    h = torch.tensor([[[[1.0, 2.0], [3.0, 4.0]], [[0.0, -1.0], [2.0, 5.0]]]]).repeat(2, 1, 1, 1)
    h[1] *= 2.0  # two images with different statistics, so batch and instance norms differ
    cond = torch.rand(2, 5, 4, 4)
    gamma, beta = spade.modulation(cond, (2, 2))
    assert gamma.shape == beta.shape == (2, 2, 2, 2)
    torch.testing.assert_close(spade(h, cond), (1 + gamma) * _by_hand_norm(h, dims) + beta)


def test_spade_with_known_gamma_and_beta() -> None:
    spade = SPADE(1, cond_channels=5, hidden=3, norm="batch").train()
    with torch.no_grad():
        spade.gamma.weight.zero_()
        spade.gamma.bias.fill_(0.5)  # gamma = 0.5: the features are scaled by 1.5
        spade.beta.weight.zero_()
        spade.beta.bias.fill_(-0.25)
    h = torch.tensor([[[[1.0, 3.0], [5.0, 7.0]]]])  # mean 4, biased variance 5
    expected = 1.5 * (h - 4.0) / (5.0 + 1e-5) ** 0.5 - 0.25
    torch.testing.assert_close(spade(h, torch.rand(1, 5, 2, 2)), expected)


def test_untrained_spade_is_near_plain_normalisation() -> None:
    # With gamma written as (1 + gamma), zero modulation heads give exactly the normalised input.
    spade = SPADE(3, hidden=4, norm="instance")
    with torch.no_grad():
        for conv in (spade.gamma, spade.beta):
            conv.weight.zero_()
            conv.bias.zero_()
    h = torch.randn(2, 3, 4, 4)
    torch.testing.assert_close(spade(h, torch.rand(2, 5, 4, 4)), _by_hand_norm(h, (2, 3)))


def test_resize_condition_area_averages_cells() -> None:
    cond = torch.arange(16.0).view(1, 1, 4, 4)
    torch.testing.assert_close(resize_condition(cond, (2, 2), "area"), torch.tensor([[[[2.5, 4.5], [10.5, 12.5]]]]))
    assert resize_condition(cond, (4, 4), "nearest") is cond


def test_spade_res_block_shapes_and_resizing() -> None:
    block = SPADEResBlock(6, 4, hidden=4, kernel_size=3, norm="batch", resize="nearest", separable=True)
    out = block(torch.randn(2, 6, 8, 12), torch.rand(2, 5, 32, 48))
    assert out.shape == (2, 4, 8, 12)


def test_gradients_flow_into_psi_and_texture_encoder() -> None:
    torch.manual_seed(0)
    net = GeoSemTransNet(GeoSemTransNetConfig.preset("lite")).train()
    out = net(*_inputs(2, 64, 64, 64))
    (out - torch.rand_like(out)).abs().mean().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert net.psi.proj.weight.grad.abs().sum() > 0
    assert net.psi.norm.weight.grad.abs().sum() > 0
    assert net.encoder.stages[0].down[0].weight.grad.abs().sum() > 0
    assert net.encoder.stages[3].down[0].weight.grad.abs().sum() > 0


def test_output_depends_on_geometry_and_semantics(lite: GeoSemTransNet) -> None:
    rgb, fg, alpha, normal, mask, dino = _inputs(1, 64, 64, 64)
    with torch.inference_mode():
        base = lite(rgb, fg, alpha, normal, mask, dino)
        again = lite(rgb, fg, alpha, normal, mask, dino)
        flipped = lite(rgb, fg, alpha, -normal, mask, dino)
        other = lite(rgb, fg, alpha, normal, mask, DinoFeatures(patch=-dino.patch, layers=dino.layers))
    torch.testing.assert_close(base, again, rtol=0, atol=0)  # deterministic in eval mode
    assert not torch.allclose(base, flipped)
    assert not torch.allclose(base, other)


def test_bf16_autocast(lite: GeoSemTransNet) -> None:
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = lite(*_inputs(1, 64, 96, 64))
    assert out.shape == (1, 3, 64, 96)
    assert torch.isfinite(out).all() and ((out >= 0) & (out <= 1)).all()


def test_rejects_mismatched_inputs(lite: GeoSemTransNet) -> None:
    with pytest.raises(ValueError, match="DINO dim 64"):
        lite(*_inputs(1, 64, 64, 32))
    rgb, fg, alpha, normal, mask, dino = _inputs(1, 80, 64, 64)
    with pytest.raises(ValueError, match="does not match"):
        lite(rgb, fg, alpha, normal, mask, _inputs(1, 64, 64, 64)[-1])


@pytest.mark.parametrize("size", ["lite", "full"])
def test_config_round_trips_through_json(size: str) -> None:
    cfg = GeoSemTransNetConfig.preset(size)  # type: ignore[arg-type]
    back = GeoSemTransNetConfig(**json.loads(json.dumps(dataclasses.asdict(cfg))))
    net = GeoSemTransNet(back)
    assert net.config == back
    assert sum(p.numel() for p in net.parameters()) == sum(p.numel() for p in GeoSemTransNet(cfg).parameters())


def test_full_preset_runs_at_64() -> None:
    cfg = GeoSemTransNetConfig.preset("full")
    assert cfg.dino_dim == 384
    net = GeoSemTransNet(cfg).eval()
    with torch.inference_mode():
        out = net(*_inputs(1, 64, 64, 384))
    assert out.shape == (1, 3, 64, 64) and ((out >= 0) & (out <= 1)).all()


def test_lite_is_small() -> None:
    assert sum(p.numel() for p in GeoSemTransNet(GeoSemTransNetConfig.preset("lite")).parameters()) < 500_000
