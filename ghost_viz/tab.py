"""Tab: the controller of one browser tab, from an upload to clouds in its scene and a line in its recording.

Every handler is wrapped by ``_guarded``: a bad upload, a model error or a lost connection becomes a
notification in this tab and a log line, never an exception in viser's thread pool, and the tab keeps
working. Model work goes through the app's one ``ModelQueue``; a tab has at most one run waiting, which
reads the tab's latest input and switches when it starts, so dragging a slider queues one run, not fifty.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import CancelledError
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from ghost import geometry
from ghost.data import Sample
from ghost_viz import download, export, viser_internals
from ghost_viz.engine import STAGE_LABELS
from ghost_viz.figure import CloudRender, figure_bytes
from ghost_viz.framing import fit_camera, oblique_direction
from ghost_viz.inputs import (
    UploadError,
    decode_depth,
    decode_image,
    decode_mask,
    fit_for_models,
    match_size,
    parse_intrinsics,
    validate_intrinsics,
)
from ghost_viz.multiview import MultiView
from ghost_viz.panels import Panels, gui_pictures, layers_html, make_panels, metrics_markdown
from ghost_viz.rerun_log import TabRecording, recording_path
from ghost_viz.scene import Cloud, SceneLayout, build_clouds, draw_clouds
from ghost_viz.state import CLOUD_TITLES, RunOptions, RunResult, TabState
from ghost_viz.uploads import UploadLimits
from ghost_viz.worker import QueueFull

if TYPE_CHECKING:
    from ghost_viz.app import GhostVizApp, InitialView

log = logging.getLogger(__name__)

RENDER_SIZE = (480, 640)  # (H, W) of each cloud's render in the figure export
GLASS_RENDER_SIZE = (360, 480)  # and of its close-up on the glass
RENDER_FOV = math.radians(40.0)  # vertical; narrower than the browser's, so that perspective stays mild
EXPECTED_STAGES = ("backbone", "transdino", "transdecomp", "dafnet", "geosemtransnet", "depth_raw", "depth_ghost")
STEP_OF = {STAGE_LABELS[s]: i for i, s in enumerate(EXPECTED_STAGES)}  # progress-bar position of each stage


def _lens(camera: Any) -> tuple[float, float]:
    """The browser camera's (vertical FOV, aspect), rounded so that a resize, not float noise, changes it."""
    fov, aspect = float(getattr(camera, "fov", 0.0) or 0.0), float(getattr(camera, "aspect", 0.0) or 0.0)
    fov = fov if 0.05 < fov < 3.0 else math.radians(50.0)  # before the browser has said
    aspect = aspect if 0.1 < aspect < 10.0 else 1.5
    return round(fov, 2), round(aspect, 2)


SETTLE_S = 2.0  # after a fit, the browser's reports are of its camera on its way there, not of the person


@dataclass(frozen=True)
class AimedView:
    """A view the app fitted: what it frames, for which lens, where it put the camera, and when."""

    points: np.ndarray
    lens: tuple[float, float]
    position: np.ndarray
    at: float  # time.monotonic() of the fit

    def reached(self, camera: Any) -> bool:
        """Whether the browser's camera is where the fit put it (it echoes the position back rounded)."""
        here = getattr(camera, "position", None)
        size = float(np.ptp(self.points, axis=0).max()) or 1.0
        return here is None or bool(np.abs(np.asarray(here, float) - self.position).max() <= 1e-3 * size)

    def untouched(self, camera: Any) -> bool:
        """Whether the person has left the camera alone: it is still settling, or where the fit put it."""
        return time.monotonic() - self.at < SETTLE_S or self.reached(camera)


def _seconds(timings: dict[str, float]) -> str:
    return " · ".join(f"{STAGE_LABELS.get(k, k)} {v:.2f} s" for k, v in timings.items())


