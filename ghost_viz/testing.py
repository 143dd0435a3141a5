"""Helpers for the app's tests and benchmark: an engine on random weights, a stand-in client, Chromium.

Random weights (``ghost.checkpoint.init_weights`` and a random mono-lite) run exactly the code and the
cost of the real models, so tests and timings stay honest about everything but the pictures.
"""

from __future__ import annotations

import contextlib
import time
import urllib.request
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


# Fraction of the 3D canvas that is drawn (not the white background), sampled every 4th pixel.
CANVAS_DRAWN_JS = """() => {
  const c = [...document.querySelectorAll('canvas')].sort((a, b) => b.width*b.height - a.width*a.height)[0];
  const t = document.createElement('canvas'); t.width = c.width; t.height = c.height;
  const g = t.getContext('2d'); g.drawImage(c, 0, 0);
  const d = g.getImageData(0, 0, c.width, c.height).data;
  let drawn = 0;
  for (let i = 0; i < d.length; i += 16) if (d[i+3] > 0 && (d[i] < 235 || d[i+1] < 235 || d[i+2] < 235)) drawn++;
  return drawn / (d.length / 16);
}"""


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
        self.camera = SimpleNamespace(position=None, look_at=None, up_direction=None)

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
    import viser

    handle._impl.value = viser.UploadedFile(name=name, content=content)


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
