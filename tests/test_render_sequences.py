"""scripts/render_sequences.py on the real renderer: the command line writes every view of a scene in the
synth-v1 layout with cameras.json and objects.ply, and its poses, K and depth agree: each view's depth,
back-projected with its K and pose, lies on the glass meshes and the table, and lands inside the other
views' masks (tiny Mitsuba renders, scalar back end if no LLVM)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from ghost import geometry
from ghost.data.cleargrasp import intrinsics_from_json
from ghost.data.io import read_depth, read_mask
from ghost.data.synth import SynthV1

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
SCRIPT = SCRIPTS / "render_sequences.py"
ASSET = Path(__file__).resolve().parents[1] / "assets" / "sequences" / "scene-000"
WIDTH, HEIGHT, VIEWS, ARC = 64, 48, 3, 100.0
FOLDERS = {
    "rgb-imgs": "rgb.jpg",
    "background-imgs": "background.jpg",
    "opaque-rgb-imgs": "opaque-rgb.jpg",
    "segmentation-masks": "segmentation-mask.png",
    "depth-imgs-rectified": "depth-rectified.exr",
    "background-depth-imgs": "background-depth.exr",
    "camera-normals": "cameraNormals.exr",
    "json-files": "masks.json",
}


@pytest.fixture(scope="module")
def scene(shared_renderer, tmp_path_factory) -> Path:
    """One orbit of 3 views (seed 1, scene 2: 500+ glass pixels in each), rendered by the command line."""
    out = tmp_path_factory.mktemp("sequences")
    args = ["--out", str(out), "--views", str(VIEWS), "--seed", "1", "--start", "2", "--arc", str(ARC)]
    size = ["--width", str(WIDTH), "--height", str(HEIGHT), "--spp", "2"]
    run = subprocess.run(
        [sys.executable, str(SCRIPT), "--renderer", str(shared_renderer), *args, *size],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.count("s/view") == VIEWS
    assert sorted(p.name for p in out.iterdir()) == ["scene-002"]  # named from --start
    return out / "scene-002"


def load_views(scene: Path) -> list[dict]:
    """Per view: K, camera-to-world, mask, depth and the depth's points in the world frame."""
    out = []
    for view in json.loads((scene / "cameras.json").read_text())["views"]:
        name = view["name"]
        depth = read_depth(scene / "depth-imgs-rectified" / f"{name}-depth-rectified.exr")
        K, camera_to_world = np.array(view["K"]), np.linalg.inv(np.array(view["world_to_camera"]))
        points = geometry.backproject(depth, K).astype(np.float64) @ camera_to_world[:3, :3].T + camera_to_world[:3, 3]
        mask = read_mask(scene / "segmentation-masks" / f"{name}-segmentation-mask.png")
        out.append({"K": K, "camera_to_world": camera_to_world, "depth": depth, "mask": mask, "points": points})
    return out


@pytest.fixture(scope="module")
def views(scene) -> list[dict]:
    return load_views(scene)


def distance_to_mesh(mesh: trimesh.Trimesh, points: np.ndarray, spacing: float = 1e-3, k: int = 8) -> np.ndarray:
    """Exact point-to-triangle distances, to the best of the faces under the k nearest of a dense surface
    sample (trimesh's own closest_point needs rtree, which the project does not install)."""
    samples, faces = trimesh.sample.sample_surface(mesh, int(mesh.area / spacing**2) + 1000, seed=0)
    _, nearest = cKDTree(samples).query(points, k=k)
    repeated = np.repeat(points, k, axis=0)
    closest = trimesh.triangles.closest_point(mesh.triangles[faces[nearest].reshape(-1)], repeated)
    return np.linalg.norm(closest - repeated, axis=1).reshape(-1, k).min(1)


