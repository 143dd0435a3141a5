"""scripts/render_clutter.py: glass objects in touching groups, trays, and the command line on the
real renderer (a tiny Mitsuba render)."""

from __future__ import annotations

import itertools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


@pytest.fixture(scope="module")
def render_clutter():
    sys.path.insert(0, str(SCRIPTS))
    try:
        import render_clutter
    finally:
        sys.path.remove(str(SCRIPTS))
    return render_clutter


def test_a_group_touches_and_no_object_is_inside_another(render_clutter):
    import trimesh

    radii = []

    def cylinder(rng):
        radii.append(float(rng.uniform(0.02, 0.05)))
        return trimesh.creation.cylinder(radius=radii[-1], height=float(rng.uniform(0.05, 0.2)), sections=64)

    for seed in range(5):
        radii.clear()
        group = render_clutter.touching_group(cylinder, np.random.default_rng(seed), 3)
        parts = group.split(only_watertight=False)
        assert len(parts) == 3
        assert abs(group.bounds[0][2]) < 1e-9  # it stands on the table
        centres = [p.bounds.mean(0)[:2] for p in parts]
        radius = {id(p): (p.bounds[1][0] - p.bounds[0][0]) / 2 for p in parts}
        gaps = {
            (i, j): np.linalg.norm(centres[i] - centres[j]) - radius[id(parts[i])] - radius[id(parts[j])]
            for i, j in itertools.combinations(range(3), 2)
        }
        tolerance = 0.004  # the footprints are sampled surfaces
        assert all(gap > -tolerance for gap in gaps.values()), gaps  # none inside another
        for k in range(3):  # each touches another (within the gap and the sampling)
            nearest = min(gap for pair, gap in gaps.items() if k in pair)
            assert nearest < render_clutter.GAP[1] + tolerance, gaps


def test_the_tray_encloses_the_region_the_objects_keep_to(render_clutter):
    tray = render_clutter.tray_mesh(np.random.default_rng(0))
    (x0, y0, z0), (x1, y1, z1) = tray.bounds
    hx, hy = render_clutter.TRAY_REGION
    assert x0 < -hx - render_clutter.TRAY_MARGIN and x1 > hx + render_clutter.TRAY_MARGIN
    assert y0 < -hy - render_clutter.TRAY_MARGIN and y1 > hy + render_clutter.TRAY_MARGIN
    assert 0.04 <= z1 <= 0.12 and z0 < 0


def test_the_command_line_renders_cluttered_frames(shared_renderer, tmp_path):
    run = subprocess.run(
        [sys.executable, str(SCRIPTS / "render_clutter.py"), "--renderer", str(shared_renderer), "--tray", "1",
         "--group-max", "3", "--out", str(tmp_path), "--count", "1", "--seed", "5", "--width", "64",
         "--height", "48", "--spp", "2"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    for folder in ("rgb-imgs", "opaque-rgb-imgs", "background-imgs", "segmentation-masks", "depth-imgs-rectified"):
        assert len(list((tmp_path / folder).iterdir())) == 1, folder


def test_bad_options_are_refused(render_clutter, shared_renderer):
    run = subprocess.run(
        [sys.executable, str(SCRIPTS / "render_clutter.py"), "--renderer", str(shared_renderer), "--tray", "2",
         "--out", "unused", "--count", "1"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert run.returncode == 2 and "--tray" in run.stderr
