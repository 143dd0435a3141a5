"""Geometry against hand-computed values, round trips and known planes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ghost import geometry

K_SMALL = geometry.intrinsics_matrix(2.0, 4.0, 1.0, 0.0)


def plane_depth(normal: np.ndarray, offset: float, K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """z-depth of the plane n . P = offset seen through K: along the ray r (z = 1), t = offset / (n . r)."""
    h, w = size
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    return (offset / (rays @ normal)).astype(np.float32)


def test_intrinsics_from_fov():
    K = geometry.intrinsics_from_fov(640, 480, math.radians(90))
    np.testing.assert_allclose(K, [[320, 0, 319.5], [0, 320, 239.5], [0, 0, 1]])
    K = geometry.intrinsics_from_fov(640, 480, math.radians(90), 2 * math.atan(0.5))
    assert K[1, 1] == pytest.approx(480)


def test_intrinsics_from_yaml(cleargrasp_real_dir, tmp_path):
    path = cleargrasp_real_dir / "camera_intrinsics.yaml"
    np.testing.assert_allclose(geometry.intrinsics_from_yaml(path), [[921, 0, 642], [0, 921, 359], [0, 0, 1]])
    half = geometry.intrinsics_from_yaml(path, image_size=(360, 640))
    np.testing.assert_allclose(half, [[460.5, 0, 320.75], [0, 460.5, 179.25], [0, 0, 1]])
    (tmp_path / "bad.yaml").write_text("fx: 1\n")
    with pytest.raises(ValueError, match="bad.yaml"):
        geometry.intrinsics_from_yaml(tmp_path / "bad.yaml")


def test_scale_crop_flip_intrinsics():
    K = geometry.intrinsics_matrix(4.0, 4.0, 1.5, 1.5)  # a 4x4 image, centre (1.5, 1.5)
    np.testing.assert_allclose(geometry.scale_intrinsics(K, 0.5, 0.5), geometry.intrinsics_matrix(2, 2, 0.5, 0.5))
    np.testing.assert_allclose(geometry.crop_intrinsics(K, 1, 1), geometry.intrinsics_matrix(4, 4, 0.5, 0.5))
    flipped = geometry.flip_intrinsics(geometry.intrinsics_matrix(4, 4, 1.0, 1.5), 4)
    assert flipped[0, 2] == 2.0


def test_backproject_by_hand():
    depth = np.zeros((2, 4), np.float32)
    depth[1, 3] = 2.0  # pixel u = 3, v = 1
    points = geometry.backproject(depth, K_SMALL)
    assert points.shape == (2, 4, 3) and points.dtype == np.float32
    np.testing.assert_allclose(points[1, 3], [(3 - 1) * 2 / 2, (1 - 0) * 2 / 4, 2])
    assert not points[0].any()  # invalid depth gives the origin


def test_project_backproject_round_trip():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.2, 3.0, (6, 7)).astype(np.float32)
    K = geometry.intrinsics_from_fov(7, 6, 1.1)
    uv, z = geometry.project(geometry.backproject(depth, K), K)
    v, u = np.mgrid[0:6, 0:7]
    np.testing.assert_allclose(z, depth, rtol=1e-6)
    np.testing.assert_allclose(uv, np.stack([u, v], -1), atol=1e-4)
    uv, _ = geometry.project(np.zeros((1, 3)), K)
    assert np.isnan(uv).all()


def test_point_cloud_keeps_valid_pixels():
    depth = np.array([[1.0, 0.0], [2.0, np.nan]], np.float32)
    rgb = np.arange(12, dtype=np.float32).reshape(2, 2, 3)
    points, colors = geometry.point_cloud(depth, K_SMALL, rgb=rgb, mask=np.array([[True, True], [False, True]]))
    assert points.shape == (1, 3) and colors.tolist() == [[0, 1, 2]]


@pytest.mark.parametrize("baseline", [1, 3])
def test_normals_of_a_tilted_plane(baseline):
    K = geometry.intrinsics_from_fov(40, 30, 1.0)
    normal = np.array([0.0, -0.6, -0.8])  # a table seen from above: up (-y) and towards the camera
    depth = plane_depth(normal, -0.8, K, (30, 40))
    depth[10, 10] = 0  # a hole: its own normal is invalid, its neighbours fall back to one side
    normals = geometry.normals_from_depth(depth, K, baseline=baseline)
    valid = depth > 0
    np.testing.assert_allclose(normals[valid], np.broadcast_to(normal, (valid.sum(), 3)), atol=1e-5)
    assert not normals[10, 10].any()


def test_normals_of_a_fronto_parallel_plane_face_the_camera():
    normals = geometry.normals_from_depth(np.full((5, 6), 2.0, np.float32), K_SMALL)
    np.testing.assert_allclose(normals, np.broadcast_to([0, 0, -1], (5, 6, 3)), atol=1e-6)
    lonely = np.zeros((5, 6), np.float32)
    lonely[2, 2] = 1.0
    assert not geometry.normals_from_depth(lonely, K_SMALL).any()


def test_point_normals_of_a_plane():
    u, v = np.meshgrid(np.linspace(0, 1, 8), np.linspace(0, 1, 8))
    points = np.stack([u.ravel(), v.ravel(), 0.5 * u.ravel()], -1)
    normals = geometry.point_normals(points, k=8)
    expected = np.array([-0.5, 0, 1]) / math.sqrt(1.25)
    np.testing.assert_allclose(np.abs(normals @ expected), 1, atol=1e-6)


def test_align_recovers_scale_and_shift():
    rng = np.random.default_rng(1)
    gt = rng.uniform(0.4, 1.2, (8, 9)).astype(np.float32)
    pred = (gt - 0.3) / 2  # gt = 2 pred + 0.3
    pred[0, 0] = 0  # an invalid prediction stays 0
    valid = np.ones_like(gt, bool)
    for robust in (False, True):
        aligned, scale, shift = geometry.align_depth(pred, gt, valid, robust=robust)
        assert (scale, shift) == pytest.approx((2.0, 0.3), abs=1e-5)
        np.testing.assert_allclose(aligned[valid & (pred > 0)], gt[valid & (pred > 0)], atol=1e-5)
        assert aligned[0, 0] == 0
    aligned, scale, shift = geometry.align_depth(gt / 3, gt, valid, mode="scale")
    assert (scale, shift) == (pytest.approx(3.0), 0.0)


def test_align_scale_by_hand_and_robustness():
    pred = np.array([[1.0, 2.0, 1.0]])
    gt = np.array([[2.0, 3.0, 100.0]])
    _, scale, _ = geometry.align_depth(pred, gt, np.array([[True, True, False]]), mode="scale")
    assert scale == pytest.approx((1 * 2 + 2 * 3) / (1 + 4))  # sum(p g) / sum(p p) inside valid only
    pred = np.ones((1, 10))
    gt = np.full((1, 10), 2.0)
    gt[0, 0] = 50.0  # one outlier
    _, scale, _ = geometry.align_depth(pred, gt, np.ones_like(gt, bool), mode="scale", robust=True)
    assert scale == 2.0  # median(g / p) ignores it


def test_align_refuses_too_few_pixels():
    with pytest.raises(ValueError, match="valid pixels"):
        geometry.align_depth(np.ones((2, 2)), np.ones((2, 2)), np.zeros((2, 2), bool))
    with pytest.raises(ValueError, match="mode"):
        geometry.align_depth(np.ones((2, 2)), np.ones((2, 2)), np.ones((2, 2), bool), mode="affine")


def test_save_point_cloud_ply_and_glb(tmp_path):
    import trimesh

    points = np.array([[0, 0, 1], [0.1, 0.2, 1.5], [0, 0, 0]], np.float32)  # the last is an invalid pixel
    colors = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    ply = trimesh.load(geometry.save_point_cloud(tmp_path / "c.ply", points, colors))
    np.testing.assert_allclose(ply.vertices, points[:2], atol=1e-6)
    np.testing.assert_array_equal(ply.colors[:, :3], [[255, 0, 0], [0, 255, 0]])
    scene = trimesh.load(geometry.save_point_cloud(tmp_path / "c.glb", points, colors))
    (glb,) = scene.geometry.values()
    np.testing.assert_allclose(glb.vertices, points[:2] * [1, -1, -1], atol=1e-6)  # glTF is y up
    with pytest.raises(ValueError, match="xyz"):
        geometry.save_point_cloud(tmp_path / "c.xyz", points)


def _random_similarity(rng) -> geometry.Similarity:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))  # a rotation, not a reflection
    return geometry.Similarity(float(rng.uniform(0.3, 3.0)), q, rng.normal(size=3))


def test_umeyama_recovers_a_similarity_from_camera_centres():
    rng = np.random.default_rng(3)
    truth = _random_similarity(rng)
    centres = rng.normal(size=(6, 3))
    found = geometry.umeyama(centres, truth.apply(centres))
    assert found.scale == pytest.approx(truth.scale, rel=1e-9)
    assert np.allclose(found.rotation, truth.rotation, atol=1e-9)
    assert np.allclose(found.translation, truth.translation, atol=1e-9)
    mirrored = centres * np.array([1.0, 1.0, -1.0])  # no rotation maps these: the fit stays a rotation
    assert np.linalg.det(geometry.umeyama(centres, mirrored).rotation) == pytest.approx(1.0)
    assert np.allclose(geometry.Similarity.from_matrix(truth.matrix()).apply(centres), truth.apply(centres))
    with pytest.raises(ValueError, match="matching points"):
        geometry.umeyama(centres[:2], centres[:2])


def _scene_points(rng, n: int) -> np.ndarray:
    """Random samples of a ball on a table beside a box's top: a surface ICP can lock onto."""
    d = rng.normal(size=(n, 3))
    ball = np.array([0.0, 0.0, 0.8]) + 0.1 * d / np.linalg.norm(d, axis=1, keepdims=True)
    table = np.column_stack([rng.uniform(-0.3, 0.3, n), np.full(n, 0.1), rng.uniform(0.5, 1.1, n)])
    box = np.column_stack([rng.uniform(0.15, 0.25, n), rng.uniform(-0.1, 0.1, n), np.full(n, 0.7)])
    return np.concatenate([ball, table, box])


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))))


