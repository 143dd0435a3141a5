"""Render synth-v1-style frames from farther away: training frames for mono-lite's metric scale.

../shared/tools/render_scenes.py puts its camera 0.28-0.6 m from the objects. Real photos of glass
on a table are taken from farther too (ClearGrasp's D435 frames: 0.6-0.9 m with a 70-degree field of
view), so a depth model trained only on those renders regresses towards nearer depths. This script
renders the same scenes (layout, masks, depth, normals, backgrounds, painted twins) with the camera
moved back along its own line of sight by a factor drawn from ``--distance-scale LO HI`` for each
scene; the look-at target, field of view and everything else stay the renderer's.

It wraps the renderer instead of copying it: ``build_scenes`` is wrapped to move every sensor of the
scene (the path-traced ones and the AOV ones) and the camera record that the depth and normals are
computed from.

    DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM-19.so \\
      python scripts/render_far.py --renderer ../shared/tools/render_scenes.py --distance-scale 1.3 2.3 \\
      --out runs/far --count 400 --seed 50 --width 256 --height 192 --spp 32 [--hdri ../shared/data/hdri]

Needs the renderer's own dependencies (its docstring), not the project's.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from render_lookalikes import load_renderer


def move_camera_back(rs, low: float, high: float) -> None:
    """Patch the renderer so that each scene's camera is ``U(low, high)`` times as far from its target."""
    build_scenes = rs.build_scenes

    def build_scenes_from_farther(rng, width, height, spp, tmp, hdri_dir=None):
        scenes, camera = build_scenes(rng, width, height, spp, tmp, hdri_dir)
        target = camera["target"]
        origin = target + float(rng.uniform(low, high)) * (camera["origin"] - target)
        to_world = rs.look_at(origin, target)
        for scene in scenes.values():
            scene["sensor"] = dict(scene["sensor"], to_world=to_world)
        return scenes, dict(camera, origin=origin)

    rs.build_scenes = build_scenes_from_farther


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--renderer", type=Path, required=True, help="path of render_scenes.py")
    parser.add_argument(
        "--distance-scale",
        type=float,
        nargs=2,
        default=(1.3, 2.3),
        metavar=("LO", "HI"),
        help="the camera's distance from its target is multiplied by U(LO, HI) per scene",
    )
    args, renderer_args = parser.parse_known_args()
    low, high = args.distance_scale
    if not 0 < low <= high:
        parser.error("--distance-scale needs 0 < LO <= HI")
    rs = load_renderer(args.renderer)
    move_camera_back(rs, low, high)
    sys.argv = [str(args.renderer), *renderer_args]  # the rest is the renderer's own command line
    rs.main()


if __name__ == "__main__":
    main()
