"""Render each synth-v1-style scene from a sequence of camera poses: multi-view data with known poses.

../shared/tools/render_scenes.py renders one view of each scene. Multi-view reconstruction needs
several views of the same glass with the cameras that took them, so this script builds one scene as
the renderer does and renders it from ``--views`` poses on an arc around the renderer's look-at
target: at its distance and elevation (``--path orbit``), or with the slow drift of a hand-held
camera in elevation, distance and aim (``--path handheld``). Every view is written in the renderer's
per-frame layout (same files, encodings, mask rule and json), one folder per scene:

  <out>/scene-000/rgb-imgs/000000000-rgb.jpg ... json-files/000000000-masks.json   one frame per view
  <out>/scene-000/cameras.json    K and world_to_camera per view (OpenCV camera axes, metres, z up)
  <out>/scene-000/objects.ply     the transparent objects' meshes, merged, in the world frame

Scene i is drawn from its own generator, seeded by ``--seed`` and i, so ``--start`` extends a set with
the scenes a longer run would have rendered. A sequence keeps all its views, even those where the
glass is small or out of sight, and uses one exposure (set on its first view) as one camera would.

It uses the renderer as a library instead of copying it: ``build_scenes`` builds the scene, every
sensor of it is moved to each pose as scripts/render_far.py moves them, and ``geometry``,
``to_srgb8`` and ``write_exr`` make the files.

    DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM-19.so \\
      python scripts/render_sequences.py --renderer ../shared/tools/render_scenes.py \\
      --out runs/sequences --scenes 8 --views 12 --seed 61 --width 256 --height 192 --spp 40 \\
      [--hdri ../shared/data/hdri] [--path orbit|handheld] [--arc 100]

Needs the renderer's own dependencies (its docstring), not the project's.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import trimesh
from render_lookalikes import load_renderer

DEFAULT_RENDERER = Path(__file__).resolve().parents[2] / "shared" / "tools" / "render_scenes.py"
AZIMUTH_RANGE = 60.0  # degrees either side of -y, build_scenes' own range: the wall stays behind the objects
HANDHELD = {"elevation_deg": 5.0, "distance_frac": 0.10, "target_m": 0.01}  # the drift's largest excursions
FOLDERS = (
    "rgb-imgs",
    "background-imgs",
    "opaque-rgb-imgs",
    "segmentation-masks",
    "depth-imgs-rectified",
    "background-depth-imgs",
    "camera-normals",
    "json-files",
)
CONVENTION = "OpenCV: x right, y down, z forward; world_to_camera maps world points (metres, z up) to camera points"


# ---------------------------------------------------------------- camera path
def spherical(camera: dict) -> tuple[float, float, float]:
    """Distance, elevation and azimuth (radians) of the camera about its target, as build_scenes draws them:
    origin = target + d (sin(az) cos(el), -cos(az) cos(el), sin(el))."""
    offset = np.asarray(camera["origin"], dtype=np.float64) - camera["target"]
    distance = float(np.linalg.norm(offset))
    return distance, math.asin(offset[2] / distance), math.atan2(offset[0], -offset[1])


def arc_azimuths(centre: float, arc: float, views: int) -> np.ndarray:
    """``views`` azimuths (radians) evenly over ``arc`` radians about ``centre``, shifted (and the arc
    shortened if it must) to stay within +-AZIMUTH_RANGE, where the renderer's cameras are."""
    limit = math.radians(AZIMUTH_RANGE)
    arc = min(arc, 2 * limit)
    centre = float(np.clip(centre, -limit + arc / 2, limit - arc / 2))
    if views == 1:
        return np.array([centre])
    return centre + np.linspace(-arc / 2, arc / 2, views)


def smooth_drift(rng, views: int, dims: int) -> np.ndarray:
    """(views, dims) in [-1, 1] that varies slowly along the path: a random walk, smoothed, centred and scaled."""
    if views < 2:
        return np.zeros((views, dims))
    walk = np.cumsum(rng.normal(size=(views + 8, dims)), axis=0)  # 8 more so the smoothing has no edge
    kernel = np.exp(-0.5 * (np.arange(-4, 5) / 2.0) ** 2)
    walk = np.stack([np.convolve(walk[:, d], kernel / kernel.sum(), mode="valid") for d in range(dims)], 1)
    walk -= walk.mean(0)
    return walk / np.maximum(np.abs(walk).max(0), 1e-9)


