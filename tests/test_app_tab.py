"""Tab handlers and app state without a browser (ghost_viz.tab, ghost_viz.app) through a stand-in client."""

from __future__ import annotations

import io
import threading
import time

import numpy as np
import pytest
from PIL import Image

from ghost_viz.app import GhostVizApp, build_parser, demo_sample, main
from ghost_viz.framing import CameraPose, look_rotation, project_ndc
from ghost_viz.tab import Tab
from ghost_viz.testing import FakeClient, random_engine, set_upload


def _png(h: int = 60, w: int = 80, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    buffer = io.BytesIO()
    Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(buffer, "PNG")
    return buffer.getvalue()


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    engine = random_engine(tmp_path_factory.mktemp("weights"))
    app = GhostVizApp(engine, port=0, session_dir=tmp_path_factory.mktemp("sessions"), preload=False)
    app.initial = None
    yield app
    app.stop()


@pytest.fixture
def tab(app):
    client = FakeClient(app.server, client_id=len(app.tabs) + 100)
    tab = Tab(app, client)
    app.tabs[client.client_id] = tab
    yield tab
    app._on_disconnect(client)


def _upload(tab: Tab, handle, name: str, data: bytes, handler) -> None:
    set_upload(handle, name, data)
    handler(None)


def test_photo_upload_runs_and_shows_everything(tab):
    p = tab.panels
    _upload(tab, p.input.photo, "glass.png", _png(), tab._guarded(tab.on_photo))
    result = tab.state.result
    assert result is not None and result.sample.name == "glass" and result.layers.input_size == (60, 80)
    assert set(tab.clouds) == {"raw", "ghost"}  # no ground truth yet
    boxes = tab.layout.boxes  # side by side, apart, by what is drawn
    assert boxes["raw"].hi[0] < boxes["ghost"].lo[0]
    assert tab.layout.frames["raw"].position[0] < tab.layout.frames["ghost"].position[0]
    assert {"decode", "backbone", "depth_raw", "depth_ghost", "clouds"} <= set(tab.last_timing)
    assert tab.last_timing["to_clouds"] > 0
    grid = p.layers.grid.content
    for key in ("rgb", "mask", "composite", "difference", "probability", "depth_raw", "depth_ghost"):
        assert f'data-layer="{key}"' in grid, key
    assert 'data-layer="depth_gt"' not in grid and grid.count("data:image/jpeg;base64,") == 12
    assert "No ground truth" in p.metrics.content
    done = [n for n in tab.client.notifications if n.title.startswith("Done")]
    assert done and "TransDINO" in done[-1].body and not done[-1].loading
    assert tab.recording.path.is_file() and tab.recording.path.stat().st_size > 10_000


def test_a_phone_photo_brings_its_exif_focal_length_to_the_clouds(tab):
    """A JPEG whose EXIF says 26 mm (35 mm equivalent) is back-projected with that camera, not the
    FOV slider's, and the user is told where K came from."""
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = 26
    buffer = io.BytesIO()
    Image.fromarray(np.random.default_rng(3).integers(0, 256, (60, 80, 3), dtype=np.uint8)).save(
        buffer, "JPEG", exif=exif
    )
    _upload(tab, tab.panels.input.photo, "phone.jpg", buffer.getvalue(), tab._guarded(tab.on_photo))
    result = tab.state.result
    assert result.K_source == "frame"
    assert result.K[0, 0] == pytest.approx(26 / np.hypot(36, 24) * np.hypot(60, 80))
    assert any("intrinsics from EXIF" in note for note in tab.state.input_notes)


def test_a_broken_upload_is_a_notification_and_the_next_one_works(tab):
    handler = tab._guarded(tab.on_photo)
    good = _png()
    for name, data in [("cut.png", good[: len(good) // 2]), ("zip.png", b"PK\x03\x04" + b"\x00" * 64), ("e.png", b"")]:
        _upload(tab, tab.panels.input.photo, name, data, handler)
        assert tab.client.notifications[-1].title == "Upload rejected", name
        assert tab.client.notifications[-1].color == "red"
    assert tab.state.result is None
    _upload(tab, tab.panels.input.photo, "fine.png", good, handler)
    assert tab.state.result is not None and tab.state.result.sample.name == "fine"


def test_ground_truth_uploads_add_metrics_without_rerunning_the_models(tab):
    p = tab.panels
    _upload(tab, p.input.photo, "glass.png", _png(), tab._guarded(tab.on_photo))
    mask = np.zeros((60, 80), np.uint8)
    mask[20:40, 20:60] = 255
    buffer = io.BytesIO()
    Image.fromarray(mask).save(buffer, "PNG")
    _upload(tab, p.input.mask, "mask.png", buffer.getvalue(), tab._guarded(tab.on_mask))
    assert tab.state.result.sample.mask.sum() == 20 * 40
    depth = io.BytesIO()
    np.save(depth, np.full((60, 80), 0.8, np.float32))
    _upload(tab, p.input.depth, "depth.npy", depth.getvalue(), tab._guarded(tab.on_depth))
    result = tab.state.result
    assert result.metrics is not None and result.recomputed == ()
    assert "gt" in tab.clouds and 'data-layer="error_ghost"' in p.layers.grid.content
    assert tab.layout.boxes["ghost"].hi[0] < tab.layout.boxes["gt"].lo[0]
    assert "RMSE" in p.metrics.content and "Depth alignment: none" in p.metrics.content
    p.input.align.value = "scale"  # re-scores from the cache: no model runs again
    aligned = tab.state.result
    assert aligned.recomputed == () and aligned.alignment.startswith("scale, to the ground truth")
    assert "Depth alignment: scale, to the ground truth" in p.metrics.content
    outside = ~aligned.sample.mask
    assert np.median(aligned.depths["raw"].depth[outside]) == pytest.approx(0.8, rel=0.02)
    p.input.align.value = "none"
    _upload(
        tab,
        p.input.intrinsics_file,
        "k.json",
        b'{"fx": 70, "fy": 70, "cx": 39.5, "cy": 29.5}',
        tab._guarded(tab.on_intrinsics),
    )
    assert tab.state.result.K_source == "frame" and tab.state.result.K[0, 0] == 70
    # With the uploaded mask in TransDINO's place there is no probability to show.
    assert 'data-layer="probability"' in p.layers.grid.content
    p.debug.gt_mask.value = True
    assert tab.state.result.layers.overrides.get("transdino") == "given"
    assert 'data-layer="probability"' not in p.layers.grid.content and 'data-layer="mask"' in p.layers.grid.content
    p.debug.gt_mask.value = False
    # A mask of another view is refused, the tab keeps its input.
    wrong = io.BytesIO()
    Image.fromarray(np.zeros((10, 50), np.uint8)).save(wrong, "PNG")
    _upload(tab, p.input.mask, "wrong.png", wrong.getvalue(), tab._guarded(tab.on_mask))
    assert tab.client.notifications[-1].title == "Upload rejected"
    assert tab.state.sample.mask.sum() == 20 * 40


def test_debug_switches_and_view_controls(tab):
    p = tab.panels
    _upload(tab, p.input.photo, "glass.png", _png(), tab._guarded(tab.on_photo))
    p.debug.drop_transdecomp.value = True  # viser calls on_update synchronously
    assert tab.state.result.layers.overrides == {"transdecomp": "skipped"}
    assert tab.state.result.recomputed == ("ghost", "depth_ghost")
    assert "skipped" in p.debug.summary.content
    before = len(tab.client.notifications)
    p.view.mask_only.value = True
    p.view.point_size.value = 6.0
    assert tab.state.view.mask_only and tab.state.view.point_size == pytest.approx(0.006)
    assert len(tab.client.notifications) == before  # a view change runs no model
    tab.panels.view.gap.value = 1.5
    tab.on_view(type("E", (), {"client": tab.client})())
    boxes = tab.layout.boxes
    assert tab.state.view.gap == 1.5 and boxes["ghost"].lo[0] - boxes["raw"].hi[0] == pytest.approx(1.5)
    tab.focus_glass()  # the random mask has glass somewhere; the camera frames it
    _assert_in_view(tab.client.camera, tab.layout.glass_points())
    tab.reset_camera()
    _assert_in_view(tab.client.camera, tab.layout.view_points(frustums=True))


def _assert_in_view(camera, points: np.ndarray) -> None:
    """Every one of ``points`` lands inside the image of ``camera`` (the stand-in's lens), within the margin."""
    forward = np.subtract(camera.look_at, camera.position)
    pose = CameraPose(np.asarray(camera.position), np.asarray(camera.look_at), look_rotation(forward))
    ndc = project_ndc(points, pose, fov_y=camera.fov, aspect=camera.aspect)
    assert np.all(ndc[:, 2] > 0) and np.abs(ndc[:, :2]).max() <= 0.91


def test_exports_are_downloads(tab):
    p = tab.panels
    _upload(tab, p.input.photo, "../../etc/glass.png", _png(), tab._guarded(tab.on_photo))
    tab._guarded(lambda e: tab.on_export_figure("png", e))(None)
    tab._guarded(lambda e: tab.on_export_figure("pdf", e))(None)
    tab._guarded(lambda e: tab.on_export_cloud("raw", e))(None)
    p.export.cloud_format.value = "glb"
    tab._guarded(lambda e: tab.on_export_cloud("ghost", e))(None)
    tab._guarded(tab.on_export_layers)(None)
    names = [name for name, _ in tab.client.downloads]
    assert names == [
        "ghost-glass-figure.png", "ghost-glass-figure.pdf", "ghost-glass-raw.ply", "ghost-glass-ghost.glb",
        "ghost-glass-layers.npz",
    ]  # fmt: skip
    figures = dict(tab.client.downloads)
    assert figures["ghost-glass-figure.png"][:8] == b"\x89PNG\r\n\x1a\n"
    assert figures["ghost-glass-figure.pdf"][:5] == b"%PDF-"
    # the recording is streamed over the real websocket: tests/adversarial/test_recordings.py
    tab._guarded(lambda e: tab.on_export_cloud("gt", e), "Cloud export failed")(None)
    assert "no ground-truth depth" in tab.client.notifications[-1].body
    assert tab.client.notifications[-1].title == "Cloud export failed"  # not "Upload rejected"


def test_tabs_keep_their_own_results_and_closing_frees_them(app):
    clients = [FakeClient(app.server, client_id=500 + i) for i in range(2)]
    tabs = [Tab(app, c) for c in clients]
    threads = [
        threading.Thread(
            target=lambda t=t, i=i: _upload(
                t, t.panels.input.photo, f"tab{i}.png", _png(seed=i), t._guarded(t.on_photo)
            )
        )
        for i, t in enumerate(tabs)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    assert [t.state.result.sample.name for t in tabs] == ["tab0", "tab1"]
    assert not np.array_equal(tabs[0].state.result.layers.rgb, tabs[1].state.result.layers.rgb)
    for t in tabs:
        assert all(n.color != "red" for n in t.client.notifications)
        t.close()
        assert t.state.result is None and t.state.sample is None and not t.clouds and t.recording.closed


def test_start_shows_the_preloaded_sample(app, tmp_path):
    sample = demo_sample(48, 64)
    from ghost_viz.app import InitialView
    from ghost_viz.scene import build_clouds
    from ghost_viz.state import RunOptions

    result = app.engine.compute(sample, RunOptions(), {}, index=1)
    clouds, notes = build_clouds(result)
    tab = Tab(app, FakeClient(app.server, client_id=900))
    tab.start(InitialView(sample, result, {}, clouds, notes))
    assert tab.state.result is result and tab.clouds is clouds and tab.state.source == "sample"
    tab.close()


def test_cli_defaults_and_errors(tmp_path, capsys):
    args = build_parser().parse_args([])
    assert (args.host, args.port, args.depth, args.weights) == ("127.0.0.1", 8080, "mono-lite", None)
    assert main(["--weights", str(tmp_path / "nowhere"), "--depth", "file:" + str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_a_waiting_tab_is_told_its_place(app, tab):
    _upload(tab, tab.panels.input.photo, "glass.png", _png(), tab._guarded(tab.on_photo))
    release, started = threading.Event(), threading.Event()
    app.queue.submit(lambda: (started.set(), release.wait(30)))  # another tab's long run
    assert started.wait(10)
    runner = threading.Thread(target=tab._guarded(lambda: tab.request_run()))
    runner.start()
    time.sleep(0.3)
    waiting = [n for n in tab.client.notifications if n.title == "Waiting for the model"]
    assert waiting and "1 run from other tabs ahead" in waiting[-1].body
    release.set()
    runner.join(60)
    assert tab.client.notifications[-1].title.startswith("Done")


def test_a_failing_model_is_reported_and_the_tab_keeps_its_run(app, tab, monkeypatch):
    _upload(tab, tab.panels.input.photo, "glass.png", _png(), tab._guarded(tab.on_photo))
    before = tab.state.result

    def broken(*args, **kwargs):
        raise RuntimeError("depth model crashed")

    monkeypatch.setattr(app.engine.depth_model, "predict", broken)
    tab.panels.debug.drop_dafnet.value = True
    failed = tab.client.notifications[-1]
    assert failed.title == "Run failed" and "crashed" in failed.body and failed.color == "red"
    assert tab.state.result is before
    monkeypatch.undo()
    tab.panels.debug.drop_dafnet.value = False
    tab.panels.debug.drop_dafnet.value = True
    assert tab.state.result.layers.overrides == {"dafnet": "skipped"}


@pytest.mark.parametrize(
    "path", ["/../../../../etc/passwd", "/..%2f..%2f..%2fetc%2fpasswd", "/%2e%2e/%2e%2e/etc/passwd"]
)
def test_the_server_serves_no_file_outside_its_client(app, path):
    import http.client

    connection = http.client.HTTPConnection("127.0.0.1", app.port, timeout=10)
    connection.request("GET", path)  # http.client sends the path as it is, like curl --path-as-is
    response = connection.getresponse()
    body = response.read()
    assert response.status in (400, 403, 404) and b"root:" not in body


def test_the_server_binds_loopback_by_default(app):
    assert app.server.get_host() in ("127.0.0.1", "localhost")


def test_progress_names_each_network_as_it_starts(app):
    seen = []
    sample = demo_sample(48, 64)
    app.engine.pipeline.clear_cache()  # an earlier test ran this frame: its stages would be reused
    app.engine.compute(
        sample,
        __import__("ghost_viz.state").state.RunOptions(),
        {},
        index=1,
        progress=lambda stage, done: seen.append(stage),
    )
    assert seen[:2] == ["GHOST pipeline", "Backbone"]
    assert {"TransDINO", "TransDecomp", "DAF-Net", "GeoSemTransNet", "Depth (raw)", "Depth (GHOST)"} <= set(seen)
