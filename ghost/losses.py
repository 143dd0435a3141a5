"""The training losses of the paper (Sec. 3.2-3.5), one pure torch function per term, named as in the paper.

Equation numbers follow the compiled order of shared/paper/ghost-icml2026.tex (labels in brackets).

Conventions shared by every function here:

* Tensors are ``(B, C, H, W)``. Masks, alpha mattes, foreground grey maps and kappa are ``(B, 1, H, W)``
  and broadcast over channels. Masks may be bool or float in [0, 1] (a soft mask weights pixels).
* Every term returns a scalar: a value per image, then the mean over the batch, so each image counts
  the same whatever the size of its object (the paper's "normalized by the object area to be
  invariant to object scale", Sec. 3.3, applied to every masked term).
* A masked mean divides by the mask's pixel count times the number of channels (a per-pixel,
  per-channel mean). The pixel count is clamped to at least one pixel, so an image with an empty
  mask contributes exactly 0 (with zero, finite gradients) and still counts in the batch mean.
* Normals are in the OpenCV camera frame (x right, y down, z forward; a surface facing the camera
  has n_z < 0, see ``ghost/layers.py``). Every loss re-normalises the normals it is given, so it sees
  directions only; unit inputs are unchanged.
* Inputs are cast to float32 first, so the losses are computed in full precision when the networks
  run under bf16 autocast.
* Spatial gradients are forward differences between horizontal (x) or vertical (y) neighbours; a
  restriction to a mask keeps only the pairs whose two pixels are both inside it.

The weighted total of each network takes its weights from a frozen ``*LossWeights`` dataclass whose
defaults are the paper's, and returns ``(total, terms)``: ``terms`` maps each weight's name to the
unweighted term (for logging), so ``total == sum(weight[name] * terms[name])``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ghost.models.blocks import unit_vectors

# ITU-R BT.601 luma weights (R, G, B).
BT601 = (0.299, 0.587, 0.114)
_NORMAL_EPS = 1e-6


# --------------------------------------------------------------------------------------------------
# Shared helpers


def _check(x: torch.Tensor, name: str, channels: int | None = None) -> torch.Tensor:
    if x.ndim != 4:
        raise ValueError(f"{name} must be (B, C, H, W), got shape {tuple(x.shape)}")
    if channels is not None and x.shape[1] != channels:
        raise ValueError(f"{name} must have {channels} channel(s), got shape {tuple(x.shape)}")
    # Half-precision inputs (bf16 autocast) are summed in float32; float64 stays float64 (gradcheck).
    return x if x.dtype == torch.float64 else x.float()


def _masked_mean(values: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Per image: sum(w * v) / (C * max(sum_HW w, 1)); then the batch mean."""
    channels = values.shape[1]
    num = (weight * values).flatten(1).sum(1)
    den = weight.flatten(1).sum(1).clamp_min(1.0) * (channels / weight.shape[1])
    return (num / den).mean()


def _dx(t: torch.Tensor) -> torch.Tensor:
    return t[..., :, 1:] - t[..., :, :-1]


def _dy(t: torch.Tensor) -> torch.Tensor:
    return t[..., 1:, :] - t[..., :-1, :]


def _pair_masks(mask: torch.Tensor | None) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    if mask is None:
        return None, None
    return mask[..., :, 1:] * mask[..., :, :-1], mask[..., 1:, :] * mask[..., :-1, :]


def _pair_mean(values: torch.Tensor, pair_mask: torch.Tensor | None) -> torch.Tensor:
    if pair_mask is None:
        return values.mean()
    return _masked_mean(values, pair_mask)


def _unit(normal: torch.Tensor) -> torch.Tensor:
    return unit_vectors(normal, eps=_NORMAL_EPS)


def _check_weights(obj: object) -> None:
    for name, value in vars(obj).items():
        if isinstance(value, float) and (value < 0 or not math.isfinite(value)):
            raise ValueError(f"{type(obj).__name__}.{name} must be finite and >= 0, got {value}")


# --------------------------------------------------------------------------------------------------
# TransDINO (Sec. 3.2)


