"""The multi-view mode of one tab: several views of a scene -> GHOST on each -> two reconstructions side by side.

The person adds photos one at a time (viser's upload button takes one file) or loads a sequence (from
``--data`` or the bundled ``assets/sequences``), then presses Reconstruct. GHOST runs on every view and
the reconstruction model (``app.recon_model``; default: TSDF fusion of the engine's depth model) on the
raw views and on GHOST's (photos without poses: the default takes COLMAP's cameras of the photos for
GHOST's views too), each step a job of the app's one model queue, so other tabs' runs take their
turns in between; the tab's notification and progress bar say which view is running. Both
reconstructions are drawn as soon as they exist; with ground truth they are then aligned onto it,
drawn again beside the true surface, and scored as the paper's Table 4 (``score_reconstruction``).

Handlers run through the tab's ``_guarded``: bad input is one notification, and what was loaded or shown
stays as it was. The records and checks are in ``ghost_viz.multiview_data``, the scene in
``ghost_viz.multiview_scene``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import logging
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import CancelledError
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from ghost.data import Sample
from ghost.recon.colmap import estimate_cameras
from ghost_viz import export
from ghost_viz.inputs import UploadError, decode_image
from ghost_viz.multiview_data import (
    MAX_VIEW_SIDE,
    ROW_TITLES,
    MultiViewInput,
    MultiViewResult,
    UploadedView,
    check_new_view,
    check_runnable,
    colmap_missing,
    digest,
    metrics_markdown,
    needs_colmap,
    read_picked,
    unique_name,
    uploads_input,
)
from ghost_viz.multiview_scene import ROOT, MultiViewLayout, SceneCloud, draw_multiview, export_bytes, scene_clouds
from ghost_viz.panels import MultiViewPanel

if TYPE_CHECKING:
    from ghost_viz.tab import Tab

log = logging.getLogger(__name__)


class Progress:
    """A reconstruction's notification and progress bar: one step per view, reconstruction and scoring."""

    def __init__(self, client: viser.ClientHandle, bar: viser.GuiProgressBarHandle, steps: int) -> None:
        self.note = client.add_notification("Queued", "Waiting for the model…", loading=True, with_close_button=False)
        self.bar, self.steps, self.done = bar, steps, 0
        bar.value = 0.0

    def step(self, title: str, body: str = "") -> None:
        self.note.title, self.note.body = title, body or "…"
        self.bar.value = 100.0 * min(self.done, self.steps) / (self.steps + 1)
        self.done += 1

    def on_position(self, ahead: int) -> None:
        if ahead > 0:
            self.note.body = f"waiting: {ahead} run{'s' if ahead > 1 else ''} from other tabs ahead"

    def finish(self, title: str, body: str) -> None:
        self.bar.value = 100.0
        self.note.title, self.note.body = title, body
        self.note.loading, self.note.with_close_button, self.note.auto_close_seconds = False, True, 10.0


