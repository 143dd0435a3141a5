"""End to end in a real browser: Playwright drives Debian's headless Chromium against the viser app.

Opens the app (which starts on a preprocessed ClearGrasp frame), uploads another real ClearGrasp photo
through the upload button, waits for its run, checks the GHOST layers in the page and both point clouds
in the scene and on the canvas, saves a screenshot, and reads the tab's .rrd back with the rerun CLI.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ghost_viz.testing import CHROMIUM, CHROMIUM_FLAGS, random_engine, wait_http

pytestmark = pytest.mark.slow
if not Path(CHROMIUM).exists():
    pytest.skip(f"{CHROMIUM} is missing: install Debian's chromium (apt-get install -y chromium)", allow_module_level=True)
sync_playwright = pytest.importorskip("playwright.sync_api", reason="pip install playwright").sync_playwright

PHOTO = "000000123-transparent-rgb-img.jpg"
TIMEOUT = 180.0  # seconds; two shared cores can be very busy

# Fraction of the 3D canvas that is drawn (not the white background).
CANVAS_DRAWN_JS = """() => {
  const c = [...document.querySelectorAll('canvas')].sort((a, b) => b.width*b.height - a.width*a.height)[0];
  const t = document.createElement('canvas'); t.width = c.width; t.height = c.height;
  const g = t.getContext('2d'); g.drawImage(c, 0, 0);
  const d = g.getImageData(0, 0, c.width, c.height).data;
  let drawn = 0;
  for (let i = 0; i < d.length; i += 16) if (d[i+3] > 0 && (d[i] < 235 || d[i+1] < 235 || d[i+2] < 235)) drawn++;
  return drawn / (d.length / 16);
}"""


@pytest.fixture(scope="module")
def app(tmp_path_factory, cleargrasp_real_dir):
    from ghost_viz.app import GhostVizApp

    engine = random_engine(tmp_path_factory.mktemp("weights"))
    app = GhostVizApp(engine, port=0, data=cleargrasp_real_dir, session_dir=tmp_path_factory.mktemp("sessions"))
    wait_http(f"http://127.0.0.1:{app.port}/")
    yield app
    app.stop()


@pytest.fixture
def page(tmp_path):
    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS,
            viewport={"width": 1400, "height": 900})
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
        assert tab.shown.wait_for(lambda: tab.state.result.sample.name == Path(PHOTO).stem and tab.last_timing,
                                  timeout=TIMEOUT), "the upload's run never finished"
    result = tab.state.result
    assert result.layers.input_size == (720, 1280) and tab.state.source == "upload"
    assert {"raw", "ghost"} <= set(tab.frames) and len(tab.clouds["raw"].points) > 100_000
    assert len(tab.clouds["ghost"].points) > 100_000

    # The GHOST layers reached the page as images, and the clouds the canvas.
    page.get_by_role("tab", name="Layers").click()
    page.wait_for_function("() => [...document.images].filter(i => i.naturalWidth >= 300).length >= 10", polling=500)
    page.get_by_role("tab", name="Input").click()
    page.wait_for_function(f"() => ({CANVAS_DRAWN_JS})() > 0.05", polling=500)
    shot = tmp_path / "app.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 20_000
    render = tab.client.get_render(240, 320, timeout=60.0)
    assert render.shape == (240, 320, 3) and (np.abs(render.astype(int) - 255).max(axis=2) > 30).mean() > 0.05

    # The tab's recording holds both runs (the start-up sample and the upload), readable while the app runs.
    path = tab.recording.path
    assert path.is_file() and path.parent == app.session_dir and re.fullmatch(r"\d{8}T\d{6}Z-tab\d+\.rrd", path.name)
    rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    printed = subprocess.run([rerun, "rrd", "print", "-v", str(path)], capture_output=True, text=True, timeout=120)
    assert printed.returncode == 0, printed.stderr
    for entity in ("/world/raw/points", "/world/ghost/points", "/layers/composite", "/world/ghost/camera/depth"):
        assert _rows(printed.stdout, entity) >= 2, entity

    # A broken upload becomes a notification, and the tab keeps working.
    broken = tmp_path / "broken.jpg"
    broken.write_bytes((cleargrasp_real_dir / PHOTO).read_bytes()[:5000])
    upload.locator("xpath=preceding-sibling::input[@type='file']").set_input_files(str(broken))
    page.get_by_text("Upload rejected").wait_for()
    assert tab.state.result is result
