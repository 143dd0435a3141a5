"""Helpers for the app's tests and benchmark: an engine on random weights, a stand-in client, Chromium.

Random weights (``ghost.checkpoint.init_weights`` and a random mono-lite) run exactly the code and the
cost of the real models, so tests and timings stay honest about everything but the pictures.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from ghost_viz.engine import Engine

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
]  # fmt: skip


# The largest canvas's pixels as RGBA bytes in ``d`` (0 is returned while the page has no 3D view yet).
_CANVAS_PIXELS_JS = """
  const c = [...document.querySelectorAll('canvas')].sort((a, b) => b.width*b.height - a.width*a.height)[0];
  if (!c) return 0;
  const t = document.createElement('canvas'); t.width = c.width; t.height = c.height;
  const g = t.getContext('2d'); g.drawImage(c, 0, 0);
  const d = g.getImageData(0, 0, c.width, c.height).data;
"""

# Fraction of the 3D canvas that is drawn (not the white background), sampled every 4th pixel.
CANVAS_DRAWN_JS = (
    "() => {"
    + _CANVAS_PIXELS_JS
    + """
  let drawn = 0;
  for (let i = 0; i < d.length; i += 16) if (d[i+3] > 0 && (d[i] < 235 || d[i+1] < 235 || d[i+2] < 235)) drawn++;
  return drawn / (d.length / 16);
}"""
)

# A cheap fingerprint of the 3D canvas (every 64th pixel summed with its index): it changes when new
# clouds are drawn, and lets a benchmark time when they reached the screen.
CANVAS_SIGNATURE_JS = (
    "() => {"
    + _CANVAS_PIXELS_JS
    + """
  let sum = 0;
  for (let i = 0; i < d.length; i += 256) sum = (sum + d[i] * (i % 9973) + d[i+1]) % 1000000007;
  return sum;
}"""
)


@contextlib.contextmanager
def chromium_page(profile: Path, *, viewport: tuple[int, int], timeout: float) -> Iterator[Any]:
    """A Playwright page of the system's headless Chromium (``CHROMIUM_FLAGS``) in its own profile folder,
    ``viewport`` (width, height) CSS pixels, every wait bounded by ``timeout`` seconds; it accepts the
    app's downloads (its exports)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(profile), executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS,
            viewport={"width": viewport[0], "height": viewport[1]}, accept_downloads=True,
        )  # fmt: skip
        context.set_default_timeout(timeout * 1000)
        try:
            yield context.pages[0] if context.pages else context.new_page()
        finally:
            context.close()


def wait_until(predicate: Callable[[], object], what: str, timeout: float) -> None:
    """Poll ``predicate`` every 0.2 s until it holds; an AssertionError naming ``what`` after ``timeout`` s."""
    deadline = time.time() + timeout
    while not predicate():
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(0.2)


def close_webgl_warning(page) -> None:
    """Dismiss viser's "Software WebGL rendering detected" notice (headless Chromium renders in software)."""
    page.add_style_tag(content="#webgl-software-rendering { display: none !important; }")


def random_engine(folder: str | Path) -> Engine:
    """GHOST-lite and mono-lite with random weights written under ``folder`` (about a second)."""
    from ghost.checkpoint import init_weights
    from ghost.downstream.mono import MonoLite, MonoLiteConfig, MonoLiteDepth, save_mono
    from ghost.pipeline import GhostPipeline

    folder = Path(folder)
    if not (folder / "ghost" / "manifest.json").is_file():
        init_weights(folder / "ghost", size="lite")
    if not (folder / "mono" / "config.json").is_file():
        save_mono(folder / "mono", MonoLite(MonoLiteConfig()), {"trained": False, "note": "random, for tests"})
    pipeline = GhostPipeline.from_pretrained(folder / "ghost")
    return Engine(pipeline, MonoLiteDepth(folder / "mono"), depth_name="mono-lite (random)")


def default_or_random_engine(folder: str | Path, depth: str = "mono-lite") -> tuple[Engine, str]:
    """The embedded default when it is on disk, else random weights of the same architectures."""
    try:
        return Engine.load(None, depth), "embedded default"
    except Exception as error:  # noqa: BLE001 - any missing piece means "not landed yet"
        return random_engine(folder), f"random weights of the same architectures ({type(error).__name__}: {error})"


@dataclass
class FakeNotification:
    title: str
    body: str
    color: Any = None
    loading: bool = False
    with_close_button: bool = True
    auto_close_seconds: float | None = None
    removed: bool = False
    titles: list[str] = field(default_factory=list)  # every title it has shown, in order

    def __post_init__(self) -> None:
        self.titles = [self.title]

    def __setattr__(self, name: str, value: Any) -> None:
        if name == "title":
            self.__dict__.setdefault("titles", []).append(value)
        super().__setattr__(name, value)

    def remove(self) -> None:
        self.removed = True


