"""Render synth-v1-style frames of cluttered glass: objects touching one another, often in a tray.

../shared/tools/render_scenes.py stands 1-3 glass objects apart from each other on an open table.
Real photos of glass show them touching and hiding one another, lying on their side, in bins and
trays: ClearGrasp's synthetic frames are such scenes, and they are where TransDINO finds least of
the glass. This script renders the renderer's scenes with two changes, so that a network can learn
that glass is still glass there:

- each glass object becomes a group of 1 to ``--group-max`` objects that touch (each drawn by the
  renderer, so with its shapes, sizes and the renderer's share lying on their side), with one glass
  material per group;
- with probability ``--tray``, the objects stand in an open tray (a floor and four walls 4-12 cm
  high) of dark plastic half the time, else of one of the renderer's textures; its centre region
  then holds every object.

Everything else (lights, environment, camera, the painted twins, the masks, depth and normals) stays
the renderer's; the painted twin of a group is the same group, coated. ``--distance-scale`` moves
the camera back as ``scripts/render_far.py`` does (default 1: where the renderer puts it).

It wraps the renderer instead of copying it:

    DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM-19.so \\
      python scripts/render_clutter.py --renderer ../shared/tools/render_scenes.py \\
      --out runs/clutter --count 300 --seed 70 --width 256 --height 192 --spp 32 [--hdri ../shared/data/hdri]

Needs the renderer's own dependencies (its docstring), not the project's.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import trimesh
from render_far import move_camera_back
from render_lookalikes import load_renderer
from scipy.spatial import cKDTree

TRAY_REGION = (0.16, 0.12)  # half-extents (m) of where the objects' centres lie inside a tray
TRAY_MARGIN = 0.06  # from that region to the tray's inner walls
GAP = (0.001, 0.004)  # the clearance (m) between two objects of a group: they touch, as far as a camera sees


def _footprint_radius(mesh) -> float:
    lo, hi = mesh.bounds
    return float(np.linalg.norm((hi - lo)[:2]) / 2)


def _footprint(mesh: trimesh.Trimesh, rng) -> np.ndarray:
    """Points of the mesh's surface seen from above (N, 2): its footprint on the table."""
    points, _ = trimesh.sample.sample_surface(mesh, 1500, seed=int(rng.integers(1 << 31)))
    return points[:, :2]


def _clearance(points: np.ndarray, others: list[cKDTree]) -> float:
    return min(float(tree.query(points)[0].min()) for tree in others)


def touching_group(make_mesh, rng, size: int) -> trimesh.Trimesh:
    """Up to ``size`` objects of ``make_mesh`` (the renderer's glass objects), each turned about the
    vertical and slid against the others from a random side until their footprints are ``GAP``
    apart: they touch and none is inside another. One mesh, standing on z = 0."""
    members, trees = [], []
    for _ in range(size):
        mesh = make_mesh(rng)
        mesh.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 0, 1]))
        lo, hi = mesh.bounds
        mesh.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
        footprint = _footprint(mesh, rng)
        if members:
            # Along a random direction from the first object's centre, the nearest distance at which
            # the footprints are still the gap apart (bisection: inside it they overlap).
            angle = rng.uniform(0, 2 * np.pi)
            direction = np.array([math.cos(angle), math.sin(angle)])
            gap = rng.uniform(*GAP)
            near, far = 0.0, 2 * (_footprint_radius(trimesh.util.concatenate(members)) + _footprint_radius(mesh))
            for _ in range(20):
                middle = (near + far) / 2
                near, far = (middle, far) if _clearance(footprint + middle * direction, trees) < gap else (near, middle)
            offset = far * direction
            mesh.apply_translation([offset[0], offset[1], 0.0])
            footprint = footprint + offset
        members.append(mesh)
        trees.append(cKDTree(footprint))
    return trimesh.util.concatenate(members)


