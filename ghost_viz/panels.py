"""The GUI of one tab as dataclasses of viser handles (viser's SMPL-demo pattern), and the pictures they show.

``make_panels(client.gui, ...)`` builds every control of one tab in its own ``client.gui``, so that a
tab's widgets, images and notifications are never broadcast to another tab. The handlers live in
``tab.py``; this module only lays things out.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass

import cv2
import numpy as np
import viser

from ghost.visualize import FIG1_CAPTIONS, LAYER_STEMS, colormap, difference, mask_probability, outlined_layer_images
from ghost_viz.scene import MAX_CLOUD_POINTS
from ghost_viz.state import ALIGN_CHOICES, CLOUD_TITLES, CLOUDS, RunResult, ViewSettings

GUI_IMAGE_WIDTH = 640  # the Layers grid's pictures: small in the grid, sharp when one is enlarged
LAYER_KEYS = (*LAYER_STEMS, "difference", "probability")
DEPTH_KEYS = ("depth_raw", "depth_ghost", "depth_gt", "error_raw", "error_ghost")
EXTRA_CAPTIONS = ("|Composite - RGB|", "TransDINO probability (0-1; outline: the mask)")
TITLES = dict(zip(LAYER_KEYS, (*FIG1_CAPTIONS, *EXTRA_CAPTIONS), strict=True)) | {
    "depth_raw": "Depth: raw photo", "depth_ghost": "Depth: GHOST image",
    "depth_gt": "Depth: ground truth", "error_raw": "|error|: raw", "error_ghost": "|error|: GHOST",
}  # fmt: skip
# The Layers grid: two columns of thumbnails; a click shows one over the page, a second click puts it
# back. Each picture sits in a label with a hidden checkbox that the click toggles: plain HTML and CSS,
# so enlarging costs no round trip to the server.
LAYERS_GRID_CSS = """<style>
.ghost-layers { display: grid; grid-template-columns: repeat(2, minmax(0, 1fr)); gap: 6px 8px; }
.ghost-layers figure { margin: 0; }
.ghost-layers img { width: 100%; display: block; cursor: zoom-in; border-radius: 2px; }
.ghost-layers input { display: none; }
.ghost-layers input:checked + img {
  position: fixed; z-index: 10000; left: 50%; top: 50%; transform: translate(-50%, -50%);
  width: 92vw; height: 88vh; object-fit: contain; cursor: zoom-out;
  background: rgba(0, 0, 0, 0.6); box-shadow: 0 0 0 100vmax rgba(0, 0, 0, 0.6);
}
.ghost-layers figcaption { font-size: 0.75em; text-align: center; line-height: 1.3; margin-top: 1px; }
</style>"""
INTRINSICS_CHOICES = ("auto", "frame", "model", "fov")
PHOTO_MIME = "image/png,image/jpeg,image/webp,.exr,.png,.jpg,.jpeg,.webp"
MAX_DPI = 600  # of an exported figure: 9,600 px across at 16 in


@dataclass
class InputPanel:
    photo: viser.GuiUploadButtonHandle
    mask: viser.GuiUploadButtonHandle
    depth: viser.GuiUploadButtonHandle
    intrinsics_file: viser.GuiUploadButtonHandle
    frame: viser.GuiDropdownHandle | None
    load_frame: viser.GuiButtonHandle | None
    intrinsics: viser.GuiDropdownHandle
    fov: viser.GuiSliderHandle
    align: viser.GuiDropdownHandle
    run: viser.GuiButtonHandle
    progress: viser.GuiProgressBarHandle
    status: viser.GuiMarkdownHandle


@dataclass
class LayerPanel:
    grid: viser.GuiHtmlHandle  # every layer, the depth maps and the error maps, as one grid
    scale: viser.GuiMarkdownHandle


@dataclass
class ViewPanel:
    point_size: viser.GuiSliderHandle
    color_by: viser.GuiDropdownHandle
    mask_only: viser.GuiCheckboxHandle
    min_confidence: viser.GuiSliderHandle
    gap: viser.GuiSliderHandle
    shown_points: viser.GuiSliderHandle
    show: dict[str, viser.GuiCheckboxHandle]
    frustums: viser.GuiCheckboxHandle
    reset_view: viser.GuiButtonHandle
    focus_glass: viser.GuiButtonHandle
    note: viser.GuiMarkdownHandle


@dataclass
class DebugPanel:
    gt_mask: viser.GuiCheckboxHandle
    gt_normals: viser.GuiCheckboxHandle
    drop_transdecomp: viser.GuiCheckboxHandle
    drop_dafnet: viser.GuiCheckboxHandle
    summary: viser.GuiMarkdownHandle


@dataclass
class ExportPanel:
    figure_dpi: viser.GuiSliderHandle
    figure_png: viser.GuiButtonHandle
    figure_pdf: viser.GuiButtonHandle
    cloud_format: viser.GuiDropdownHandle
    clouds: dict[str, viser.GuiButtonHandle]
    layers: viser.GuiButtonHandle
    recording: viser.GuiButtonHandle


@dataclass
class MultiViewPanel:
    add_view: viser.GuiUploadButtonHandle
    clear: viser.GuiButtonHandle
    sequence: viser.GuiDropdownHandle | None
    load_sequence: viser.GuiButtonHandle | None
    views: viser.GuiMarkdownHandle
    reconstruct: viser.GuiButtonHandle
    progress: viser.GuiProgressBarHandle
    status: viser.GuiMarkdownHandle
    metrics: viser.GuiMarkdownHandle
    cloud_format: viser.GuiDropdownHandle
    export_raw: viser.GuiButtonHandle
    export_ghost: viser.GuiButtonHandle


@dataclass
class Panels:
    input: InputPanel
    layers: LayerPanel
    view: ViewPanel
    debug: DebugPanel
    metrics: viser.GuiMarkdownHandle
    export: ExportPanel
    multiview: MultiViewPanel


def make_panels(
    gui: viser.GuiApi, *, frames: list[str], view: ViewSettings, fov_deg: float, sequences: list[str] = ()
) -> Panels:
    """Build one tab's GUI in ``gui`` (a ``client.gui``): one tab of the tab group per panel."""
    tabs = gui.add_tab_group()
    with tabs.add_tab("Input", viser.Icon.PHOTO):
        inputs = _input_panel(gui, frames, fov_deg)
    with tabs.add_tab("Multi-view", viser.Icon.BOX_MULTIPLE):
        multiview = _multiview_panel(gui, list(sequences))
    with tabs.add_tab("Layers", viser.Icon.STACK_2):
        grid = gui.add_html(layers_html({}))
        scale = gui.add_markdown("")
    with tabs.add_tab("3D", viser.Icon.CUBE):
        view_panel = _view_panel(gui, view)
    with tabs.add_tab("Debug", viser.Icon.BUG):
        gui.add_markdown(
            "Replace a stage by ground truth or drop it (the paper's Tables 5-6); only what changed runs again."
        )
        debug = DebugPanel(
            gt_mask=gui.add_checkbox(
                "GT mask for TransDINO", False, hint="replace TransDINO's mask by the ground truth"
            ),
            gt_normals=gui.add_checkbox(
                "GT normals for DAF-Net", False, hint="replace DAF-Net's normals by the ground truth"
            ),
            drop_transdecomp=gui.add_checkbox("Drop TransDecomp", False),
            drop_dafnet=gui.add_checkbox("Drop DAF-Net", False),
            summary=gui.add_markdown(""),
        )
    with tabs.add_tab("Metrics", viser.Icon.CHART_BAR):
        metrics = gui.add_markdown("No run yet.")
    with tabs.add_tab("Export", viser.Icon.DOWNLOAD):
        export = _export_panel(gui)
    return Panels(
        input=inputs, layers=LayerPanel(grid, scale), view=view_panel, debug=debug, metrics=metrics, export=export,
        multiview=multiview,
    )  # fmt: skip


