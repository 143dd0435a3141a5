"""The training-time blur that takes the renders' Monte Carlo noise away as a cue for glass."""

from __future__ import annotations

import math

import pytest
import torch

from ghost.train.augment import gaussian_blur, random_blur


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
