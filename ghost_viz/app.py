"""``ghost-viz``: the viser app. Drop in a photo of glass, see every GHOST layer and both depths in 3D.

    ghost-viz [--host 127.0.0.1] [--port 8080] [--weights DIR] [--depth NAME] [--data DIR] [--session-dir DIR]
              [--allow-origin http://HOST:PORT ...]

The server binds loopback unless told otherwise (viser has no authentication: reach it from another
machine through ``ssh -L 8080:127.0.0.1:8080``), and its websocket accepts only pages served by itself
(``ghost_viz.origin``; docs/RELIABILITY.md). It loads the models once, processes a sample so the
first view is not empty, and then gives every browser tab its own ``Tab`` (GUI, state, scene, rerun
recording). All model calls of all tabs share one ``ModelQueue``.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import viser

from ghost.checkpoint import CheckpointError
from ghost.cli import (
    add_depth_model_arguments,
    add_recon_model_arguments,
    depth_model_options,
    recon_model_from_arguments,
)
from ghost.data import Sample, open_dataset
from ghost.downstream import available_depth_models
from ghost.recon import ReconstructionModel, available_recon_models
from ghost.recon.fusion import DepthFusion
from ghost_viz.engine import Engine
from ghost_viz.inputs import fit_for_models
from ghost_viz.multiview_data import sequence_folders
from ghost_viz.origin import OriginPolicy, guard_handshakes
from ghost_viz.rerun_log import MAX_RECORDING_BYTES, repair_recordings
from ghost_viz.scene import MAX_CLOUD_POINTS, Cloud, build_clouds
from ghost_viz.state import RunOptions, RunResult, ViewSettings
from ghost_viz.tab import Tab
from ghost_viz.worker import ModelQueue

log = logging.getLogger("ghost_viz")

LOOPBACK = {"127.0.0.1", "localhost", "::1"}
DEFAULT_DEPTH = "mono-lite"
SAMPLES_DIR = Path(__file__).resolve().parent.parent / "assets" / "samples"


@dataclass(frozen=True)
class InitialView:
    """The start-up sample, run once by the server, that every new tab opens on."""

    sample: Sample
    result: RunResult
    cache: dict  # the run's stage cache, shared by the tabs (its entries are never changed)
    clouds: dict[str, Cloud]
    notes: list[str]


def demo_sample(height: int = 480, width: int = 640) -> Sample:
    """A drawn stand-in frame (a checkered table seen through a glass ellipse), for when no sample is on disk."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    checks = ((u // 40 + (v // 40)) % 2).astype(np.float32)
    rgb = np.stack([0.55 + 0.3 * checks, 0.5 + 0.25 * checks, 0.4 + 0.2 * checks], -1) * (
        0.7 + 0.3 * v[..., None] / height
    )
    inside = ((u - width / 2) / (width / 6)) ** 2 + ((v - height / 2) / (height / 3)) ** 2 < 1
    bent = np.roll(rgb, 18, axis=1) * 0.85 + 0.12  # refraction shifts and brightens what lies behind the glass
    rgb = np.where(inside[..., None], bent, rgb)
    from ghost.geometry import intrinsics_from_fov

    return Sample(
        name="demo", rgb=np.clip(rgb, 0, 1).astype(np.float32), K=intrinsics_from_fov(width, height, np.radians(60))
    )


def default_session_dir() -> Path:
    """Where recordings go without --session-dir: the user's state directory, never the working tree
    (a session's recordings reach hundreds of MB)."""
    state = os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state"
    return Path(state) / "ghost-viz" / "sessions"


