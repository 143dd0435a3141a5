"""Multi-view reconstruction: the Sequence reader, TSDF fusion, the per-view scale sweep, COLMAP cameras,
and ``ghost eval-recon`` on the bundled rendered sequence (assets/sequences)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ghost import geometry
from ghost.data.sequence import Sequence, open_sequences, read_sequence
from ghost.downstream import get_depth_model
from ghost.geometry import camera_centres, camera_to_world
from ghost.recon import Reconstruction, get_recon_model
from ghost.recon.base import check_views
from ghost.recon.evaluate import REGIONS, score_reconstruction
from ghost.recon.fusion import FusionSettings, fuse, raycast
from ghost.recon.scale import sweep_scales

ROOT = Path(__file__).resolve().parents[1]
BUNDLED = ROOT / "assets" / "sequences"


@pytest.fixture(scope="module")
def sequence() -> Sequence:
    return read_sequence(BUNDLED / "scene-000")


def _write_depths(folder: Path, sequence: Sequence, factors, variant: str = "raw") -> None:
    """The true depth of every view, divided by its factor, as a ``file`` depth model reads it."""
    for view, factor in zip(sequence.views, factors, strict=True):
        (folder / view.name).mkdir(parents=True, exist_ok=True)
        np.save(folder / view.name / f"{variant}.npy", (view.depth / factor).astype(np.float32))


# --- the reader -------------------------------------------------------------------------------


def test_the_bundled_sequence_reads_with_its_cameras_and_objects(sequence):
    assert open_sequences(BUNDLED).names == ["scene-000", "scene-002"]  # 12 hand-held views, 8 on an orbit
    assert len(open_sequences(BUNDLED)[1]) == 8
    assert len(open_sequences(BUNDLED / "scene-000")) == 1  # a sequence folder is a set of one
    assert len(sequence) == 12 and sequence.size == (192, 256) and sequence.poses.shape == (12, 4, 4)
    assert all(view.mask.any() and view.depth.max() > 0 for view in sequence.views)
    centres = sequence.camera_centres()
    for pose, centre in zip(sequence.poses, centres, strict=True):  # a centre maps to the camera's origin
        assert np.allclose(pose[:3, :3] @ centre + pose[:3, 3], 0, atol=1e-9)
    # the views see the objects' mesh where their masks say: poses, K and depth agree
    from scipy.spatial import cKDTree

    surface = sequence.objects.sample(200_000, seed=0)
    distance = cKDTree(surface).query(sequence.world_points(region="objects"))[0]
    assert np.median(distance) < 0.001
    assert len(sequence.world_points(region="scene")) > len(sequence.world_points(region="objects"))


def _copy_sequence(tmp_path: Path) -> Path:
    folder = tmp_path / "scene"
    shutil.copytree(BUNDLED / "scene-000", folder)
    return folder


def test_cameras_that_do_not_fit_the_frames_are_refused(tmp_path):
    folder = _copy_sequence(tmp_path)
    cameras = json.loads((folder / "cameras.json").read_text())
    cameras["views"][3]["name"] = "000000099"
    (folder / "cameras.json").write_text(json.dumps(cameras))
    with pytest.raises(ValueError, match="no frame"):
        read_sequence(folder)
    cameras["views"][3]["name"] = "000000003"
    cameras["views"][3]["world_to_camera"][0][0] = 2.0  # not a rotation
    (folder / "cameras.json").write_text(json.dumps(cameras))
    with pytest.raises(ValueError, match="rigid"):
        read_sequence(folder)
    (folder / "cameras.json").write_text("{")
    with pytest.raises(ValueError, match="cannot read"):
        read_sequence(folder)
    with pytest.raises(ValueError, match="no sequences"):
        open_sequences(tmp_path / "scene" / "rgb-imgs")


def test_photos_without_cameras_are_a_sequence_without_poses(tmp_path):
    for path in sorted((BUNDLED / "scene-000" / "rgb-imgs").glob("*.jpg"))[:3]:
        shutil.copy(path, tmp_path / path.name)
    photos = read_sequence(tmp_path)
    assert len(photos) == 3 and photos.poses is None and photos.objects is None
    with pytest.raises(ValueError, match="no poses"):
        photos.world_points()


def test_views_are_checked_before_any_model_runs(sequence):
    rgb = sequence.views[0].rgb
    with pytest.raises(ValueError, match="at least 2 views"):
        check_views([rgb], None, None)
    with pytest.raises(ValueError, match="one size"):
        check_views([rgb, rgb[:100]], None, None)
    with pytest.raises(ValueError, match=r"poses must be \(2, 4, 4\)"):
        check_views([rgb, rgb], None, np.eye(4)[None])
    with pytest.raises(ValueError, match="unknown reconstruction model"):
        get_recon_model("no-such-model")


# --- fusion and scale ---------------------------------------------------------------------------


def test_fusing_exact_depth_gives_back_the_surface_without_bias(sequence):
    """The TSDF of the true depths, ray-cast from the same cameras, lies on the true surface: within a
    millimetre, and not half a pixel's depth change behind it (open3d's pixel convention)."""
    views, K, poses = [v.rgb for v in sequence.views], sequence.K, sequence.poses
    settings = FusionSettings(truncation=5, min_weight=1)  # whole numbers, as --recon-option KEY=5 gives them
    surface = fuse(views, [v.depth for v in sequence.views], K, poses, settings)
    points = raycast(surface, K, poses, sequence.size)
    errors, along = [], []
    for view, pose, seen in zip(sequence.views, poses, points, strict=True):
        truth = camera_to_world(geometry.backproject(view.depth, view.K), pose)
        both = (view.depth > 0) & np.any(seen != 0, axis=-1)
        assert both.mean() > 0.8 * (view.depth > 0).mean()
        errors.append(np.linalg.norm(seen - truth, axis=-1)[both])
        along.append(((seen @ pose[:3, :3].T + pose[:3, 3])[..., 2] - view.depth)[both])
    assert np.median(np.concatenate(errors)) < 0.001
    assert abs(np.median(np.concatenate(along))) < 0.0002


def test_the_sweep_finds_each_views_depth_scale(sequence):
    factors = np.array([0.7, 1.3, 1.0, 0.85, 1.2, 0.95, 1.1, 0.8, 1.25, 1.0, 0.9, 1.15])
    depths = [view.depth / f for view, f in zip(sequence.views, factors, strict=True)]
    found = sweep_scales([v.rgb for v in sequence.views], depths, sequence.K, sequence.poses)
    assert np.allclose(found, factors, rtol=0.03)


def test_the_sweep_survives_views_whose_points_leave_every_neighbour(sequence):
    """Cameras far off (a bad structure from motion): no factor puts a point in view 0's neighbours, so
    every factor costs the same and the view keeps its scale, instead of the sweep failing."""
    poses = sequence.poses.copy()
    poses[1:3, :3, 3] += [0.0, 0.0, -50.0]  # views 1 and 2 50 m behind everything view 0 sees
    views, depths = [v.rgb for v in sequence.views[:3]], [v.depth for v in sequence.views[:3]]
    found = sweep_scales(views, depths, sequence.K[:3], poses[:3])
    assert found[0] == 1.0 and np.all(np.isfinite(found))


def test_fusion_at_known_poses_repairs_each_views_scale(sequence, tmp_path):
    """Depth off by a different factor in every view, fused at the true poses: with the sweep the objects
    come back to within millimetres; each view keeping its own scale leaves them centimetres off."""
    factors = np.linspace(0.75, 1.3, len(sequence))
    _write_depths(tmp_path, sequence, factors)
    depth_model = get_depth_model(f"file:{tmp_path}")
    truth = {region: sequence.world_points(region=region) for region in REGIONS}
    cd = {}
    for view_scale in (True, False):
        model = get_recon_model("tsdf", depth=depth_model, view_scale=view_scale)
        reconstruction = model.reconstruct(
            [v.rgb for v in sequence.views], K=sequence.K, poses=sequence.poses,
            keys=[f"{v.name}/raw" for v in sequence.views],
        )  # fmt: skip
        assert isinstance(reconstruction, Reconstruction) and reconstruction.points.shape == (12, 192, 256, 3)
        assert reconstruction.metric and np.allclose(reconstruction.poses, sequence.poses)
        scores, alignment = score_reconstruction(reconstruction, sequence, truth)
        assert alignment.scale == pytest.approx(1.0, abs=1e-6)  # known poses: the cameras' scale is 1
        cd[view_scale] = scores["objects_cd"]
    assert cd[True] < 0.004 < cd[False]


@pytest.mark.parametrize(
    ("mapper", "view_scale"), [("auto", True), ("auto", False), ("global", True)], ids=["auto", "no-sweep", "global"]
)
def test_photos_without_poses_get_colmaps_cameras_in_metres(sequence, tmp_path, mapper, view_scale):
    pytest.importorskip("pycolmap")
    _write_depths(tmp_path, sequence, np.ones(len(sequence)))
    depth_model = get_depth_model(f"file:{tmp_path}")
    model = get_recon_model("tsdf", depth=depth_model, mapper=mapper, view_scale=view_scale)
    reconstruction = model.reconstruct(
        [v.rgb for v in sequence.views], K=sequence.K, keys=[f"{v.name}/raw" for v in sequence.views]
    )
    found, true = reconstruction.camera_centres(), sequence.camera_centres()
    similarity = geometry.umeyama(found, true)
    assert similarity.scale == pytest.approx(1.0, rel=0.05)  # metres from the depth model, with or without the sweep
    assert np.max(np.linalg.norm(similarity.apply(found) - true, axis=1)) < 0.005
    assert np.allclose(camera_centres(reconstruction.poses), found)


def test_cameras_estimated_beforehand_are_the_ones_fused(sequence, tmp_path):
    """The app runs COLMAP while GHOST runs and hands its cameras over: the fusion takes them as they are,
    in metres (one scale for the whole set), instead of running COLMAP again."""
    pytest.importorskip("pycolmap")
    from ghost.recon.colmap import CameraEstimate, estimate_cameras

    views = [v.rgb for v in sequence.views]
    estimate = estimate_cameras(views, sequence.K)
    # Cameras COLMAP would never find (each centre moved 2 cm along its x axis): the fusion must use these.
    moved = estimate.poses.copy()
    moved[:, 0, 3] += 0.02 * np.median(np.linalg.norm(camera_centres(estimate.poses), axis=1))
    cameras = CameraEstimate(estimate.K, moved, estimate.observations)
    _write_depths(tmp_path, sequence, np.ones(len(sequence)))
    model = get_recon_model("tsdf", depth=get_depth_model(f"file:{tmp_path}"), view_scale=False)
    reconstruction = model.reconstruct(views, keys=[f"{v.name}/raw" for v in sequence.views], cameras=cameras)
    assert np.allclose(reconstruction.K, estimate.K)
    assert np.allclose(reconstruction.poses[:, :3, :3], moved[:, :3, :3])
    scales = np.linalg.norm(reconstruction.poses[:, :3, 3], axis=1) / np.linalg.norm(moved[:, :3, 3], axis=1)
    assert np.allclose(scales, scales[0], rtol=1e-6)  # one scale for all the cameras, in metres:
    span = np.linalg.norm(np.ptp(camera_centres(estimate.poses), axis=0))
    assert scales[0] * span == pytest.approx(np.linalg.norm(np.ptp(sequence.camera_centres(), axis=0)), rel=0.05)
    with pytest.raises(ValueError, match="cameras are for 12 views, not 11"):
        model.reconstruct(views[:11], cameras=cameras)


# --- ghost eval-recon ---------------------------------------------------------------------------


@pytest.mark.slow
def test_eval_recon_with_colmaps_cameras_fuses_every_row_at_the_photos_cameras(sequence, tmp_path):
    """``--cameras colmap``: the photos placed as uploads are (no K, no poses), GHOST's views at those
    cameras, both scored against the truth."""
    pytest.importorskip("pycolmap")
    from ghost.pipeline import GhostPipeline
    from ghost.recon.evaluate import evaluate_reconstruction, evaluate_sequence

    model = get_recon_model("tsdf")
    scored, reconstructions = evaluate_sequence(sequence, model, GhostPipeline.from_pretrained(), cameras="colmap")
    (raw, raw_alignment), (ghost, _) = reconstructions["raw"], reconstructions["ghost"]
    assert np.array_equal(ghost.poses, raw.poses) and np.array_equal(ghost.K, raw.K)
    assert not np.allclose(raw.poses, sequence.poses, atol=1e-3)  # COLMAP's cameras, not the given ones
    assert raw.K[0, 0, 0] == pytest.approx(sequence.K[0, 0, 0], rel=0.1)  # its focal length, within 10 %
    assert raw_alignment.scale == pytest.approx(1.0, rel=0.3)  # in metres, from mono-lite's depth
    for row in ("raw", "ghost"):
        assert 0 < scored[row]["objects_cd"] < 0.1, row

    class FeedForward:  # a model that places the views itself
        name = "feed-forward"

    with pytest.raises(ValueError, match="it needs tsdf, not feed-forward"):
        evaluate_reconstruction([sequence], FeedForward(), None, tmp_path, cameras="colmap")


@pytest.mark.slow
def test_eval_recon_writes_table_4_for_raw_and_ghost(tmp_path):
    out = tmp_path / "eval"
    run = subprocess.run(
        [sys.executable, "-m", "ghost.cli", "eval-recon", "--data", str(BUNDLED), "--limit", "1", "--out", str(out)],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    assert "inside the objects' masks" in run.stdout and "Acc ↓" in run.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"raw", "ghost"}  # the bundled sequence ships without its painted twins
    for row in summary.values():
        assert all(np.isfinite(row[f"{region}_{key}"]) for region in REGIONS for key in ("acc", "cd", "fscore"))
        assert row["objects_cd"] == pytest.approx((row["objects_acc"] + row["objects_comp"]) / 2)
    assert summary["ghost"]["objects_cd"] != summary["raw"]["objects_cd"]  # GHOST's views were reconstructed
    import csv

    with (out / "sequences.csv").open() as handle:
        lines = list(csv.DictReader(handle))
    assert [(line["sequence"], line["row"]) for line in lines] == [("scene-000", "raw"), ("scene-000", "ghost")]
    assert all(float(line["scale"]) == pytest.approx(1.0, abs=1e-6) for line in lines)  # known metric poses
    table = (out / "summary.md").read_text()
    cd = 100 * summary["raw"]["objects_cd"]  # printed as the paper prints it: metres x 100
    assert f"| mono-lite+tsdf | {100 * summary['raw']['objects_acc']:.3f} |" in table and f"{cd:.3f}" in table
    from PIL import Image

    with Image.open(out / "figure.png") as figure:
        assert figure.width > 1000 and figure.height > 300
