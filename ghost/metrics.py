"""The paper's metrics (Sec. 4, Tables 1-6) as pure NumPy functions, named as in its tables.

Choices the paper leaves open, made once here:

* Every metric is computed inside the ground-truth transparent-object mask, over the pixels where
  the ground truth is valid (depth > 0, normal non-zero). A region with no such pixel gives NaN for
  every key, never 0, and a frame with NaN is dropped from a mean by the caller (``numpy.nanmean``).
* A missing prediction inside the region is scored, not dropped: depth <= 0 or non-finite counts as
  depth 0 (its error is the whole gt depth and it fails every delta); a zero normal counts as 90 degrees.
* Depth: RMSE and MAE in metres; REL = mean |pred - gt| / gt; delta_t = fraction of pixels with
  max(pred / gt, gt / pred) < t (a fraction, as in Table 2).
* Normals are unoriented (as the paper evaluates them): the angle is arccos |n_pred . n_gt|, in
  [0, 90] degrees; mean, median and RMSE in degrees, within_t in percent (as in Table 2).
* Reconstruction: SI units (metres, degrees), F-score in percent. The paper's Table 4 shows
  Acc, Comp and CD x 100 and ND / 10: ``paper_scale`` converts.
"""

from __future__ import annotations

import numpy as np

from ghost import geometry

DEPTH_THRESHOLDS = (1.01, 1.03, 1.05, 1.10, 1.25)
DEPTH_KEYS = ("rmse", "rel", "mae") + tuple(f"delta_{t:.2f}" for t in DEPTH_THRESHOLDS)
NORMAL_THRESHOLDS = (11.25, 22.5, 30.0)
NORMAL_KEYS = ("mean", "median", "rmse", "within_11.25", "within_22.5", "within_30")
RECONSTRUCTION_KEYS = ("acc", "comp", "cd", "nd", "fscore")


def _region(mask: np.ndarray, shape: tuple[int, ...], valid_gt: np.ndarray) -> np.ndarray:
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != shape:
        raise ValueError(f"mask has shape {mask.shape}, the maps are {shape}")
    return mask & valid_gt


def depth_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """RMSE, REL, MAE and delta_{1.01,1.03,1.05,1.10,1.25} of depth (H, W) inside ``mask`` (H, W).

    Keys: ``rmse``, ``rel``, ``mae``, ``delta_1.01`` ... ``delta_1.25`` (see the module docstring).
    """
    pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 2:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} must be the same (H, W)")
    region = _region(mask, gt.shape, np.isfinite(gt) & (gt > 0))
    if not region.any():
        return dict.fromkeys(DEPTH_KEYS, float("nan"))
    p, g = pred[region], gt[region]
    p = np.where(np.isfinite(p) & (p > 0), p, 0.0)
    error = np.abs(p - g)
    with np.errstate(divide="ignore"):
        ratio = np.where(p > 0, np.maximum(p / g, g / p), np.inf)
    out = {"rmse": np.sqrt(np.mean(error**2)), "rel": np.mean(error / g), "mae": np.mean(error)}
    out.update({f"delta_{t:.2f}": np.mean(ratio < t) for t in DEPTH_THRESHOLDS})
    return {k: float(v) for k, v in out.items()}


