"""App latency and memory: ghost-viz in its own process, driven by headless Chromium (Playwright).

1. Latency: one tab uploads a 640x480 photo ``--repeats`` times through the upload button. The server
   logs, per run, the seconds from the upload's last byte (viser hands the assembled file to the
   handler) to both point clouds being in the tab's scene (queued and flushed to the browser), split by
   stage; the table shows the median of each.
2. Memory: three more tabs each upload a 1280x720 photo, so four tabs each hold a 1280x720 run; the
   server process's peak resident memory (VmHWM) is read from /proc.
3. Browser cost, for each display budget (``--shown-points``, the points per cloud sent to the browser):
   the seconds from opening a tab to its first clouds on the canvas, for one tab and for ``--tabs`` tabs
   opened at once (the last of them), and from a 1280x720 upload to its clouds on the canvas
   (``CANVAS_SIGNATURE_JS`` changes), all measured in the page by headless Chromium (SwiftShader).
4. ``--screenshots DIR`` saves docs/app-*.png screenshots of a tab (the fitted 3D view, "Focus on glass",
   the layers grid and one layer enlarged, metrics, debug) and the figure its Export tab downloads
   (app-figure.png, scaled to 1,800 px across).
5. ``--multiview`` measures the Multi-view tab instead: the bundled 12-view 256x192 sequence, once
   picked ("Load sequence") and once uploaded photo by photo ("Add view"), from the click (the first
   upload) to both reconstructions in the scene (the server's log: queued and flushed to the tab's
   websocket), split by step. Uploaded photos have no poses: COLMAP places them on its own thread while
   GHOST runs, and "COLMAP after GHOST" is how long the run then still waited for it. It runs twice:
   through a websocket client that draws nothing (the server's own latency), then in headless
   Chromium, whose software WebGL redraws the scene continuously and so takes about one of the two
   cores meanwhile. Then, in this process, where each reconstruction's time goes (depth model, scale
   sweep, TSDF fusion, ray casting: a cProfile of ``reconstruct``) and what scoring costs. With
   ``--screenshots DIR`` it saves app-multiview.png.

    python benchmarks/app_latency.py [--repeats 5] [--tabs 5] [--json PATH] [--screenshots docs] [--multiview]

Models: the embedded default (assets/weights: GHOST-lite and mono-lite). Photos: ClearGrasp real frames
(shared/data/cleargrasp-sample), which also give the ground truth shown in the screenshots.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ghost_viz.testing import (  # noqa: E402
    CANVAS_DRAWN_JS,
    CANVAS_SIGNATURE_JS,
    CHROMIUM,
    CHROMIUM_FLAGS,
    ServedApp,
    close_webgl_warning,
    serve,
)

SHARED = Path(os.environ.get("GHOST_SHARED_DATA", ROOT.parent / "shared" / "data"))
CLEARGRASP = SHARED / "cleargrasp-sample"
PHOTOS = [CLEARGRASP / "real-val" / "d435" / f"{n}-transparent-rgb-img.jpg" for n in ("000000080", "000000123")]
SHOWN = re.compile(r"tab (\d+) showed run (\d+) \((\d+)x(\d+)\): (\{.*\})")
MULTIVIEW = re.compile(r"tab (\d+) showed multi-view run (\d+) \((\d+) views, (\d+)x(\d+)\): (\{.*\})")
SEQUENCE = ROOT / "assets" / "sequences" / "scene-000"
MODELS = "embedded default (GHOST-lite + mono-lite)"  # the server runs with no weight flags
BUDGETS = (80_000, 320_000)  # the default display budget, and every point of a cloud (the old behaviour)
STAGE_ORDER = ("decode", "queue", "backbone", "transdino", "transdecomp", "dafnet", "geosemtransnet", "depth_raw",
               "depth_ghost", "metrics", "clouds")  # fmt: skip


def _runs(server: ServedApp) -> list[dict]:
    """Every run the server has logged as shown: tab, run, (H, W) and its timings."""
    return [
        {"tab": int(m[1]), "run": int(m[2]), "size": (int(m[4]), int(m[3])), "timings": json.loads(m[5])}
        for m in SHOWN.finditer(server.log())
    ]


def _wait_runs(server: ServedApp, count: int, timeout: float = 600) -> list[dict]:
    deadline = time.time() + timeout
    while len(_runs(server)) < count:
        if time.time() > deadline or not server.alive():
            raise RuntimeError(f"expected {count} runs, saw {len(_runs(server))}:\n" + server.log()[-3000:])
        time.sleep(0.2)
    return _runs(server)


def _photo(path: Path, size: tuple[int, int], out: Path, variant: int = 0) -> Path:
    image = cv2.imread(str(path))
    image = cv2.resize(image, size, interpolation=cv2.INTER_AREA) if (image.shape[1], image.shape[0]) != size else image
    # A distinct corner per variant: the pipeline reuses the stages of an identical earlier image, and
    # the latency must time the networks, not that cache.
    image[:8, :8] = (37 * variant) % 256
    cv2.imwrite(str(out), image, [cv2.IMWRITE_JPEG_QUALITY, 92])
    return out


def _upload(page, path: Path) -> None:
    button = page.get_by_role("button", name="Upload photo")
    button.locator("xpath=preceding-sibling::input[@type='file']").set_input_files(str(path))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5, help="640x480 uploads to time (median reported)")
    parser.add_argument("--json", type=Path, default=None, help="write the numbers here")
    parser.add_argument("--screenshots", type=Path, default=None, help="save app-*.png screenshots into this folder")
    parser.add_argument("--tabs", type=int, default=5, help="tabs opened at once for the browser-cost table")
    parser.add_argument("--multiview", action="store_true", help="time the Multi-view tab instead (point 5)")
    args = parser.parse_args()
    if not Path(CHROMIUM).exists():
        print(f"{CHROMIUM} is missing: apt-get install -y chromium", file=sys.stderr)
        return 2
    if args.multiview:
        return multiview_benchmark(args)
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="ghost-viz-bench-") as tmp:
        tmp = Path(tmp)
        flags = ["--data", str(CLEARGRASP)] if CLEARGRASP.is_dir() else []
        small = [
            _photo(PHOTOS[i % len(PHOTOS)], (640, 480), tmp / f"small{i}.jpg", variant=i) for i in range(args.repeats)
        ]
        large = [_photo(p, (1280, 720), tmp / f"large{i}.jpg") for i, p in enumerate(PHOTOS)]
        server = serve(tmp / "latency", *flags)
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS)
                pages = []

                def open_tab():
                    page = browser.new_context(viewport={"width": 1400, "height": 900}).new_page()
                    page.set_default_timeout(600_000)
                    page.goto(server.url)
                    page.get_by_role("button", name="Upload photo").wait_for()
                    pages.append(page)
                    return page

                first = open_tab()
                _wait_runs(server, 1)  # the start-up sample, shown on connect
                if args.screenshots:
                    _screenshots(first, args.screenshots)
                for i in range(args.repeats):
                    _upload(first, small[i])
                    _wait_runs(server, 2 + i)
                latency = [r for r in _runs(server) if "to_clouds" in r["timings"] and r["size"] == (480, 640)]
                done = len(_runs(server))
                for _ in range(3):
                    open_tab()
                _wait_runs(server, done + 3)  # each new tab shows the start-up sample
                done = len(_runs(server))
                for i, page in enumerate(pages):
                    _upload(page, large[i % 2])
                _wait_runs(server, done + 4)
                peak, current = server.peak_mb(), server.rss_mb()
                browser.close()
        finally:
            server.stop()

        browser_cost = {
            budget: _browser_cost(_with_budget(flags, budget), tmp, large[0], args.tabs) for budget in BUDGETS
        }

    stages = {k: statistics.median(r["timings"].get(k, 0.0) for r in latency) for k in STAGE_ORDER}
    total = statistics.median(r["timings"]["to_clouds"] for r in latency)
    report = {"models": MODELS, "latency_640x480_s": total, "stages_s": stages, "runs": len(latency),
              "peak_rss_4x1280x720_mb": peak, "rss_after_mb": current,
              "browser_s": {str(k): v for k, v in browser_cost.items()}}  # fmt: skip
    print(f"models: {MODELS}")
    print(f"640x480 upload -> both clouds in the scene, median of {len(latency)}: {total:.3f} s (target <= 1.5 s)")
    print("| stage | median s |\n|---|---|")
    for k, v in stages.items():
        print(f"| {k} | {v:.3f} |")
    print(
        f"server peak RSS with four tabs each holding a 1280x720 run: {peak:.0f} MB (target <= 3072 MB); "
        f"now {current:.0f} MB"
    )
    print(f"browser (headless Chromium, software WebGL): seconds to clouds on the canvas, {args.tabs} tabs at once")
    print("| points per cloud shown | one tab opened | last of the tabs opened at once | 1280x720 upload |")
    print("|---|---|---|---|")
    for budget, cost in browser_cost.items():
        print(f"| {budget:,} | {cost['one_tab']:.1f} | {cost['tabs_at_once']:.1f} | {cost['upload_1280x720']:.1f} |")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


def _with_budget(flags: list[str], budget: int) -> list[str]:
    return [*flags, "--shown-points", str(budget)]


def _wait_drawn(page, deadline: float) -> None:
    while page.evaluate(f"({CANVAS_DRAWN_JS})") < 0.05:
        if time.time() > deadline:
            raise TimeoutError("the clouds never reached the canvas")
        time.sleep(0.1)


def _browser_cost(flags: list[str], tmp: Path, photo: Path, tabs: int) -> dict[str, float]:
    """Seconds to clouds on the canvas, measured in the page (see the module docstring, point 3)."""
    from playwright.sync_api import sync_playwright

    server = serve(tmp / f"budget-{flags[-1]}", *flags)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS)

            def new_page():
                page = browser.new_context(viewport={"width": 1400, "height": 900}).new_page()
                page.set_default_timeout(600_000)
                return page

            first = new_page()
            start = time.time()
            first.goto(server.url)
            _wait_drawn(first, start + 600)
            one_tab = time.time() - start
            pages = [new_page() for _ in range(tabs)]
            start = time.time()
            for page in pages:
                page.goto(server.url, wait_until="commit")
            for page in pages:
                _wait_drawn(page, start + 900)
            at_once = time.time() - start
            for page in pages:
                page.context.close()
            time.sleep(2)  # the closed tabs' runs leave the queue
            before, runs = first.evaluate(f"({CANVAS_SIGNATURE_JS})"), len(_runs(server))
            start = time.time()
            _upload(first, photo)
            _wait_runs(server, runs + 1)
            while first.evaluate(f"({CANVAS_SIGNATURE_JS})") == before:
                if time.time() > start + 600:
                    raise TimeoutError("the upload's clouds never reached the canvas")
                time.sleep(0.1)
            upload = time.time() - start
            browser.close()
    finally:
        server.stop()
    return {"one_tab": one_tab, "tabs_at_once": at_once, "upload_1280x720": upload}


def _screenshots(page, folder: Path) -> None:
    """The first tab as it opens (the start-up ClearGrasp frame with ground truth): the fitted 3D view, the
    glass close-up, the layers grid and one layer enlarged, metrics, debug, and the exported figure."""
    folder.mkdir(parents=True, exist_ok=True)
    close_webgl_warning(page)
    page.wait_for_function(f"() => ({CANVAS_DRAWN_JS})() > 0.05", polling=500)
    time.sleep(3)  # let the browser draw every cloud at full density
    page.screenshot(path=str(folder / "app-3d.png"))
    page.get_by_role("tab", name="3D").click()
    page.get_by_role("button", name="Focus on glass").click()
    time.sleep(3)
    page.screenshot(path=str(folder / "app-glass.png"))
    page.get_by_role("button", name="Reset view").click()
    for tab, name in (("Layers", "app-layers.png"), ("Metrics", "app-metrics.png"), ("Debug", "app-debug.png")):
        page.get_by_role("tab", name=tab).click()
        time.sleep(1.5)
        page.screenshot(path=str(folder / name))
        if tab == "Layers":
            page.locator('.ghost-layers figure[data-layer="composite"] img').click()
            time.sleep(1)
            page.screenshot(path=str(folder / "app-layer-enlarged.png"))
            page.locator('.ghost-layers figure[data-layer="composite"] img').click()  # and back
    page.get_by_role("tab", name="Export").click()
    with page.expect_download(timeout=120_000) as download:
        page.get_by_role("button", name="Figure (PNG)").click()
    figure = cv2.imread(download.value.path())
    width = 1800  # the docs copy; the download itself is 200 DPI (3,200 px across)
    cv2.imwrite(
        str(folder / "app-figure.png"),
        cv2.resize(figure, (width, round(figure.shape[0] * width / figure.shape[1])), interpolation=cv2.INTER_AREA),
    )
    page.get_by_role("tab", name="Input").click()


def _multiview_runs(server: ServedApp) -> list[dict]:
    return [{"views": int(m[3]), "timings": json.loads(m[6])} for m in MULTIVIEW.finditer(server.log())]


def _multiview_once(server: ServedApp, load, reconstruct, label: str) -> dict:
    """One reconstruction in an open tab: ``load()`` puts the views in (returns once the tab lists them),
    ``reconstruct()`` presses the button. Returns the seconds to the views loaded and to both
    reconstructions in the scene (the server's clock for the run, from the press), and the run's timings."""
    runs = len(_multiview_runs(server))
    start = time.time()
    load()
    loaded = time.time() - start
    reconstruct()
    deadline = time.time() + 900
    while len(_multiview_runs(server)) <= runs:  # logged once the run (scoring included) is done
        if time.time() > deadline or not server.alive() or "Cannot reconstruct" in server.log()[-2000:]:
            raise RuntimeError(f"{label}: the run never finished:\n" + server.log()[-3000:])
        time.sleep(0.2)
    timings = _multiview_runs(server)[-1]["timings"]
    return {"input": label, "loaded_s": loaded, "to_scene_s": loaded + timings["to_scene"], "timings": timings}


def _wire_rows(server: ServedApp, photos: list[Path]) -> list[dict]:
    """The uploads and the pick through a websocket client that draws nothing (``WireClient``)."""
    tab = server.tab()

    def shows(text: str, start: int):
        return lambda: tab.wait_for(
            lambda m: m.get("type") == "GuiUpdateMessage" and text in str(m.get("updates", {})),
            timeout=600, start=start,
        )  # fmt: skip

    def upload() -> None:
        button = tab.upload_button("Add view")
        tab.click("Clear views")
        for i, photo in enumerate(photos, start=1):
            start = len(tab.messages)
            tab.upload(button, photo.name, photo.read_bytes())
            shows(f"{i} view{'s' if i > 1 else ''}, 256x192", start)()

    def pick() -> None:
        start = len(tab.messages)
        tab.click("Load sequence")
        shows("Sequence scene-000", start)()

    try:
        rows = [_multiview_once(server, upload, lambda: tab.click("Reconstruct"), "12 photos uploaded")]
        rows.append(_multiview_once(server, pick, lambda: tab.click("Reconstruct"), "sequence picked"))
    finally:
        tab.close()
    return rows


def _browser_rows(server: ServedApp, photos: list[Path], screenshots: Path | None) -> list[dict]:
    """The same in headless Chromium, through the real buttons."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS)
        page = browser.new_context(viewport={"width": 1400, "height": 900}).new_page()
        page.set_default_timeout(600_000)
        page.goto(server.url)
        page.get_by_role("button", name="Upload photo").wait_for()
        close_webgl_warning(page)
        page.get_by_role("tab", name="Multi-view").click()

        def upload() -> None:
            page.get_by_role("button", name="Clear views").click()
            page.get_by_text("No views loaded.").wait_for()
            button = page.get_by_role("button", name="Add view")
            for i, photo in enumerate(photos, start=1):
                button.locator("xpath=preceding-sibling::input[@type='file']").set_input_files(str(photo))
                page.get_by_text(f"{i} view{'s' if i > 1 else ''}, 256x192").wait_for()

        def pick() -> None:
            page.get_by_role("button", name="Load sequence").click()
            page.get_by_text("Sequence scene-000").wait_for()

        def reconstruct() -> None:
            page.get_by_role("button", name="Reconstruct", exact=True).click()

        # The uploads first: with three clouds and 36 textured frustums on screen, software WebGL slows
        # the page (and so each upload) down several times.
        rows = [_multiview_once(server, upload, reconstruct, "12 photos uploaded")]
        rows.append(_multiview_once(server, pick, reconstruct, "sequence picked"))
        if screenshots:
            screenshots.mkdir(parents=True, exist_ok=True)
            time.sleep(3)
            page.screenshot(path=str(screenshots / "app-multiview.png"))
        browser.close()
    return rows


def _recon_breakdown() -> dict[str, dict[str, float]]:
    """Where a reconstruction's time goes, in this process: cProfile's cumulative seconds of the fusion's
    steps while ``reconstruct`` runs on the bundled sequence's raw views and on GHOST's, then scoring."""
    import cProfile
    import pstats

    from ghost.data.sequence import read_sequence
    from ghost.recon.evaluate import REGIONS, score_reconstruction
    from ghost.recon.fusion import DepthFusion
    from ghost_viz.engine import Engine

    engine = Engine.load(None, "mono-lite")
    model = DepthFusion(engine.depth_model)
    model.warm_up()  # as the app does at start
    sequence = read_sequence(SEQUENCE)
    rows = {"raw": [v.rgb for v in sequence.views]}
    start = time.perf_counter()
    rows["ghost"] = [engine.pipeline(v.rgb).composite for v in sequence.views]
    ghost = time.perf_counter() - start
    steps = {"_predict": "depth", "sweep_scales": "scale sweep", "fuse": "TSDF fusion", "raycast": "ray casting"}
    truth = {region: sequence.world_points(region=region) for region in REGIONS}
    out: dict[str, dict[str, float]] = {}
    for row, views in rows.items():
        profile = cProfile.Profile()
        start = time.perf_counter()
        profile.enable()
        recon = model.reconstruct(views, K=sequence.K, poses=sequence.poses)
        profile.disable()
        total = time.perf_counter() - start
        seen = {name[2]: cumulative for name, (_, _, _, cumulative, _) in pstats.Stats(profile).stats.items()}
        out[row] = {label: seen.get(name, float("nan")) for name, label in steps.items()} | {"reconstruct": total}
        start = time.perf_counter()
        score_reconstruction(recon, sequence, truth)
        out[row]["scoring"] = time.perf_counter() - start
    out["GHOST, 12 views"] = {"pipeline": ghost}
    return out


def multiview_benchmark(args: argparse.Namespace) -> int:
    """Point 5 of the module docstring: a websocket client (nothing drawn), then headless Chromium."""
    photos = sorted((SEQUENCE / "rgb-imgs").glob("*.jpg"))
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="ghost-viz-bench-") as tmp:
        server = serve(Path(tmp) / "multiview")
        try:
            rows = {"websocket client": _wire_rows(server, photos),
                    "headless Chromium": _browser_rows(server, photos, args.screenshots)}  # fmt: skip
        finally:
            server.stop()
    breakdown = _recon_breakdown()
    print(f"models: {MODELS}; reconstruction: mono-lite+tsdf (the default); 12 views at 256x192; "
          f"load average {load:.1f} at the start")  # fmt: skip
    print("| client | input | input loaded | GHOST, 12 views | COLMAP after GHOST | raw reconstruction | "
          "GHOST reconstruction | draw | **both in the scene** | scoring + aligned draw | total |")  # fmt: skip
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for client, client_rows in rows.items():
        for row in client_rows:
            t = row["timings"]
            ghost = sum(v for k, v in t.items() if k.startswith("ghost_"))
            after = t.get("score", 0.0) + t.get("draw_aligned", 0.0)
            colmap = f"{t['colmap_wait']:.1f}" if "colmap_wait" in t else "–"
            cells = [client, row["input"], f"{row['loaded_s']:.1f}", f"{ghost:.1f}", colmap, f"{t['recon_raw']:.1f}",
                     f"{t['recon_ghost']:.1f}", f"{t['draw']:.2f}", f"**{row['to_scene_s']:.1f}**", f"{after:.1f}",
                     f"{row['loaded_s'] + t['total']:.1f}"]  # fmt: skip
            print("| " + " | ".join(cells) + " |")
    print("\nIn this process, the bundled sequence (seconds; cProfile's cumulative time of each step):")
    labels = list(breakdown["raw"])
    print("| views | " + " | ".join(labels) + " |\n|---|" + "---:|" * len(labels))
    for row in ("raw", "ghost"):
        print(f"| {row} | " + " | ".join(f"{breakdown[row].get(k, float('nan')):.2f}" for k in labels) + " |")
    print(f"GHOST on the 12 views: {breakdown['GHOST, 12 views']['pipeline']:.2f} s")
    if args.json:
        report = {"load_average": load, "multiview": rows, "breakdown": breakdown}
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
