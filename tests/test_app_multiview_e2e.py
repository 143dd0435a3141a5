"""The Multi-view tab end to end in a real browser: Playwright drives Debian's headless Chromium.

Four photos of the bundled sequence go in through the "Add view" button, Reconstruct runs GHOST and the
TSDF fusion on them (COLMAP places the cameras), the two reconstructions appear side by side on the
canvas with their cameras, and both exports arrive as downloads. Where COLMAP cannot place the photos on
this machine, the bundled sequence (which has its cameras) is picked instead.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from ghost_viz.multiview_data import BUNDLED_SEQUENCES
from ghost_viz.testing import (
    CANVAS_DRAWN_JS,
    CANVAS_SIGNATURE_JS,
    CHROMIUM,
    chromium_page,
    close_webgl_warning,
    default_or_random_engine,
    wait_http,
    wait_until,
)

pytestmark = pytest.mark.slow
if not Path(CHROMIUM).exists():
    pytest.skip(
        f"{CHROMIUM} is missing: install Debian's chromium (apt-get install -y chromium)", allow_module_level=True
    )
import playwright.sync_api  # noqa: E402, F401 - a missing playwright is an error, not a skip

PHOTOS = [sorted((BUNDLED_SEQUENCES / "scene-000" / "rgb-imgs").glob("*.jpg"))[i] for i in (0, 3, 6, 9)]
TIMEOUT = 180.0


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    from ghost_viz.app import GhostVizApp

    engine, _ = default_or_random_engine(tmp_path_factory.mktemp("weights"))
    # No start-up sample: the tab opens on an empty scene, and the browser's software WebGL draws only
    # what this test puts there.
    app = GhostVizApp(engine, port=0, session_dir=tmp_path_factory.mktemp("sessions"), preload=False)
    wait_http(f"http://127.0.0.1:{app.port}/")
    yield app
    app.stop()


@pytest.fixture
def page(tmp_path):
    with chromium_page(tmp_path / "profile", viewport=(1200, 800), timeout=TIMEOUT) as page:
        yield page


def _wait(predicate, what: str, timeout: float = TIMEOUT) -> None:
    wait_until(predicate, what, timeout)


def _reconstruct(page, mv) -> None:
    before = mv.result
    page.get_by_role("button", name="Reconstruct", exact=True).click()
    _wait(lambda: not mv.busy and (mv.result is not before or _failed(page)), "the reconstructions")


def _failed(page) -> bool:
    return page.get_by_text("Cannot reconstruct").count() > 0


def test_four_photos_become_two_reconstructions_in_a_real_browser(app, page, tmp_path):
    import trimesh

    page.goto(f"http://127.0.0.1:{app.port}/")
    page.get_by_role("button", name="Upload photo").wait_for()
    _wait(lambda: len(app.tabs) == 1, "the tab")
    close_webgl_warning(page)
    tab = next(iter(app.tabs.values()))
    mv = tab.multiview
    before = page.evaluate(f"({CANVAS_SIGNATURE_JS})")

    page.get_by_role("tab", name="Multi-view").click()
    add = page.get_by_role("button", name="Add view")
    for i, photo in enumerate(PHOTOS, start=1):
        add.locator("xpath=preceding-sibling::input[@type='file']").set_input_files(str(photo))
        _wait(lambda i=i: mv.input is not None and len(mv.input.sequence) == i, f"view {i} to load")
    page.get_by_text("4 views, 256x192").wait_for()
    _reconstruct(page, mv)
    expected = 4
    if mv.result is None:  # COLMAP could not place the photos here: the sequence has its cameras
        page.get_by_role("button", name="Load sequence").click()
        page.get_by_text("Sequence scene-000").wait_for()
        _reconstruct(page, mv)
        expected = 12
    assert mv.result is not None, page.get_by_text("Cannot reconstruct").all_inner_texts()

    # Two reconstructions (and the truth, for the sequence) stand apart, each with all its cameras; the
    # photo's clouds are hidden.
    assert {"raw", "ghost"} <= set(mv.layout.boxes) and mv.active
    names = list(mv.layout.boxes)
    for left, right in zip(names, names[1:]):
        assert mv.layout.boxes[left].hi[0] < mv.layout.boxes[right].lo[0]
    assert all(len(mv.layout.frustums[n]) == expected for n in ("raw", "ghost"))
    assert not mv._roots["single"].visible and mv._roots["multi"].visible
    page.wait_for_function(f"() => ({CANVAS_SIGNATURE_JS})() !== {before} && ({CANVAS_DRAWN_JS})() > 0.03", polling=500)
    render = tab.client.get_render(240, 320, timeout=60.0)
    assert (np.abs(render.astype(int) - 255).max(axis=2) > 30).mean() > 0.02
    shot = Path(os.environ.get("GHOST_VIZ_ARTIFACTS", tmp_path)) / "e2e-multiview.png"  # CI may keep it
    shot.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(shot))

    # Both reconstructions download, as PLY.
    stem = "uploads" if expected == 4 else "scene-000"
    for row, label in (("raw", "Reconstruction: raw views"), ("ghost", "Reconstruction: GHOST views")):
        with page.expect_download(timeout=TIMEOUT * 1000) as download:
            page.get_by_role("button", name=label).click()
        saved = tmp_path / download.value.suggested_filename
        download.value.save_as(str(saved))
        assert saved.name == f"ghost-{stem}-multiview-{row}.ply"
        cloud = trimesh.load(saved)
        assert len(cloud.vertices) == int(mv.result.reconstructions[row].valid.sum())
