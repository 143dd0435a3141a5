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
import time
from pathlib import Path

import numpy as np
import pytest

from ghost_viz.testing import CANVAS_DRAWN_JS, CHROMIUM, CHROMIUM_FLAGS, random_engine, wait_http

pytestmark = pytest.mark.slow
if not Path(CHROMIUM).exists():
    pytest.skip(
        f"{CHROMIUM} is missing: install Debian's chromium (apt-get install -y chromium)", allow_module_level=True
    )
from playwright.sync_api import sync_playwright  # noqa: E402 - a missing playwright is an error, not a skip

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
    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(tmp_path / "profile"),
            executable_path=CHROMIUM,
            headless=True,
            args=CHROMIUM_FLAGS,
            viewport={"width": 1400, "height": 900},
        )
        context.set_default_timeout(TIMEOUT * 1000)
        yield context.pages[0] if context.pages else context.new_page()
        context.close()


def _wait(predicate, what: str, timeout: float = TIMEOUT) -> None:
    deadline = time.time() + timeout
    while not predicate():
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(0.2)


def _rows(printed: str, entity: str) -> int:
    return sum(int(n) for n in re.findall(rf"with (\d+) rows? .* - {re.escape(entity)} - ", printed))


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
    assert {"raw", "ghost"} <= set(tab.frames) and len(tab.clouds["raw"].points) > 50_000
    assert len(tab.clouds["ghost"].points) > 50_000

    # The GHOST layers reached the page as images, and the clouds the canvas.
    page.get_by_role("tab", name="Layers").click()
    page.wait_for_function(
        "() => [...document.images].filter(i => i.src.startsWith('blob:') && i.naturalWidth > 0).length >= 10",
        polling=500,
    )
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

    # The figure export renders the clouds in this browser and arrives as a download.
    page.get_by_role("tab", name="Export").click()
    with page.expect_download(timeout=TIMEOUT * 1000) as download:
        page.get_by_role("button", name="Figure (PNG)").click()
    figure = tmp_path / download.value.suggested_filename
    download.value.save_as(str(figure))
    assert figure.name == f"ghost-{Path(PHOTO).stem}-figure.png" and figure.read_bytes()[:4] == b"\x89PNG"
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