def test_icp_finishes_what_the_camera_centres_start():
    """A reconstruction in its own frame, sampled apart from the truth: camera centres 1 cm off put it
    near the truth, ICP brings it to the sampling's own Chamfer floor."""
    from ghost.metrics import reconstruction_metrics

    rng = np.random.default_rng(4)
    gt = _scene_points(rng, 3000)
    gt_centres = np.array([[-0.4, -0.3, 0.0], [0.4, -0.3, 0.0], [0.0, 0.4, 0.1], [0.0, 0.0, -0.2]])
    frame = _random_similarity(rng)
    points = frame.apply(_scene_points(rng, 3000))
    centres = frame.apply(gt_centres + rng.normal(scale=0.01, size=gt_centres.shape))
    truth = geometry.umeyama(frame.apply(gt), gt)  # the exact way back
    coarse = geometry.umeyama(centres, gt_centres)
    fine = geometry.align_reconstruction(points, gt, centres, gt_centres, icp_threshold=0.03, icp_scale=True)
    floor = reconstruction_metrics(_scene_points(rng, 3000), gt)["cd"]  # two samplings, perfectly aligned
    cd_coarse, cd_fine = (reconstruction_metrics(s.apply(points), gt)["cd"] for s in (coarse, fine))
    assert cd_fine < 1.05 * floor < 0.5 * cd_coarse
    assert _angle_deg(fine.rotation, truth.rotation) < min(0.5, _angle_deg(coarse.rotation, truth.rotation))
    assert fine.scale == pytest.approx(truth.scale, rel=0.01)
    rigid = geometry.align_reconstruction(points, gt, centres, gt_centres, icp_threshold=0.03)
    assert rigid.scale == pytest.approx(coarse.scale, rel=1e-9)  # the default keeps the cameras' scale
    assert reconstruction_metrics(rigid.apply(points), gt)["cd"] < 0.5 * cd_coarse


def test_a_35mm_equivalent_focal_length_gives_the_full_frames_diagonal_view():
    """18 mm on a 3:2 photo is 90 degrees across, as on 36x24 mm film, at any size or orientation."""
    from ghost.geometry import intrinsics_from_35mm

    for width, height in ((3000, 2000), (300, 200), (200, 300)):
        K = intrinsics_from_35mm(width, height, 18.0)
        assert K[0, 0] == K[1, 1]
        long_side = max(width, height)
        assert 2 * np.degrees(np.arctan(long_side / 2 / K[0, 0])) == pytest.approx(90.0)
        assert (K[0, 2], K[1, 2]) == ((width - 1) / 2, (height - 1) / 2)