def test_the_command_line_writes_every_view_in_the_synth_v1_layout(scene):
    for folder, suffix in FOLDERS.items():
        assert sorted(p.name for p in (scene / folder).iterdir()) == [f"{i:09d}-{suffix}" for i in range(VIEWS)]
    cameras = json.loads((scene / "cameras.json").read_text())
    assert cameras["convention"].startswith("OpenCV: x right, y down, z forward")
    assert cameras["path"] == "orbit" and cameras["generator"]["seed"] == 1 and cameras["generator"]["spp"] == 2
    assert [v["name"] for v in cameras["views"]] == [f"{i:09d}" for i in range(VIEWS)]
    frames = SynthV1(scene)  # the per-frame reader sees the same K as cameras.json
    assert len(frames) == VIEWS
    for view, frame in zip(cameras["views"], frames):
        K = intrinsics_from_json(scene / "json-files" / f"{view['name']}-masks.json", (HEIGHT, WIDTH))
        np.testing.assert_allclose(view["K"], K, atol=1e-9)
        np.testing.assert_allclose(frame.K, K, atol=1e-9)
        assert frame.rgb.shape[:2] == (HEIGHT, WIDTH) and frame.mask.sum() > 100
        world_to_camera = np.array(view["world_to_camera"])
        np.testing.assert_allclose(world_to_camera[:3, :3] @ world_to_camera[:3, :3].T, np.eye(3), atol=1e-9)
        assert np.linalg.det(world_to_camera[:3, :3]) == pytest.approx(1.0)  # a rotation, not a mirror
    objects = trimesh.load(scene / "objects.ply", force="mesh")
    assert len(objects.faces) > 0 and objects.bounds[0, 2] == pytest.approx(0.0, abs=1e-6)  # standing on z = 0


def assert_on_the_glass(views: list[dict], objects: trimesh.Trimesh) -> None:
    # 2 mm even at 64x48: the renderer's AOV takes its one sample at a random spot of the pixel, not at
    # the centre that K assumes, so the error grows with the pixel's footprint (1.0-1.5 mm measured at
    # 64x48, 0.2-0.35 mm at 256x192). K's centre half a pixel off gives 2.5 mm at 64x48, a wrong
    # rotation or a mirror centimetres.
    for view in views:
        glass = view["mask"] & (view["depth"] > 0)
        assert distance_to_mesh(objects, view["points"][glass]).mean() < 2e-3


def assert_on_the_table(views: list[dict]) -> None:
    for view in views:
        z = view["points"][~view["mask"] & (view["depth"] > 0), 2]
        on_table = np.abs(z) < 1e-2  # the wall and opaque distractors are the rest
        assert on_table.mean() > 0.6
        # the random sample spot scatters the points about the plane (mean |z| measured: 1.2 mm at
        # 64x48) but does not shift them (median z: 0.01 mm; the median, as the feet of distractors
        # are within 1 cm of the table too); K's centre half a pixel off shifts them by 2.3 mm
        assert np.abs(z[on_table]).mean() < 2e-3 and abs(np.median(z[on_table])) < 0.5e-3


