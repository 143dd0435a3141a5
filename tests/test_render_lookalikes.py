"""scripts/render_lookalikes.py on the real renderer: the look-alikes are in every render of a scene and
never in its mask, and the command line renders a frame (tiny Mitsuba renders, scalar back end if no LLVM)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "render_lookalikes.py"
WIDTH, HEIGHT = 64, 48


@pytest.fixture(scope="module")
def renderer(shared_renderer):
    spec = importlib.util.spec_from_file_location("render_lookalikes", SCRIPT)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    rs = script.load_renderer(shared_renderer)
    rs.pick_variant()
    script.add_lookalikes(rs, 3, 3)
    return rs


def test_every_render_of_a_scene_holds_the_lookalikes_and_only_glass_differs(renderer, tmp_path):
    scenes, _ = renderer.build_scenes(np.random.default_rng(0), WIDTH, HEIGHT, 4, tmp_path)
    for name, scene in scenes.items():
        assert {"lookalike0", "lookalike1", "lookalike2"} <= set(scene), name
    glass = set(scenes["transparent"]) - set(scenes["background"])
    assert glass and all(key.startswith("glass") for key in glass)
    assert set(scenes["opaque"]) == set(scenes["transparent"])  # the painted twin of the same glass


def test_where_a_lookalike_is_seen_the_mask_is_empty(renderer, tmp_path):
    import mitsuba as mi

    scenes, camera = renderer.build_scenes(np.random.default_rng(3), WIDTH, HEIGHT, 4, tmp_path)

    def depth(scene: dict) -> np.ndarray:
        return renderer.geometry(np.array(mi.render(mi.load_dict(scene), seed=0)), camera)[0]

    with_glass = depth(scenes["aov"])
    without_lookalikes = depth({k: v for k, v in scenes["aov"].items() if not k.startswith("lookalike")})
    background = depth(scenes["aov_background"])
    mask = (with_glass > 0) & (np.abs(with_glass - background) > 1e-4)  # the renderer's own rule
    lookalike_seen = (with_glass > 0) & (np.abs(with_glass - without_lookalikes) > 1e-4)
    assert mask.sum() > 20 and lookalike_seen.sum() > 20, "this seed must show both glass and look-alikes"
    assert not (mask & lookalike_seen).any()


def test_the_command_line_renders_a_frame(shared_renderer, tmp_path):
    run = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            "--renderer",
            str(shared_renderer),
            "--out",
            str(tmp_path),
            "--count",
            "1",
            "--seed",
            "5",
            "--width",
            str(WIDTH),
            "--height",
            str(HEIGHT),
            "--spp",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    for folder in (
        "rgb-imgs",
        "background-imgs",
        "opaque-rgb-imgs",
        "segmentation-masks",
        "depth-imgs-rectified",
        "background-depth-imgs",
        "camera-normals",
        "json-files",
    ):
        assert len(list((tmp_path / folder).iterdir())) == 1, folder