def _input_panel(gui: viser.GuiApi, frames: list[str], fov_deg: float) -> InputPanel:
    photo = gui.add_upload_button(
        "Upload photo",
        icon=viser.Icon.UPLOAD,
        mime_type=PHOTO_MIME,
        hint="PNG, JPEG, WEBP or EXR; runs GHOST at once",
    )
    with gui.add_folder("Ground truth (optional)", expand_by_default=False):
        mask = gui.add_upload_button("Upload mask", mime_type=PHOTO_MIME, hint="non-zero = transparent object")
        depth = gui.add_upload_button(
            "Upload depth", mime_type=".npy,.exr,.png", hint=".npy / EXR in metres, 16-bit PNG in millimetres"
        )
        intrinsics_file = gui.add_upload_button(
            "Upload intrinsics",
            mime_type=".json,.yaml,.yml,.txt",
            hint="fx, fy, cx, cy (+ xres, yres) as JSON/YAML, or 4 / 9 numbers",
        )
    frame = load_frame = None
    if frames:
        frame = gui.add_dropdown("Dataset frame", tuple(frames), initial_value=frames[0])
        load_frame = gui.add_button("Load frame", icon=viser.Icon.DATABASE)
    intrinsics = gui.add_dropdown(
        "Intrinsics",
        INTRINSICS_CHOICES,
        initial_value="auto",
        hint="auto: the frame's K, else the depth model's, else the FOV slider",
    )
    fov = gui.add_slider("Horizontal FOV (°)", min=20.0, max=120.0, step=1.0, initial_value=fov_deg)
    align = gui.add_dropdown(
        "Align depth",
        ALIGN_CHOICES,
        initial_value="none",
        hint="fitted outside the glass mask: both to the ground-truth depth when there is one, "
        "else GHOST's to the raw photo's; the clouds, depth maps and metrics follow",
    )
    run = gui.add_button("Run", icon=viser.Icon.PLAYER_PLAY)
    progress = gui.add_progress_bar(0.0, animated=False)
    status = gui.add_markdown("")
    return InputPanel(
        photo, mask, depth, intrinsics_file, frame, load_frame, intrinsics, fov, align, run, progress, status
    )