class MultiView:
    """One tab's multi-view input, its last result and what it drew; ``tab`` is the owning ``Tab``."""

    def __init__(self, tab: Tab, panel: MultiViewPanel) -> None:
        self.tab, self.panel = tab, panel
        self.lock = threading.RLock()  # input, result, busy
        self.input: MultiViewInput | None = None
        self.result: MultiViewResult | None = None
        self.clouds: dict[str, SceneCloud] = {}
        self.layout: MultiViewLayout | None = None
        self.active = False  # the scene shows the multi-view clouds (and hides the single photo's)
        self.busy = False
        self.runs = 0
        self.last_timing: dict[str, float] = {}
        self.shown = threading.Condition()  # notified after every draw (tests and the benchmark wait on it)
        self._roots: dict[str, Any] = {}
        # id(rgb) -> (rgb, (GHOST image, GHOST's mask)): a view's GHOST pass is not run twice
        self._composites: dict[int, tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]] = {}
        g = tab._guarded
        panel.add_view.on_upload(g(self.on_add_view))
        panel.clear.on_click(g(self.on_clear, "Cannot clear"))
        if panel.load_sequence is not None:
            panel.load_sequence.on_click(g(self.on_load_sequence, "Cannot load the sequence"))
        panel.reconstruct.on_click(g(self.on_reconstruct, "Cannot reconstruct"))
        panel.export_raw.on_click(g(functools.partial(self.on_export, "raw"), "Export failed"))
        panel.export_ghost.on_click(g(functools.partial(self.on_export, "ghost"), "Export failed"))

    # --- inputs --------------------------------------------------------------------------------

    def on_add_view(self, event: viser.GuiEvent) -> None:
        name, content = self.tab._take(self.panel.add_view)
        stem = export.safe_stem(name, "view")

        def decode() -> UploadedView:
            photo = decode_image(content, stem, max_side=MAX_VIEW_SIDE)
            view = Sample(name=stem, rgb=photo.rgb)
            return UploadedView(view, photo.original_size, digest(content), digest(photo.rgb))

        new = self.tab._decode(stem, decode)
        with self.lock:
            loaded = self.input.uploads if self.input is not None and self.input.source == "upload" else ()
            check_new_view(loaded, new)
            renamed = unique_name(stem, [u.view.name for u in loaded])
            if renamed != stem:
                new = dataclasses.replace(new, view=new.view.replace(name=renamed))
            replaced = self.input.sequence.name if self.input is not None and self.input.source == "sequence" else None
            self.input = uploads_input((*loaded, new))
        self._show_input(f"the photos replace sequence {replaced}" if replaced else None)

    def on_clear(self, event: viser.GuiEvent) -> None:
        with self.lock:
            self.input = None
        self._show_input()

    def on_load_sequence(self, event: viser.GuiEvent) -> None:
        label = self.panel.sequence.value
        folder = self.tab.app.sequence_folders.get(label)
        if folder is None:
            raise UploadError(f"no sequence named {label!r}")
        sequence = self.tab._decode(label, lambda: read_picked(folder))
        with self.lock:
            self.input = MultiViewInput(sequence, "sequence")
        self._show_input()

    def _show_input(self, note: str | None = None) -> None:
        with self.lock:
            text = self.input.describe() if self.input is not None else "No views loaded."
        self.panel.views.content = text + (f"  \n_{note}_" if note else "")

    # --- running -------------------------------------------------------------------------------

    def on_reconstruct(self, event: viser.GuiEvent) -> None:
        with self.lock:
            if self.busy:
                raise UploadError("a reconstruction is already running in this tab; wait for it")
            run_input = self.input
            check_runnable(run_input)
            missing = colmap_missing(self.tab.app.recon_model, run_input)
            if missing:
                raise UploadError(missing)
            same = self.result is not None and self.result.input is run_input
            self.busy = not same
        if same:  # nothing changed since the last reconstruction: show it again
            self.show(self.result)
            self.tab.notify("Already reconstructed", "These views have not changed: shown again.", seconds=5)
            return
        try:
            self.reconstruct(run_input)
        finally:
            with self.lock:
                self.busy = False

    def _queued(self, fn: Callable[[], Any], progress: Progress) -> Any:
        """``fn()`` as one job of the app's model queue; a closed tab's job ends the run."""
        if self.tab.state.closed:
            raise CancelledError()
        future = self.tab.app.queue.submit(fn, owner=self.tab, on_position=progress.on_position)
        return future.result()

    def _ghost(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """GHOST's image of one view and TransDINO's mask of it."""
        hit = self._composites.get(id(rgb))
        if hit is not None and hit[0] is rgb:
            return hit[1]
        layers = self.tab.app.engine.pipeline(rgb)
        self._composites[id(rgb)] = (rgb, (layers.composite, layers.mask))
        return layers.composite, layers.mask

    def reconstruct(self, run_input: MultiViewInput) -> MultiViewResult | None:
        """GHOST on every view, both reconstructions, the first draw, then alignment, metrics and the final
        draw when there is ground truth; None when the tab closed meanwhile."""
        t0 = time.perf_counter()
        colmap = needs_colmap(self.tab.app.recon_model, run_input)
        steps = len(run_input.sequence) + 2 + colmap + run_input.scorable
        progress = Progress(self.tab.client, self.panel.progress, steps)
        try:
            result = self._run(run_input, progress, t0)
        except CancelledError:
            progress.note.remove()
            return None
        except BaseException:
            progress.note.remove()
            self.panel.progress.value = 0.0
            raise
        self._finish(result, progress, t0)
        return result

    def _run(self, run_input: MultiViewInput, progress: Progress, t0: float) -> MultiViewResult:
        sequence, model = run_input.sequence, self.tab.app.recon_model
        timings: dict[str, float] = {}
        raw_views = [v.rgb for v in sequence.views]
        cameras = None
        if needs_colmap(model, run_input):
            # COLMAP needs the photos only, and its matching and mapping leave a core idle: it places them
            # on the app's structure-from-motion thread while GHOST repaints them.
            cameras = self.tab.app.sfm_queue.submit(
                functools.partial(estimate_cameras, raw_views, sequence.K, mapper=model.mapper), owner=self.tab
            )
        ghosted = []
        for i, view in enumerate(sequence.views, start=1):
            progress.step(f"GHOST: view {i} of {len(sequence)}", view.name)
            start = time.perf_counter()
            ghosted.append(self._queued(functools.partial(self._ghost, view.rgb), progress))
            timings[f"ghost_{i}"] = time.perf_counter() - start
        self._composites = {id(v.rgb): (v.rgb, g) for v, g in zip(sequence.views, ghosted, strict=True)}
        composites, masks = (tuple(layer) for layer in zip(*ghosted, strict=True))
        reconstructions = {}
        K, poses = sequence.K, sequence.poses
        options = {}
        if cameras is not None:
            progress.step("Placing the photos", "COLMAP: structure from motion")
            start = time.perf_counter()
            try:
                options["cameras"] = cameras.result()
            except ValueError as error:  # COLMAP's own message: which photos it could not place
                raise UploadError(f"placing the photos: {error}") from error
            timings["colmap_wait"] = time.perf_counter() - start
        for row, images in (("raw", raw_views), ("ghost", composites)):
            progress.step(f"Reconstructing the {ROW_TITLES[row]}", getattr(model, "name", ""))
            keys = [f"{v.name}/{row}" for v in sequence.views]
            job = functools.partial(model.reconstruct, images, K=K, poses=poses, keys=keys, **options)
            start = time.perf_counter()
            try:
                reconstructions[row] = self._queued(job, progress)
            except ValueError as error:  # the model's own message, meant for the person
                raise UploadError(f"the {ROW_TITLES[row]}: {error}") from error
            timings[f"recon_{row}"] = time.perf_counter() - start
            if cameras is not None:
                # GHOST repaints only the glass, so its views keep the photos' cameras, in the metres the raw
                # fusion gave them: the two fusions then differ by their depth alone.
                K, poses, options = reconstructions["raw"].K, reconstructions["raw"].poses, {}
        with self.lock:
            self.runs += 1
            index = self.runs
        name = getattr(model, "name", type(model).__name__)
        result = MultiViewResult(index, run_input, composites, reconstructions, name, masks=masks, timings=timings)
        timings["draw"] = self.show(result)
        timings["to_scene"] = time.perf_counter() - t0
        if run_input.scorable:
            progress.step("Scoring against the ground truth", "aligning each reconstruction, then Table 4")
            start = time.perf_counter()
            result = dataclasses.replace(result, **self._score(result))
            timings["score"] = time.perf_counter() - start
            timings["draw_aligned"] = self.show(result, switch=False)
        return result

    def _finish(self, result: MultiViewResult, progress: Progress, t0: float) -> None:
        """The run's recording entry, its timings in the notification, the status line and the log."""
        timings, sequence = result.timings, result.sequence
        timings["total"] = time.perf_counter() - t0
        self._log(result)
        ghost = sum(v for k, v in timings.items() if k.startswith("ghost_"))
        parts = [f"GHOST {len(sequence)} views {ghost:.1f} s"] + [
            f"{label} {timings[k]:.1f} s"
            for k, label in (("recon_raw", "raw"), ("recon_ghost", "GHOST"), ("draw", "draw"), ("score", "scoring"))
            if k in timings
        ]
        progress.finish(f"Done: reconstructions in {timings['to_scene']:.1f} s", " · ".join(parts))
        self.last_timing = timings
        self.panel.status.content = f"Run {result.index}: {' · '.join(parts)}; total {timings['total']:.1f} s."
        log.info(
            "tab %s showed multi-view run %d (%d views, %dx%d): %s",
            self.tab.state.tab_id, result.index, len(sequence), sequence.size[1], sequence.size[0],
            json.dumps({k: round(v, 4) for k, v in timings.items()}),
        )  # fmt: skip
        with self.shown:
            self.shown.notify_all()

    @staticmethod
    def _score(result: MultiViewResult) -> dict[str, Any]:
        """Each reconstruction aligned onto the truth and scored (``score_reconstruction``, as ghost eval-recon)."""
        from ghost.recon.evaluate import REGIONS, score_reconstruction

        sequence = result.sequence
        truth = {region: sequence.world_points(region=region) for region in REGIONS}
        metrics, alignments = {}, {}
        for row, recon in result.reconstructions.items():
            metrics[row], alignments[row] = score_reconstruction(recon, sequence, truth)
        return {"metrics": metrics, "alignments": alignments}

    def _log(self, result: MultiViewResult) -> None:
        tab = self.tab
        with tab._panel_lock:
            if not tab.recording.log_multiview(result, self.clouds) and not tab._told_recording_full:
                tab._told_recording_full = True
                tab.notify("Recording full", f"{tab.recording.path.name} is full: this run is not recorded.",
                           color="yellow", seconds=None)  # fmt: skip

    # --- the scene -----------------------------------------------------------------------------

    def show(self, result: MultiViewResult, *, switch: bool = True) -> float:
        """Draw ``result`` (the scene switches to the multi-view clouds unless ``switch`` is False and a
        photo's run is on screen), its metrics and the fitted view; returns the seconds it took."""
        start = time.perf_counter()
        tab = self.tab
        with self.lock:  # the same sequence's true cloud is built once
            same = self.result is not None and self.result.sequence is result.sequence
            truth = self.clouds.get("gt") if same else None
        clouds = scene_clouds(result, truth)
        with tab._draw_lock:
            with self.lock:
                if tab.state.closed:
                    raise CancelledError()
                self.result, self.clouds = result, clouds
            if not (switch or self.active):  # a photo was run meanwhile: its clouds stay on screen
                self.panel.metrics.content = metrics_markdown(result)
                return time.perf_counter() - start
            self._draw()
            tab.client.flush()
            elapsed = time.perf_counter() - start
            if (not self.active or tab._aimed is not None or not tab._camera_set) and tab._camera_ready():
                tab._aim(self.layout.view_points())
                tab._camera_set = True
            self.active = True
        self.panel.metrics.content = metrics_markdown(result)
        with self.shown:
            self.shown.notify_all()
        return elapsed

    def _draw(self) -> None:
        """(Re)draw the clouds with the 3D panel's settings and show this mode; the caller holds the tab's
        draw lock."""
        scene = self.tab.client.scene
        if not self._roots:
            self._roots = {
                "single": scene.add_frame("/clouds", show_axes=False),
                "multi": scene.add_frame(ROOT, show_axes=False),
            }
        self.layout = draw_multiview(scene, self.clouds, self.tab.state.view)
        self._roots["single"].visible, self._roots["multi"].visible = False, True
        counts = ", ".join(f"{ROW_TITLES[n]} {c:,}" for n, c in self.layout.drawn.items())
        self.tab.panels.view.note.content = f"Points: {counts}"

    def redraw(self) -> None:
        """The 3D panel changed: draw again (no model call); the caller holds the tab's draw lock."""
        if self.active and self.clouds:
            self._draw()

    def leave(self) -> None:
        """A single-photo run is shown: hide the multi-view clouds; the caller holds the tab's draw lock."""
        if self.active:
            self.active = False
            self._roots["single"].visible, self._roots["multi"].visible = True, False

    @contextlib.contextmanager
    def single_shown(self) -> Iterator[None]:
        """The single photo's clouds visible for a while (its figure's renders), whatever the mode."""
        if not self.active:
            yield
            return
        self._roots["single"].visible, self._roots["multi"].visible = True, False
        try:
            yield
        finally:
            self._roots["single"].visible, self._roots["multi"].visible = False, True

    # --- exports -------------------------------------------------------------------------------

    def on_export(self, row: str, event: viser.GuiEvent) -> None:
        result = self.result
        if result is None:
            raise UploadError("nothing to export yet: reconstruct first")
        fmt = self.panel.cloud_format.value
        stem = export.safe_stem(result.sequence.name, "views")
        self.tab._send(f"ghost-{stem}-multiview-{row}.{fmt}", export_bytes(result, row, fmt))

    def close(self) -> None:
        with self.lock:
            self.input = self.result = None
            self.clouds, self.layout, self._composites = {}, None, {}