@dataclass
class FakeClient:
    """Enough of ``viser.ClientHandle`` to drive a ``Tab`` without a browser (GUI/scene: the server's)."""

    server: Any
    client_id: int = 1
    notifications: list[FakeNotification] = field(default_factory=list)
    downloads: list[tuple[str, bytes]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.scene, self.gui = self.server.scene, self.server.gui
        self.camera = SimpleNamespace(position=None, look_at=None, up_direction=None, fov=0.9, aspect=1.5)

    def add_notification(self, title: str, body: str, **kw: Any) -> FakeNotification:
        kw.pop("auto_close", None)
        note = FakeNotification(title, body, **kw)
        self.notifications.append(note)
        return note

    def send_file_download(self, filename: str, content: bytes, **kw: Any) -> None:
        self.downloads.append((filename, content))

    def get_render(self, height: int, width: int, **kw: Any) -> np.ndarray:
        return np.full((height, width, 3), 200, np.uint8)

    def flush(self) -> None:
        pass

    def atomic(self) -> contextlib.AbstractContextManager:
        return contextlib.nullcontext()


def set_upload(handle: Any, name: str, content: bytes) -> None:
    """What viser does when a file arrives: set the button's value (tests then call the handler)."""
    from ghost_viz.viser_internals import set_upload as set_value

    assert set_value(handle, name, content), "viser's upload button no longer takes a value this way"


def wait_http(url: str, timeout: float = 15.0) -> None:
    deadline = time.time() + timeout
    while True:
        try:
            urllib.request.urlopen(url, timeout=2).close()
            return
        except OSError as error:
            if time.time() > deadline:
                raise TimeoutError(f"{url} never answered") from error
            time.sleep(0.1)


def _status_kib(pid: int, field: str) -> int:
    text = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(rf"^{field}:\s+(\d+) kB", text, re.M).group(1))


