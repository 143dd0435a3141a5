"""The adversarial suite's harness: the app as its own process, a wall-clock limit, and its peak memory.

The app runs as ``python -m ghost_viz.app`` on the embedded default, exactly as a user starts it, so a
hang shows as a timeout, a memory blow-up as its own VmHWM (reset before each attack through
/proc/PID/clear_refs), and a crash as its exit code; attacks come over the real websocket
(``ghost_viz.testing.WireClient``) or through the real parsers.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from ghost_viz.testing import WireClient, wait_http


@contextlib.contextmanager
def wall_clock(seconds: float) -> Iterator[None]:
    """Fail the test if the block runs longer than ``seconds`` (SIGALRM interrupts a Python-level loop)."""

    def expired(signum, frame):
        raise TimeoutError(f"still running after the {seconds:.0f} s wall-clock limit")

    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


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


def serve(folder: Path, *args: str, timeout: float = 120.0) -> ServedApp:
    """Start ``python -m ghost_viz.app --port 0`` with recordings in ``folder/sessions``; wait for it to serve."""
    folder.mkdir(parents=True, exist_ok=True)
    log_path = folder / "server.log"
    session_dir = folder / "sessions"
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    with log_path.open("wb") as log_file:
        process = subprocess.Popen(
            [sys.executable, "-m", "ghost_viz.app", "--port", "0", "--session-dir", str(session_dir), *args],
            stdout=log_file, stderr=subprocess.STDOUT, env=env)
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
    wait_http(f"http://127.0.0.1:{app.port}/")
    return app


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> Iterator[ServedApp]:
    app = serve(tmp_path_factory.mktemp("served"))
    yield app
    app.stop()
    assert app.process.returncode in (0, -signal.SIGTERM), app.log()[-3000:]