def camera_path(rng, camera: dict, views: int, path: str, arc_deg: float) -> list[dict]:
    """One camera dict {origin, target, fov_x} per view, on the arc about the renderer's target."""
    distance, elevation, azimuth = spherical(camera)
    azimuths = arc_azimuths(azimuth, math.radians(arc_deg), views)
    distances = np.full(views, distance)
    elevations = np.full(views, elevation)
    targets = np.repeat(np.asarray(camera["target"], dtype=np.float64)[None], views, 0)
    if path == "handheld":  # hand-held wobble, not jitter: each pose is near the one before
        drift = smooth_drift(rng, views, 5)
        elevations += math.radians(HANDHELD["elevation_deg"]) * drift[:, 0]
        distances *= 1 + HANDHELD["distance_frac"] * drift[:, 1]
        targets += HANDHELD["target_m"] * drift[:, 2:5]
    cameras = []
    for d, el, az, target in zip(distances, elevations, azimuths, targets):
        origin = target + d * np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])
        cameras.append({"origin": origin, "target": target, "fov_x": camera["fov_x"]})
    return cameras


def at_view(rs, scenes: dict, camera: dict) -> dict:
    """The scenes with every sensor (the path-traced ones and the AOV ones) at this view's pose."""
    to_world = rs.look_at(camera["origin"], camera["target"])
    return {name: dict(scene, sensor=dict(scene["sensor"], to_world=to_world)) for name, scene in scenes.items()}


# ---------------------------------------------------------------- cameras.json
def intrinsics(fov_x_deg: float, width: int, height: int) -> np.ndarray:
    """K as ghost.data.cleargrasp reads it from a frame's json (the fov spans the film edge to edge,
    square pixels, principal point at ((W - 1) / 2, (H - 1) / 2) with pixel centres at integers)."""
    fx = (width / 2) / math.tan(math.radians(fov_x_deg) / 2)
    return np.array([[fx, 0.0, (width - 1) / 2], [0.0, fx, (height - 1) / 2], [0.0, 0.0, 1.0]])


def world_to_camera(rs, camera: dict) -> np.ndarray:
    """4x4 from the renderer's camera frame: camera-to-world rotation columns [right, -up, fwd] (OpenCV)."""
    fwd, right, up = rs.camera_frame(camera["origin"], camera["target"])
    rotation = np.stack([right, -up, fwd], axis=1)  # camera to world
    out = np.eye(4)
    out[:3, :3] = rotation.T
    out[:3, 3] = -rotation.T @ camera["origin"]
    return out


def cameras_record(rs, cameras: list[dict], width: int, height: int, path: str, generator: dict) -> dict:
    views = [
        {
            "name": f"{i:09d}",
            "K": intrinsics(camera["fov_x"], width, height).tolist(),
            "world_to_camera": world_to_camera(rs, camera).tolist(),
        }
        for i, camera in enumerate(cameras)
    ]
    return {"convention": CONVENTION, "views": views, "path": path, "generator": generator}


def glass_meshes(scenes: dict) -> trimesh.Trimesh:
    """The transparent objects as Mitsuba loads them: the PLYs (world frame, metres) build_scenes wrote."""
    glass = set(scenes["transparent"]) - set(scenes["background"])
    meshes = [trimesh.load(scenes["transparent"][key]["filename"], force="mesh") for key in sorted(glass)]
    return trimesh.util.concatenate(meshes)


# ---------------------------------------------------------------- one view
def render_view(rs, scenes: dict, camera: dict, seed: int) -> dict:
    """The three path-traced renders (linear, not exposed) and the geometry of one view, as render_one's."""
    mi = rs.mi
    loaded = {name: mi.load_dict(scene) for name, scene in scenes.items()}
    out = {k: np.array(mi.render(loaded[k], seed=seed)) for k in ("transparent", "background", "opaque")}
    out["depth"], out["normals"] = rs.geometry(np.array(mi.render(loaded["aov"], seed=seed)), camera)
    out["depth_bg"], _ = rs.geometry(np.array(mi.render(loaded["aov_background"], seed=seed)), camera)
    return out


def exposure_of(transparent: np.ndarray) -> float:
    """render_one's camera exposure for HDRI-lit scenes: the 97th percentile of the input photo to 0.8."""
    lum = np.clip(transparent[..., :3], 0, None).mean(-1)
    return float(np.clip(0.8 / max(np.percentile(lum, 97), 1e-6), 0.05, 20.0))


