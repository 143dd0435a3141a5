"""The Multi-view tab (ghost_viz.multiview) on a real viser server through a stand-in client, real models.

The bundled 12-view sequence is picked and reconstructed once for the module (GHOST on every view, TSDF
fusion of the raw and the GHOST views, alignment and Table 4); the tests then read that run's scene,
metrics, exports and recording, upload photos, and try each bad input against what is loaded.
"""

from __future__ import annotations

import io
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ghost_viz.app import GhostVizApp
from ghost_viz.framing import CameraPose, look_rotation, project_ndc
from ghost_viz.multiview_data import BUNDLED_SEQUENCES, REGION_TITLES
from ghost_viz.tab import Tab
from ghost_viz.testing import FakeClient, default_or_random_engine, set_upload

SEQUENCE = BUNDLED_SEQUENCES / "scene-000"
PHOTOS = sorted((SEQUENCE / "rgb-imgs").glob("*.jpg"))
UPLOADED = [PHOTOS[i] for i in (0, 3, 6, 9)]


def _bad_sequences(root: Path) -> Path:
    """Copies of the bundled sequence whose cameras.json disagrees with its frames, one way each."""
    record = json.loads((SEQUENCE / "cameras.json").read_text())

    def copy(name: str, change) -> None:
        folder = root / name
        shutil.copytree(SEQUENCE, folder)
        cameras = json.loads(json.dumps(record))
        change(cameras)
        (folder / "cameras.json").write_text(json.dumps(cameras))

    def other_size(cameras: dict) -> None:
        cameras.pop("generator")
        for view in cameras["views"]:  # K written for 640x480 images
            view["K"] = (np.diag([2.5, 2.5, 1.0]) @ np.asarray(view["K"])).tolist()

    copy("fewer-cameras", lambda c: c.update(views=c["views"][:-1]))
    copy("other-size", lambda c: c["generator"].update(width=640, height=480))
    copy("other-K", other_size)
    copy("unknown-view", lambda c: c["views"][0].update(name="000000099"))
    return root


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    engine, _ = default_or_random_engine(tmp_path_factory.mktemp("weights"))
    data = _bad_sequences(tmp_path_factory.mktemp("sequences"))
    app = GhostVizApp(engine, port=0, data=data, session_dir=tmp_path_factory.mktemp("sessions"), preload=False)
    yield app
    app.stop()


@pytest.fixture(scope="module")
def tab(app):
    client = FakeClient(app.server, client_id=300)
    tab = Tab(app, client)
    app.tabs[client.client_id] = tab
    yield tab
    app._on_disconnect(client)


def _press(tab: Tab, handler, failed: str = "Cannot reconstruct") -> None:
    tab._guarded(handler, failed)(None)


def _add(tab: Tab, name: str, data: bytes) -> None:
    set_upload(tab.multiview.panel.add_view, name, data)
    _press(tab, tab.multiview.on_add_view, "Upload rejected")


def _last(tab: Tab):
    return tab.client.notifications[-1]


def _png(array: np.ndarray, level: int = 6) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, "PNG", compress_level=level)
    return buffer.getvalue()


@pytest.fixture(scope="module")
def picked(tab):
    """The bundled sequence, picked and reconstructed (once for the module)."""
    mv = tab.multiview
    mv.panel.sequence.value = "scene-000"
    _press(tab, mv.on_load_sequence, "Cannot load the sequence")
    assert "Sequence scene-000**: 12 views, 256x192, with poses, depth and masks" in mv.panel.views.content
    _press(tab, mv.on_reconstruct)
    assert mv.result is not None, [(n.title, n.body) for n in tab.client.notifications]
    return mv.result


def _assert_in_view(camera, points: np.ndarray) -> None:
    forward = np.subtract(camera.look_at, camera.position)
    pose = CameraPose(np.asarray(camera.position), np.asarray(camera.look_at), look_rotation(forward))
    ndc = project_ndc(points, pose, fov_y=camera.fov, aspect=camera.aspect)
    assert np.all(ndc[:, 2] > 0) and np.abs(ndc[:, :2]).max() <= 0.91


