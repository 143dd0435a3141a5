"""Class 7: recordings are thinned, capped per tab, exported from disk in chunks, and readable after kill -9."""

from __future__ import annotations

import io
import signal
import subprocess
import sys

import numpy as np
from PIL import Image

from .conftest import serve, wall_clock

MB = 2**20


def _photo(h: int, w: int, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    buffer = io.BytesIO()
    Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(buffer, "PNG")
    return buffer.getvalue()


def _verify(path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120
    )


def _run(tab, photo_button: str, seed: int, size=(480, 640)) -> None:
    start = len(tab.messages)
    tab.upload(photo_button, f"photo{seed}.png", _photo(*size, seed))
    tab.notification("Done", timeout=90, start=start)


def test_a_run_adds_a_few_mb_and_the_cap_stops_the_growth(tmp_path):
    app = serve(tmp_path, "--max-recording-mb", "12", threads=1)
    try:
        with wall_clock(240):
            tab = app.tab()
            photo = tab.upload_button("Upload photo")
            (recording,) = app.session_dir.glob("*.rrd")
            sizes = [recording.stat().st_size]
            for seed in range(3):
                _run(tab, photo, seed)
                sizes.append(recording.stat().st_size)
            per_run = np.diff(sizes) / MB
            assert per_run.max() < 5, per_run  # a 640x480 run was 12 MB
            for seed in range(3, 8):
                _run(tab, photo, seed)
            body = tab.notification("Recording full", timeout=5)["body"]
            assert "12 MB" in body and "reload" in body
            full = recording.stat().st_size
            _run(tab, photo, 99)
            assert recording.stat().st_size == full  # nothing more is written
            assert full < 12 * MB + 5 * MB
    finally:
        app.stop()


def test_the_export_streams_a_verifiable_copy_from_disk(tmp_path):
    app = serve(tmp_path, threads=1)
    try:
        with wall_clock(400):
            tab = app.tab()
            photo = tab.upload_button("Upload photo")
            for seed in range(12):  # 1280x960 runs of about 8 MB each
                _run(tab, photo, seed, size=(960, 1280))
            (recording,) = app.session_dir.glob("*.rrd")
            assert recording.stat().st_size > 60 * MB
            app.reset_peak()
            before = app.rss_mb()
            start = len(tab.messages)
            tab.click("Session recording (.rrd)")
            name, data = tab.download(start=start, timeout=300)
            assert name == recording.name and len(data) >= 0.9 * recording.stat().st_size
            assert app.peak_mb() - before < 60, app.peak_mb() - before  # the file is never read whole
            copy = tmp_path / name
            copy.write_bytes(data)
            assert _verify(copy).returncode == 0  # with its footer, though the tab's recording is still open
    finally:
        app.stop()


def test_recordings_left_open_by_kill_9_are_repaired_when_the_app_starts(tmp_path):
    app = serve(tmp_path, threads=1)
    tab = app.tab()
    _run(tab, tab.upload_button("Upload photo"), 0)
    (recording,) = app.session_dir.glob("*.rrd")
    app.stop(signal.SIGKILL)
    size = recording.stat().st_size
    assert _verify(recording).returncode != 0  # rerun writes its footer on a clean close only
    assert (recording.parent / (recording.name + ".open")).is_file()
    again = serve(tmp_path, threads=1)
    try:
        assert _verify(recording).returncode == 0
        assert recording.stat().st_size >= size  # the data before the kill is kept
        assert "left open by a crash" in again.log()
        assert not (recording.parent / (recording.name + ".open")).exists()
    finally:
        again.stop()