def write_frame(rs, out: Path, stem: str, view: dict, exposure: float, camera: dict, size: tuple, spp: int) -> int:
    """The frame's files, as render_one writes them (even when its mask is small). Returns the mask's pixels."""
    width, height = size
    depth, depth_bg = view["depth"], view["depth_bg"]
    mask = (depth > 0) & (np.abs(depth - depth_bg) > 1e-4)  # render_one's rule: removing the glass changes the hit
    q = [cv2.IMWRITE_JPEG_QUALITY, 95]
    cv2.imwrite(str(out / "rgb-imgs" / f"{stem}-rgb.jpg"), rs.to_srgb8(view["transparent"] * exposure), q)
    cv2.imwrite(str(out / "background-imgs" / f"{stem}-background.jpg"), rs.to_srgb8(view["background"] * exposure), q)
    cv2.imwrite(str(out / "opaque-rgb-imgs" / f"{stem}-opaque-rgb.jpg"), rs.to_srgb8(view["opaque"] * exposure), q)
    cv2.imwrite(str(out / "segmentation-masks" / f"{stem}-segmentation-mask.png"), mask.astype(np.uint8) * 255)
    rs.write_exr(out / "depth-imgs-rectified" / f"{stem}-depth-rectified.exr", depth)
    rs.write_exr(out / "background-depth-imgs" / f"{stem}-background-depth.exr", depth_bg)
    rs.write_exr(out / "camera-normals" / f"{stem}-cameraNormals.exr", view["normals"])
    fov_x = math.radians(camera["fov_x"])
    fov_y = 2 * math.atan(math.tan(fov_x / 2) * height / width)
    meta = {
        "image": {"width_px": width, "height_px": height},
        "camera": {"field_of_view": {"x_axis_rads": fov_x, "y_axis_rads": fov_y}},
        "generator": {
            "renderer": f"mitsuba {rs.mi.__version__}",
            "spp": spp,
            "normals": "camera frame: x right, y up, z towards the camera",
            "depth": "z-depth along the optical axis, metres; 0 = no surface",
        },
    }
    (out / "json-files" / f"{stem}-masks.json").write_text(json.dumps(meta, indent=1))
    return int(mask.sum())


# ---------------------------------------------------------------- one scene
def render_sequence(rs, out: Path, index: int, args, variant: str) -> None:
    rng = np.random.default_rng(args.seed * 1_000_003 + index)  # scene i is the same whatever --start is
    size = (args.width, args.height)
    for folder in FOLDERS:
        (out / folder).mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:  # the scene's meshes live here while its views render
        scenes, camera = rs.build_scenes(rng, args.width, args.height, args.spp, Path(tmp), args.hdri)
        cameras = camera_path(rng, camera, args.views, args.path, args.arc)
        seeds = [int(s) for s in rng.integers(1 << 30, size=args.views)]  # one per view, for all its renders
        glass_meshes(scenes).export(out / "objects.ply")
        exposure, t0 = 1.0, time.time()
        for i, (view_camera, seed) in enumerate(zip(cameras, seeds)):
            view = render_view(rs, at_view(rs, scenes, view_camera), view_camera, seed)
            if i == 0 and args.hdri is not None:  # one camera, one exposure for the whole sequence
                exposure = exposure_of(view["transparent"])
            glass_px = write_frame(rs, out, f"{i:09d}", view, exposure, view_camera, size, args.spp)
            print(
                f"[{variant}] {out.name} view {i + 1}/{args.views}  glass {glass_px} px  "
                f"{(time.time() - t0) / (i + 1):.2f} s/view",
                flush=True,
            )
    generator = {
        "renderer": f"mitsuba {rs.mi.__version__}",
        "variant": variant,
        "scenes": "render_scenes.build_scenes",
        "spp": args.spp,
        "seed": args.seed,
        "scene_index": index,
        "width": args.width,
        "height": args.height,
        "hdri": None if args.hdri is None else str(args.hdri),
        "arc_deg": args.arc,
        "exposure": exposure,
        "view_seeds": seeds,
    }
    record = cameras_record(rs, cameras, args.width, args.height, args.path, generator)
    (out / "cameras.json").write_text(json.dumps(record, indent=1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--renderer", type=Path, default=DEFAULT_RENDERER, help="path of render_scenes.py")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--scenes", type=int, default=1)
    parser.add_argument("--views", type=int, default=12)
    parser.add_argument("--start", type=int, default=0, help="index of the first scene (to extend a set)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--spp", type=int, default=48)
    parser.add_argument("--hdri", type=Path, default=None, help="folder of equirectangular .exr environment maps")
    parser.add_argument("--path", choices=("orbit", "handheld"), default="orbit")
    parser.add_argument("--arc", type=float, default=100.0, help="degrees of azimuth the views spread over")
    args = parser.parse_args()
    if args.views < 1 or args.scenes < 1:
        parser.error("--views and --scenes must be at least 1")
    rs = load_renderer(args.renderer)
    variant = rs.pick_variant()
    for index in range(args.start, args.start + args.scenes):
        render_sequence(rs, args.out / f"scene-{index:03d}", index, args, variant)


if __name__ == "__main__":
    main()
