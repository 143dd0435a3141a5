"""The 3D view's layout and cameras (ghost_viz.framing): a row of clouds that never overlap, fitted views."""

from __future__ import annotations

import math

import numpy as np
import pytest
from viser import transforms as tf

from ghost_viz.framing import (
    Box,
    auto_gap,
    box_of,
    fit_camera,
    look_rotation,
    oblique_direction,
    project_ndc,
    side_by_side,
)


def _box(x0: float, x1: float) -> Box:
    return Box(np.array([x0, -0.2, 0.5]), np.array([x1, 0.3, 1.5]))


def test_boxes_stand_in_a_row_a_gap_apart_centred_on_zero():
    boxes = {"raw": _box(-0.1, 0.1), "ghost": _box(-0.4, 0.6), "gt": _box(0.2, 0.3)}  # widths 0.2, 1.0, 0.1
    offsets = side_by_side(boxes, gap=0.05)
    placed = [boxes[n].shifted(offsets[n]) for n in boxes]
    for left, right in zip(placed, placed[1:]):
        assert right.lo[0] - left.hi[0] == pytest.approx(0.05)
    assert placed[0].lo[0] == pytest.approx(-placed[-1].hi[0])
    assert auto_gap(boxes) == pytest.approx(0.2)


def test_a_box_holds_the_bulk_of_a_cloud_not_its_flying_pixels():
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, (10_000, 3))
    points[:10] = 50.0  # a few flying pixels
    points[10] = np.nan
    box = box_of(points)
    assert np.all(box.hi < 1.01) and np.all(box.lo > -1.01)
    assert box_of(np.full((3, 3), np.nan)) is None


@pytest.mark.parametrize("aspect", [0.75, 1.5, 2.4])
def test_a_fitted_camera_shows_every_point_and_wastes_little(aspect):
    rng = np.random.default_rng(1)
    points = rng.normal(size=(500, 3)) * np.array([1.0, 0.3, 0.5]) + np.array([2.0, 0.0, 1.5])
    fov = math.radians(50)
    pose = fit_camera(points, direction=oblique_direction(), fov_y=fov, aspect=aspect, margin=0.9)
    ndc = project_ndc(points, pose, fov_y=fov, aspect=aspect)
    assert np.all(ndc[:, 2] > 0)  # every point in front of the camera
    assert np.abs(ndc[:, :2]).max() == pytest.approx(0.9, abs=1e-6)  # inside the margin, and touching it
    for axis in (0, 1):  # and centred: perspective does not push the image to one side
        assert abs(ndc[:, axis].max() + ndc[:, axis].min()) < 0.05
    forward = pose.look_at - pose.position
    tilt = math.degrees(math.acos(forward[2] / np.linalg.norm(forward)))
    assert tilt > 20  # oblique: the clouds read as surfaces, not as flat photos
    assert forward[1] > 0  # from above (y is down)


def test_rotations_keep_the_scene_up_and_match_viser():
    for direction in (oblique_direction(), np.array([0.0, 0.0, 1.0]), np.array([0.3, -0.2, 0.9])):
        R = look_rotation(direction)
        assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
        assert R[1, 1] > 0  # the camera's down axis points down the scene's y: -y stays up
        assert np.allclose(R[:, 2], direction / np.linalg.norm(direction))
    pose = fit_camera(np.eye(3), direction=oblique_direction(), fov_y=1.0, aspect=1.0)
    assert np.allclose(tf.SO3(pose.wxyz).as_matrix(), pose.rotation)