def _assert_side_by_side(layout, names: tuple[str, ...]) -> None:
    assert tuple(layout.boxes) == names
    boxes = [layout.boxes[n] for n in names]
    for left, right in zip(boxes, boxes[1:]):
        assert left.hi[0] < right.lo[0], (left, right)  # apart along x, cameras included


def test_a_picked_sequence_shows_raw_ghost_and_truth_with_table_4(tab, picked):
    mv = tab.multiview
    assert mv.active and set(mv.clouds) == {"raw", "ghost", "gt"}
    _assert_side_by_side(mv.layout, ("raw", "ghost", "gt"))
    for name in ("raw", "ghost", "gt"):
        frustums = mv.layout.frustums[name]
        assert len(frustums) == 12 and all(f.image is not None for f in frustums), name
        assert mv.layout.drawn[name] == min(len(mv.clouds[name].points), tab.state.view.shown_points)
        assert len(mv.clouds[name].points) > 200_000  # 12 views of 256x192: the full cloud, thinned only to draw
    # Aligned onto the truth: the same scene in the same frame, so the clouds' bulk nearly coincide.
    assert picked.alignments is not None and set(picked.metrics) == {"raw", "ghost"}
    middles = {n: np.median(mv.clouds[n].points, axis=0) for n in mv.clouds}
    assert np.linalg.norm(middles["raw"] - middles["gt"]) < 0.05
    table = mv.panel.metrics.content
    for title in REGION_TITLES.values():
        assert title in table
    assert table.count("| change (%) |") == 2 and table.count("| raw views |") == 2
    assert re.search(r"\| GHOST views \| \d+\.\d{3} \|", table)
    # Progress per view, then each reconstruction, then the scoring; the camera frames all three.
    note = next(n for n in tab.client.notifications if "GHOST: view 1 of 12" in n.titles)
    for i in range(1, 13):
        assert f"GHOST: view {i} of 12" in note.titles
    assert {"Reconstructing the raw views", "Reconstructing the GHOST views"} <= set(note.titles)
    assert note.title.startswith("Done") and not note.loading
    assert {"ghost_12", "recon_raw", "recon_ghost", "draw", "score", "to_scene"} <= set(mv.last_timing)
    _assert_in_view(tab.client.camera, mv.layout.view_points())


def test_exports_are_ply_and_glb_of_both_reconstructions(tab, picked):
    import trimesh

    mv = tab.multiview
    for fmt in ("ply", "glb"):
        mv.panel.cloud_format.value = fmt
        for row in ("raw", "ghost"):
            _press(tab, lambda e, row=row: mv.on_export(row, e), "Export failed")
            name, data = tab.client.downloads[-1]
            assert name == f"ghost-scene-000-multiview-{row}.{fmt}"
            loaded = trimesh.load(io.BytesIO(data), file_type=fmt)
            cloud = loaded if fmt == "ply" else next(iter(loaded.geometry.values()))
            assert len(cloud.vertices) == int(picked.reconstructions[row].valid.sum()), (row, fmt)
            assert cloud.visual.vertex_colors.shape[0] == len(cloud.vertices)


def test_the_recording_gets_every_view_and_both_clouds(tab, picked):
    tab.recording.stream.flush()
    rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    printed = subprocess.run([rerun, "rrd", "print", "-v", str(tab.recording.path)], capture_output=True, text=True,
                             timeout=120)  # fmt: skip
    assert printed.returncode == 0, printed.stderr
    for row in ("raw", "ghost"):
        for view in picked.sequence.views:
            entity = f"/multiview/{row}/views/{view.name}"
            assert f" - {entity} - " in printed.stdout and f" - {entity}/image - " in printed.stdout, entity
        assert f" - /multiview/{row}/points - " in printed.stdout
    assert " - /multiview/gt/points - " in printed.stdout and " - /multiview/metrics - " in printed.stdout
    assert "Pinhole" in printed.stdout and "Transform3D" in printed.stdout


