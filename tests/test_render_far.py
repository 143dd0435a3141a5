"""scripts/render_far.py on the real renderer: the camera moves back along its line of sight, the depth
it writes is measured from the moved camera, and the command line renders a frame (tiny Mitsuba renders)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
SCRIPT = SCRIPTS / "render_far.py"
WIDTH, HEIGHT = 129, 97  # odd: the centre pixel lies on the optical axis


@pytest.fixture(scope="module")
def renderers(shared_renderer):
    """The renderer as it is, and a second copy of it patched to put the camera twice as far."""
    sys.path.insert(0, str(SCRIPTS))
    try:
        import render_far
    finally:
        sys.path.remove(str(SCRIPTS))
    near, far = render_far.load_renderer(shared_renderer), render_far.load_renderer(shared_renderer)
    near.pick_variant()
    render_far.move_camera_back(far, 2.0, 2.0)
    return near, far


def test_the_camera_moves_back_along_its_line_of_sight(renderers, tmp_path):
    import mitsuba as mi

    near, far = renderers
    (tmp_path / "near").mkdir()
    (tmp_path / "far").mkdir()
    near_scenes, near_camera = near.build_scenes(np.random.default_rng(4), WIDTH, HEIGHT, 4, tmp_path / "near")
    far_scenes, far_camera = far.build_scenes(np.random.default_rng(4), WIDTH, HEIGHT, 4, tmp_path / "far")
    target = near_camera["target"]
    np.testing.assert_allclose(far_camera["target"], target)
    distance = np.linalg.norm(near_camera["origin"] - target)
    np.testing.assert_allclose(far_camera["origin"] - target, 2 * (near_camera["origin"] - target))
    assert set(far_scenes) == set(near_scenes)

    def depth(renderer, scene: dict, camera: dict) -> np.ndarray:
        return renderer.geometry(np.array(mi.render(mi.load_dict(scene), seed=0)), camera)[0]

    for name in ("aov", "aov_background"):  # every sensor moved, and depth is measured from where it went
        near_depth = depth(near, near_scenes[name], near_camera)
        far_depth = depth(far, far_scenes[name], far_camera)
        centre = (HEIGHT // 2, WIDTH // 2)  # its ray passes through the target: it hits the same point
        assert near_depth[centre] > 0 and far_depth[centre] > 0
        assert far_depth[centre] - near_depth[centre] == pytest.approx(distance, abs=0.02)
        assert np.median(far_depth[far_depth > 0]) > 1.5 * np.median(near_depth[near_depth > 0])


def test_the_command_line_renders_a_frame(shared_renderer, tmp_path):
    run = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            "--renderer",
            str(shared_renderer),
            "--distance-scale",
            "1.5",
            "2",
            "--out",
            str(tmp_path),
            "--count",
            "1",
            "--seed",
            "5",
            "--width",
            "64",
            "--height",
            "48",
            "--spp",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    for folder in ("rgb-imgs", "opaque-rgb-imgs", "background-imgs", "depth-imgs-rectified", "json-files"):
        assert len(list((tmp_path / folder).iterdir())) == 1, folder
