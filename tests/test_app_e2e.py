"""End to end in a real browser: Playwright drives Debian's headless Chromium against the viser app.

Opens the app (which starts on a preprocessed ClearGrasp frame), uploads another real ClearGrasp photo
through the upload button, waits for its run, checks the GHOST layers in the page and both point clouds
in the scene and on the canvas, saves a screenshot, and reads the tab's .rrd back with the rerun CLI.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ghost_viz.testing import CANVAS_DRAWN_JS, CHROMIUM, chromium_page, random_engine, wait_http, wait_until

pytestmark = pytest.mark.slow
if not Path(CHROMIUM).exists():
    pytest.skip(
        f"{CHROMIUM} is missing: install Debian's chromium (apt-get install -y chromium)", allow_module_level=True
    )
import playwright.sync_api  # noqa: E402, F401 - a missing playwright is an error, not a skip

PHOTO = "000000123-transparent-rgb-img.jpg"
TIMEOUT = 180.0  # seconds; two shared cores can be very busy


@pytest.fixture(scope="module")
def app(tmp_path_factory, cleargrasp_real_dir):
    from ghost_viz.app import GhostVizApp

    engine = random_engine(tmp_path_factory.mktemp("weights"))
    # Fewer points than the default keep SwiftShader (software WebGL) quick on two cores.
    app = GhostVizApp(
        engine, port=0, data=cleargrasp_real_dir, session_dir=tmp_path_factory.mktemp("sessions"), max_points=120_000
    )
    wait_http(f"http://127.0.0.1:{app.port}/")
    yield app
    app.stop()


@pytest.fixture
def page(tmp_path):
    with chromium_page(tmp_path / "profile", viewport=(1400, 900), timeout=TIMEOUT) as page:
        yield page


def _wait(predicate, what: str, timeout: float = TIMEOUT) -> None:
    wait_until(predicate, what, timeout)


def _rows(printed: str, entity: str) -> int:
    return sum(int(n) for n in re.findall(rf"with (\d+) rows? .* - {re.escape(entity)} - ", printed))


def _scene_boxes(tab) -> list[tuple[float, float]]:
    """The x extent (bulk: 0.5-99.5 %) of each visible cloud as the scene holds it, left to right."""
    extents = []
    for nodes in tab.layout.nodes.values():
        if nodes.frame.visible:
            x = np.asarray(nodes.points.points)[:, 0] + nodes.frame.position[0]
            extents.append(tuple(np.quantile(x, [0.005, 0.995])))
    return sorted(extents)


def _assert_in_view(tab) -> None:
    """Every visible cloud (all but 1 % of its points) and its title lie inside the image of the camera the
    browser reports."""
    from viser import transforms as tf

    from ghost_viz.framing import CameraPose, project_ndc

    camera = tab.client.camera
    pose = CameraPose(np.asarray(camera.position), np.asarray(camera.look_at), tf.SO3(camera.wxyz).as_matrix())
    for name, nodes in tab.layout.nodes.items():
        if not nodes.frame.visible:
            continue
        offset = np.asarray(nodes.frame.position)
        points = np.asarray(nodes.points.points) + offset
        label = np.asarray(nodes.label.position) + offset  # the title too: never clipped by the panel
        ndc = project_ndc(np.vstack([points, label]), pose, fov_y=camera.fov, aspect=camera.aspect)
        inside = (ndc[:, 2] > 0) & (np.abs(ndc[:, :2]).max(axis=1) <= 1.0)
        assert inside[-1] and inside.mean() >= 0.99, (name, inside.mean())
    forward = pose.rotation[:, 2]
    assert np.degrees(np.arccos(forward[2])) > 20 and forward[1] > 0  # oblique, from above


def _filled(render: np.ndarray) -> float:
    """The fraction of a render's area that the bounding box of everything drawn (not background) covers."""
    drawn = np.abs(render.astype(int) - 255).max(axis=2) > 30
    if not drawn.any():
        return 0.0
    rows, cols = np.flatnonzero(drawn.any(axis=1)), np.flatnonzero(drawn.any(axis=0))
    return (rows[-1] - rows[0] + 1) * (cols[-1] - cols[0] + 1) / drawn.size