def test_bad_sequences_are_refused_and_the_loaded_one_stays(tab, picked):
    mv = tab.multiview
    loaded, shown = mv.input, mv.result
    expected = {
        "fewer-cameras": "cameras.json lists 11 views but the folder holds 12 frames",
        "other-size": "cameras.json describes 640x480 views, but the images are 256x192",
        "other-K": "outside its 256x192 image: cameras.json was written for other images",
        "unknown-view": "names views with no frame",
    }
    for label, message in expected.items():
        mv.panel.sequence.value = label
        _press(tab, mv.on_load_sequence, "Cannot load the sequence")
        assert _last(tab).title == "Cannot load the sequence" and message in _last(tab).body, label
        assert _last(tab).color == "red" and mv.input is loaded and mv.result is shown


def test_uploaded_photos_reconstruct_without_poses(tab, picked):
    mv = tab.multiview
    _press(tab, mv.on_clear, "Cannot clear")
    for path in UPLOADED:
        _add(tab, path.name, path.read_bytes())
    assert "**4 views, 256x192** uploaded" in mv.panel.views.content
    _press(tab, mv.on_reconstruct)
    if mv.result is picked:
        body = _last(tab).body
        if "COLMAP" in body and "pip install" not in body:
            pytest.skip(f"COLMAP could not place 4 views of the bundled scene here: {body}")
        pytest.fail(body)
    result = mv.result
    assert result.input.source == "upload" and result.metrics is None and result.alignments is None
    assert set(mv.clouds) == {"raw", "ghost"}
    raw, ghost = result.reconstructions["raw"], result.reconstructions["ghost"]
    assert np.array_equal(ghost.poses, raw.poses) and np.array_equal(ghost.K, raw.K)  # COLMAP ran on the photos
    _assert_side_by_side(mv.layout, ("raw", "ghost"))
    assert all(len(mv.layout.frustums[n]) == 4 for n in ("raw", "ghost"))
    assert "No ground truth" in mv.panel.metrics.content
    _assert_in_view(tab.client.camera, mv.layout.view_points())
    # Without true masks the objects are the glass GHOST found: "Focus on glass" frames it in both clouds.
    assert len(result.masks) == 4 and all(m.shape == (192, 256) for m in result.masks)
    for name in ("raw", "ghost"):
        assert mv.clouds[name].objects is not None and mv.clouds[name].objects.any()
    tab.focus_glass()
    _assert_in_view(tab.client.camera, mv.layout.glass_points())


def test_without_pycolmap_uploads_say_how_to_install_it(tab, monkeypatch):
    mv = tab.multiview
    if mv.input is None or mv.input.source != "upload":
        _press(tab, mv.on_clear, "Cannot clear")
        for path in UPLOADED[:2]:
            _add(tab, path.name, path.read_bytes())
    shown = mv.result
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # `import pycolmap` now fails, as where it is absent
    _press(tab, mv.on_reconstruct)
    assert _last(tab).title == "Cannot reconstruct" and "pip install pycolmap" in _last(tab).body
    assert mv.result is shown


def test_bad_photos_are_refused_and_the_views_stay(tab, picked):
    mv = tab.multiview
    _press(tab, mv.on_clear, "Cannot clear")
    first = PHOTOS[0].read_bytes()
    pixels = np.asarray(Image.open(PHOTOS[1]).convert("RGB"))
    _add(tab, "a.jpg", first)
    _add(tab, "b.png", _png(pixels, level=1))
    loaded, shown = mv.input, mv.result
    cases = [
        ("a-again.jpg", first, "a-again is the same file as view 1 (a)"),
        ("b-again.png", _png(pixels, level=9), "b-again has the same pixels as view 2 (b)"),
        ("small.png", _png(pixels[::2, ::2]), "small is 128x96, but the views loaded are 256x192"),
        ("cut.jpg", PHOTOS[2].read_bytes()[:3000], "cut"),
        ("text.jpg", b"not a photo at all", "text"),
    ]
    for name, data, message in cases:
        _add(tab, name, data)
        assert _last(tab).title == "Upload rejected" and message in _last(tab).body, (name, _last(tab).body)
        assert mv.input is loaded and mv.result is shown
    assert "**2 views, 256x192** uploaded: a, b" in mv.panel.views.content


