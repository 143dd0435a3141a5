"""Each loss of ghost/losses.py against values worked out by hand on 2x2 to 4x4 inputs."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

from ghost import losses as L

A = pytest.approx


def img(rows: list[list[float]]) -> torch.Tensor:
    """(1, 1, H, W) from nested rows."""
    return torch.tensor(rows, dtype=torch.float32)[None, None]


def vec(pixels: list[list[tuple[float, float, float]]]) -> torch.Tensor:
    """(1, 3, H, W) from rows of 3-vectors."""
    return torch.tensor(pixels, dtype=torch.float32).permute(2, 0, 1)[None]


def grey_rgb(rows: list[list[float]]) -> torch.Tensor:
    """(1, 3, H, W) with R = G = B, so that its BT.601 luma is the given value."""
    return img(rows).expand(1, 3, -1, -1).clone()


# --------------------------------------------------------------------------------------------------
# TransDINO


def test_dice_and_iou_by_hand_on_probabilities():
    prob = img([[0.5, 1.0], [0.0, 0.5]])
    target = img([[1, 1], [0, 0]])
    # sum(p t) = 0.5 + 1 = 1.5, sum p = 2, sum t = 2, eps = 1
    # dice = 1 - (2 * 1.5 + 1) / (2 + 2 + 1) = 1 - 4/5 = 0.2
    assert L.dice_loss(prob, target, from_logits=False).item() == A(0.2)
    # iou = 1 - (1.5 + 1) / (2 + 2 - 1.5 + 1) = 1 - 2.5/3.5 = 2/7
    assert L.iou_loss(prob, target, from_logits=False).item() == A(2 / 7)


def test_dice_and_iou_apply_the_sigmoid_to_logits():
    logits = torch.zeros(1, 1, 2, 2)  # p = 0.5 everywhere
    target = img([[1, 1], [0, 0]]).bool()
    # sum(p t) = 1, sum p = 2, sum t = 2: dice = 1 - 3/5 = 0.4; iou = 1 - 2 / (2 + 2 - 1 + 1) = 0.5
    assert L.dice_loss(logits, target).item() == A(0.4)
    assert L.iou_loss(logits, target).item() == A(0.5)


def test_dice_and_iou_perfect_is_zero_disjoint_is_near_one():
    target = torch.zeros(1, 1, 8, 8)
    target[..., :4, :] = 1
    perfect = 40.0 * (2 * target - 1)
    disjoint = -perfect
    for loss in (L.dice_loss, L.iou_loss):
        assert loss(perfect, target).item() == A(0.0, abs=1e-6)
        # 1 - eps / (64 + eps) = 1 - 1/65 for both
        assert loss(disjoint, target).item() == A(1 - 1 / 65, abs=1e-6)
        assert loss(disjoint, target).item() > 0.98


def test_dice_is_per_image_then_batch_mean():
    a, ta = img([[0.5, 1.0], [0.0, 0.5]]), img([[1, 1], [0, 0]])  # 0.2 (above)
    b, tb = img([[1.0, 1.0], [1.0, 1.0]]), img([[1, 1], [1, 1]])  # 1 - 9/9 = 0
    both = L.dice_loss(torch.cat([a, b]), torch.cat([ta, tb]), from_logits=False)
    assert both.item() == A(0.1)


def test_transdino_total_is_the_paper_weighting():
    logits, target = torch.zeros(1, 1, 2, 2), img([[1, 1], [0, 0]])
    total, terms = L.transdino_loss(logits, target)
    assert terms["dice"].item() == A(0.4) and terms["iou"].item() == A(0.5)
    assert total.item() == A(0.5 * 0.4 + 0.5 * 0.5)
    total, _ = L.transdino_loss(logits, target, weights=L.TransDINOLossWeights(dice=1.0, iou=0.0))
    assert total.item() == A(0.4)


# --------------------------------------------------------------------------------------------------
# TransDecomp


def test_alpha_blend_by_hand():
    alpha, fg = torch.full((1, 1, 1, 1), 0.25), torch.full((1, 1, 1, 1), 0.8)
    background = torch.tensor([0.4, 0.0, 1.0]).view(1, 3, 1, 1)
    # 0.25 * 0.8 + 0.75 * (0.4, 0, 1) = (0.5, 0.2, 0.95)
    assert L.alpha_blend(alpha, fg, background).flatten().tolist() == A([0.5, 0.2, 0.95])


def test_masked_l1_by_hand_and_ignores_outside():
    image = torch.zeros(1, 3, 2, 2)
    recon = vec([[(0.3, 0.6, 0.9), (0.1, 0.1, 0.1)], [(5.0, 5.0, 5.0), (5.0, 5.0, 5.0)]])
    mask = img([[1, 1], [0, 0]])
    # (0.3 + 0.6 + 0.9 + 0.1 * 3) / (3 channels * 2 pixels) = 2.1 / 6 = 0.35
    assert L.masked_l1_reconstruction(recon, image, mask).item() == A(0.35)
    recon[..., 1, :] = -7.0  # outside the mask
    assert L.masked_l1_reconstruction(recon, image, mask).item() == A(0.35)


def test_masked_l1_empty_mask_is_zero_with_finite_gradients():
    recon = torch.rand(2, 3, 4, 4, requires_grad=True)
    loss = L.masked_l1_reconstruction(recon, torch.rand(2, 3, 4, 4), torch.zeros(2, 1, 4, 4))
    loss.backward()
    assert loss.item() == 0.0
    assert torch.isfinite(recon.grad).all() and (recon.grad == 0).all()


def test_masked_l1_is_per_image_area_normalised():
    image = torch.zeros(2, 3, 2, 2)
    recon = torch.ones(2, 3, 2, 2)
    mask = torch.stack([img([[1, 0], [0, 0]])[0], img([[1, 1], [1, 1]])[0]])
    # each image's mean error is 1, whatever its mask area
    assert L.masked_l1_reconstruction(recon, image, mask).item() == A(1.0)


def test_total_variation_by_hand():
    # vertical |2-0| + |4-1| = 5, horizontal |1-0| + |4-2| = 3; N = 4 pixels: 8 / 4 = 2
    assert L.total_variation(img([[0, 1], [2, 4]])).item() == A(2.0)
    # 2x3: horizontal 1 + 2 + 0 + 0 = 3, vertical 0 + 1 + 3 = 4; N = 6: 7 / 6
    assert L.total_variation(img([[0, 1, 3], [0, 0, 0]])).item() == A(7 / 6)


def test_total_variation_of_constant_is_zero():
    assert L.total_variation(torch.full((2, 1, 5, 7), 0.3)).item() == 0.0


def test_transdecomp_total_is_the_paper_weighting():
    alpha = img([[1.0, 0.0], [0.0, 0.0]])
    fg = img([[0.5, 0.0], [0.0, 0.0]])
    background = torch.zeros(1, 3, 2, 2)
    image = torch.zeros(1, 3, 2, 2)
    mask = img([[1, 1], [0, 0]])
    # I^ = (0.5, 0.5, 0.5) at (0,0) and 0 elsewhere: rec = 1.5 / (3 * 2) = 0.25
    # tv: vertical |0 - 0.5| = 0.5, horizontal |0 - 0.5| = 0.5; / 4 = 0.25
    total, terms = L.transdecomp_loss(alpha, fg, background, image, mask)
    assert terms["rec"].item() == A(0.25) and terms["tv"].item() == A(0.25)
    assert total.item() == A(5.0 * 0.25 + 0.5 * 0.25)


# --------------------------------------------------------------------------------------------------
# DAF-Net


def _vmf_case() -> tuple[torch.Tensor, ...]:
    pred = vec([[(0, 0, -1), (1, 0, 0)], [(0, 0, -1), (0.3, 0.2, 0.1)]])
    gt = vec([[(0, 0, -1), (0, 0, -1)], [(0, -0.6, -0.8), (0, 0, 0)]])
    kappa = img([[2.0, 1.0], [math.e, 123.0]])
    mask = img([[1, 1], [1, 0]])
    return pred, kappa, gt, mask


def test_vmf_by_hand():
    pred, kappa, gt, mask = _vmf_case()
    # (0,0): 2 * (1 - 1) - ln 2;  (0,1): 1 * (1 - 0) - 0;  (1,0): e * (1 - 0.8) - 1;  (1,1) outside
    expected = (-math.log(2) + 1 + (0.2 * math.e - 1)) / 3
    assert L.vmf_nll(pred, kappa, gt, mask).item() == A(expected, abs=1e-6)


def test_vmf_is_sign_agnostic_and_scale_free():
    pred, kappa, gt, mask = _vmf_case()
    ref = L.vmf_nll(pred, kappa, gt, mask).item()
    assert L.vmf_nll(-pred, kappa, gt, mask).item() == A(ref, abs=1e-6)
    assert L.vmf_nll(pred, kappa, -gt, mask).item() == A(ref, abs=1e-6)
    assert L.vmf_nll(3.0 * pred, kappa, gt, mask).item() == A(ref, abs=1e-6)


def test_vmf_grows_with_angle_at_fixed_kappa():
    gt = torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1)
    kappa, mask = torch.full((1, 1, 1, 1), 5.0), torch.ones(1, 1, 1, 1)
    values = []
    for deg in (0, 10, 30, 60, 89):
        t = math.radians(deg)
        pred = torch.tensor([math.sin(t), 0.0, -math.cos(t)]).view(1, 3, 1, 1)
        values.append(L.vmf_nll(pred, kappa, gt, mask).item())
    assert values == sorted(values) and len(set(values)) == len(values)


def test_edge_aware_smoothness_by_hand():
    normal = vec([[(0, 0, -1), (0, -0.6, -0.8)], [(0, 0, -1), (0, 0, -1)]])
    alpha = img([[0.0, 1.0], [0.0, 0.0]])
    gamma = math.log(2)  # exp(-gamma * 1) = 0.5
    # |n(0,1) - n(0,0)|_1 = 0.6 + 0.2 = 0.8, the only pair that differs besides (0,1)-(1,1), also 0.8.
    # x: row 0: 0.5 * 0.8, row 1: 1 * 0 -> mean 0.2;  y: col 0: 1 * 0, col 1: 0.5 * 0.8 -> mean 0.2
    assert L.edge_aware_smoothness(normal, alpha, gamma=gamma).item() == A(0.4)
    full = torch.ones(1, 1, 2, 2)
    assert L.edge_aware_smoothness(normal, alpha, gamma=gamma, mask=full).item() == A(0.4)
    # with pixel (0,1) outside the mask only the pairs (1,0)-(1,1) and (0,0)-(1,0) remain, both 0
    mask = img([[1, 0], [1, 1]])
    assert L.edge_aware_smoothness(normal, alpha, gamma=gamma, mask=mask).item() == A(0.0)


def test_edge_aware_smoothness_of_constant_normals_is_zero():
    normal = torch.tensor([0.0, 0.6, -0.8]).view(1, 3, 1, 1).expand(2, 3, 4, 5)
    assert L.edge_aware_smoothness(normal, torch.rand(2, 1, 4, 5)).item() == A(0.0, abs=1e-7)


def test_dafnet_total_is_the_weighted_sum():
    pred, kappa, gt, mask = _vmf_case()
    alpha = torch.rand(1, 1, 2, 2)
    weights = L.DAFNetLossWeights(vmf=2.0, smooth=0.5, gamma=3.0)
    total, terms = L.dafnet_loss(pred, kappa, gt, alpha, mask, weights=weights)
    assert terms["vmf"].item() == A(L.vmf_nll(pred, kappa, gt, mask).item())
    smooth = L.edge_aware_smoothness(pred, alpha, gamma=3.0, mask=mask).item()
    assert terms["smooth"].item() == A(smooth)
    assert total.item() == A(2.0 * terms["vmf"].item() + 0.5 * smooth)


# --------------------------------------------------------------------------------------------------
# GeoSemTransNet

HEADLIGHT = (0.0, 0.0, -1.0)


def test_t_gray_is_bt601():
    rgb = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]).view(3, 3).T.reshape(1, 3, 1, 3)
    assert L.t_gray(rgb).flatten().tolist() == A([0.299, 0.587, 0.114])


def test_shading_orients_normals_and_normalises_light():
    normal = vec([[(0, 0, -1), (0, 0, 1), (0, -1, 0), (0, 1, 0)]])
    # default light (0, -0.5, -0.866): facing camera 0.866; pointing away -> flipped -> 0.866;
    # facing up (-y) 0.5; facing down <n, l> = -0.5 -> ReLU 0
    s = L.lambertian_shading(normal).flatten().tolist()
    assert s == A([math.sqrt(3) / 2, math.sqrt(3) / 2, 0.5, 0.0])
    assert L.lambertian_shading(normal, (0, -5, -5 * math.sqrt(3))).flatten().tolist() == A(s)
    batch_light = torch.tensor([L.DEFAULT_LIGHT, HEADLIGHT])
    both = L.lambertian_shading(normal.expand(2, -1, -1, -1), batch_light)
    assert both[1].flatten().tolist() == A([1.0, 1.0, 0.0, 0.0])


def test_shape_from_shading_by_hand():
    normal = vec([[(0, 0, -1), (0, 0, 1)], [(0.6, 0, -0.8), (1, 0, 0)]])
    rgb = vec([[(1, 1, 1), (0, 0, 0)], [(1, 0, 0), (0.5, 0.5, 0.5)]])
    mask = img([[1, 1], [1, 0]])
    # headlight shading: 1, 1 (flipped), 0.8, (outside); grey: 1, 0, 0.299
    # (|1 - 1| + |0 - 1| + |0.299 - 0.8|) / 3 = 1.501 / 3
    loss = L.shape_from_shading_loss(rgb, normal, mask, light=(0, 0, -5))
    assert loss.item() == A(1.501 / 3)


def test_gradient_consistency_by_hand():
    normal = vec([[(0, 0, -1), (0.6, 0, -0.8)], [(0, 0, -1), (0, 0, -1)]])  # shading [[1, .8], [1, 1]]
    rgb = grey_rgb([[0.5, 0.5], [0.5, 0.1]])
    # x: row 0 |0 - (-0.2)| = 0.2, row 1 |-0.4 - 0| = 0.4 -> 0.3
    # y: col 0 |0 - 0| = 0, col 1 |-0.4 - 0.2| = 0.6 -> 0.3
    assert L.gradient_consistency_loss(rgb, normal, light=HEADLIGHT).item() == A(0.6)
    # without pixel (1,1): x keeps row 0 (0.2), y keeps col 0 (0)
    mask = img([[1, 1], [1, 0]])
    assert L.gradient_consistency_loss(rgb, normal, mask, light=HEADLIGHT).item() == A(0.2)


def test_gradient_consistency_shares_the_minimiser_of_sfs():
    normal = torch.nn.functional.normalize(torch.randn(2, 3, 6, 5), dim=1)
    mask = torch.ones(2, 1, 6, 5)
    shading = L.lambertian_shading(normal)
    rgb = shading.expand(-1, 3, -1, -1)  # grey image equal to the shading
    assert L.shape_from_shading_loss(rgb, normal, mask).item() == A(0.0, abs=1e-6)
    assert L.gradient_consistency_loss(rgb, normal, mask).item() == A(0.0, abs=1e-6)


def test_foreground_consistency_by_hand():
    rgb = vec([[(0.5, 0.5, 0.5), (1, 0, 0)], [(9, 9, 9), (0.7, 0.1, 0.3)]])
    fg = img([[0.3, 0.5], [0.0, 0.2]])
    alpha = img([[0.5, 1.0], [0.9, 0.0]])
    mask = img([[1, 1], [0, 1]])
    # (0,0): 0.5 * 3 * 0.2 = 0.3; (0,1): 1 * (0.5 + 0.5 + 0.5) = 1.5; (1,0) outside; (1,1): alpha 0
    # (0.3 + 1.5) / (3 channels * 3 pixels) = 0.2
    assert L.foreground_consistency_loss(rgb, fg, alpha, mask).item() == A(0.2)


def test_boundary_band_and_loss_by_hand():
    mask = torch.zeros(1, 1, 4, 4)
    mask[..., 1, 1] = 1
    band = L.boundary_band(mask, 1)[0, 0]
    expected = torch.zeros(4, 4)
    expected[:3, :3] = 1
    expected[1, 1] = 0
    assert torch.equal(band, expected)
    image = torch.rand(1, 3, 4, 4)
    gen = image.clone()
    gen[..., 0, 0] += 0.8  # in the ring
    gen[..., 3, 3] += 0.3  # outside, beyond the ring
    gen[..., 1, 1] += 5.0  # inside the mask: never counted
    # ring of 8 pixels: 3 * 0.8 / (3 * 8) = 0.1; all 15 outside pixels: (2.4 + 0.9) / (3 * 15)
    assert L.boundary_loss(gen, image, mask, band_px=1).item() == A(0.1)
    assert L.boundary_loss(gen, image, mask, band_px=None).item() == A(3.3 / 45)
    assert L.boundary_loss(gen, image, torch.zeros(1, 1, 4, 4), band_px=1).item() == 0.0


def test_opaque_supervision_by_hand():
    gen = torch.zeros(1, 3, 2, 2)
    opaque = vec([[(0.3, 0.3, 0.3), (1, 1, 1)], [(0, 0, 0), (0, 0, 0)]])
    mask = img([[1, 0], [1, 0]])
    # (0.9 + 0) / (3 * 2) = 0.15
    assert L.opaque_supervision_loss(gen, opaque, mask).item() == A(0.15)


def _geosem_inputs(b: int = 2, h: int = 8, w: int = 6) -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    mask = torch.zeros(b, 1, h, w)
    mask[..., 2:6, 2:5] = 1
    return dict(
        image=torch.rand(b, 3, h, w),
        normal=torch.randn(b, 3, h, w),
        mask=mask,
        alpha=torch.rand(b, 1, h, w) * mask,
        foreground=torch.rand(b, 1, h, w) * mask,
    )


def test_geosemtransnet_total_is_the_paper_weighting():
    x = _geosem_inputs()
    gen = torch.rand(2, 3, 8, 6)
    total, terms = L.geosemtransnet_loss(gen, **x)
    assert set(terms) == {"sfs", "grad", "fg", "bound"}
    assert terms["sfs"].item() == A(L.shape_from_shading_loss(gen, x["normal"], x["mask"]).item())
    assert terms["grad"].item() == A(L.gradient_consistency_loss(gen, x["normal"], x["mask"]).item())
    expected = 10 * terms["sfs"] + 5 * terms["grad"] + 2 * terms["fg"] + 1 * terms["bound"]
    assert total.item() == A(expected.item())


def test_geosemtransnet_opaque_term_is_opt_in():
    x = _geosem_inputs()
    gen, opaque = torch.rand(2, 3, 8, 6), torch.rand(2, 3, 8, 6)
    base, _ = L.geosemtransnet_loss(gen, **x, opaque_rgb=opaque)  # weight 0: ignored
    weights = L.GeoSemTransNetLossWeights(opaque=3.0)
    with pytest.raises(ValueError, match="opaque_rgb"):
        L.geosemtransnet_loss(gen, **x, weights=weights)
    total, terms = L.geosemtransnet_loss(gen, **x, opaque_rgb=opaque, weights=weights)
    assert total.item() == A(base.item() + 3.0 * terms["opaque"].item())


# --------------------------------------------------------------------------------------------------
# All totals: gradients, precision, empty masks, configuration


def _all_totals(b: int, mask: torch.Tensor, dtype: torch.dtype = torch.float32):
    h, w = mask.shape[-2:]
    leaves = {
        "logits": torch.randn(b, 1, h, w),
        "alpha": torch.rand(b, 1, h, w),
        "fg": torch.rand(b, 1, h, w),
        "normal": torch.randn(b, 3, h, w),
        "kappa": torch.rand(b, 1, h, w) + 0.1,
        "gen": torch.rand(b, 3, h, w),
    }
    leaves = {k: v.to(dtype).requires_grad_() for k, v in leaves.items()}
    image, gt = torch.rand(b, 3, h, w), torch.randn(b, 3, h, w)
    totals = [
        L.transdino_loss(leaves["logits"], mask)[0],
        L.transdecomp_loss(leaves["alpha"], leaves["fg"], torch.rand(b, 3, h, w), image, mask)[0],
        L.dafnet_loss(leaves["normal"], leaves["kappa"], gt, leaves["alpha"], mask)[0],
        L.geosemtransnet_loss(
            leaves["gen"],
            image=image,
            normal=leaves["normal"],
            mask=mask,
            alpha=leaves["alpha"],
            foreground=leaves["fg"],
        )[0],
    ]
    return totals, leaves


@pytest.mark.parametrize("empty", [False, True])
def test_all_totals_have_finite_gradients(empty: bool):
    torch.manual_seed(1)
    mask = torch.zeros(2, 1, 16, 12)
    if not empty:
        mask[..., 3:11, 2:9] = 1
    totals, leaves = _all_totals(2, mask)
    sum(totals).backward()
    for t in totals:
        assert t.ndim == 0 and torch.isfinite(t)
    for name, leaf in leaves.items():
        assert leaf.grad is not None and torch.isfinite(leaf.grad).all(), name


def test_bf16_inputs_give_float32_losses():
    mask = torch.zeros(1, 1, 8, 8)
    mask[..., 2:6, 2:6] = 1
    totals, _ = _all_totals(1, mask, torch.bfloat16)
    assert all(t.dtype == torch.float32 and torch.isfinite(t) for t in totals)


@pytest.mark.parametrize(
    "cls",
    [L.TransDINOLossWeights, L.TransDecompLossWeights, L.DAFNetLossWeights, L.GeoSemTransNetLossWeights],
)
def test_weights_round_trip_through_json_and_are_frozen(cls):
    w = cls()
    assert cls(**json.loads(json.dumps(dataclasses.asdict(w)))) == w
    with pytest.raises(dataclasses.FrozenInstanceError):
        w.__setattr__(dataclasses.fields(w)[0].name, 1.0)
    with pytest.raises(ValueError):
        cls(**{dataclasses.fields(w)[0].name: -1.0})


def test_paper_default_weights():
    assert (L.TransDINOLossWeights().dice, L.TransDINOLossWeights().iou) == (0.5, 0.5)
    assert (L.TransDecompLossWeights().rec, L.TransDecompLossWeights().tv) == (5.0, 0.5)
    g = L.GeoSemTransNetLossWeights()
    assert (g.sfs, g.grad, g.fg, g.bound, g.opaque) == (10.0, 5.0, 2.0, 1.0, 0.0)


def test_bad_shapes_are_rejected():
    with pytest.raises(ValueError, match="channel"):
        L.masked_l1_reconstruction(torch.rand(1, 3, 2, 2), torch.rand(1, 3, 2, 2), torch.ones(1, 3, 2, 2))
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        L.total_variation(torch.rand(2, 2))
    with pytest.raises(ValueError, match="non-zero"):
        L.lambertian_shading(torch.rand(1, 3, 2, 2), (0, 0, 0))


def _gradcheck_inputs(seed: int = 0):
    """Random float64 inputs on a 2x6x6 batch with a fixed binary mask (its second image empty)."""
    g = torch.Generator().manual_seed(seed)

    def rand(*shape):
        return torch.rand(*shape, generator=g, dtype=torch.float64)

    mask = torch.zeros(2, 1, 6, 6, dtype=torch.float64)
    mask[0, :, 1:5, 2:5] = 1
    normals = torch.nn.functional.normalize(rand(2, 3, 6, 6) - 0.5, dim=1) + torch.tensor([0, 0, -1.0]).view(1, 3, 1, 1)
    return rand, mask, normals


@pytest.mark.parametrize(
    "name",
    ["dice", "iou", "rec", "tv", "vmf", "smooth", "sfs", "grad", "fg", "bound", "opaque"],
)
def test_masked_losses_have_the_gradients_their_formulas_imply(name):
    """torch.autograd.gradcheck in float64: each loss's analytic gradient matches finite differences
    with respect to every network output it takes (the mask and the targets are constants)."""
    rand, mask, normals = _gradcheck_inputs()
    rgb, target_rgb = rand(2, 3, 6, 6), rand(2, 3, 6, 6)
    alpha, kappa = rand(2, 1, 6, 6), 0.5 + rand(2, 1, 6, 6)
    cases = {
        "dice": (lambda x: L.dice_loss(x, mask), rand(2, 1, 6, 6) - 0.5),
        "iou": (lambda x: L.iou_loss(x, mask), rand(2, 1, 6, 6) - 0.5),
        "rec": (lambda x: L.masked_l1_reconstruction(x, target_rgb, mask), rgb),
        "tv": (L.total_variation, rand(2, 1, 6, 6)),
        "vmf": (lambda n, k: L.vmf_nll(n, k, normals.flip(1), mask), normals, kappa),
        "smooth": (lambda n, a: L.edge_aware_smoothness(n, a, mask=mask), normals, alpha),
        "sfs": (lambda x, n: L.shape_from_shading_loss(x, n, mask), rgb, normals),
        "grad": (lambda x, n: L.gradient_consistency_loss(x, n, mask), rgb, normals),
        "fg": (lambda x, f, a: L.foreground_consistency_loss(x, f, a, mask), rgb, rand(2, 1, 6, 6), alpha),
        "bound": (lambda x: L.boundary_loss(x, target_rgb, mask, band_px=1), rgb),
        "opaque": (lambda x: L.opaque_supervision_loss(x, target_rgb, mask), rgb),
    }
    loss, *inputs = cases[name]
    inputs = [x.detach().clone().requires_grad_(True) for x in inputs]
    assert loss(*inputs).dtype == torch.float64
    assert torch.autograd.gradcheck(loss, inputs, eps=1e-6, atol=1e-5)