def _view_panel(gui: viser.GuiApi, view: ViewSettings) -> ViewPanel:
    point_size = gui.add_slider("Point size (mm)", min=0.5, max=20.0, step=0.5, initial_value=view.point_size * 1000)
    color_by = gui.add_dropdown("Colour by", ("RGB", "depth error", "mask"), initial_value=view.color_by)
    mask_only = gui.add_checkbox("Mask only", view.mask_only)
    min_confidence = gui.add_slider(
        "Drop least confident (%)", min=0.0, max=95.0, step=5.0, initial_value=view.min_confidence
    )
    gap = gui.add_slider(
        "Gap between clouds (m)",
        min=0.0,
        max=2.0,
        step=0.01,
        initial_value=0.1 if view.gap is None else view.gap,
        hint="Clouds stand in a row by their extents; this is the space between neighbours",
    )
    shown_points = gui.add_slider(
        "Points shown per cloud (k)",
        min=10,
        max=MAX_CLOUD_POINTS // 1000,
        step=10,
        initial_value=view.shown_points // 1000,
        hint="What the browser draws; exports keep every pixel",
    )
    show = {name: gui.add_checkbox(f"Show {CLOUD_TITLES[name]}", view.show[name]) for name in CLOUDS}
    frustums = gui.add_checkbox("Camera frustums", view.frustums)
    reset_view = gui.add_button("Reset view", icon=viser.Icon.FOCUS_CENTERED, hint="every cloud, from above")
    focus_glass = gui.add_button("Focus on glass", icon=viser.Icon.ZOOM_IN, hint="the object mask's region, all clouds")
    note = gui.add_markdown("")
    return ViewPanel(
        point_size, color_by, mask_only, min_confidence, gap, shown_points, show, frustums, reset_view, focus_glass,
        note,
    )  # fmt: skip


