"""TabRecording: one rerun recording per browser tab, ``<session-dir>/<timestamp>-tab<id>.rrd``.

Per run (timeline ``run``): the input and every layer as images; for each of the raw, GHOST and
ground-truth clouds a camera (``world/<cloud>/camera``: a Pinhole with the run's one K, in the OpenCV
RDF frame) holding its image and its full-resolution depth as a DepthImage (uint16 millimetres, which
rerun back-projects itself), plus the back-projected points thinned to ``RECORDING_POINTS``; the
metrics as scalars and as a markdown table. The default blueprint puts the 3D views side by side above
the layer strip. A 640x480 run adds 2-3 MB.

A tab's recording stops growing at ``MAX_RECORDING_BYTES``; the tab says so once (``log_run``
returns False from then on), and reloading the tab starts a new one.

The file sink is flushed after every run, so the data before a crash is on disk, but rerun writes the
footer that ``rerun rrd verify`` requires only on a clean close. Each open recording therefore has a
``.open`` marker beside it, removed on close; ``repair_recordings`` (run when the app starts) rewrites
every recording whose marker survived a crash with ``rerun rrd merge``, which adds the footer.
"""

from __future__ import annotations

import logging
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ghost.visualize import layer_images, to_uint8
from ghost_viz.multiview_data import ROW_TITLES, MultiViewResult
from ghost_viz.multiview_data import metrics_markdown as metrics_table
from ghost_viz.multiview_scene import SceneCloud
from ghost_viz.panels import metrics_markdown
from ghost_viz.scene import Cloud
from ghost_viz.state import CLOUD_TITLES, CLOUDS, RunResult

log = logging.getLogger(__name__)

RECORDING_POINTS = 20_000  # per cloud; the DepthImage beside it keeps every pixel
MULTIVIEW_POINTS = 100_000  # per multi-view cloud: its views' images are logged beside it
MAX_RECORDING_BYTES = 256 * 2**20  # per tab: about 100 runs of a 640x480 photo
OPEN_SUFFIX = ".open"

LAYER_TITLES = {
    "rgb": "RGB", "mask": "Mask", "alpha": "Alpha", "foreground": "Foreground x Alpha", "normal": "Normals",
    "confidence": "Confidence", "textured": "Textured", "composite": "Composite",
}  # fmt: skip


def blueprint() -> rrb.Blueprint:
    """A tab per mode. One photo: 3D views of the three clouds side by side, the layers below, the metrics
    at the bottom. Multi-view: the reconstructions and the ground truth side by side, Table 4 below."""
    views_3d = [rrb.Spatial3DView(origin=f"world/{name}", name=CLOUD_TITLES[name]) for name in CLOUDS]
    layers = [rrb.Spatial2DView(origin=f"layers/{key}", name=title) for key, title in LAYER_TITLES.items()]
    depth = [rrb.Spatial2DView(origin=f"world/{name}/camera", name=f"depth: {CLOUD_TITLES[name]}") for name in CLOUDS]
    multiview = [rrb.Spatial3DView(origin=f"multiview/{name}", name=title) for name, title in ROW_TITLES.items()]
    return rrb.Blueprint(
        rrb.Tabs(
            rrb.Vertical(
                rrb.Horizontal(*views_3d),
                rrb.Horizontal(*layers),
                rrb.Horizontal(
                    *depth,
                    rrb.TextDocumentView(origin="metrics/table", name="metrics"),
                    rrb.TimeSeriesView(origin="metrics", name="metrics per run"),
                ),
                row_shares=[3, 1, 1],
                name="One photo",
            ),
            rrb.Vertical(
                rrb.Horizontal(*multiview),
                rrb.TextDocumentView(origin="multiview/metrics", name="Table 4"),
                row_shares=[3, 1],
                name="Multi-view",
            ),
        ),
        collapse_panels=True,
    )


def recording_path(session_dir: str | Path, tab_id: int, *, now: float | None = None) -> Path:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(time.time() if now is None else now))
    return Path(session_dir) / f"{stamp}-tab{tab_id}.rrd"