def assert_in_the_other_silhouettes(views: list[dict], pairs) -> None:
    """Any point of a glass surface projects inside the glass's silhouette in every other view, unless
    that view sees something nearer there (an opaque object in front): the relative poses agree. The
    mask is dilated by a pixel, and "nearer" has 3 mm of slack, for the same sampling reason as above."""
    for a, b in pairs:
        points = views[a]["points"][views[a]["mask"] & (views[a]["depth"] > 0)]
        world_to_camera = np.linalg.inv(views[b]["camera_to_world"])
        uv, z = geometry.project(points @ world_to_camera[:3, :3].T + world_to_camera[:3, 3], views[b]["K"])
        col, row = np.round(uv).astype(int).T
        height, width = views[b]["mask"].shape
        seen = (col >= 0) & (col < width) & (row >= 0) & (row < height)  # the glass may leave the frame
        col, row, z = col[seen], row[seen], z[seen]
        silhouette = cv2.dilate(views[b]["mask"].astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        depth = views[b]["depth"][row, col]
        hidden = (depth > 0) & (depth < z - 3e-3)
        assert seen.sum() > 20 and (silhouette[row, col] | hidden).mean() > 0.98, (a, b)


def test_the_glass_depth_back_projects_onto_the_glass_meshes(scene, views):
    assert_on_the_glass(views, trimesh.load(scene / "objects.ply", force="mesh"))


def test_the_rest_back_projects_onto_the_table_plane(views):
    assert_on_the_table(views)


def test_every_view_sees_the_glass_where_the_others_put_it(views):
    assert_in_the_other_silhouettes(views, ((0, 1), (1, 2), (2, 0), (0, 2)))


def test_the_committed_sequence_is_consistent_too():
    """assets/sequences (256x192, hand-held, HDRI-lit; its background and normals folders left out)."""
    views = load_views(ASSET)
    assert len(views) == 12
    assert_on_the_glass(views, trimesh.load(ASSET / "objects.ply", force="mesh"))
    assert_on_the_table(views)
    assert_in_the_other_silhouettes(views, [(i, i + 1) for i in range(11)] + [(0, 11), (11, 0)])


def test_an_orbit_keeps_distance_and_elevation_and_spreads_its_azimuths(views):
    centres = np.array([v["camera_to_world"][:3, 3] for v in views])
    axes = np.array([v["camera_to_world"][:3, 2] for v in views])
    # the target: where the optical axes meet (least squares), since every view looks at it
    projectors = np.eye(3) - axes[:, :, None] * axes[:, None, :]
    target = np.linalg.solve(projectors.sum(0), np.einsum("nij,nj->i", projectors, centres))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", projectors, target - centres), 0, atol=1e-9)
    offsets = centres - target
    distances = np.linalg.norm(offsets, axis=1)
    np.testing.assert_allclose(distances, distances[0], rtol=1e-9)
    np.testing.assert_allclose(offsets[:, 2], offsets[0, 2], atol=1e-9)  # one elevation
    azimuths = np.degrees(np.arctan2(offsets[:, 0], -offsets[:, 1]))  # build_scenes' azimuth
    np.testing.assert_allclose(np.diff(azimuths), ARC / (VIEWS - 1), atol=1e-6)
    assert azimuths.min() >= -60 - 1e-6 and azimuths.max() <= 60 + 1e-6
    for view in views:  # upright: image down is world down, no roll
        assert view["camera_to_world"][2, 1] < 0 and abs(view["camera_to_world"][2, 0]) < 1e-9


def test_a_handheld_path_drifts_smoothly_within_its_bounds():
    sys.path.insert(0, str(SCRIPTS))
    try:
        import render_sequences as seq
    finally:
        sys.path.remove(str(SCRIPTS))
    camera = {"origin": np.array([0.3, -0.3, 0.4]), "target": np.array([0.01, -0.02, 0.03]), "fov_x": 60.0}
    distance, elevation, _ = seq.spherical(camera)
    orbit = seq.camera_path(np.random.default_rng(0), camera, 12, "orbit", ARC)
    handheld = seq.camera_path(np.random.default_rng(0), camera, 12, "handheld", ARC)
    steps = []
    for still, moved in zip(orbit, handheld):
        d, el, az = seq.spherical(moved)
        assert abs(d / distance - 1) <= 0.1 + 1e-9 and abs(math.degrees(el - elevation)) <= 5 + 1e-9
        assert az == pytest.approx(seq.spherical(still)[2])  # the arc's azimuths, drifting off them in the rest
        assert np.abs(moved["target"] - camera["target"]).max() <= 0.01 + 1e-9
        steps.append([d, math.degrees(el)])
    steps = np.abs(np.diff(steps, axis=0))
    assert steps[:, 0].max() < 0.5 * 0.2 * distance and steps[:, 1].max() < 0.5 * 10  # smooth, not jitter
    assert not np.allclose([v["origin"] for v in orbit], [v["origin"] for v in handheld])
