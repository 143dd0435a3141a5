"""TabRecording: one rerun recording per browser tab, ``<session-dir>/<timestamp>-tab<id>.rrd``.

Per run (timeline ``run``): the input and every layer as images; for each of the raw, GHOST and
ground-truth clouds a camera (``world/<cloud>/camera``: a Pinhole with the run's one K, in the OpenCV
RDF frame) holding its image and its depth as a DepthImage, plus the back-projected points; the
metrics as scalars and as a markdown table. The default blueprint puts the 3D views side by side above
the layer strip.

The file sink is flushed after every run: the file on disk is a valid recording even when the server
is killed afterwards (rerun writes its footer only on a clean close, and reads files without one).
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from ghost.visualize import layer_images, to_uint8

from ghost_viz.panels import metrics_markdown
from ghost_viz.scene import Cloud
from ghost_viz.state import CLOUD_TITLES, CLOUDS, RunResult

log = logging.getLogger(__name__)

LAYER_TITLES = {
    "rgb": "RGB", "mask": "Mask", "alpha": "Alpha", "foreground": "Foreground x Alpha", "normal": "Normals",
    "confidence": "Confidence", "textured": "Textured", "composite": "Composite",
}  # fmt: skip


def blueprint() -> rrb.Blueprint:
    """3D views of the three clouds side by side, the layers below, the metrics at the bottom."""
    views_3d = [rrb.Spatial3DView(origin=f"world/{name}", name=CLOUD_TITLES[name]) for name in CLOUDS]
    layers = [rrb.Spatial2DView(origin=f"layers/{key}", name=title) for key, title in LAYER_TITLES.items()]
    depth = [rrb.Spatial2DView(origin=f"world/{name}/camera", name=f"depth: {CLOUD_TITLES[name]}") for name in CLOUDS]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(*views_3d),
            rrb.Horizontal(*layers),
            rrb.Horizontal(*depth, rrb.TextDocumentView(origin="metrics/table", name="metrics"),
                           rrb.TimeSeriesView(origin="metrics", name="metrics per run")),
            row_shares=[3, 1, 1],
        ),
        collapse_panels=True,
    )


def recording_path(session_dir: str | Path, tab_id: int, *, now: float | None = None) -> Path:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(time.time() if now is None else now))
    return Path(session_dir) / f"{stamp}-tab{tab_id}.rrd"


class TabRecording:
    """A rerun RecordingStream with a file sink of its own (one per tab, never the global stream)."""

    def __init__(self, path: str | Path, *, tab_id: int) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = rr.RecordingStream("ghost-viz", recording_id=f"{self.path.stem}")
        self.stream.save(self.path, default_blueprint=blueprint())
        self.stream.log("world", rr.ViewCoordinates.RDF, static=True)
        self.stream.flush()
        self.tab_id = tab_id
        self.closed = False

    def log_run(self, result: RunResult, clouds: dict[str, Cloud]) -> None:
        """Log one run (see the module docstring) and flush it to disk."""
        if self.closed:
            return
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
            if name not in depths:
                rec.log(f"world/{name}", rr.Clear(recursive=True))
                continue
            rec.log(f"world/{name}/camera", rr.Pinhole(image_from_camera=result.K, width=w, height=h,
                                                       camera_xyz=rr.ViewCoordinates.RDF))
            rec.log(f"world/{name}/camera/image", rr.Image(to_uint8(images[name])).compress(jpeg_quality=85))
            rec.log(f"world/{name}/camera/depth", rr.DepthImage(depths[name], meter=1.0))
            cloud = clouds.get(name)
            if cloud is not None:
                rec.log(f"world/{name}/points", rr.Points3D(cloud.points, colors=cloud.rgb, radii=rr.Radius.ui_points(1.5)))
        for key, values in _scalar_metrics(result).items():
            rec.log(f"metrics/{key}", rr.Scalars(values))
        rec.log("metrics/table", rr.TextDocument(metrics_markdown(result), media_type=rr.MediaType.MARKDOWN))
        rec.flush()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self.stream.flush()
            self.stream.disconnect()  # ends the file sink (writes the footer)
        except Exception:  # closing a tab must never raise
            log.exception("closing %s failed", self.path)


def _scalar_metrics(result: RunResult) -> dict[str, float]:
    out = {}
    for row, values in (result.metrics or {}).items():
        for key, value in values.items():
            if value is not None and math.isfinite(value):
                out[f"{row}/{key}"] = float(value)
    out.update({f"timing/{k}": float(v) for k, v in result.timings.items()})
    return out