def test_too_few_views_and_unplaceable_photos_are_reported(tab, picked):
    mv = tab.multiview
    shown = mv.result
    _press(tab, mv.on_clear, "Cannot clear")
    _press(tab, mv.on_reconstruct)
    assert "no views yet" in _last(tab).body
    _add(tab, "only.jpg", PHOTOS[0].read_bytes())
    _press(tab, mv.on_reconstruct)
    assert _last(tab).title == "Cannot reconstruct" and "at least 2 views; 1 is loaded" in _last(tab).body
    assert mv.result is shown
    # Four unrelated photos: the reconstruction itself refuses them, in its own words.
    _press(tab, mv.on_clear, "Cannot clear")
    rng = np.random.default_rng(0)
    for i in range(4):
        _add(tab, f"noise{i}.png", _png(rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)))
    _press(tab, mv.on_reconstruct)
    assert _last(tab).title == "Cannot reconstruct" and _last(tab).color == "red"
    assert "placing the photos: COLMAP could not reconstruct these photos" in _last(tab).body, _last(tab).body
    assert mv.result is shown and mv.layout is not None and mv.active
    assert mv.panel.progress.value == 0.0


def test_a_photo_run_hides_the_reconstructions_and_back(tab, picked):
    mv = tab.multiview
    set_upload(tab.panels.input.photo, "photo.jpg", PHOTOS[5].read_bytes())
    _press(tab, tab.on_photo, "Upload rejected")
    assert tab.state.result is not None and not mv.active
    assert mv._roots["single"].visible and not mv._roots["multi"].visible
    tab.reset_camera()  # the photo's clouds, not the reconstructions
    _assert_in_view(tab.client.camera, tab.layout.view_points(frustums=True))
    mv.show(mv.result)
    assert mv.active and mv._roots["multi"].visible and not mv._roots["single"].visible
    tab.panels.view.frustums.value = False  # the 3D panel applies to the reconstructions too
    assert all(not f.visible for f in mv.layout.frustums["raw"])
    tab.panels.view.frustums.value = True


def test_the_recon_flags_pick_the_model_and_tsdf_shares_the_engines_depth_model(app):
    from ghost.recon.fusion import DepthFusion
    from ghost_viz.app import build_parser, recon_model_for

    args = build_parser().parse_args([])
    assert args.recon == "tsdf"
    model = recon_model_for(build_parser().parse_args(["--recon-option", "voxel=0.004"]), app.engine)
    assert isinstance(model, DepthFusion) and model.depth_model is app.engine.depth_model
    assert model.settings.voxel == 0.004
    with pytest.raises(ValueError, match="tsdf has no weights"):
        recon_model_for(build_parser().parse_args(["--recon-weights", "w.pt"]), app.engine)
    with pytest.raises(ValueError, match="unknown reconstruction model"):
        recon_model_for(build_parser().parse_args(["--recon", "nope"]), app.engine)
    assert isinstance(app.recon_model, DepthFusion) and app.recon_model.depth_model is app.engine.depth_model


def test_closing_the_tab_mid_run_ends_the_run(app):
    import threading
    import time

    client = FakeClient(app.server, client_id=301)
    other = Tab(app, client)
    mv = other.multiview
    mv.panel.sequence.value = "scene-000"
    _press(other, mv.on_load_sequence, "Cannot load the sequence")
    runner = threading.Thread(target=lambda: _press(other, mv.on_reconstruct))
    runner.start()
    deadline = time.monotonic() + 60
    while not any("GHOST: view 2 of 12" in n.titles for n in client.notifications):
        assert time.monotonic() < deadline and runner.is_alive()
        time.sleep(0.05)
    other.close()
    runner.join(60)
    assert not runner.is_alive() and mv.result is None and not mv.clouds
    assert not any(n.color == "red" for n in client.notifications)
    assert app.queue.waiting() == 0