def _export_panel(gui: viser.GuiApi) -> ExportPanel:
    hint = "layers, depth maps with colour bars, each cloud with a close-up of its glass, metrics"
    figure_dpi = gui.add_slider("Figure DPI", min=72, max=MAX_DPI, step=1, initial_value=200)
    figure_png = gui.add_button("Figure (PNG)", icon=viser.Icon.PHOTO, hint=hint)
    figure_pdf = gui.add_button("Figure (PDF)", icon=viser.Icon.FILE_VECTOR, hint=hint + "; text and lines as vectors")
    cloud_format = gui.add_dropdown("Point-cloud format", ("ply", "glb"), initial_value="ply")
    clouds = {name: gui.add_button(f"Cloud: {CLOUD_TITLES[name]}", icon=viser.Icon.CLOUD_DOWNLOAD) for name in CLOUDS}
    layers = gui.add_button("Layers (NPZ)", icon=viser.Icon.FILE_ZIP)
    recording = gui.add_button("Session recording (.rrd)", icon=viser.Icon.MOVIE)
    return ExportPanel(figure_dpi, figure_png, figure_pdf, cloud_format, clouds, layers, recording)


def _multiview_panel(gui: viser.GuiApi, sequences: list[str]) -> MultiViewPanel:
    """Several views of one scene (``ghost_viz.multiview``): photos or a sequence, Reconstruct, metrics, export."""
    gui.add_markdown("Several views of one scene: each reconstructed from the photos and from GHOST's images.")
    add_view = gui.add_upload_button(
        "Add view", icon=viser.Icon.PHOTO_PLUS, mime_type=PHOTO_MIME, hint="one photo per click, all of one size"
    )
    clear = gui.add_button("Clear views", icon=viser.Icon.TRASH)
    sequence = load_sequence = None
    if sequences:
        sequence = gui.add_dropdown("Sequence", tuple(sequences), initial_value=sequences[0])
        load_sequence = gui.add_button("Load sequence", icon=viser.Icon.DATABASE, hint="its views, cameras and truth")
    views = gui.add_markdown("No views loaded.")
    reconstruct = gui.add_button("Reconstruct", icon=viser.Icon.PLAYER_PLAY)
    progress = gui.add_progress_bar(0.0, animated=False)
    status = gui.add_markdown("")
    with gui.add_folder("Metrics (Table 4)"):
        metrics = gui.add_markdown("No reconstruction yet.")
    with gui.add_folder("Export"):
        cloud_format = gui.add_dropdown("Format", ("ply", "glb"), initial_value="ply")
        export_raw = gui.add_button("Reconstruction: raw views", icon=viser.Icon.CLOUD_DOWNLOAD)
        export_ghost = gui.add_button("Reconstruction: GHOST views", icon=viser.Icon.CLOUD_DOWNLOAD)
    return MultiViewPanel(
        add_view, clear, sequence, load_sequence, views, reconstruct, progress, status, metrics, cloud_format,
        export_raw, export_ghost,
    )  # fmt: skip


def _thumb(image: np.ndarray, width: int = GUI_IMAGE_WIDTH) -> np.ndarray:
    h, w = image.shape[:2]
    if w <= width:
        return image
    return cv2.resize(image, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)


@dataclass(frozen=True)
class ScalarMap:
    """A depth or error map (metres, NaN where there is none) and the colour scale it is shown with."""

    values: np.ndarray
    lo: float
    hi: float


def _valid(depth: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float32)


def depth_maps(result: RunResult) -> dict[str, ScalarMap]:
    """The depth maps, each on its own scale (its 2nd-98th percentile), and the error maps on one shared scale.

    Own scales, because a relative model's depth or a far-off metric scale would otherwise be one flat colour
    on the ground truth's scale; one error scale, because the errors are what raw and GHOST are compared by.
    """
    gt = result.gt_depth
    maps = {"depth_raw": result.depths["raw"].depth, "depth_ghost": result.depths["ghost"].depth}
    if gt is not None:
        maps["depth_gt"] = gt
    out = {}
    for key, depth in maps.items():
        values = _valid(depth)
        finite = values[np.isfinite(values)]
        lo, hi = np.percentile(finite, [2, 98]) if finite.size else (0.0, 1.0)
        out[key] = ScalarMap(values, float(lo), float(max(hi, lo + 1e-6)))
    if gt is not None:
        errors = {f"error_{row}": np.abs(_valid(result.depths[row].depth) - _valid(gt)) for row in ("raw", "ghost")}
        finite = np.concatenate([e[np.isfinite(e)] for e in errors.values()])
        emax = float(np.percentile(finite, 98)) if finite.size else 1.0
        out.update({key: ScalarMap(e, 0.0, max(emax, 1e-6)) for key, e in errors.items()})
    return out


