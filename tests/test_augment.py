"""The render-to-photo augmentations that take the renders' Monte Carlo noise away as a cue for glass,
and the 16:9 crops that show training what the pipeline does to a D435 photo."""

from __future__ import annotations

import math

import pytest
import torch

from ghost.train.augment import (
    CameraModel,
    add_render_grain,
    augment_batch,
    denoise_renders,
    gaussian_blur,
    grain_bank,
    random_blur,
    simulate_camera,
)


def test_gaussian_blur_spreads_a_point_like_a_unit_gaussian():
    point = torch.zeros(1, 3, 21, 21)
    point[:, :, 10, 10] = 1
    blurred = gaussian_blur(point, 1.0)
    assert blurred.sum().item() == pytest.approx(3.0)  # energy kept, per channel
    assert blurred[0, 0, 10, 10].item() == pytest.approx(1 / (2 * math.pi), rel=1e-3)
    assert blurred[0, 0, 10, 11].item() == pytest.approx(math.exp(-0.5) / (2 * math.pi), rel=1e-3)


def test_gaussian_blur_keeps_flat_images_and_lowers_pixel_noise():
    flat = torch.full((2, 3, 24, 32), 0.4)
    torch.testing.assert_close(gaussian_blur(flat, 1.5), flat)  # reflected borders add nothing
    noise = torch.randn(1, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    assert gaussian_blur(noise, 1.0).std() < 0.4 * noise.std()
    assert torch.equal(gaussian_blur(noise, 0.0), noise)


def test_random_blur_draws_one_sigma_per_image():
    images = torch.randn(6, 3, 16, 16, generator=torch.Generator().manual_seed(1))
    assert torch.equal(random_blur(images, torch.Generator().manual_seed(0), 0.0), images)
    blurred = random_blur(images, torch.Generator().manual_seed(0), 2.0)
    sigmas = (torch.rand(6, generator=torch.Generator().manual_seed(0)) * 2.0).tolist()
    for image, out, sigma in zip(images, blurred, sigmas):
        torch.testing.assert_close(out, gaussian_blur(image[None], sigma)[0])
    assert len({round(float(out.std()), 4) for out in blurred}) == 6  # six different strengths


def _grain(images: torch.Tensor) -> torch.Tensor:
    """Per-image standard deviation of the high frequencies (image minus its 1 px blur)."""
    return (images - gaussian_blur(images, 1.0)).flatten(1).std(dim=1)


def test_denoising_takes_the_grain_off_a_noisy_render():
    generator = torch.Generator().manual_seed(2)
    ramp = torch.linspace(0.2, 0.8, 64).view(1, 1, 1, 64).expand(1, 3, 48, 64)
    noisy = (ramp + 0.04 * torch.randn(1, 3, 48, 64, generator=generator)).clamp(0, 1)
    colours = (noisy * 255).round().to(torch.uint8)
    clean = denoise_renders(colours, strength=10)
    assert clean.dtype == torch.uint8 and clean.shape == colours.shape
    assert _grain(clean.float() / 255) < 0.3 * _grain(colours.float() / 255)
    assert (clean.float() / 255 - ramp).abs().mean() < 0.02  # the picture itself stays


def test_render_grain_comes_from_the_glass_and_lands_on_every_pixel():
    """The grain the denoiser took out of the glass, and only there, is put back on glass and table
    alike: a grey frame gets it as much on one half as on the other."""
    generator = torch.Generator().manual_seed(4)
    clean = torch.full((2, 3, 32, 32), 128, dtype=torch.uint8)
    glass = torch.zeros(2, 1, 32, 32, dtype=torch.uint8)
    glass[..., 8:24, 8:24] = 1
    noisy = clean.clone()
    noisy[:, :, 8:24, 8:24] = (
        (128 + 12 * torch.randn(2, 3, 16, 16, generator=generator)).round().clamp(0, 255).to(torch.uint8)
    )
    noisy[:, :, :4, :4] = 250  # a table highlight the denoiser also removed: not grain of the glass
    bank = grain_bank(noisy, clean, glass, generator, size=256)
    assert bank.shape == (256, 3) and bank.dtype == torch.int16
    assert bank.abs().max() < 80 and 8 < bank.float().std() < 16

    flat = torch.full((64, 3, 32, 64), 0.5)
    out = add_render_grain(flat, torch.Generator().manual_seed(0), bank, p=1.0)
    left, right = (out[..., :32] - 0.5).flatten(1).std(1), (out[..., 32:] - 0.5).flatten(1).std(1)
    assert torch.allclose(left, right, rtol=0.25, atol=2e-3)
    assert 0.2 < (left.max() / (bank.float().std() / 255)).item() <= 1.1  # one strength in [0, 1] a frame
    assert len({round(v, 4) for v in left.tolist()}) > 32
    assert torch.equal(add_render_grain(flat, torch.Generator().manual_seed(0), bank, p=0.0), flat)
    with pytest.raises(ValueError, match="no glass"):
        grain_bank(noisy, clean, torch.zeros_like(glass), generator)


def test_camera_model_adds_the_same_noise_on_glass_and_table():
    """One frame, two halves of one grey: the camera's grain must not tell them apart, and must
    bring a grain-free render up to a real photo's noise level."""
    flat = torch.full((16, 3, 64, 64), 0.5)
    camera = CameraModel(max_blur=0.0, jpeg_quality=(90, 90), p=1.0)
    out = simulate_camera(flat, torch.Generator().manual_seed(0), camera)
    left, right = _grain(out[..., :32]), _grain(out[..., 32:])
    assert torch.allclose(left, right, rtol=0.2, atol=1e-3)
    noise = (out - 0.5).flatten(1).std(dim=1)
    assert 0.2 / 255 < noise.median() < 6 / 255  # a few grey levels, as a D435 shows
    assert 0 <= out.min() and out.max() <= 1


def test_camera_model_is_reproducible_and_can_be_switched_off():
    images = torch.rand(3, 3, 32, 32, generator=torch.Generator().manual_seed(3))
    camera = CameraModel()
    first = simulate_camera(images, torch.Generator().manual_seed(5), camera)
    assert torch.equal(first, simulate_camera(images, torch.Generator().manual_seed(5), camera))
    assert not torch.equal(first, images)
    off = simulate_camera(images, torch.Generator().manual_seed(5), CameraModel(p=0.0))
    assert torch.equal(off, images)


def test_camera_white_balance_and_exposure_shift_each_frame_by_one_gain_per_channel():
    """A grey frame comes out a tint of one gain per channel: green changes only with exposure, red
    and blue within the white-balance range, and a frame's pixels all alike."""
    grey = torch.full((64, 3, 8, 8), 0.4)
    camera = CameraModel(p=0.0, max_white_balance=0.2, max_exposure=0.5)
    out = simulate_camera(grey, torch.Generator().manual_seed(0), camera)
    assert torch.equal(out, out[..., :1, :1].expand_as(out))
    gains = out[:, :, 0, 0] / 0.4
    exposure = gains[:, 1]
    assert 2**-0.5 - 1e-4 <= exposure.min() and exposure.max() <= 2**0.5 + 1e-4
    assert exposure.std() > 0.1  # every frame its own exposure
    balance = gains[:, [0, 2]] / exposure[:, None]
    assert 0.8 - 1e-4 <= balance.min() and balance.max() <= 1.2 + 1e-4
    assert (balance[:, 0] - balance[:, 1]).abs().max() > 0.2  # a tint, not a grey gain
    plain = simulate_camera(grey, torch.Generator().manual_seed(0), CameraModel(p=0.0))
    assert torch.equal(plain, grey)


def test_wide_crops_squeeze_the_frame_as_the_pipeline_squeezes_a_16_9_photo():
    """With max_aspect 16/9 a crop can be wider than 4:3; resized to 4:3, a circle becomes taller
    than wide, and K follows the pixels: fx / fy falls from 1 to (4/3) / (16/9) = 0.75."""
    h, w = 192, 256
    K = torch.tensor([[[200.0, 0, 128], [0, 200.0, 96], [0, 0, 1]]])
    batch = {"rgb": torch.rand(1, 3, h, w), "mask": torch.zeros(1, 1, h, w), "K": K}
    fx_over_fy = []
    for seed in range(40):
        out = augment_batch(
            batch,
            (96, 128),
            torch.Generator().manual_seed(seed),
            min_crop=1.0,
            max_aspect=16 / 9,
            flip=False,
            jitter=0.0,
        )
        assert out["rgb"].shape == (1, 3, 96, 128)
        fx_over_fy.append(float(out["K"][0, 0, 0] / out["K"][0, 1, 1]))
    assert max(fx_over_fy) == pytest.approx(1.0, abs=0.05)
    assert 0.75 - 1e-3 <= min(fx_over_fy) < 0.8


def test_letterboxed_crops_keep_their_aspect_and_pad_the_bottom_as_mono_lite_runs_a_photo():
    """With letterbox a wide crop is resized to the model's width at its own aspect (K stays
    isotropic), its colour's last row repeats below it and its depth there is 0 (no loss)."""
    h, w = 180, 320
    K = torch.tensor([[[250.0, 0, 160], [0, 250.0, 90], [0, 0, 1]]])
    batch = {"opaque_rgb": torch.rand(1, 3, h, w), "depth": torch.ones(1, 1, h, w), "K": K}
    image_rows = []
    for seed in range(20):
        out = augment_batch(
            batch,
            (96, 128),
            torch.Generator().manual_seed(seed),
            min_crop=0.6,
            max_aspect=16 / 9,
            flip=False,
            jitter=0.0,
            letterbox=True,
        )
        assert out["opaque_rgb"].shape == (1, 3, 96, 128)
        assert float(out["K"][0, 0, 0] / out["K"][0, 1, 1]) == pytest.approx(1.0, abs=0.02)
        rows = int((out["depth"][0, 0, :, 0] > 0).sum())
        assert torch.equal(out["depth"][0, 0, :rows], torch.ones(rows, 128))
        assert torch.equal(out["depth"][0, 0, rows:], torch.zeros(96 - rows, 128))
        last = out["opaque_rgb"][0, :, rows - 1 : rows]
        assert torch.equal(out["opaque_rgb"][0, :, rows:], last.expand(3, 96 - rows, 128))
        image_rows.append(rows)
    assert 72 <= min(image_rows) < 80 and max(image_rows) >= 90  # 16:9 to 4:3 crops