def test_upload_a_cleargrasp_frame_in_a_real_browser(app, page, cleargrasp_real_dir, tmp_path):
    page.goto(f"http://127.0.0.1:{app.port}/")
    upload = page.get_by_role("button", name="Upload photo")
    upload.wait_for()
    assert page.evaluate("() => !!document.createElement('canvas').getContext('webgl2')")
    _wait(lambda: len(app.tabs) == 1 and next(iter(app.tabs.values())).state.result is not None, "the start-up sample")
    tab = next(iter(app.tabs.values()))
    assert tab.state.source == "sample" and tab.state.result.sample.name == "000000080"

    # The hidden <input type=file> sits right before its button.
    upload.locator("xpath=preceding-sibling::input[@type='file']").set_input_files(str(cleargrasp_real_dir / PHOTO))
    with tab.shown:
        assert tab.shown.wait_for(
            lambda: tab.state.result.sample.name == Path(PHOTO).stem and tab.last_timing, timeout=TIMEOUT
        ), "the upload's run never finished"
    result = tab.state.result
    assert result.layers.input_size == (720, 1280) and tab.state.source == "upload"
    assert {"raw", "ghost"} <= set(tab.layout.frames) and len(tab.clouds["raw"].points) > 50_000
    assert len(tab.clouds["ghost"].points) > 50_000

    # The clouds stand apart, and the browser's camera looks at all of them obliquely.
    boxes = _scene_boxes(tab)
    for left, right in zip(boxes, boxes[1:]):
        assert left[1] < right[0], f"clouds overlap along x: {boxes}"
    _wait(lambda: tab._aimed is not None and tab._aimed.reached(tab.client.camera), "the fitted view")
    _assert_in_view(tab)

    # Upload and run notifications are gone once the run has ended.
    _wait(lambda: not page.get_by_text(re.compile("^(Uploading|Reading|Running|Queued)")).count(), "toasts to clear")

    # The GHOST layers reached the page as a grid of pictures; a click enlarges one.
    page.get_by_role("tab", name="Layers").click()
    page.wait_for_function(
        "() => [...document.querySelectorAll('.ghost-layers img')].filter(i => i.naturalWidth > 0).length >= 11",
        polling=500,
    )
    thumbnail = page.locator('.ghost-layers figure[data-layer="composite"] img')
    small = thumbnail.bounding_box()["width"]
    thumbnail.click()
    _wait(lambda: thumbnail.bounding_box()["width"] > 2.5 * small, "the picture to enlarge")
    thumbnail.click()  # a second click puts it back
    _wait(lambda: thumbnail.bounding_box()["width"] == small, "the picture to go back")
    page.get_by_role("tab", name="Input").click()
    page.wait_for_function(f"() => ({CANVAS_DRAWN_JS})() > 0.05", polling=500)
    shot = Path(os.environ.get("GHOST_VIZ_ARTIFACTS", tmp_path)) / "e2e-app.png"  # CI may keep it as an artifact
    shot.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 20_000
    render = tab.client.get_render(240, 320, timeout=60.0)
    assert render.shape == (240, 320, 3) and (np.abs(render.astype(int) - 255).max(axis=2) > 30).mean() > 0.02

    # The tab's recording holds both runs (the start-up sample and the upload), readable while the app runs.
    path = tab.recording.path
    assert path.is_file() and path.parent == app.session_dir and re.fullmatch(r"\d{8}T\d{6}Z-tab\d+\.rrd", path.name)
    rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    printed = subprocess.run([rerun, "rrd", "print", "-v", str(path)], capture_output=True, text=True, timeout=120)
    assert printed.returncode == 0, printed.stderr
    for entity in ("/world/raw/points", "/world/ghost/points", "/layers/composite", "/world/ghost/camera/depth"):
        assert _rows(printed.stdout, entity) >= 2, entity

    # The figure's 3D thumbnails fill their cells; the figure arrives as a PNG and as a PDF.
    for name, render in tab.render_clouds().items():
        assert _filled(render.view) >= 0.5, name
        assert render.glass is not None and _filled(render.glass) >= 0.5, name
    page.get_by_role("tab", name="Export").click()
    for fmt, magic in (("png", b"\x89PNG"), ("pdf", b"%PDF")):
        with page.expect_download(timeout=TIMEOUT * 1000) as download:
            page.get_by_role("button", name=f"Figure ({fmt.upper()})").click()
        figure = tmp_path / download.value.suggested_filename
        download.value.save_as(str(figure))
        assert figure.name == f"ghost-{Path(PHOTO).stem}-figure.{fmt}" and figure.read_bytes()[:4] == magic
    page.get_by_role("tab", name="Input").click()

    # A broken upload becomes a notification, and the tab keeps working.
    broken = tmp_path / "broken.jpg"
    broken.write_bytes((cleargrasp_real_dir / PHOTO).read_bytes()[:5000])
    upload.locator("xpath=preceding-sibling::input[@type='file']").set_input_files(str(broken))
    page.get_by_text("Upload rejected").wait_for()
    assert tab.state.result is result

    # A file over the upload limit is refused with a visible message, and the button's spinner ends.
    from ghost_viz.inputs import MAX_UPLOAD_BYTES

    big = tmp_path / "big.png"
    big.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * (MAX_UPLOAD_BYTES + 2**20))
    rejected = page.get_by_text("Upload rejected").count()
    upload.locator("xpath=preceding-sibling::input[@type='file']").set_input_files(str(big))
    page.get_by_text("is 51 MB; the limit is 50 MB").wait_for()
    _wait(lambda: page.get_by_text("Upload rejected").count() > rejected and upload.is_enabled(), "the spinner to end")
    assert tab.state.result is result
