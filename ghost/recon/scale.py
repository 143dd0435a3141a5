"""Each view's depth scale from the known poses: a photometric sweep over one factor per view.

A monocular metric depth model gets each view's scale wrong, and differently for each view (mono-lite
on rendered sequences: from 0.7 to 1.35 of the truth within one scene). Fused at the true poses, such
views disagree by centimetres and the TSDF cancels their surfaces. The poses fix it. Scaling view i's
depth by a factor f moves its points along their rays. Only near the true f do the points land, in the
neighbouring views, on pixels of the same colour, because the poses' baselines are metric. So for every
factor on a coarse log grid, the sweep projects view i's points into its neighbours and scores the
mean truncated colour difference; a fine grid around the best factor, refined by a parabola, gives
the view's scale.

This is plane-sweep stereo with one unknown per view instead of one per pixel, so it needs no feature
matches and works on the weak texture of small views. Glass breaks photometric consistency, but it is
a small part of a view, and the truncation caps what each of its pixels costs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ghost import geometry

ROW = 1024


@dataclass(frozen=True)
class ScaleSweep:
    """The sweep's settings.

    low, high, steps: the coarse grid of factors, log-spaced (0.5 to 2 in 19 steps: 8 % apart).
    fine_steps: the fine grid across the best coarse factor's two neighbours (9 steps: 2 % apart).
    neighbours: the views on each side, in sequence order, that view i is compared with.
    stride: every stride-th pixel of view i takes part (the cost is a mean over thousands of pixels).
    truncation: a pixel's colour difference (mean over RGB, 0-1 scale) counts at most this much; a
        point that leaves a neighbour's view counts this much too, so that no factor wins by pushing
        points out of sight.
    blur: the Gaussian (pixels) both images get first, so that the cost varies smoothly with f.
    """

    low: float = 0.5
    high: float = 2.0
    steps: int = 19
    fine_steps: int = 9
    neighbours: int = 2
    stride: int = 3
    truncation: float = 0.1
    blur: float = 1.0

    @property
    def factors(self) -> np.ndarray:
        return np.exp(np.linspace(np.log(self.low), np.log(self.high), self.steps))

    def fine_factors(self, best: int) -> np.ndarray:
        """The fine grid between the coarse factors either side of coarse factor ``best``."""
        logs = np.log(self.factors)
        low, high = logs[max(best - 1, 0)], logs[min(best + 1, self.steps - 1)]
        return np.exp(np.linspace(low, high, self.fine_steps))


def sweep_scales(
    views: Sequence[np.ndarray],
    depths: Sequence[np.ndarray],
    K: np.ndarray,
    poses: np.ndarray,
    sweep: ScaleSweep | None = None,
) -> np.ndarray:
    """(N,) the factor that makes each view's depth agree, in colour, with its neighbours at ``poses``."""
    import cv2

    sweep = sweep or ScaleSweep()
    images = [cv2.GaussianBlur(np.asarray(v, np.float32), (0, 0), sweep.blur) for v in views]
    out = np.ones(len(views))
    for i, depth in enumerate(depths):
        points = geometry.backproject(depth, K[i])[:: sweep.stride, :: sweep.stride].reshape(-1, 3)
        colours = images[i][:: sweep.stride, :: sweep.stride].reshape(-1, 3)
        seen = points[:, 2] > 0
        points, colours = points[seen].astype(np.float64), colours[seen]
        others = [j for j in range(i - sweep.neighbours, i + sweep.neighbours + 1) if j != i and 0 <= j < len(views)]
        if len(points) == 0 or not others:
            continue

        view = (points, colours, poses[i], others)
        coarse = _costs(sweep.factors, view, images, K, poses, sweep)
        if np.ptp(coarse) == 0:  # no factor puts a point in sight of a neighbour: the depth model's scale stays
            continue
        best = int(np.argmin(coarse))
        fine = sweep.fine_factors(best)
        out[i] = _refined_minimum(_costs(fine, view, images, K, poses, sweep), fine)
    return out


def _costs(factors: np.ndarray, view: tuple, images, K, poses, sweep: ScaleSweep) -> np.ndarray:
    """The cost of each factor for one view: (its camera points, their colours, its pose, its neighbours).

    A factor's cost is the mean, over its points and the neighbours, of the truncated colour difference
    between a point and the neighbour's pixel it lands on; a point out of the neighbour's sight costs the
    truncation. All factors are scored at once. View i's point p scaled by f lands in view j at
    K_j (R_ji f p + t_ji) = f a + b, with a = K_j R_ji p and b = K_j t_ji, so each factor costs one
    multiply-add per point instead of a rigid transform.
    """
    points, colours, pose, others = view
    f = factors.astype(np.float32)[:, None]  # (F, 1)
    cost = np.zeros((len(factors), len(points)), np.float32)
    for j in others:
        h, w = images[j].shape[:2]
        relative = poses[j] @ geometry.invert_rigid(pose[None])[0]  # view i's camera to view j's
        a = (points @ (K[j] @ relative[:3, :3]).T).astype(np.float32)  # (P, 3)
        b = (K[j] @ relative[:3, 3]).astype(np.float32)  # (3,)
        z = f * a[:, 2] + b[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = (f * a[:, 0] + b[0]) / z, (f * a[:, 1] + b[1]) / z
        inside = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
        difference = np.full(inside.shape, sweep.truncation, np.float32)
        if inside.any():
            sampled = _bilinear(images[j], np.stack([u[inside], v[inside]], axis=1))
            seen = np.broadcast_to(colours, (len(factors), *colours.shape))[inside]
            gap = np.abs(sampled - seen)
            difference[inside] = np.minimum((gap[:, 0] + gap[:, 1] + gap[:, 2]) / 3, sweep.truncation)
        cost += difference
    return cost.sum(axis=1, dtype=np.float64) / (len(others) * len(points))


def _bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(M, 3) colours of ``image`` at the pixels ``uv`` (M, 2), all inside it, interpolated bilinearly.

    cv2.remap does it, but takes maps of fewer than 32767 rows: the points go in as rows of ``ROW``.
    """
    import cv2

    count = len(uv)
    maps = np.zeros((-(-count // ROW) * ROW, 2), np.float32)
    maps[:count] = uv
    maps = maps.reshape(-1, ROW, 2)
    return cv2.remap(image, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR).reshape(-1, 3)[:count]


def _refined_minimum(costs: np.ndarray, factors: np.ndarray) -> float:
    """The factor at the parabola's vertex through the lowest cost and its two neighbours (log scale)."""
    k = int(np.argmin(costs))
    offset = 0.0
    if 0 < k < len(costs) - 1:
        a, b, c = costs[k - 1 : k + 2]
        curvature = a - 2 * b + c
        offset = 0.5 * (a - c) / curvature if curvature > 0 else 0.0
    logs = np.log(factors)
    return float(np.exp(logs[k] + offset * (logs[1] - logs[0])))