class TabRecording:
    """A rerun RecordingStream with a file sink of its own (one per tab, never the global stream)."""

    def __init__(self, path: str | Path, *, tab_id: int, max_bytes: int = MAX_RECORDING_BYTES) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.marker = open_marker(self.path)
        self.marker.touch()
        self.stream = rr.RecordingStream("ghost-viz", recording_id=f"{self.path.stem}")
        self.stream.save(self.path, default_blueprint=blueprint())
        self.stream.log("world", rr.ViewCoordinates.RDF, static=True)
        self.stream.flush()
        self.tab_id = tab_id
        self.max_bytes = max_bytes
        self.closed = False

    @property
    def full(self) -> bool:
        return self.path.is_file() and self.path.stat().st_size >= self.max_bytes

    def log_run(self, result: RunResult, clouds: dict[str, Cloud]) -> bool:
        """Log one run (see the module docstring) and flush it to disk; False when the cap stopped it."""
        if self.closed:
            return True
        if self.full:
            return False
        rec = self.stream
        rec.set_time("run", sequence=result.index)
        layers = result.layers
        h, w = layers.input_size
        rec.log("input/rgb", rr.Image(to_uint8(layers.rgb)).compress(jpeg_quality=90))
        rec.log("input/name", rr.TextDocument(result.sample.name))
        for key, image in layer_images(layers).items():
            entry = rr.Image(image)
            rec.log(f"layers/{key}", entry.compress(jpeg_quality=90) if key not in ("mask", "normal") else entry)
        images = {"raw": layers.rgb, "ghost": layers.composite, "gt": layers.rgb}
        depths = {name: d.depth for name, d in result.depths.items()}
        if result.gt_depth is not None:
            depths["gt"] = result.gt_depth
        for name in CLOUDS:
            if name not in depths:  # this run has no such cloud: clear what an earlier run logged there
                for entity in ("camera", "camera/image", "camera/depth", "points"):
                    rec.log(f"world/{name}/{entity}", rr.Clear(recursive=False))
                continue
            rec.log(
                f"world/{name}/camera",
                rr.Pinhole(image_from_camera=result.K, width=w, height=h, camera_xyz=rr.ViewCoordinates.RDF),
            )
            rec.log(f"world/{name}/camera/image", rr.Image(to_uint8(images[name])).compress(jpeg_quality=85))
            millimetres = np.clip(np.nan_to_num(depths[name], nan=0.0, posinf=0.0) * 1000.0, 0, 65535)
            rec.log(f"world/{name}/camera/depth", rr.DepthImage(millimetres.round().astype(np.uint16), meter=1000.0))
            cloud = clouds.get(name)
            if cloud is not None:
                step = max(1, math.ceil(len(cloud.points) / RECORDING_POINTS))
                rec.log(
                    f"world/{name}/points",
                    rr.Points3D(cloud.points[::step], colors=cloud.rgb[::step], radii=rr.Radius.ui_points(1.5)),
                )
        for key, values in _scalar_metrics(result).items():
            rec.log(f"metrics/{key}", rr.Scalars(values))
        rec.log("metrics/table", rr.TextDocument(metrics_markdown(result), media_type=rr.MediaType.MARKDOWN))
        rec.flush()
        return True

    def log_multiview(self, result: MultiViewResult, clouds: dict[str, SceneCloud]) -> bool:
        """Log one multi-view reconstruction (timeline ``multiview``): per reconstruction, one entity per
        view (``multiview/<row>/views/<view>``: its pose as a Transform3D, a Pinhole with its K, and the image
        that row reconstructed) and the fused cloud; the ground truth's cloud; Table 4. Everything is in
        the frame the tab shows (``ghost_viz.multiview_scene``). False when the cap stopped it."""
        if self.closed:
            return True
        if self.full:
            return False
        rec = self.stream
        rec.set_time("multiview", sequence=result.index)
        h, w = result.sequence.size
        for name in ("raw", "ghost", "gt"):
            cloud = clouds.get(name)
            if cloud is None:  # no ground truth this time: clear what an earlier run logged
                rec.log(f"multiview/{name}/points", rr.Clear(recursive=False))
                continue
            rec.log(f"multiview/{name}", rr.ViewCoordinates.RDF, static=True)
            if name != "gt":
                images = result.images(name)
                for i, view in enumerate(result.sequence.views):
                    entity = f"multiview/{name}/views/{view.name}"
                    cameras = cloud.cameras
                    rec.log(entity, rr.Transform3D(translation=cameras.positions[i], mat3x3=cameras.rotations[i]))
                    rec.log(entity, rr.Pinhole(image_from_camera=cameras.K[i], width=w, height=h,
                                               camera_xyz=rr.ViewCoordinates.RDF))  # fmt: skip
                    rec.log(f"{entity}/image", rr.Image(to_uint8(images[i])).compress(jpeg_quality=85))
            step = max(1, math.ceil(len(cloud.points) / MULTIVIEW_POINTS))
            rec.log(
                f"multiview/{name}/points",
                rr.Points3D(cloud.points[::step], colors=cloud.colours[::step], radii=rr.Radius.ui_points(1.5)),
            )
        rec.log("multiview/metrics", rr.TextDocument(metrics_table(result), media_type=rr.MediaType.MARKDOWN))
        rec.flush()
        return True

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self.stream.flush()
            self.stream.disconnect()  # ends the file sink (writes the footer)
            self.marker.unlink(missing_ok=True)
        except Exception:  # closing a tab must never raise
            log.exception("closing %s failed", self.path)

    def snapshot(self, folder: Path, *, timeout: float = 300.0) -> Path:
        """A copy of the recording so far, with its footer (``rerun rrd merge``), written in ``folder``."""
        self.stream.flush()
        copy = folder / self.path.name
        run = _merge(self.path, copy, timeout)
        if run.returncode != 0 or not copy.is_file():
            raise RuntimeError(f"rerun rrd merge could not copy {self.path.name}: {run.stderr.strip()[-300:]}")
        return copy