def tray_mesh(rng) -> trimesh.Trimesh:
    """An open tray around ``TRAY_REGION``: a floor 1 mm above the table and four walls."""
    hx, hy = TRAY_REGION[0] + TRAY_MARGIN, TRAY_REGION[1] + TRAY_MARGIN
    height, wall = rng.uniform(0.04, 0.12), 0.01
    boxes = [trimesh.creation.box(extents=(2 * hx + 2 * wall, 2 * hy + 2 * wall, 0.006),
                                  transform=trimesh.transformations.translation_matrix([0, 0, -0.002]))]  # fmt: skip
    for sx in (-1, 1):
        centre = [sx * (hx + wall / 2), 0, height / 2]
        boxes.append(trimesh.creation.box(extents=(wall, 2 * hy + 2 * wall, height),
                                          transform=trimesh.transformations.translation_matrix(centre)))  # fmt: skip
    for sy in (-1, 1):
        centre = [0, sy * (hy + wall / 2), height / 2]
        boxes.append(trimesh.creation.box(extents=(2 * hx, wall, height),
                                          transform=trimesh.transformations.translation_matrix(centre)))  # fmt: skip
    return trimesh.util.concatenate(boxes)


def tray_bsdf(rs, rng) -> dict:
    if rng.uniform() < 0.5:  # dark plastic, like the bins of ClearGrasp's scenes
        grey = float(rng.uniform(0.02, 0.15))
        return {"type": "roughplastic", "diffuse_reflectance": {"type": "rgb", "value": [grey] * 3},
                "alpha": float(rng.uniform(0.05, 0.3))}  # fmt: skip
    return {"type": "diffuse", "reflectance": rs.bitmap(rs.any_texture(rng, 256), float(rng.uniform(2, 6)))}


def clutter(rs, group_max: int, tray_probability: float) -> None:
    """Patch the renderer: glass objects in touching groups; trays with ``tray_probability``."""
    single_mesh, place_on_table, build_scenes = rs.transparent_mesh, rs.place_on_table, rs.build_scenes
    in_tray = [False]

    def grouped_mesh(rng):
        return touching_group(single_mesh, rng, int(rng.integers(1, group_max + 1)))

    def place_in_tray(mesh, rng, placed):
        """The renderer's placement, over the tray's region instead of the whole table, groups
        allowed to touch one another."""
        if not in_tray[0]:
            return place_on_table(mesh, rng, placed)
        mesh.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 0, 1]))
        radius = _footprint_radius(mesh)
        for _ in range(50):
            x, y = rng.uniform(-TRAY_REGION[0], TRAY_REGION[0]), rng.uniform(-TRAY_REGION[1], TRAY_REGION[1])
            if all(math.hypot(x - px, y - py) > 0.8 * (radius + pr) for px, py, pr in placed):
                break
        placed.append((x, y, radius))
        lo, hi = mesh.bounds
        mesh.apply_translation([x - (lo[0] + hi[0]) / 2, y - (lo[1] + hi[1]) / 2, -lo[2]])
        return mesh

    def build_cluttered_scenes(rng, width, height, spp, tmp, hdri_dir=None):
        in_tray[0] = bool(rng.uniform() < tray_probability)
        scenes, camera = build_scenes(rng, width, height, spp, tmp, hdri_dir)
        if in_tray[0]:
            tray = rs.mi_mesh("tray", tray_mesh(rng), tray_bsdf(rs, rng), tmp)
            for scene in scenes.values():
                scene["tray"] = tray
        return scenes, camera

    rs.transparent_mesh = grouped_mesh
    rs.place_on_table = place_in_tray
    rs.build_scenes = build_cluttered_scenes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--renderer", type=Path, required=True, help="path of render_scenes.py")
    parser.add_argument("--group-max", type=int, default=3, help="at most this many glass objects per group")
    parser.add_argument("--tray", type=float, default=0.5, help="probability that a scene's objects are in a tray")
    parser.add_argument("--distance-scale", type=float, nargs=2, default=(1.0, 1.0), metavar=("LO", "HI"),
                        help="the camera's distance from its target is multiplied by U(LO, HI) per scene")  # fmt: skip
    args, renderer_args = parser.parse_known_args()
    if args.group_max < 1 or not 0 <= args.tray <= 1:
        parser.error("--group-max needs at least 1 and --tray a probability")
    low, high = args.distance_scale
    if not 0 < low <= high:
        parser.error("--distance-scale needs 0 < LO <= HI")
    rs = load_renderer(args.renderer)
    clutter(rs, args.group_max, args.tray)
    if (low, high) != (1.0, 1.0):
        move_camera_back(rs, low, high)
    sys.argv = [str(args.renderer), *renderer_args]  # the rest is the renderer's own command line
    rs.main()


if __name__ == "__main__":
    main()