def _soft_overlap(logits: torch.Tensor, target: torch.Tensor, from_logits: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Per image: (sum(p t), sum p + sum t) over (C, H, W), p the soft prediction."""
    prob = _check(logits, "logits")
    prob = torch.sigmoid(prob) if from_logits else prob
    target = _check(target, "target", prob.shape[1])
    inter = (prob * target).flatten(1).sum(1)
    return inter, prob.flatten(1).sum(1) + target.flatten(1).sum(1)


def dice_loss(
    logits: torch.Tensor, target: torch.Tensor, *, eps: float = 1.0, from_logits: bool = True
) -> torch.Tensor:
    """L_Dice of Eq. (4): soft Dice loss, 1 - (2 sum(p t) + eps) / (sum p + sum t + eps).

    The paper names the loss only; this is the usual soft Dice.

    * It takes logits (TransDINO's head emits one logit per pixel) and applies the sigmoid here,
      so training and inference share one activation. Pass ``from_logits=False`` for probabilities.
    * Sums run over (C, H, W) of each image (per-image Dice), then the loss is averaged over the batch.
    * ``eps`` = 1.0, one pixel's worth of smoothing: negligible against an object of hundreds of
      pixels at 256 x 256, it makes an empty target with an empty prediction a loss of 0 (not 0/0),
      and with an empty target the loss sum(p) / (sum(p) + 1) keeps a gradient that pushes stray
      positives down, where a tiny eps would saturate at 1 and give none.

    Args:
        logits: (B, 1, H, W) logits (or probabilities with ``from_logits=False``).
        target: (B, 1, H, W) binary mask (bool or float).
    """
    inter, total = _soft_overlap(logits, target, from_logits)
    return (1.0 - (2.0 * inter + eps) / (total + eps)).mean()


def iou_loss(logits: torch.Tensor, target: torch.Tensor, *, eps: float = 1.0, from_logits: bool = True) -> torch.Tensor:
    """L_IoU of Eq. (4): soft Jaccard loss, 1 - (sum(p t) + eps) / (sum p + sum t - sum(p t) + eps).

    Same conventions as :func:`dice_loss`: logits in (sigmoid applied here), per-image sums over
    (C, H, W), batch mean, ``eps`` = 1.0 for the same reasons.

    Args:
        logits: (B, 1, H, W) logits (or probabilities with ``from_logits=False``).
        target: (B, 1, H, W) binary mask (bool or float).
    """
    inter, total = _soft_overlap(logits, target, from_logits)
    union = total - inter
    return (1.0 - (inter + eps) / (union + eps)).mean()


@dataclass(frozen=True)
class TransDINOLossWeights:
    """lambda_Dice = lambda_IoU = 0.5 (Eq. 4, Sec. 3.2); ``eps`` is the smoothing of both terms."""

    dice: float = 0.5
    iou: float = 0.5
    eps: float = 1.0

    def __post_init__(self) -> None:
        _check_weights(self)


def transdino_loss(
    logits: torch.Tensor, target: torch.Tensor, *, weights: TransDINOLossWeights = TransDINOLossWeights()
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_total of Eq. (4) = lambda_Dice L_Dice + lambda_IoU L_IoU, on TransDINO's logits (B, 1, H, W)."""
    terms = {
        "dice": dice_loss(logits, target, eps=weights.eps),
        "iou": iou_loss(logits, target, eps=weights.eps),
    }
    return weights.dice * terms["dice"] + weights.iou * terms["iou"], terms


# --------------------------------------------------------------------------------------------------
# TransDecomp (Sec. 3.3)


def alpha_blend(alpha: torch.Tensor, foreground: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    """I^ = alpha * F + (1 - alpha) * B, Eq. (7) [eq:reconstruction].

    The grey foreground F (B, 1, H, W) and alpha (B, 1, H, W) broadcast over the RGB background
    prior B (B, 3, H, W): a grey F adds the same intensity to every colour channel.
    """
    alpha = _check(alpha, "alpha", 1)
    foreground = _check(foreground, "foreground", 1)
    background = _check(background, "background")
    return alpha * foreground + (1.0 - alpha) * background


def masked_l1_reconstruction(reconstructed: torch.Tensor, image: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """L_rec of Eq. (9) [eq:recon_loss]: sum(M |I^ - I|) / sum(M).

    * The absolute error is also averaged over the channels (the paper's formula is per pixel), so
      the value is a mean per-pixel, per-channel L1 in the units of the image.
    * Normalised per image by its mask area, then averaged over the batch.
    * The denominator is clamped to one pixel: an image with an empty mask gives 0.

    Args:
        reconstructed: (B, C, H, W) I^, e.g. from :func:`alpha_blend`.
        image: (B, C, H, W) the input I.
        mask: (B, 1, H, W) object mask M.
    """
    reconstructed = _check(reconstructed, "reconstructed")
    image = _check(image, "image", reconstructed.shape[1])
    mask = _check(mask, "mask", 1)
    return _masked_mean((reconstructed - image).abs(), mask)


def total_variation(foreground: torch.Tensor) -> torch.Tensor:
    """L_tv of Eq. (10) [eq:tv_loss]: (1/N) sum_ij |F_i+1,j - F_i,j| + |F_i,j+1 - F_i,j|.

    * N is the number of pixels H * W (times channels), as in the paper, while the sums run over the
      (H-1) W vertical and H (W-1) horizontal differences that exist (no padding): the last row and
      column contribute no difference of their own.
    * Over the whole image, as the paper writes it, so the jump of F to 0 at the silhouette (F is 0
      outside the mask by construction) is part of the term.
    * Per image, then the batch mean.

    Args:
        foreground: (B, C, H, W) the foreground prediction F^ (C = 1 for TransDecomp).
    """
    foreground = _check(foreground, "foreground")
    b = foreground.shape[0]
    per_image = _dy(foreground).abs().reshape(b, -1).sum(1) + _dx(foreground).abs().reshape(b, -1).sum(1)
    return (per_image / foreground[0].numel()).mean()


@dataclass(frozen=True)
class TransDecompLossWeights:
    """lambda_rec = 5.0 and lambda_smooth = 0.5 (Eq. 8, Sec. 3.3); ``tv`` is lambda_smooth."""

    rec: float = 5.0
    tv: float = 0.5

    def __post_init__(self) -> None:
        _check_weights(self)


def transdecomp_loss(
    alpha: torch.Tensor,
    foreground: torch.Tensor,
    background: torch.Tensor,
    image: torch.Tensor,
    mask: torch.Tensor,
    *,
    weights: TransDecompLossWeights = TransDecompLossWeights(),
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_total of Eq. (8) = lambda_rec L_rec + lambda_smooth L_tv.

    I^ is rebuilt from TransDecomp's outputs by Eq. (7), so the loss trains alpha and F "solely
    through the physics of light transport".

    Args:
        alpha: (B, 1, H, W) predicted alpha^ in [0, 1].
        foreground: (B, 1, H, W) predicted grey F^ in [0, 1].
        background: (B, 3, H, W) background prior B.
        image: (B, 3, H, W) input I.
        mask: (B, 1, H, W) object mask M.
    """
    terms = {
        "rec": masked_l1_reconstruction(alpha_blend(alpha, foreground, background), image, mask),
        "tv": total_variation(foreground),
    }
    return weights.rec * terms["rec"] + weights.tv * terms["tv"], terms


# --------------------------------------------------------------------------------------------------
# DAF-Net (Sec. 3.4)


def vmf_nll(
    normal_pred: torch.Tensor,
    kappa: torch.Tensor,
    normal_gt: torch.Tensor,
    mask: torch.Tensor,
    *,
    kappa_min: float = 1e-6,
) -> torch.Tensor:
    """L_vmf of Eq. (13): mean over the mask of kappa (1 - |n^ . n_gt|) - log kappa.

    * Sign-agnostic through |n^ . n_gt|: n^ and -n^ give the same value, and at fixed kappa it grows
      with the angle between the two lines from 0 to 90 degrees.
    * This is the large-kappa form of the vMF NLL the paper writes (the exact normaliser
      log(kappa / (4 pi sinh kappa)) differs by a constant plus a term that vanishes as kappa grows).
      Its per-pixel minimum is at kappa = 1 / (1 - |cos|); the loss can be negative, and a perfect
      prediction drives kappa without bound, so the network's kappa head should be bounded.
    * Both normals are re-normalised; kappa is clamped below at ``kappa_min`` so log stays finite.
    * Mean over the mask per image, then the batch mean; an empty mask gives 0.

    Args:
        normal_pred: (B, 3, H, W) predicted normals n^.
        kappa: (B, 1, H, W) predicted concentration kappa^ > 0.
        normal_gt: (B, 3, H, W) ground-truth normals (any values outside the mask).
        mask: (B, 1, H, W) the pixels Omega where the ground truth is valid.
    """
    normal_pred = _unit(_check(normal_pred, "normal_pred", 3))
    normal_gt = _unit(_check(normal_gt, "normal_gt", 3))
    kappa = _check(kappa, "kappa", 1).clamp_min(kappa_min)
    mask = _check(mask, "mask", 1)
    cos = (normal_pred * normal_gt).sum(1, keepdim=True).abs()
    return _masked_mean(kappa * (1.0 - cos) - torch.log(kappa), mask)


def edge_aware_smoothness(
    normal_pred: torch.Tensor,
    alpha: torch.Tensor,
    *,
    gamma: float = 10.0,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """L_smooth of Eq. (14): sum over d in {x, y} of E[exp(-gamma |grad_d A|) |grad_d n^|].

    * |grad_d n^| is the L1 norm of the change of the normal vector between neighbours: the sum of
      the absolute differences of its 3 components, so the term measures how far the normal turns
      and does not depend on how the vector is stored. The normals are re-normalised first, so the
      term cannot be lowered by shrinking them.
    * E is the mean over the neighbour pairs of each direction (per image, then the batch mean).
    * With ``mask``, only pairs whose two pixels are inside the mask count: DAF-Net's normals outside
      the object are unsupervised and set to 0 downstream, and the silhouette is a discontinuity the
      paper wants kept ("sharp silhouettes"), which the alpha weight alone would not spare where
      the object is very transparent (alpha small inside). :func:`dafnet_loss` passes the mask.
    * gamma = 10 by default (the paper gives no value): alpha lies in [0, 1], so a jump of 0.3 or more
      between neighbours (a clear edge of the matte) cuts the weight to <= 0.05, while the slow
      variation of alpha inside an object (~0.01 per pixel) keeps it near 0.9.

    Args:
        normal_pred: (B, 3, H, W) predicted normals n^.
        alpha: (B, 1, H, W) the input alpha matte A (TransDecomp's alpha_trans).
        gamma: sensitivity to edges of the matte.
        mask: optional (B, 1, H, W) object mask.
    """
    normal_pred = _unit(_check(normal_pred, "normal_pred", 3))
    alpha = _check(alpha, "alpha", 1)
    pair_x, pair_y = _pair_masks(None if mask is None else _check(mask, "mask", 1))
    loss = normal_pred.new_zeros(())
    for grad, pair in ((_dx, pair_x), (_dy, pair_y)):
        weight = torch.exp(-gamma * grad(alpha).abs())
        loss = loss + _pair_mean(weight * grad(normal_pred).abs().sum(1, keepdim=True), pair)
    return loss


@dataclass(frozen=True)
class DAFNetLossWeights:
    """lambda_vmf, lambda_smooth (Eq. 12) and gamma (Eq. 14); the paper gives no value for any of them.

    * ``vmf`` = 1.0: the data term sets the scale. At initialisation (kappa ~ 1, normals unrelated to
      the ground truth, |cos| ~ 0.5 on average) it is ~0.5 per pixel, and its gradient wrt n^ grows
      with kappa as training sharpens the prediction.
    * ``smooth`` = 0.1: the term is a prior, not a target. Measured at 256 x 256 (mask on): the exact
      normals of a sphere of radius 100 / 60 / 30 px give L_smooth = 0.04 / 0.06 / 0.12, while
      independent per-pixel normals (the noise of an untrained head) give ~4. Weighted by 0.1, real
      curvature costs ~0.01, well under the vMF term's ~0.5, whereas noise costs ~0.4: the prior
      removes speckle without flattening the shape.
    * ``gamma`` = 10.0: see :func:`edge_aware_smoothness`.
    * ``smooth_in_mask`` = True: restrict L_smooth to pairs inside the object mask (see there).
    """

    vmf: float = 1.0
    smooth: float = 0.1
    gamma: float = 10.0
    smooth_in_mask: bool = True

    def __post_init__(self) -> None:
        _check_weights(self)


def dafnet_loss(
    normal_pred: torch.Tensor,
    kappa: torch.Tensor,
    normal_gt: torch.Tensor,
    alpha: torch.Tensor,
    mask: torch.Tensor,
    *,
    weights: DAFNetLossWeights = DAFNetLossWeights(),
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L of Eq. (12) = lambda_vmf L_vmf + lambda_smooth L_smooth (shapes as in the two terms)."""
    terms = {
        "vmf": vmf_nll(normal_pred, kappa, normal_gt, mask),
        "smooth": edge_aware_smoothness(
            normal_pred, alpha, gamma=weights.gamma, mask=mask if weights.smooth_in_mask else None
        ),
    }
    return weights.vmf * terms["vmf"] + weights.smooth * terms["smooth"], terms


# --------------------------------------------------------------------------------------------------
# GeoSemTransNet (Sec. 3.5)

# From the surface towards the camera, tilted 30 degrees upwards (-y is up in the OpenCV frame).
DEFAULT_LIGHT = (0.0, -0.5, -math.sqrt(3.0) / 2.0)


def t_gray(rgb: torch.Tensor) -> torch.Tensor:
    """T_gray of Eq. (16): ITU-R BT.601 luma 0.299 R + 0.587 G + 0.114 B, (B, 3, H, W) -> (B, 1, H, W).

    Applied to the image values as they are (sRGB-encoded in [0, 1]); the paper does not linearise.
    """
    rgb = _check(rgb, "rgb", 3)
    return (rgb * rgb.new_tensor(BT601).view(1, 3, 1, 1)).sum(1, keepdim=True)


def _camera_facing(normal: torch.Tensor) -> torch.Tensor:
    # A visible surface faces the camera (n_z < 0); DAF-Net's normals are sign-agnostic (Eq. 13), so
    # flip those pointing away. This uses the optical axis, not the per-pixel ray: exact for an
    # orthographic camera, off only at grazing angles near silhouettes for a perspective one.
    normal = _unit(normal)
    return torch.where(normal[:, 2:3] > 0, -normal, normal)


def _light_vector(light: Sequence[float] | torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    vec = torch.as_tensor(light, dtype=torch.float32, device=like.device)
    if vec.shape not in ((3,), (like.shape[0], 3)):
        raise ValueError(f"light must have shape (3,) or (B, 3), got {tuple(vec.shape)}")
    norm = vec.norm(dim=-1, keepdim=True)
    if bool((norm <= 0).any()):
        raise ValueError("light must be a non-zero vector")
    return (vec / norm).reshape(-1, 3, 1, 1)


def lambertian_shading(normal: torch.Tensor, light: Sequence[float] | torch.Tensor = DEFAULT_LIGHT) -> torch.Tensor:
    """ReLU(<N, l>) of Eq. (16): the shading of a white Lambertian surface under one distant light.

    * ``light`` is the direction from the surface towards the light, in the OpenCV camera frame,
      normalised here; shape (3,) or (B, 3). The paper says only "a dominant light source vector l".
      Default: :data:`DEFAULT_LIGHT`, towards the camera and 30 degrees up, (0, -0.5, -0.866). A light
      at the camera would be (0, 0, -1), because a surface facing the camera has n_z < 0. Tilting it
      up adds the "light from above" that natural photos, and the depth models trained on them,
      expect, and it separates surfaces that slope up from those that slope down, which a head-on
      light shades alike. At 30 degrees, only surfaces that turn more than 60 degrees downwards fall
      into the ReLU's attached shadow.
    * Normals are re-normalised and flipped to face the camera first (n_z <= 0): DAF-Net's vMF loss
      is sign-agnostic, and a normal pointing into the object would otherwise be shaded black.
    * No albedo and no ambient term, as in the paper. The light is fixed in the camera frame, so it
      moves with the camera from view to view.

    Args:
        normal: (B, 3, H, W) normals N.
        light: direction l.

    Returns:
        (B, 1, H, W) shading in [0, 1].
    """
    normal = _camera_facing(_check(normal, "normal", 3))
    return torch.relu((normal * _light_vector(light, normal)).sum(1, keepdim=True))


def shape_from_shading_loss(
    generated_rgb: torch.Tensor,
    normal: torch.Tensor,
    mask: torch.Tensor,
    light: Sequence[float] | torch.Tensor = DEFAULT_LIGHT,
) -> torch.Tensor:
    """L_sfs of Eq. (16): || T_gray(I_gen) M - ReLU(<N, l>) M ||_1.

    * ||.||_1 is taken as a mean over the masked pixels (per image, then the batch mean), not a raw
      sum, so its scale does not depend on image or object size and the paper's weights are
      comparable across terms.
    * T_gray is BT.601 luma (:func:`t_gray`); the shading, the light and the orientation of the
      normals are as in :func:`lambertian_shading`.

    Args:
        generated_rgb: (B, 3, H, W) I_gen in [0, 1].
        normal: (B, 3, H, W) normals N (DAF-Net's).
        mask: (B, 1, H, W) object mask M.
        light: direction l towards the light, OpenCV camera frame.
    """
    gray = t_gray(generated_rgb)
    mask = _check(mask, "mask", 1)
    return _masked_mean((gray - lambertian_shading(normal, light)).abs(), mask)


def gradient_consistency_loss(
    generated_rgb: torch.Tensor,
    normal: torch.Tensor,
    mask: torch.Tensor | None = None,
    light: Sequence[float] | torch.Tensor = DEFAULT_LIGHT,
) -> torch.Tensor:
    """L_grad of Eq. (17): || grad I_gen - grad N ||_1, read as || grad T_gray(I_gen) - grad ReLU(<N,l>) ||_1.

    The paper subtracts the gradient of a 3-channel image from that of a 3-channel normal map, whose
    channels do not correspond (red is not n_x). Here the normal map's gradient is projected on the
    light, grad <N, l> = <grad N, l> (where the ReLU is open), which turns it into the change of
    shading it causes: a 1-channel map in the units of the grey image. This is the one reading that
    agrees with L_sfs (both are minimised by T_gray(I_gen) = ReLU(<N, l>)), so the two
    heaviest terms of Eq. (18) cannot pull the image in different directions; L_grad adds the
    gradient-domain half, which penalises blurred or missing edges at creases more than L_sfs does.
    (Matching |grad I| to |grad N| instead would ask for edges of a different size than L_sfs's
    target has.) Normals are oriented and lit as in :func:`lambertian_shading`.

    Forward differences; ||.||_1 is the sum over d in {x, y} of the mean absolute difference over
    neighbour pairs, restricted to pairs inside ``mask`` when given (outside the object the normals
    mean nothing and the image should keep the background's own edges). Per image, then batch mean.

    Args:
        generated_rgb: (B, 3, H, W) I_gen.
        normal: (B, 3, H, W) normals N.
        mask: optional (B, 1, H, W) object mask.
        light: direction l towards the light, OpenCV camera frame.
    """
    gray = t_gray(generated_rgb)
    shading = lambertian_shading(normal, light)
    pair_x, pair_y = _pair_masks(None if mask is None else _check(mask, "mask", 1))
    loss = gray.new_zeros(())
    for grad, pair in ((_dx, pair_x), (_dy, pair_y)):
        loss = loss + _pair_mean((grad(gray) - grad(shading)).abs(), pair)
    return loss


def foreground_consistency_loss(
    generated_rgb: torch.Tensor, foreground: torch.Tensor, alpha: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """L_fg of Eq. (18), which the paper names without a formula: mean over M of alpha |I_gen - F|.

    Equivalently |alpha I_gen - I_fg| with I_fg = alpha F, the foreground layer of TransDecomp: seen
    through the object's opacity, the generated image must reproduce the object's own appearance.

    * The weight alpha is how much the evidence F is worth: by Eq. (7), F is visible in the photo
      only in proportion to alpha, so where the glass is nearly clear (alpha ~ 0) F is poorly
      determined and the texture is left to L_sfs. The target is never the photo itself, which
      inside a transparent object shows the background through it, the very thing GHOST removes.
    * Each RGB channel is compared with the grey F, which keeps the object's own reflections and
      steers the texture towards a neutral coat (like ClearGrasp's painted ground truth) instead of
      leaving its colour unconstrained.
    * Normalised by the mask area, not by sum(alpha M), so a mostly clear object contributes little.
      Per image, then batch mean; an empty mask gives 0.

    Args:
        generated_rgb: (B, 3, H, W) I_gen.
        foreground: (B, 1, H, W) grey F from TransDecomp.
        alpha: (B, 1, H, W) alpha from TransDecomp.
        mask: (B, 1, H, W) object mask M.
    """
    generated_rgb = _check(generated_rgb, "generated_rgb", 3)
    foreground = _check(foreground, "foreground", 1)
    alpha = _check(alpha, "alpha", 1)
    mask = _check(mask, "mask", 1)
    return _masked_mean(alpha * (generated_rgb - foreground).abs(), mask)


def boundary_band(mask: torch.Tensor, band_px: int | None) -> torch.Tensor:
    """The pixels outside ``mask`` within ``band_px`` pixels of it (Chebyshev distance), (B, 1, H, W).

    ``band_px=None`` gives every pixel outside the mask. Soft masks give a soft band.
    """
    mask = _check(mask, "mask", 1)
    if band_px is None:
        return 1.0 - mask
    if band_px < 1:
        raise ValueError(f"band_px must be >= 1 or None, got {band_px}")
    dilated = F.max_pool2d(mask, kernel_size=2 * band_px + 1, stride=1, padding=band_px)
    return dilated * (1.0 - mask)


def boundary_loss(
    generated_rgb: torch.Tensor, image: torch.Tensor, mask: torch.Tensor, *, band_px: int | None = 8
) -> torch.Tensor:
    """L_bound of Eq. (18), named without a formula in the paper: L1 to the input in a ring around the object.

    Mean of |I_gen - I| over the pixels outside the mask and within ``band_px`` of it (per channel,
    per image, then batch mean). The composite keeps the input outside the mask, so what matters is
    that the generated texture continues its surroundings across the seam; asking the network to
    reproduce the photo in a ring around the object teaches it exactly that, and the ring's own
    normalisation gives the seam full weight whatever the size of the background. Inside the mask
    the photo shows the transparent object, so no pixel there is pulled towards it.
    ``band_px`` = 8 by default (3% of the 256 px side: a few texels of context on each seam without
    spending the term on far background the composite discards); ``None`` uses the whole outside
    region (the network then learns the identity there, so its raw output is a usable full image).
    An empty band (empty or full mask) gives 0.

    Args:
        generated_rgb: (B, 3, H, W) I_gen.
        image: (B, 3, H, W) the input I_rgb.
        mask: (B, 1, H, W) object mask M.
        band_px: band width in pixels, or None.
    """
    generated_rgb = _check(generated_rgb, "generated_rgb")
    image = _check(image, "image", generated_rgb.shape[1])
    return _masked_mean((generated_rgb - image).abs(), boundary_band(mask, band_px))


def opaque_supervision_loss(generated_rgb: torch.Tensor, opaque_rgb: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Optional, not in the paper: mean over M of |I_gen - I_opaque| towards a ground-truth opaque image.

    For data with a painted (opaque) twin of each frame (ClearGrasp, synth-v1's opaque-rgb-imgs).
    Per channel, per image by mask area, then batch mean; an empty mask gives 0. Weight 0 in the
    default :class:`GeoSemTransNetLossWeights`, which is the paper's objective.

    Args:
        generated_rgb: (B, 3, H, W) I_gen.
        opaque_rgb: (B, 3, H, W) ground-truth opaque image.
        mask: (B, 1, H, W) object mask M.
    """
    generated_rgb = _check(generated_rgb, "generated_rgb")
    opaque_rgb = _check(opaque_rgb, "opaque_rgb", generated_rgb.shape[1])
    mask = _check(mask, "mask", 1)
    return _masked_mean((generated_rgb - opaque_rgb).abs(), mask)


@dataclass(frozen=True)
class GeoSemTransNetLossWeights:
    """lambda_sfs = 10, lambda_grad = 5, lambda_fg = 2, lambda_bound = 1 (Eq. 18, Sec. 3.5), plus choices.

    * ``opaque`` = 0.0: weight of :func:`opaque_supervision_loss` (0 = the paper's objective). Where
      both are on, it competes with L_sfs, which pins the texture's luma to the shading of a light
      that is not the scene's, so the weight decides which of the two the texture follows (the
      embedded weights' choice and why: their model card and docs/experiments.md).
    * ``light``: direction l of Eq. (16), see :func:`lambertian_shading` (a list after JSON is fine).
    * ``band_px``: width of the ring of :func:`boundary_loss` (None = all pixels outside the mask).
    """

    sfs: float = 10.0
    grad: float = 5.0
    fg: float = 2.0
    bound: float = 1.0
    opaque: float = 0.0
    light: tuple[float, float, float] = DEFAULT_LIGHT
    band_px: int | None = 8

    def __post_init__(self) -> None:
        _check_weights(self)
        object.__setattr__(self, "light", tuple(float(v) for v in self.light))
        if len(self.light) != 3 or not any(self.light):
            raise ValueError(f"light must be a non-zero 3-vector, got {self.light}")


def geosemtransnet_loss(
    generated_rgb: torch.Tensor,
    *,
    image: torch.Tensor,
    normal: torch.Tensor,
    mask: torch.Tensor,
    alpha: torch.Tensor,
    foreground: torch.Tensor,
    opaque_rgb: torch.Tensor | None = None,
    weights: GeoSemTransNetLossWeights = GeoSemTransNetLossWeights(),
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_total of Eq. (18) = lambda_sfs L_sfs + lambda_grad L_grad + lambda_fg L_fg + lambda_bound L_bound.

    Plus ``weights.opaque * opaque_supervision_loss`` when that weight is > 0 (then ``opaque_rgb``
    is required; its term appears in ``terms`` only then). L_grad is restricted to the mask.

    Args:
        generated_rgb: (B, 3, H, W) I_gen.
        image: (B, 3, H, W) input I_rgb.
        normal: (B, 3, H, W) normals N.
        mask: (B, 1, H, W) object mask M.
        alpha: (B, 1, H, W) alpha from TransDecomp.
        foreground: (B, 1, H, W) grey F from TransDecomp.
        opaque_rgb: optional (B, 3, H, W) ground-truth opaque image.
    """
    terms = {
        "sfs": shape_from_shading_loss(generated_rgb, normal, mask, weights.light),
        "grad": gradient_consistency_loss(generated_rgb, normal, mask, weights.light),
        "fg": foreground_consistency_loss(generated_rgb, foreground, alpha, mask),
        "bound": boundary_loss(generated_rgb, image, mask, band_px=weights.band_px),
    }
    if weights.opaque > 0:
        if opaque_rgb is None:
            raise ValueError("GeoSemTransNetLossWeights.opaque > 0 needs opaque_rgb")
        terms["opaque"] = opaque_supervision_loss(generated_rgb, opaque_rgb, mask)
    total = sum(getattr(weights, name) * value for name, value in terms.items())
    return total, terms