class GhostVizApp:
    """The server: models, queue, dataset, one ``Tab`` per connected browser tab."""

    def __init__(
        self,
        engine: Engine,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        data: str | Path | None = None,
        session_dir: str | Path | None = None,
        max_points: int = MAX_CLOUD_POINTS,
        preload: bool = True,
        allow_origins: tuple[str, ...] = (),
        max_recording_bytes: int = MAX_RECORDING_BYTES,
        shown_points: int = ViewSettings.shown_points,
        recon_model: ReconstructionModel | None = None,
    ) -> None:
        self.engine = engine
        # The multi-view mode's model; by default TSDF fusion of the engine's own depth model (one copy).
        self.recon_model = recon_model if recon_model is not None else DepthFusion(engine.depth_model)
        self.queue = ModelQueue()
        # Decoding an upload, or laying out a figure at 600 DPI, can take hundreds of MB: one at a time
        # bounds what concurrent tabs hold.
        self.decode_queue = ModelQueue(max_pending=8, name="ghost-viz-decode")
        # COLMAP places a Multi-view tab's photos beside the model queue (ghost_viz.multiview), one run at a time.
        self.sfm_queue = ModelQueue(max_pending=8, name="ghost-viz-sfm")
        self.dataset = open_dataset(data) if data else self._bundled_samples()
        self.frame_names: list[str] = list(self.dataset.names) if self.dataset is not None else []
        self.sequence_folders = sequence_folders(data)  # the Multi-view tab's picker: --data's, then the bundled
        self.session_dir = Path(session_dir) if session_dir is not None else default_session_dir()
        self.session_dir.mkdir(parents=True, exist_ok=True)
        self.max_recording_bytes = max_recording_bytes
        self.shown_points = int(min(max(shown_points, 10_000), MAX_CLOUD_POINTS))  # each new tab's display budget
        for path in repair_recordings(self.session_dir):
            log.warning("recording %s was left open by a crash; its footer is restored", path)
        self.max_points = max_points
        self.tabs: dict[int, Tab] = {}
        self._tabs_lock = threading.Lock()
        # A browser may close its tab while _on_connect still builds it: such ids are remembered here
        # so that the tab is closed as soon as it exists, instead of living on with nobody to see it.
        self._connecting: set[int] = set()
        self._gone_while_connecting: set[int] = set()
        self.initial: InitialView | None = self._preload() if preload else None
        if preload and isinstance(self.recon_model, DepthFusion):  # before serving: start-up owns its cost
            self.queue.submit(self._warm_up).result()
        self.origin_policy = OriginPolicy.with_extra(host, allow_origins)
        with guard_handshakes(self.origin_policy):
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.gui.configure_theme(control_width="large", show_share_button=False, brand_color=(30, 110, 190))
        self.server.gui.main_panel.dock_right()
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)

    @property
    def port(self) -> int:
        return self.server.get_port()

    @staticmethod
    def _bundled_samples():
        """The sample frames in assets/ (the frame picker without --data), or None."""
        if not SAMPLES_DIR.is_dir():
            return None
        try:
            return open_dataset(SAMPLES_DIR)
        except (FileNotFoundError, ValueError):
            log.exception("cannot read the bundled samples in %s", SAMPLES_DIR)
            return None

    def _preload_sample(self) -> tuple[Sample, str]:
        if self.dataset is not None:
            try:
                return self.dataset[0], f"{self.dataset.root}"
            except Exception:  # a broken frame must not stop the server
                log.exception("cannot read the first frame of %s", self.dataset.root)
        return demo_sample(), "a drawn demo frame"

    def _preload(self) -> InitialView | None:
        sample, where = self._preload_sample()
        sample, notes = fit_for_models(sample)
        log.info("processing the start-up sample %s from %s", sample.name, where)
        cache: dict = {}
        try:
            result = self.queue.submit(lambda: self.engine.compute(sample, RunOptions(), cache, index=1)).result()
        except Exception:
            log.exception("the start-up sample failed; tabs start empty")
            return None
        clouds, cloud_notes = build_clouds(result, max_points=self.max_points)
        return InitialView(sample, result, cache, clouds, notes + cloud_notes)

    def _warm_up(self) -> None:
        """The Multi-view tab's first reconstruction then costs no set-up (``DepthFusion.warm_up``: about 2 s
        and 280 MB, mostly open3d's and pycolmap's imports, which that run would pay anyway)."""
        try:
            self.recon_model.warm_up()
        except Exception:  # the tab's own run will then say what is wrong
            log.exception("warming up the reconstruction model failed")

    def _on_connect(self, client: viser.ClientHandle) -> None:
        with self._tabs_lock:
            self._connecting.add(client.client_id)
        try:
            tab = Tab(self, client)
        except Exception:
            log.exception("cannot set up tab %s", client.client_id)
            tab = None
        with self._tabs_lock:
            self._connecting.discard(client.client_id)
            gone = client.client_id in self._gone_while_connecting
            self._gone_while_connecting.discard(client.client_id)
            if tab is not None and not gone:
                self.tabs[client.client_id] = tab
        if tab is None:
            return
        if gone:
            tab.close()
            log.info("tab %s closed while it was being set up", client.client_id)
            return
        log.info("tab %s connected (%d open); recording %s", client.client_id, len(self.tabs), tab.recording.path)
        try:
            tab.start(self.initial)
        except Exception:
            log.exception("tab %s: showing the start-up sample failed", client.client_id)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._tabs_lock:
            tab = self.tabs.pop(client.client_id, None)
            if tab is None and client.client_id in self._connecting:
                self._gone_while_connecting.add(client.client_id)
        if tab is not None:
            tab.close()
            log.info("tab %s closed (%d open)", client.client_id, len(self.tabs))

    def stop(self) -> None:
        with self._tabs_lock:
            tabs = list(self.tabs.values())
            self.tabs.clear()
        for tab in tabs:
            tab.close()
        self.server.stop()
        self.queue.close()
        self.decode_queue.close()
        self.sfm_queue.close()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ghost-viz", description="The GHOST viser app: every layer, and both depths in 3D."
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default: loopback only)")
    parser.add_argument("--port", type=int, default=8080, help="port (viser tries the next ones when it is taken)")
    parser.add_argument("--weights", default=None, help="GHOST weights directory (default: the embedded GHOST-lite)")
    add_depth_model_arguments(parser, default=DEFAULT_DEPTH)
    add_recon_model_arguments(parser)
    parser.add_argument(
        "--data",
        default=None,
        help="a dataset folder to pick frames from (any layout open_dataset reads); the Multi-view tab also "
        "lists the sequences it holds, besides the bundled assets/sequences",
    )
    parser.add_argument(
        "--session-dir",
        default=None,
        help="where each tab's .rrd recording goes (default: $XDG_STATE_HOME/ghost-viz/sessions, "
        "else ~/.local/state/ghost-viz/sessions)",
    )
    parser.add_argument(
        "--shown-points",
        type=int,
        default=ViewSettings.shown_points,
        help="points per cloud sent to the browser at first (the 3D tab's slider changes it; "
        "exports keep every pixel) (default: %(default)s)",
    )
    parser.add_argument(
        "--max-recording-mb",
        type=float,
        default=MAX_RECORDING_BYTES / 2**20,
        help="a tab's recording stops growing at this size (default: %(default).0f)",
    )
    parser.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="ORIGIN",
        help="a web origin (scheme://host:port) whose pages may open the app's websocket, besides "
        "the app's own address; repeat for more (e.g. an ssh tunnel on another local port)",
    )
    return parser


