"""Every metric against values worked out by hand on tiny arrays, empty regions included."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ghost import geometry, metrics


def rotated_about_x(degrees: float) -> list[float]:
    """(0, 0, -1) rotated by ``degrees`` about the x axis."""
    a = math.radians(degrees)
    return [0.0, math.sin(a), -math.cos(a)]


# --- depth ------------------------------------------------------------------------------------


def test_depth_metrics_by_hand():
    # Four scored pixels with gt 1 and ratios 1, 1.02, 1.2, 2; one with invalid gt and one outside
    # the mask, both wildly wrong, must not count.
    pred = np.array([[1.0, 1.02, 1 / 1.2], [2.0, 9.0, 9.0]])
    gt = np.array([[1.0, 1.0, 1.0], [1.0, 0.0, 1.0]])
    mask = np.array([[True, True, True], [True, True, False]])
    m = metrics.depth_metrics(pred, gt, mask)
    errors = np.array([0, 0.02, 1 - 1 / 1.2, 1])
    assert list(m) == list(metrics.DEPTH_KEYS)
    assert m["mae"] == pytest.approx(errors.mean())  # 0.296667
    assert m["rmse"] == pytest.approx(math.sqrt((errors**2).mean()))  # 0.506995
    assert m["rel"] == pytest.approx(errors.mean())  # gt = 1
    assert m["delta_1.01"] == 0.25  # only ratio 1
    assert m["delta_1.03"] == m["delta_1.05"] == m["delta_1.10"] == 0.5  # 1, 1.02
    assert m["delta_1.25"] == 0.75  # 1, 1.02, 1.2


def test_depth_rel_divides_by_gt_and_missing_prediction_counts():
    m = metrics.depth_metrics(np.array([[3.0, 0.0]]), np.array([[2.0, 4.0]]), np.ones((1, 2), bool))
    assert m["rel"] == pytest.approx((1 / 2 + 4 / 4) / 2)  # the hole costs its whole depth
    assert m["mae"] == pytest.approx(2.5)
    assert m["delta_1.25"] == 0.0  # 1.5 and a hole both fail


def test_depth_metrics_empty_region_is_nan_not_zero():
    m = metrics.depth_metrics(np.ones((2, 2)), np.ones((2, 2)), np.zeros((2, 2), bool))
    assert all(math.isnan(v) for v in m.values())
    m = metrics.depth_metrics(np.ones((2, 2)), np.zeros((2, 2)), np.ones((2, 2), bool))  # no valid gt
    assert all(math.isnan(v) for v in m.values())
    with pytest.raises(ValueError, match="mask"):
        metrics.depth_metrics(np.ones((2, 2)), np.ones((2, 2)), np.ones((3, 2), bool))


# --- normals ----------------------------------------------------------------------------------


def test_normal_metrics_by_hand():
    gt = np.broadcast_to([0.0, 0.0, -1.0], (1, 7, 3)).copy()
    gt[0, 6] = 0  # invalid gt: not scored
    pred = np.array(
        [[rotated_about_x(0), rotated_about_x(10), rotated_about_x(20), rotated_about_x(45),
          [0, 0, 1],  # flipped: unoriented, so 0 degrees
          [0, 0, 0],  # no prediction: 90 degrees
          [1, 0, 0]]]
    )  # fmt: skip
    pred[0, 1] *= 3  # the length of a predicted normal does not matter
    m = metrics.normal_metrics(pred, gt, np.ones((1, 7), bool))
    angles = np.array([0, 10, 20, 45, 0, 90])
    assert list(m) == list(metrics.NORMAL_KEYS)
    assert m["mean"] == pytest.approx(27.5)
    assert m["median"] == pytest.approx(15.0)
    assert m["rmse"] == pytest.approx(math.sqrt((angles**2).mean()))  # 42.08
    assert m["within_11.25"] == pytest.approx(50.0)
    assert m["within_22.5"] == pytest.approx(400 / 6)
    assert m["within_30"] == pytest.approx(400 / 6)


def test_normal_metrics_empty_region_is_nan():
    m = metrics.normal_metrics(np.ones((2, 2, 3)), np.zeros((2, 2, 3)), np.ones((2, 2), bool))
    assert all(math.isnan(v) for v in m.values())


def test_normals_from_depth_protocol():
    K = geometry.intrinsics_from_fov(20, 16, 1.0)
    depth = np.full((16, 20), 0.7, np.float32)  # a wall facing the camera
    gt = np.broadcast_to([0.0, 0.0, 1.0], (16, 20, 3))  # stored with the other orientation
    m = metrics.normal_metrics_from_depth(depth, K, gt, np.ones((16, 20), bool), baseline=2)
    assert m["mean"] == pytest.approx(0, abs=1e-3) and m["within_11.25"] == 100


# --- segmentation -----------------------------------------------------------------------------


def test_iou_and_miou_by_hand():
    pred = np.array([1, 1, 0, 0, 0], bool)
    gt = np.array([0, 1, 1, 0, 0], bool)
    assert metrics.mask_iou(pred, gt) == pytest.approx(1 / 3)
    assert metrics.miou(pred, gt) == pytest.approx((1 / 3 + 2 / 4) / 2)  # background: 2 of 4
    empty = np.zeros(5, bool)
    assert math.isnan(metrics.mask_iou(empty, empty))
    assert metrics.miou(empty, empty) == 1.0  # only the background class is present
    assert math.isnan(metrics.miou(np.zeros(0, bool), np.zeros(0, bool)))


def test_mask_precision_and_recall_by_hand():
    pred = np.array([1, 1, 1, 0, 0], bool)
    gt = np.array([0, 1, 1, 1, 1], bool)
    assert metrics.mask_precision_recall(pred, gt) == pytest.approx((2 / 3, 2 / 4))
    precision, recall = metrics.mask_precision_recall(np.zeros(5, bool), gt)
    assert math.isnan(precision) and recall == 0.0  # nothing found: precision undefined
    precision, recall = metrics.mask_precision_recall(pred, np.zeros(5, bool))
    assert precision == 0.0 and math.isnan(recall)  # no glass: recall undefined
    with pytest.raises(ValueError, match="differ in shape"):
        metrics.mask_precision_recall(pred, gt[:4])


def test_mask_error_breakdown_by_hand():
    """One glass object found with a blob joined to it, a false blob apart, a second object missed."""
    gt = np.zeros((10, 10), bool)
    gt[1:4, 1:4] = True  # found
    gt[7:9, 7:9] = True  # missed
    pred = np.zeros_like(gt)
    pred[1:4, 1:5] = True  # the found object plus a joined column: an outline error, kept by both
    pred[6:8, 1:3] = True  # touches no glass
    breakdown = metrics.mask_error_breakdown(pred, gt)
    joined = pred.copy()
    joined[6:8, 1:3] = False
    assert breakdown["miou_without_false_blobs"] == pytest.approx(metrics.miou(joined, gt))
    assert breakdown["miou_with_missed_objects"] == pytest.approx(metrics.miou(pred | (gt & (np.arange(10) >= 7)), gt))
    assert metrics.miou(pred, gt) < breakdown["miou_without_false_blobs"] < 1
    # a perfect mask has nothing to remove or add; no glass and no prediction is a perfect background
    assert metrics.mask_error_breakdown(gt, gt) == {"miou_without_false_blobs": 1.0, "miou_with_missed_objects": 1.0}
    empty = np.zeros_like(gt)
    assert metrics.mask_error_breakdown(empty, empty)["miou_with_missed_objects"] == 1.0
    assert metrics.mask_error_breakdown(pred, empty)["miou_without_false_blobs"] == 1.0  # every blob is false


# --- reconstruction ---------------------------------------------------------------------------


def test_reconstruction_metrics_by_hand():
    gt = np.array([[0, 0, 0], [1, 0, 0]], float)
    pred = np.array([[0, 0, 0.1], [1, 0, 0], [3, 0, 0]], float)
    z, y = [0, 0, 1], [0, 1, 0]
    m = metrics.reconstruction_metrics(
        pred, gt, threshold=0.5, pred_normals=np.array([z, z, z]), gt_normals=np.array([z, y])
    )
    assert m["acc"] == pytest.approx((0.1 + 0 + 2) / 3)  # 0.7: prediction -> gt
    assert m["comp"] == pytest.approx((0.1 + 0) / 2)  # 0.05: gt -> prediction
    assert m["cd"] == pytest.approx(0.375)
    assert m["fscore"] == pytest.approx(100 * 2 * (2 / 3) * 1 / (2 / 3 + 1))  # P = 2/3, R = 1: 80
    assert m["nd"] == pytest.approx(((0 + 90 + 90) / 3 + (0 + 90) / 2) / 2)  # 52.5 degrees
    scaled = metrics.paper_scale(m)
    assert scaled["acc"] == pytest.approx(70) and scaled["nd"] == pytest.approx(5.25)
    assert scaled["fscore"] == m["fscore"]  # already in percent


def test_reconstruction_of_identical_planes_and_empty_clouds():
    u, v = np.meshgrid(np.linspace(0, 0.1, 10), np.linspace(0, 0.1, 10))
    plane = np.stack([u.ravel(), v.ravel(), np.full(100, 0.5)], -1)
    m = metrics.reconstruction_metrics(plane, plane, threshold=0.001)
    assert m["acc"] == m["comp"] == m["cd"] == 0 and m["fscore"] == 100
    assert m["nd"] == pytest.approx(0, abs=1e-3)  # PCA normals of the same plane
    m = metrics.reconstruction_metrics(np.zeros((0, 3)), plane)
    assert all(math.isnan(v) for v in m.values())