def depth_pictures(result: RunResult) -> tuple[dict[str, np.ndarray], str]:
    """The depth and error maps in colour (turbo), and a line that gives each one's scale."""
    maps = depth_maps(result)
    pictures = {key: colormap(m.values, vmin=m.lo, vmax=m.hi, valid=np.isfinite(m.values)) for key, m in maps.items()}
    depths = ", ".join(f"{TITLES[k].split(': ')[1]} {m.lo:.2f}-{m.hi:.2f} m" for k, m in maps.items() if "depth" in k)
    text = f"Depth colour scales (turbo, each map its own): {depths}."
    if "error_raw" in maps:
        text += f" Both error maps: 0-{maps['error_raw'].hi:.3f} m."
    return pictures, text


def gui_pictures(result: RunResult) -> tuple[dict[str, np.ndarray], str]:
    """Every picture of the Layers grid (the mask outlined on the photo and the composite) and the scales' text."""
    layers = result.layers
    pictures = outlined_layer_images(layers)
    pictures["difference"] = difference(layers.rgb, layers.composite)
    if (probability := mask_probability(layers)) is not None:
        pictures["probability"] = probability
    depth, text = depth_pictures(result)
    pictures.update(depth)
    return {k: _thumb(v) for k, v in pictures.items()}, text


def _data_uri(image: np.ndarray) -> str:
    bgr = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
    ok, buffer = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 88])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return "data:image/jpeg;base64," + base64.b64encode(buffer.tobytes()).decode("ascii")


def layers_html(pictures: dict[str, np.ndarray]) -> str:
    """The Layers grid: a captioned thumbnail per picture, in the paper's order; a click enlarges one."""
    tiles = [
        f'<figure data-layer="{key}"><label><input type="checkbox">'
        f'<img alt="{html.escape(TITLES[key])}" src="{_data_uri(image)}"></label>'
        f"<figcaption>{html.escape(TITLES[key])}</figcaption></figure>"
        for key in LAYER_KEYS + DEPTH_KEYS
        if (image := pictures.get(key)) is not None
    ]
    if not tiles:
        return "<p>No run yet.</p>"
    return LAYERS_GRID_CSS + '<div class="ghost-layers">' + "".join(tiles) + "</div>"


METRIC_ROWS = (
    ("rmse", "RMSE (m) ↓"), ("rel", "REL ↓"), ("mae", "MAE (m) ↓"),
    ("delta_1.01", "δ1.01 ↑"), ("delta_1.03", "δ1.03 ↑"), ("delta_1.05", "δ1.05 ↑"), ("delta_1.10", "δ1.10 ↑"),
    ("delta_1.25", "δ1.25 ↑"),
    ("normal_mean", "normals: mean (°) ↓"), ("normal_median", "normals: median (°) ↓"),
    ("normal_rmse", "normals: RMSE (°) ↓"),
    ("normal_within_11.25", "normals: < 11.25° (%) ↑"), ("normal_within_22.5", "normals: < 22.5° (%) ↑"),
    ("normal_within_30", "normals: < 30° (%) ↑"),
)  # fmt: skip


def metrics_markdown(result: RunResult) -> str:
    """The paper's depth and normal metrics, raw vs GHOST, as a markdown table (or why there are none)."""
    if not result.metrics:
        return "No ground truth for this frame: upload a depth map (and a mask) to see metrics."
    lines = [
        f"Inside the {result.metrics_mask} mask. Depth model: raw photo vs GHOST image. "
        f"Depth alignment: {result.alignment}.",
        "",
        "| metric | raw | GHOST |",
        "|---|---|---|",
    ]
    raw, ghost = result.metrics.get("raw", {}), result.metrics.get("ghost", {})
    for key, title in METRIC_ROWS:
        a, b = raw.get(key, float("nan")), ghost.get(key, float("nan"))
        if not (np.isfinite(a) or np.isfinite(b)):
            continue
        lines.append(f"| {title} | {a:.3f} | {b:.3f} |")
    return "\n".join(lines)