@dataclass
class ServedApp:
    """``ghost-viz`` running in its own process."""

    process: subprocess.Popen
    port: int
    session_dir: Path
    log_path: Path

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/"

    def rss_mb(self) -> float:
        return _status_kib(self.process.pid, "VmRSS") / 1024

    def reset_peak(self) -> None:
        Path(f"/proc/{self.process.pid}/clear_refs").write_text("5")

    def peak_mb(self) -> float:
        return _status_kib(self.process.pid, "VmHWM") / 1024

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def client(self, **kw) -> WireClient:
        return WireClient(self.port, **kw)

    def tab(self, **kw) -> WireClient:
        """A connected tab, ready: its GUI wired and the start-up sample's clouds drawn (after the wiring)."""
        client = self.client(**kw)
        client.send_camera()
        client.upload_button("Upload photo")
        client.wait_for(lambda m: m.get("type") == "PointCloudMessage", timeout=60)
        return client

    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.alive():
            self.process.send_signal(sig)
            try:
                self.process.wait(30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(10)


def serve(folder: Path, *args: str, threads: int | None = None, timeout: float = 300.0) -> ServedApp:
    """Start ``python -m ghost_viz.app --port 0 ARGS`` (log in ``folder/server.log``, recordings in
    ``folder/sessions``, ``threads`` torch threads or torch's choice) and wait until it serves."""
    folder.mkdir(parents=True, exist_ok=True)
    log_path = folder / "server.log"
    session_dir = folder / "sessions"
    env = {**os.environ, "PYTHONUNBUFFERED": "1", **({"OMP_NUM_THREADS": str(threads)} if threads else {})}
    with log_path.open("wb") as log_file:
        process = subprocess.Popen(
            [sys.executable, "-m", "ghost_viz.app", "--port", "0", "--session-dir", str(session_dir), *args],
            stdout=log_file,
            stderr=subprocess.STDOUT,
            env=env,
        )
    deadline = time.monotonic() + timeout
    while True:
        found = re.search(r"GHOST-Viz: http://[^:]+:(\d+)/", log_path.read_text(errors="replace"))
        if found:
            break
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            raise RuntimeError(f"ghost-viz did not start:\n{log_path.read_text(errors='replace')[-3000:]}")
        time.sleep(0.2)
    app = ServedApp(process, int(found.group(1)), session_dir, log_path)
    wait_http(app.url)
    return app


def _size_binary_placeholders(value: Any, lengths) -> None:
    """Give each of a message's binary-array placeholders its size (``nbytes``); the bytes are not kept."""
    children = value.values() if isinstance(value, dict) else value if isinstance(value, list) else ()
    for child in children:
        if isinstance(child, dict) and "__binary_index" in child:
            child["nbytes"] = lengths[child["__binary_index"]]
        else:
            _size_binary_placeholders(child, lengths)


class WireClient:
    """A client that speaks viser's websocket protocol with no browser, as a script or an attacker would.

    It sends viser's own message classes (msgpack) and decodes what the server sends (zstd-compressed
    msgpack windows; a binary array is kept as its placeholder, ``{"dtype", "nbytes"}``, not its bytes).
    ``messages`` holds every message received.
    """

    def __init__(self, port: int, *, origin: str | None = None, host: str | None = None, timeout: float = 15.0) -> None:
        """Connect to 127.0.0.1:port; ``host`` is the Host header sent (a DNS-rebinding page's name)."""
        import socket
        import threading

        import viser
        from websockets.sync.client import connect

        self.messages: list[dict] = []
        self._changed = threading.Condition()
        sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        # The timeout bounds the TCP connect only: an idle tab must not drop after `timeout` seconds.
        # It is cleared before websockets owns the socket (its reader thread may close it at once);
        # open_timeout bounds the handshake.
        sock.settimeout(None)
        self.ws = connect(
            f"ws://{host or f'127.0.0.1:{port}'}/",
            sock=sock,
            origin=origin,
            open_timeout=timeout,
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
            compression=None,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        import msgspec
        import zstandard
        from websockets.exceptions import ConnectionClosed

        zstd = zstandard.ZstdDecompressor()
        try:
            for raw in self.ws:
                size, compressed = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
                window = msgspec.msgpack.decode(zstd.decompress(raw[16 : 16 + compressed], max_output_size=size))
                lengths = window.get("binaryBufferLengths", ())
                for message in window["messages"]:
                    _size_binary_placeholders(message, lengths)
                with self._changed:
                    self.messages.extend(window["messages"])
                    self._changed.notify_all()
        except (ConnectionClosed, OSError):
            pass

    def send(self, message: Any) -> None:
        import msgspec

        self.ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def send_camera(self) -> None:
        """The message after which viser counts the client as connected (and the app opens its tab)."""
        from ghost_viz.viser_internals import messages as _messages

        self.send(
            _messages.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0),
                position=(0.0, 0.0, -1.0),
                fov=1.0,
                near=0.01,
                far=100.0,
                image_height=480,
                image_width=640,
                look_at=(0.0, 0.0, 0.0),
                up_direction=(0.0, -1.0, 0.0),
            )
        )

    def wait_for(self, predicate, timeout: float = 30.0, start: int = 0) -> dict:
        """The first message from index ``start`` on for which ``predicate(message)`` holds."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while True:
                for message in self.messages[start:]:
                    if predicate(message):
                        return message
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no such message in {timeout:.0f} s ({len(self.messages)} received)")
                self._changed.wait(left)

    def upload_button(self, label: str, timeout: float = 60.0) -> str:
        """The uuid of the upload button labelled ``label`` (waits for the tab to be built)."""
        message = self.wait_for(
            lambda m: m.get("type") == "GuiUploadButtonMessage" and m["props"]["label"] == label, timeout
        )
        return message["uuid"]

    def click(self, label: str, timeout: float = 60.0) -> None:
        """Press the button labelled ``label``, as the browser does (its value set to True)."""
        from ghost_viz.viser_internals import messages as _messages

        button = self.wait_for(lambda m: m.get("type") == "GuiButtonMessage" and m["props"]["label"] == label, timeout)
        self.send(_messages.GuiUpdateMessage(uuid=button["uuid"], updates={"value": True}))

    def download(self, start: int = 0, timeout: float = 120.0) -> tuple[str, bytes]:
        """(filename, bytes) of the first download the server sends from message ``start`` on."""
        head = self.wait_for(lambda m: m.get("type") == "FileTransferStartDownload", timeout, start)
        transfer, count = head["transfer_uuid"], head["part_count"]
        deadline = time.monotonic() + timeout
        while True:
            with self._changed:
                parts = {
                    m["part_index"]: m["content"]
                    for m in self.messages[start:]
                    if m.get("type") == "FileTransferPart" and m["transfer_uuid"] == transfer
                }
                if len(parts) == count:
                    return head["filename"], b"".join(parts[i] for i in range(count))
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{len(parts)} of {count} parts of {head['filename']} arrived")
                self._changed.wait(1.0)

    def notification(self, title_start: str, timeout: float = 60.0, start: int = 0) -> dict:
        """The props of the first notification shown or updated with a title starting ``title_start``."""
        kinds = ("NotificationShowMessage", "NotificationUpdateMessage")
        message = self.wait_for(
            lambda m: m.get("type") in kinds and m["props"]["title"].startswith(title_start), timeout, start
        )
        return message["props"]

    def upload(
        self,
        button: str,
        filename: str,
        data: bytes,
        *,
        declared: int | None = None,
        part_bytes: int = 512 * 1024,
        parts: list[bytes] | None = None,
    ) -> str:
        """Upload ``data`` in parts the way viser's browser client does; returns the transfer's uuid.

        ``declared`` (the size announced) and ``parts`` (what is actually sent) let a test lie about both.
        """
        import uuid

        from ghost_viz.viser_internals import messages as _messages

        parts = parts if parts is not None else [data[i : i + part_bytes] for i in range(0, len(data), part_bytes)]
        transfer = uuid.uuid4().hex
        self.send(
            _messages.FileTransferStartUpload(
                source_component_uuid=button,
                transfer_uuid=transfer,
                filename=filename,
                mime_type="image/png",
                part_count=len(parts),
                size_bytes=len(data) if declared is None else declared,
            )
        )
        for index, part in enumerate(parts):
            self.send(
                _messages.FileTransferPart(
                    source_component_uuid=button, transfer_uuid=transfer, part_index=index, content=part
                )
            )
        return transfer

    def close(self) -> None:
        self.ws.close()
        self._reader.join(5)
