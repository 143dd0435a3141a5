"""The adversarial suite's harness: the app as its own process, a wall-clock limit, and its peak memory.

The app runs as ``python -m ghost_viz.app`` on the embedded default (``ghost_viz.testing.serve``),
exactly as a user starts it, so a hang shows as a timeout, a memory blow-up as its own VmHWM (reset
before each attack through /proc/PID/clear_refs), and a crash as its exit code; attacks come over the
real websocket (``ghost_viz.testing.WireClient``) or through the real parsers.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator

import pytest

from ghost_viz.testing import ServedApp, serve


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


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> Iterator[ServedApp]:
    app = serve(tmp_path_factory.mktemp("served"), threads=1)  # the other core runs the attacks
    yield app
    app.stop()
    assert app.process.returncode in (0, -signal.SIGTERM), app.log()[-3000:]
