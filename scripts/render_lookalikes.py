"""Render synth-v1-style frames that add opaque look-alikes of the glass: hard negatives for TransDINO.

TransDINO's false positives on val are mostly opaque objects shaped like the glass (spheres,
cylinders, boxes), away from any glass. synth-v1 has 0-2 such distractors a scene and only boxes,
spheres and cylinders; this script renders the same scenes as ../shared/tools/render_scenes.py (same
layout, masks, depth, normals, backgrounds, painted twins) with 1-3 more opaque objects made from
the glass's own shapes (bottles, tumblers, tori, capsules too), in one of three finishes a real
table has: a textured diffuse surface, glossy plastic or ceramic (`roughplastic`, which gives the
specular highlights glass has), or brushed metal (`roughconductor`, which reflects as glass does).
They are part of every render of the scene, background and opaque twin included, so they are
never in the mask.

It wraps the renderer instead of copying it: `place_on_table` is wrapped to learn the scene's list of
occupied spots, and `build_scenes` to add the look-alikes after the original scene is built.

    DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM-19.so \\
      python scripts/render_lookalikes.py --renderer ../shared/tools/render_scenes.py \\
      --out runs/lookalikes --count 600 --seed 12 --width 256 --height 192 --spp 40 [--hdri ../shared/data/hdri]

Needs the renderer's own dependencies (its docstring), not the project's.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path


def load_renderer(path: Path):
    spec = importlib.util.spec_from_file_location("render_scenes", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def lookalike_bsdf(rs, rng) -> dict:
    """An opaque finish: textured diffuse (40 %), glossy plastic (40 %) or rough metal (20 %)."""
    finish = rng.uniform()
    if finish < 0.4:
        return {"type": "diffuse", "reflectance": rs.bitmap(rs.any_texture(rng, 256), float(rng.uniform(1, 4)))}
    if finish < 0.8:
        # half plain (ceramic, painted plastic), half textured (labels, printed packaging)
        colour = (
            {"type": "rgb", "value": rng.uniform(0.05, 0.95, 3).tolist()}
            if rng.uniform() < 0.5
            else rs.bitmap(rs.any_texture(rng, 256), float(rng.uniform(1, 4)))
        )
        return {"type": "roughplastic", "diffuse_reflectance": colour, "alpha": float(rng.uniform(0.02, 0.3))}
    return {
        "type": "roughconductor",
        "material": str(rng.choice(["Al", "Cr", "Cu", "Au"])),
        "alpha": float(rng.uniform(0.05, 0.35)),
    }


def add_lookalikes(rs, min_count: int, max_count: int) -> None:
    """Patch the renderer so that every scene gets min_count..max_count opaque look-alikes."""
    place_on_table, build_scenes = rs.place_on_table, rs.build_scenes
    placed: list = []  # the spots build_scenes occupied, as its own list (it is local to build_scenes)

    def recording_place_on_table(mesh, rng, spots):
        nonlocal placed
        placed = spots
        return place_on_table(mesh, rng, spots)

    def build_scenes_with_lookalikes(rng, width, height, spp, tmp, hdri_dir=None):
        scenes, camera = build_scenes(rng, width, height, spp, tmp, hdri_dir)
        for i in range(int(rng.integers(min_count, max_count + 1))):
            mesh = place_on_table(rs.transparent_mesh(rng), rng, placed)
            shape = rs.mi_mesh(f"lookalike{i}", mesh, lookalike_bsdf(rs, rng), tmp, uv_scale=float(rng.uniform(3, 8)))
            for scene in scenes.values():  # in the background and opaque twins too: never in the mask
                scene[f"lookalike{i}"] = shape
        return scenes, camera

    rs.place_on_table = recording_place_on_table
    rs.build_scenes = build_scenes_with_lookalikes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--renderer", type=Path, required=True, help="path of render_scenes.py")
    parser.add_argument("--min-lookalikes", type=int, default=1)
    parser.add_argument("--max-lookalikes", type=int, default=3)
    args, renderer_args = parser.parse_known_args()
    rs = load_renderer(args.renderer)
    add_lookalikes(rs, args.min_lookalikes, args.max_lookalikes)
    sys.argv = [str(args.renderer), *renderer_args]  # the rest is the renderer's own command line
    rs.main()


if __name__ == "__main__":
    main()