class RunNotice:
    """A run's notification and the progress bar while it waits in the model queue and runs."""

    def __init__(self, client: viser.ClientHandle, progress_bar: viser.GuiProgressBarHandle) -> None:
        self.note = client.add_notification("Queued", "Waiting for the model…", loading=True, with_close_button=False)
        self.progress_bar = progress_bar
        progress_bar.value = 0.0
        self.started = 0.0  # perf_counter() when the queue started the run; 0 until then

    def on_position(self, ahead: int) -> None:
        if ahead > 0:
            self.note.title = "Waiting for the model"
            self.note.body = f"{ahead} run{'s' if ahead > 1 else ''} from other tabs ahead of yours."
        else:
            self.note.title, self.note.body = "Running", "Starting…"

    def on_progress(self, stage: str, done: dict[str, float]) -> None:
        self.note.title = f"Running: {stage}"
        self.note.body = _seconds(done) or "…"
        step = STEP_OF.get(stage, len(done))
        self.progress_bar.value = 100.0 * min(step, len(EXPECTED_STAGES)) / (len(EXPECTED_STAGES) + 1)


class Tab:
    """One browser tab: its GUI (``panels``), its state, its scene nodes and its rerun recording."""

    def __init__(self, app: GhostVizApp, client: viser.ClientHandle) -> None:
        self.app, self.client = app, client
        self.state = TabState(client.client_id)
        self.state.view.shown_points = app.shown_points
        self.panels: Panels = make_panels(
            client.gui,
            frames=app.frame_names,
            view=self.state.view,
            fov_deg=self.state.options.fov_deg,
            sequences=list(app.sequence_folders),
        )
        self.recording = TabRecording(
            recording_path(app.session_dir, client.client_id),
            tab_id=client.client_id,
            max_bytes=app.max_recording_bytes,
        )
        self.clouds: dict[str, Cloud] = {}
        self.layout: SceneLayout | None = None  # where the last draw put the clouds
        self.last_timing: dict[str, float] = {}  # the latest upload-to-clouds latency, split by stage
        self.shown = threading.Condition()  # notified after every run shown (tests and benchmarks wait on it)
        self._queued = False
        self._draw_lock = threading.Lock()  # the scene nodes
        self._panel_lock = threading.Lock()  # the GUI panels and the recording
        self._redraw_wanted = False
        self._told_recording_full = False
        self._camera_set = False  # the view is aimed at the clouds once the browser reports its camera
        self._aimed: AimedView | None = None  # the last fitted view, while the person has not moved it
        # The OpenCV camera frame has y down; "up" is set on the camera only (see reset_camera), since a
        # scene-wide up direction that reaches the browser after the camera would rotate the view away.
        if hasattr(client.camera, "on_update"):
            client.camera.on_update(self._on_camera)
        self._wire()
        self.multiview = MultiView(self, self.panels.multiview)  # the Multi-view tab: its own handlers
        self.upload_limits = UploadLimits.watch(client, lambda title, body: self.notify(title, body, color="red"))

    # --- plumbing ------------------------------------------------------------------------------

    def _guarded(self, fn: Callable[..., None], failed: str = "Upload rejected") -> Callable[..., None]:
        """``fn`` as a handler whose every error becomes a notification titled ``failed`` (what failed)."""

        @functools.wraps(fn)
        def wrapper(*args: Any) -> None:
            if self.state.closed:
                return
            try:
                fn(*args)
            except UploadError as error:
                log.info("tab %s: %s: %s", self.state.tab_id, failed.lower(), error)
                self.notify(failed, str(error), color="red")
            except QueueFull as error:
                self.notify("Server busy", str(error), color="yellow")
            except Exception as error:  # noqa: BLE001 - a tab must survive any failure of one action
                log.exception("tab %s: %s failed", self.state.tab_id, getattr(fn, "__name__", "an action"))
                self.notify(failed, f"{type(error).__name__}: {error}", color="red")

        return wrapper

    def notify(self, title: str, body: str, *, color: str | None = None, seconds: float | None = 10.0) -> None:
        if self.state.closed:
            return
        try:
            self.client.add_notification(title, body, color=color, auto_close_seconds=seconds)
        except Exception:  # the tab closed while we were talking to it
            log.debug("notification to a closed tab dropped", exc_info=True)

    def _wire(self) -> None:
        p, g = self.panels, self._guarded
        p.input.photo.on_upload(g(self.on_photo))
        p.input.mask.on_upload(g(self.on_mask))
        p.input.depth.on_upload(g(self.on_depth))
        p.input.intrinsics_file.on_upload(g(self.on_intrinsics))
        if p.input.load_frame is not None:
            p.input.load_frame.on_click(g(self.on_frame, "Cannot load the frame"))
        p.input.run.on_click(g(lambda _: self.request_run(), "Cannot run"))
        for handle in (
            p.input.intrinsics,
            p.input.fov,
            p.input.align,
            p.debug.gt_mask,
            p.debug.gt_normals,
            p.debug.drop_transdecomp,
            p.debug.drop_dafnet,
        ):
            handle.on_update(g(self.on_options, "Cannot run"))
        for handle in (
            p.view.point_size,
            p.view.color_by,
            p.view.mask_only,
            p.view.min_confidence,
            p.view.gap,
            p.view.shown_points,
            p.view.frustums,
            *p.view.show.values(),
        ):
            handle.on_update(g(self.on_view, "Cannot redraw"))
        p.view.reset_view.on_click(g(lambda _: self.reset_camera(), "Cannot reset the view"))
        p.view.focus_glass.on_click(g(lambda _: self.focus_glass(), "Cannot focus on the glass"))
        p.export.figure_png.on_click(g(functools.partial(self.on_export_figure, "png"), "Figure export failed"))
        p.export.figure_pdf.on_click(g(functools.partial(self.on_export_figure, "pdf"), "Figure export failed"))
        for name, button in p.export.clouds.items():
            button.on_click(g(functools.partial(self.on_export_cloud, name), "Cloud export failed"))
        p.export.layers.on_click(g(self.on_export_layers, "Layers export failed"))
        p.export.recording.on_click(g(self.on_export_recording, "Recording export failed"))

    # --- inputs --------------------------------------------------------------------------------

    @staticmethod
    def _take(handle: viser.GuiUploadButtonHandle) -> tuple[str, bytes]:
        """The uploaded file's name and bytes; viser's own copy is dropped (up to 50 MB per button)."""
        upload = handle.value
        viser_internals.drop_upload_copy(handle)
        if not upload.content:
            raise UploadError(f"{export.safe_stem(upload.name, 'the upload')} is empty")
        return upload.name, upload.content

    def _decode(self, what: str, decode: Callable[[], Any]) -> Any:
        """``decode()`` on the app's decode queue (one decode at a time, whoever sent it); the tab is told its place."""
        note = self.client.add_notification("Reading", f"{what}…", loading=True, with_close_button=False)

        def on_position(ahead: int) -> None:
            if ahead > 0:
                plural = "s" if ahead > 1 else ""
                note.title, note.body = "Waiting to read", f"{ahead} upload{plural} from other tabs ahead of yours."
            else:
                note.title, note.body = "Reading", f"{what}…"

        try:
            return self.app.decode_queue.submit(decode, owner=self, on_position=on_position).result()
        finally:
            note.remove()

    def on_photo(self, event: viser.GuiEvent) -> None:
        t0 = time.perf_counter()
        name, content = self._take(self.panels.input.photo)
        stem = export.safe_stem(name, "upload")
        photo = self._decode(stem, lambda: decode_image(content, stem))
        decoded = time.perf_counter() - t0
        self.state.set_input(
            Sample(name=stem, rgb=photo.rgb, K=photo.K),
            source="upload",
            notes=photo.notes,
            original_size=photo.original_size,
        )
        self.request_run(t0=t0, extra={"decode": decoded})

    def _with_current(self, what: str) -> tuple[Sample, tuple[int, int]]:
        with self.state.lock:
            if self.state.sample is None:
                raise UploadError(f"upload a photo before its {what}")
            return self.state.sample, self.state.original_size or self.state.sample.size

    def _replace_input(self, **changes: object) -> None:
        with self.state.lock:
            self.state.sample = self.state.sample.replace(**changes)
        self.request_run()

    def on_mask(self, event: viser.GuiEvent) -> None:
        name, content = self._take(self.panels.input.mask)
        sample, original = self._with_current("mask")
        stem = export.safe_stem(name, "mask")
        mask = self._decode(stem, lambda: match_size(decode_mask(content, stem), sample.size, "mask", original))
        self._replace_input(mask=mask)

    def on_depth(self, event: viser.GuiEvent) -> None:
        name, content = self._take(self.panels.input.depth)
        sample, original = self._with_current("depth map")
        stem = export.safe_stem(name, "depth")
        depth = self._decode(stem, lambda: match_size(decode_depth(content, stem), sample.size, "depth map", original))
        self._replace_input(depth=depth)

    def on_intrinsics(self, event: viser.GuiEvent) -> None:
        name, content = self._take(self.panels.input.intrinsics_file)
        sample, original = self._with_current("intrinsics")
        stem = export.safe_stem(name, "intrinsics")
        K, size = parse_intrinsics(content, stem)
        h, w = sample.size
        base = size or original  # without a size in the file, K belongs to the photo as uploaded
        if tuple(base) != (h, w):
            K = geometry.scale_intrinsics(K, w / base[1], h / base[0])
        self._replace_input(K=validate_intrinsics(K, (h, w), stem))

    def on_frame(self, event: viser.GuiEvent) -> None:
        name = self.panels.input.frame.value
        t0 = time.perf_counter()
        sample = self.app.dataset.by_name(name)
        decoded = time.perf_counter() - t0
        original = sample.size
        sample, shrunk = fit_for_models(sample)
        self.state.set_input(sample, source="dataset", notes=shrunk, original_size=original)
        self.request_run(t0=t0, extra={"read": decoded})

    def on_options(self, event: viser.GuiEvent) -> None:
        p = self.panels
        options = RunOptions(
            gt_mask=p.debug.gt_mask.value, gt_normals=p.debug.gt_normals.value,
            drop_transdecomp=p.debug.drop_transdecomp.value, drop_dafnet=p.debug.drop_dafnet.value,
            intrinsics=p.input.intrinsics.value, fov_deg=float(p.input.fov.value), align=p.input.align.value,
        )  # fmt: skip
        with self.state.lock:
            changed = options != self.state.options
            self.state.options = options
        if changed and self.state.sample is not None:
            self.request_run()

    # --- running -------------------------------------------------------------------------------

    def request_run(self, *, t0: float | None = None, extra: dict[str, float] | None = None) -> RunResult | None:
        """Queue a run of the current input (unless one already waits) and show it when it is done."""
        t0 = time.perf_counter() if t0 is None else t0
        with self.state.lock:
            if self.state.sample is None:
                raise UploadError("nothing to run: upload a photo or pick a dataset frame")
            if self._queued:
                return None  # the waiting run will read this input when it starts
            self._queued = True
        notice = RunNotice(self.client, self.panels.input.progress)
        try:
            future = self.app.queue.submit(
                functools.partial(self._run_job, notice), owner=self, on_position=notice.on_position
            )
        except Exception:
            with self.state.lock:
                self._queued = False
            notice.note.remove()
            raise
        try:
            result = future.result()
        except CancelledError:
            notice.note.remove()
            return None
        except Exception as error:  # noqa: BLE001 - the tab reports it and keeps its last good run
            log.exception("tab %s: run failed", self.state.tab_id)
            self._fail(notice.note, f"{type(error).__name__}: {error}")
            return None
        timings = dict(extra or {})
        if notice.started:
            timings["queue"] = max(0.0, notice.started - t0 - sum(timings.values()))
        try:
            self.show(result, note=notice.note, t0=t0, timings=timings)
        except Exception as error:  # noqa: BLE001 - drawing failed: the spinner and the bar end, the tab goes on
            log.exception("tab %s: showing run %d failed", self.state.tab_id, result.index)
            self._fail(notice.note, f"{type(error).__name__}: {error}")
            return None
        return result

    def _run_job(self, notice: RunNotice) -> RunResult:
        """One run on the model queue's thread, of the input the tab holds when the run starts."""
        with self.state.lock:
            self._queued = False
            if self.state.closed:
                raise CancelledError()
            sample, options, cache = self.state.sample, self.state.options, self.state.cache
            self.state.runs += 1
            index = self.state.runs
        notice.started = time.perf_counter()
        return self.app.engine.compute(sample, options, cache, index=index, progress=notice.on_progress)

    def _fail(self, note: Any, message: str) -> None:
        """End a run's notification and progress bar on an error, one line in the tab."""
        note.title, note.body, note.loading, note.color = "Run failed", message.splitlines()[0][:300], False, "red"
        note.with_close_button = True
        self.panels.input.progress.value = 0.0

    def show(
        self,
        result: RunResult,
        *,
        note: Any = None,
        t0: float | None = None,
        timings: dict[str, float] | None = None,
        clouds: dict[str, Cloud] | None = None,
    ) -> None:
        """Put a finished run on screen: clouds first (the latency that matters), then panels and the log."""
        with self._draw_lock:
            with self.state.lock:
                stale = self.state.closed or (self.state.result is not None and result.index < self.state.result.index)
                if not stale:
                    self.state.result = result
            if stale:
                if note is not None:
                    note.remove()
                return
            timings = {**(timings or {}), **result.timings}
            start = time.perf_counter()
            if clouds is None:
                clouds, cloud_notes = build_clouds(result, max_points=self.app.max_points)
            else:
                cloud_notes = []
            self.clouds = clouds
            self.layout = draw_clouds(self.client.scene, clouds, self.state.view)
            self.multiview.leave()  # a photo's run is shown: the scene goes back to its clouds
            self.client.flush()
            timings["clouds"] = time.perf_counter() - start
            total = time.perf_counter() - t0 if t0 is not None else None
            if (not self._camera_set or self._aimed is not None) and self._camera_ready():
                self.reset_camera()  # the first run, or a new one while the fitted view is untouched
        self._panels_and_recording(result, clouds, cloud_notes, self.layout, timings)
        if total is not None:
            self.last_timing = {"to_clouds": total, **timings}
        h, w = result.layers.input_size
        log.info(
            "tab %s showed run %d (%dx%d): %s",
            self.state.tab_id,
            result.index,
            w,
            h,
            json.dumps({k: round(v, 4) for k, v in (self.last_timing if total is not None else timings).items()}),
        )
        self._done(note, total, timings)
        with self.shown:
            self.shown.notify_all()

    def _panels_and_recording(
        self,
        result: RunResult,
        clouds: dict[str, Cloud],
        cloud_notes: list[str],
        layout: SceneLayout,
        timings: dict[str, float],
    ) -> None:
        """The panels (unless a newer run owns them) and the run's entry in the tab's recording."""
        with self._panel_lock:
            if self.state.result is result:  # else a newer run was drawn meanwhile and owns the panels
                start = time.perf_counter()
                self._update_panels(result, cloud_notes, layout)
                timings["panels"] = time.perf_counter() - start
            start = time.perf_counter()
            if not self.recording.log_run(result, clouds) and not self._told_recording_full:
                self._told_recording_full = True
                self.notify(
                    "Recording full",
                    f"{self.recording.path.name} reached {self.recording.max_bytes / 2**20:.0f} MB: later runs "
                    "are not recorded. Export it, then reload the tab to start a new one.",
                    color="yellow",
                    seconds=None,
                )
            timings["rerun"] = time.perf_counter() - start

    def _done(self, note: Any, total: float | None, timings: dict[str, float]) -> None:
        """The progress bar full and the run's notification turned into its timings."""
        self.panels.input.progress.value = 100.0
        if note is not None:
            head = f"Clouds in {total:.2f} s" if total is not None else "Done"
            note.title = f"Done: {head}"
            note.body = _seconds({k: v for k, v in timings.items() if v >= 0.0005})
            note.loading, note.with_close_button, note.auto_close_seconds = False, True, 8.0

    def _update_panels(self, result: RunResult, cloud_notes: list[str], layout: SceneLayout) -> None:
        p = self.panels
        pictures, scale_text = gui_pictures(result)
        with self.client.atomic():
            p.layers.grid.content = layers_html(pictures)
            p.layers.scale.content = scale_text
            p.metrics.content = metrics_markdown(result)
            overrides = ", ".join(f"{k}: {v}" for k, v in result.layers.overrides.items()) or "none"
            reran = ", ".join(STAGE_LABELS.get(s, s) for s in result.recomputed) or "nothing (all cached)"
            p.debug.summary.content = f"**Overrides:** {overrides}  \n**Ran this time:** {reran}"
            s = result.sample
            h, w = s.size
            truth = [
                n
                for n, v in (("mask", s.mask), ("depth", s.depth), ("normals", s.normals), ("K", s.K))
                if v is not None
            ]
            fov_y = math.degrees(2 * math.atan2(h / 2, result.K[1, 1]))
            notes = list(dict.fromkeys([*self.state.input_notes, *result.notes, *cloud_notes]))
            lines = [
                f"**{s.name}** ({self.state.source}), {w}x{h}",
                f"Ground truth: {', '.join(truth) or 'none'}",
                f"K from {result.K_source}: fx {result.K[0, 0]:.1f}, fy {result.K[1, 1]:.1f} "
                f"(vertical FOV {fov_y:.1f}°)",
                f"Depth model: {self.app.engine.depth_name}",
                *[f"- {n}" for n in notes],
            ]
            p.input.status.content = "  \n".join(lines)
            self._show_layout(layout)

    # --- the 3D view ---------------------------------------------------------------------------

    def on_view(self, event: viser.GuiEvent) -> None:
        p, v = self.panels.view, self.state.view
        before = dataclasses.replace(v, show=dict(v.show))
        v.point_size = float(p.point_size.value) / 1000.0
        v.color_by = p.color_by.value
        v.mask_only = bool(p.mask_only.value)
        v.min_confidence = float(p.min_confidence.value)
        shown_gap = self.layout.gap if self.layout is not None else v.gap
        if event.client is not None and (shown_gap is None or abs(float(p.gap.value) - shown_gap) > 1e-6):
            v.gap = float(p.gap.value)  # the person chose a gap: keep it across runs
        v.frustums = bool(p.frustums.value)
        v.shown_points = int(np.clip(p.shown_points.value, 1, 1000)) * 1000
        v.show = {name: bool(box.value) for name, box in p.show.items()}
        if v == before:
            return  # our own slider update, or no change
        if v.color_by == "depth error" and not any(c.error is not None for c in self.clouds.values()):
            self.notify("No ground truth", "Depth error needs a ground-truth depth map: colouring by RGB.", seconds=5)
        self.redraw()

    def redraw(self) -> None:
        """Redraw the clouds from the last run (no model call); concurrent requests collapse into one."""
        self._redraw_wanted = True
        if not self._draw_lock.acquire(blocking=False):
            return  # whoever holds the lock redraws with the latest settings
        try:
            while self._redraw_wanted:
                self._redraw_wanted = False
                if self.multiview.active:  # the photo's clouds are hidden: the next run draws them anew
                    self.multiview.redraw()
                elif self.clouds:
                    self.layout = draw_clouds(self.client.scene, self.clouds, self.state.view)
                    self._show_layout(self.layout)
        finally:
            self._draw_lock.release()

    def _show_layout(self, layout: SceneLayout) -> None:
        """The 3D panel's point counts, and the gap the layout chose while the person has not."""
        counts = ", ".join(f"{CLOUD_TITLES[n]} {c:,}" for n, c in layout.drawn.items())
        self.panels.view.note.content = f"Points: {counts}"
        gap = self.panels.view.gap
        if self.state.view.gap is None and abs(gap.value - layout.gap) > 1e-6:
            gap.value = min(layout.gap, gap.max)

    def _camera_ready(self) -> bool:
        """Whether the browser has reported its camera (a view set before that is overwritten)."""
        return viser_internals.camera_reported(self.client.camera)

    def _on_camera(self, camera: Any) -> None:
        if not self._camera_set and (self.clouds or self.multiview.active):
            self._guarded(lambda: self.reset_camera())()
            return
        aimed = self._aimed
        if aimed is None:
            return
        if not aimed.untouched(camera):
            self._aimed = None  # the person moved the view: it is theirs from now on
        elif aimed.lens != _lens(camera):
            self._guarded(lambda: self._aim(aimed.points))()  # the canvas changed shape: fit it again

    def _aim(self, points: np.ndarray) -> None:
        """Turn the browser's camera to look obliquely at ``points`` (N, 3), all of them in view."""
        camera = self.client.camera
        fov, aspect = _lens(camera)
        pose = fit_camera(points, direction=oblique_direction(), fov_y=fov, aspect=aspect)
        camera.up_direction = (0.0, -1.0, 0.0)
        camera.position = tuple(pose.position)
        camera.look_at = tuple(pose.look_at)
        self._aimed = AimedView(points, (fov, aspect), pose.position, time.monotonic())

    def reset_camera(self) -> None:
        """Look at every visible cloud, its title and its frustum from above, behind and to the left."""
        if self.multiview.active and self.multiview.layout is not None:
            self._aim(self.multiview.layout.view_points())
        elif self.layout is not None:
            self._aim(self.layout.view_points(frustums=self.state.view.frustums))
        else:
            return
        self._camera_set = True

    def focus_glass(self) -> None:
        """Frame the transparent objects' region of every visible cloud at once."""
        layout = self.multiview.layout if self.multiview.active else self.layout
        points = layout.glass_points() if layout is not None else None
        if points is None:
            raise UploadError("no glass to focus on: this run's object mask is empty")
        self._aim(points)

    # --- exports -------------------------------------------------------------------------------

    def _result(self) -> RunResult:
        result = self.state.result
        if result is None:
            raise UploadError("nothing to export yet: run GHOST first")
        return result

    def _send(self, filename: str, data: bytes) -> None:
        self.client.send_file_download(filename, data, save_immediately=True)
        self.notify("Download ready", f"{filename} ({len(data) / 2**20:.1f} MB)", seconds=5)

    def _render(self, points: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """The browser's render of the scene from the oblique camera fitted to ``points`` (N, 3)."""
        h, w = size
        pose = fit_camera(points, direction=oblique_direction(), fov_y=RENDER_FOV, aspect=w / h, margin=0.96)
        return self.client.get_render(h, w, wxyz=pose.wxyz, position=pose.position, fov=RENDER_FOV, timeout=20.0)

    def render_clouds(self) -> dict[str, CloudRender]:
        """Each visible cloud rendered alone, fitted to its frame, with a close-up of its glass (for the figure)."""
        renders = {}
        with self._draw_lock:
            layout = self.layout
            if layout is None:
                return renders
            saved = {n: (c.frame.visible, c.frustum.visible, c.label.visible) for n, c in layout.nodes.items()}
            with self.multiview.single_shown():  # the figure is of the photo's run, whichever mode is shown
                try:
                    for nodes in layout.nodes.values():  # a frustum near the render's camera would hide its cloud
                        nodes.frustum.visible = nodes.label.visible = False
                    for name in layout.boxes:
                        for other, nodes in layout.nodes.items():
                            nodes.frame.visible = other == name
                        glass = layout.glass.get(name)
                        renders[name] = CloudRender(
                            view=self._render(layout.samples[name], RENDER_SIZE),
                            glass=None if glass is None else self._render(glass, GLASS_RENDER_SIZE),
                        )
                finally:
                    for n, (frame, frustum, label) in saved.items():
                        nodes = layout.nodes[n]
                        nodes.frame.visible, nodes.frustum.visible, nodes.label.visible = frame, frustum, label
        return renders

    def on_export_figure(self, fmt: str, event: viser.GuiEvent) -> None:
        """The figure: the browser renders the clouds, then the layout runs on the app's decode queue, one
        figure at a time whoever asks (at 600 DPI one takes seconds and several hundred MB)."""
        result = self._result()
        dpi = int(self.panels.export.figure_dpi.value)
        note = self.client.add_notification(
            "Figure", f"Rendering the clouds, then the {fmt.upper()} at {dpi} DPI…", loading=True,
            with_close_button=False,
        )  # fmt: skip
        try:
            renders = self.render_clouds()
            data = self.app.decode_queue.submit(
                lambda: figure_bytes(result, renders, fmt=fmt, dpi=dpi), owner=self
            ).result()
        finally:
            note.remove()
        self._send(f"ghost-{export.safe_stem(result.sample.name)}-figure.{fmt}", data)

    def on_export_cloud(self, name: str, event: viser.GuiEvent) -> None:
        result = self._result()
        if name == "gt" and result.gt_depth is None:
            raise UploadError("this frame has no ground-truth depth: upload one in Input → Ground truth")
        fmt = self.panels.export.cloud_format.value
        self._send(f"ghost-{export.safe_stem(result.sample.name)}-{name}.{fmt}", export.cloud_bytes(result, name, fmt))

    def on_export_layers(self, event: viser.GuiEvent) -> None:
        result = self._result()
        self._send(f"ghost-{export.safe_stem(result.sample.name)}-layers.npz", export.layers_npz(result))

    def on_export_recording(self, event: viser.GuiEvent) -> None:
        """The recording so far, footer included, streamed from disk (never whole in memory)."""
        with tempfile.TemporaryDirectory(prefix="ghost-viz-") as folder:
            with self._panel_lock:  # no run is logged while the copy is made
                copy = self.recording.snapshot(Path(folder))
            size = download.send_file(self.client, copy, copy.name)
        self.notify("Download ready", f"{copy.name} ({size / 2**20:.1f} MB)", seconds=5)

    # --- lifecycle -----------------------------------------------------------------------------

    def start(self, initial: InitialView | None) -> None:
        """Show the server's preprocessed sample at once, so the first view is not empty."""
        if initial is None:
            self.panels.input.status.content = "Upload a photo to start."
            return
        self.state.set_input(initial.sample, source="sample", notes=initial.notes, original_size=initial.sample.size)
        with self.state.lock:
            self.state.cache = dict(initial.cache)  # immutable entries: sharing them costs no memory
            self.state.runs = initial.result.index
        self.show(initial.result, clouds=initial.clouds)

    def close(self) -> None:
        """The tab closed: cancel its waiting run, close its recording, drop its arrays."""
        self.state.free()
        self.app.queue.cancel_owner(self)
        self.app.decode_queue.cancel_owner(self)
        self.recording.close()
        self.multiview.close()
        self.clouds, self.layout = {}, None
        with self.shown:
            self.shown.notify_all()