def open_marker(path: Path) -> Path:
    return path.with_name(path.name + OPEN_SUFFIX)


def _merge(source: Path, target: Path, timeout: float) -> subprocess.CompletedProcess:
    """``rerun rrd merge`` (the CLI that rerun-sdk installs): rewrites a recording, footer included."""
    command = [sys.executable, "-m", "rerun", "rrd", "merge", str(source), "-o", str(target)]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout)


def repair_recordings(session_dir: str | Path, *, timeout: float = 120.0) -> list[Path]:
    """Give every recording left open by a crash its footer (``rerun rrd merge``); returns those repaired.

    A recording that cannot be repaired is left as it is, with its marker, and logged.
    """
    repaired = []
    for marker in sorted(Path(session_dir).glob(f"*.rrd{OPEN_SUFFIX}")):
        path = marker.with_name(marker.name[: -len(OPEN_SUFFIX)])
        if not path.is_file():
            marker.unlink()
            continue
        fixed = path.with_name(path.name + ".repaired")
        try:
            run = _merge(path, fixed, timeout)
        except (OSError, subprocess.TimeoutExpired) as error:
            log.warning("cannot repair %s: %s", path, error)
            continue
        if run.returncode != 0 or not fixed.is_file():
            log.warning("cannot repair %s: %s", path, run.stderr.strip()[-500:])
            fixed.unlink(missing_ok=True)
            continue
        fixed.replace(path)
        marker.unlink()
        repaired.append(path)
        log.info("repaired %s, left open by a crash", path)
    return repaired


def _scalar_metrics(result: RunResult) -> dict[str, float]:
    out = {}
    for row, values in (result.metrics or {}).items():
        for key, value in values.items():
            if value is not None and math.isfinite(value):
                out[f"{row}/{key}"] = float(value)
    out.update({f"timing/{k}": float(v) for k, v in result.timings.items()})
    return out