def normal_angles(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Unoriented angle in degrees (H, W) between normal maps (H, W, 3); 90 where pred is zero."""
    pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    pred_norm = np.linalg.norm(pred, axis=-1)
    gt_norm = np.linalg.norm(gt, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.abs(np.sum(pred * gt, axis=-1)) / (pred_norm * gt_norm)
    cos = np.where(np.isfinite(cos), np.clip(cos, 0.0, 1.0), 0.0)
    return np.degrees(np.arccos(cos))


def normal_metrics(pred_normals: np.ndarray, gt_normals: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """Angular error of normal maps (H, W, 3) inside ``mask`` (H, W), normals unoriented.

    Keys: ``mean``, ``median``, ``rmse`` (degrees), ``within_11.25``, ``within_22.5``, ``within_30`` (percent).
    """
    pred, gt = np.asarray(pred_normals), np.asarray(gt_normals)
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[2] != 3:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} must be the same (H, W, 3)")
    gt_norm = np.linalg.norm(gt, axis=-1)
    region = _region(mask, gt.shape[:2], np.isfinite(gt_norm) & (gt_norm > 0))
    if not region.any():
        return dict.fromkeys(NORMAL_KEYS, float("nan"))
    angles = normal_angles(pred, gt)[region]
    out = {"mean": np.mean(angles), "median": np.median(angles), "rmse": np.sqrt(np.mean(angles**2))}
    out.update({f"within_{t:g}": 100.0 * np.mean(angles < t) for t in NORMAL_THRESHOLDS})
    return {k: float(v) for k, v in out.items()}


def normal_metrics_from_depth(
    depth: np.ndarray, K: np.ndarray, gt_normals: np.ndarray, mask: np.ndarray, *, baseline: int = 1
) -> dict[str, float]:
    """The paper's protocol: normals of the point cloud back-projected from ``depth`` via ``K``,
    scored against ``gt_normals`` with ``normal_metrics`` (see ``geometry.normals_from_depth``)."""
    return normal_metrics(geometry.normals_from_depth(depth, K, baseline=baseline), gt_normals, mask)


def _bool_masks(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two masks as bool arrays of one shape (a clear error where the shapes differ)."""
    pred, gt = np.asarray(pred, dtype=bool), np.asarray(gt, dtype=bool)
    if pred.shape != gt.shape:
        raise ValueError(f"masks differ in shape: {pred.shape} vs {gt.shape}")
    return pred, gt


def mask_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """|pred & gt| / |pred | gt| of two bool masks (H, W); NaN when both are empty."""
    pred, gt = _bool_masks(pred, gt)
    union = np.count_nonzero(pred | gt)
    return float(np.count_nonzero(pred & gt) / union) if union else float("nan")


def mask_precision_recall(pred: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """|pred & gt| / |pred| and |pred & gt| / |gt| of two bool masks (H, W): how much of what was
    found is glass, and how much of the glass was found. Each is NaN when its denominator is empty."""
    pred, gt = _bool_masks(pred, gt)
    hits = np.count_nonzero(pred & gt)
    found, present = np.count_nonzero(pred), np.count_nonzero(gt)
    return (hits / found if found else float("nan")), (hits / present if present else float("nan"))


def miou(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean IoU over the two classes, transparent object and background (Table 1's mIoU).

    A class absent from both masks is left out of the mean; NaN for empty arrays.
    """
    pred, gt = np.asarray(pred, dtype=bool), np.asarray(gt, dtype=bool)
    ious = [v for v in (mask_iou(pred, gt), mask_iou(~pred, ~gt)) if not np.isnan(v)]
    return float(np.mean(ious)) if ious else float("nan")


def mask_error_breakdown(pred: np.ndarray, gt: np.ndarray, *, missed_cover: float = 0.1) -> dict[str, float]:
    """Where a predicted mask's errors lie: the mIoU it would reach with one kind of error removed.

    * ``miou_without_false_blobs``: every predicted blob (4-connected component) that touches no
      true pixel is erased: what telling glass from glass-shaped things would be worth.
    * ``miou_with_missed_objects``: every true object (component of ``gt``) of which the prediction
      covers less than ``missed_cover`` is added: what finding every object would be worth.

    What both leave below 1 lies at found objects: their outline, blobs joined to them, parts missed.
    """
    from scipy import ndimage

    pred, gt = _bool_masks(pred, gt)
    blobs, count = ndimage.label(pred)
    touches_glass = np.zeros(count + 1, dtype=bool)
    touches_glass[np.unique(blobs[gt])] = True
    without_false_blobs = pred & touches_glass[blobs]
    objects, count = ndimage.label(gt)
    covered = ndimage.mean(pred, objects, index=np.arange(1, count + 1)) if count else np.zeros(0)
    missed = np.concatenate([[False], np.asarray(covered) < missed_cover])
    return {
        "miou_without_false_blobs": miou(without_false_blobs, gt),
        "miou_with_missed_objects": miou(pred | missed[objects], gt),
    }


def reconstruction_metrics(
    pred_points: np.ndarray,
    gt_points: np.ndarray,
    *,
    threshold: float = 0.01,
    pred_normals: np.ndarray | None = None,
    gt_normals: np.ndarray | None = None,
    k_normals: int = 16,
) -> dict[str, float]:
    """Accuracy, completeness, Chamfer, normal distance and F-score between point clouds (N, 3), (M, 3).

    acc = mean distance from each predicted point to its nearest gt point (metres); comp = the same
    from gt to prediction; cd = (acc + comp) / 2 (matches Table 4's rows); nd = mean unoriented angle
    (degrees) between a point's normal and its nearest neighbour's in the other cloud, averaged over
    both directions; fscore = 100 * 2 P R / (P + R) with precision P and recall R the fractions of
    points within ``threshold`` metres of the other cloud. Normals not given are estimated by PCA
    over ``k_normals`` neighbours. Either cloud empty: every key is NaN.
    """
    from scipy.spatial import cKDTree

    pred = np.asarray(pred_points, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
    if len(pred) == 0 or len(gt) == 0:
        return dict.fromkeys(RECONSTRUCTION_KEYS, float("nan"))
    to_gt, nearest_gt = cKDTree(gt).query(pred)
    to_pred, nearest_pred = cKDTree(pred).query(gt)
    precision, recall = np.mean(to_gt < threshold), np.mean(to_pred < threshold)
    fscore = 0.0 if precision + recall == 0 else 200.0 * precision * recall / (precision + recall)
    n_pred = geometry.point_normals(pred, k_normals) if pred_normals is None else np.reshape(pred_normals, (-1, 3))
    n_gt = geometry.point_normals(gt, k_normals) if gt_normals is None else np.reshape(gt_normals, (-1, 3))
    nd = 0.5 * (np.mean(normal_angles(n_pred, n_gt[nearest_gt])) + np.mean(normal_angles(n_gt, n_pred[nearest_pred])))
    acc, comp = np.mean(to_gt), np.mean(to_pred)
    out = {"acc": acc, "comp": comp, "cd": (acc + comp) / 2, "nd": nd, "fscore": fscore}
    return {k: float(v) for k, v in out.items()}


def paper_scale(metrics: dict[str, float]) -> dict[str, float]:
    """Reconstruction metrics as printed in the paper's Tables 4 and 6: Acc, Comp, CD x 100, ND / 10."""
    factors = {"acc": 100.0, "comp": 100.0, "cd": 100.0, "nd": 0.1}
    return {k: v * factors.get(k, 1.0) for k, v in metrics.items()}
