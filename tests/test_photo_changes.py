"""ghost.photo_changes: each change is a real, repeatable change of the photo, and K follows a resize."""

from __future__ import annotations

import numpy as np
import pytest

from ghost import photo_changes


def test_each_change_alters_the_photo_the_same_way_each_time():
    image = np.random.default_rng(1).uniform(0.2, 0.8, (48, 64, 3)).astype(np.float32)
    for name in photo_changes.CHANGES:
        out, _ = photo_changes.apply(name, image)
        assert out.dtype == np.float32 and out.ndim == 3 and out.shape[2] == 3, name
        assert 0 <= out.min() and out.max() <= 1, name
        assert np.array_equal(out, photo_changes.apply(name, image)[0]), name  # comparable across models
        assert out.shape != image.shape or np.abs(out - image).mean() > 1e-3, name


def test_a_uint8_photo_is_brought_to_unit_floats_and_k_follows_a_resize():
    photo = np.full((48, 64, 3), 255, np.uint8)
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    same, same_K = photo_changes.apply("as-is", photo, K)
    assert same.dtype == np.float32 and same.max() == 1.0 and same_K is K
    small, small_K = photo_changes.apply("half-size", photo, K)
    assert small.shape == (24, 32, 3)
    np.testing.assert_allclose(small_K[[0, 1], [0, 1]], [25.0, 25.0])
    np.testing.assert_allclose(small_K[:2, 2], [15.5, 11.5])  # the centre stays the centre
    assert photo_changes.apply("exposure-x0.6", photo, K)[1] is K
    with pytest.raises(ValueError, match="unknown change 'sepia'"):
        photo_changes.apply("sepia", photo)