def recon_model_for(args: argparse.Namespace, engine: Engine) -> ReconstructionModel:
    """The --recon model; ``tsdf`` fuses the engine's own depth model rather than loading a second copy."""
    return recon_model_from_arguments(args, depth_model=engine.depth_model)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.host not in LOOPBACK:
        log.warning(
            "binding %s: anyone who can reach it can use this app and its files (viser has no "
            "authentication); prefer the default 127.0.0.1 with `ssh -L 8080:127.0.0.1:8080`",
            args.host,
        )
    try:
        engine = Engine.load(args.weights, args.depth, **depth_model_options(args))
    except CheckpointError as error:
        print(f"ghost-viz: {error}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, ImportError) as error:
        print(
            f"ghost-viz: cannot load the depth model {args.depth!r}: {error}\n"
            f"Pass --depth NAME[:ARG]; registered: {', '.join(available_depth_models())}",
            file=sys.stderr,
        )
        return 2
    try:
        recon_model = recon_model_for(args, engine)
    except (ValueError, FileNotFoundError, ImportError) as error:
        print(
            f"ghost-viz: cannot load the reconstruction model {args.recon!r}: {error}\n"
            f"Pass --recon NAME[:ARG]; registered: {', '.join(available_recon_models())}",
            file=sys.stderr,
        )
        return 2
    try:
        app = GhostVizApp(
            engine,
            recon_model=recon_model,
            host=args.host,
            port=args.port,
            data=args.data,
            session_dir=args.session_dir,
            allow_origins=tuple(args.allow_origin),
            max_recording_bytes=int(args.max_recording_mb * 2**20),
            shown_points=args.shown_points,
        )
    except (FileNotFoundError, ValueError) as error:
        print(f"ghost-viz: {error}", file=sys.stderr)
        return 2
    print(f"GHOST-Viz: http://{args.host}:{app.port}/  (recordings in {app.session_dir.resolve()})", flush=True)
    try:
        app.server.sleep_forever()
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
