"""Classes 2 and 3: extreme aspect ratios and decode memory, attacked over the websocket of a served app.

What an upload may cost is decided from its header, before any pixel is decoded (pixels, channels and
bit depth together); what passes is shrunk in its own 8/16-bit samples; decodes run one at a time.
"""

from __future__ import annotations

import io
import struct
import threading
import zlib

import numpy as np
import pytest
from PIL import Image

from .conftest import wall_clock


def _png(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, "PNG")
    return buffer.getvalue()


def _png_declaring(width: int, height: int, bit_depth: int, colour_type: int) -> bytes:
    def chunk(kind: bytes, body: bytes) -> bytes:
        return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")

    header = struct.pack(">II", width, height) + bytes([bit_depth, colour_type, 0, 0, 0])
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(b"\x00" * 4096))
        + chunk(b"IEND", b"")
    )


def _exr_declaring(width: int, height: int, channels: int) -> bytes:
    def attribute(name: bytes, kind: bytes, value: bytes) -> bytes:
        return name + b"\x00" + kind + b"\x00" + struct.pack("<i", len(value)) + value

    entry = struct.pack("<iB3xii", 2, 0, 1, 1)  # FLOAT samples, linear 0, x/y sampling 1
    chlist = b"".join(f"C{i:02d}".encode() + b"\x00" + entry for i in range(channels)) + b"\x00"
    window = struct.pack("<4i", 0, 0, width - 1, height - 1)
    return (
        b"\x76\x2f\x31\x01\x02\x00\x00\x00"
        + attribute(b"channels", b"chlist", chlist)
        + attribute(b"dataWindow", b"box2i", window)
        + attribute(b"displayWindow", b"box2i", window)
        + b"\x00"
    )


@pytest.fixture(scope="module")
def huge_webp() -> bytes:
    """A 7000x7000 WEBP of a few KB: 147 MB of pixels once decoded."""
    buffer = io.BytesIO()
    Image.new("RGB", (7000, 7000), (90, 120, 150)).save(buffer, "WEBP", quality=10, method=0)
    return buffer.getvalue()


@pytest.mark.parametrize("width, height", [(20, 8000), (8000, 20), (3, 1280), (1000, 120)])
def test_strips_are_refused_with_the_reason_and_the_app_goes_on(served, width, height):
    with wall_clock(60):
        tab = served.tab()
        try:
            photo = tab.upload_button("Upload photo")
            tab.upload(photo, "strip.png", _png(np.full((height, width, 3), 128, np.uint8)))
            refused = tab.notification("Upload rejected", timeout=20)
            assert f"{width}x{height}" in refused["body"] and ("4:1" in refused["body"] or "px" in refused["body"])
            start = len(tab.messages)
            tab.upload(photo, "fine.png", _png(np.full((120, 160, 3), 128, np.uint8)))
            assert tab.notification("Done", timeout=40, start=start)
        finally:
            tab.close()


@pytest.mark.parametrize("name, data, why", [
    ("deep.png", _png_declaring(7000, 7000, 16, 6), "would decode to"),  # 16-bit RGBA: 374 MB
    ("channels.exr", _exr_declaring(4000, 4000, 16), "would decode to"),  # 16 float channels: 977 MB
    ("wide.png", _png_declaring(100_000, 100_000, 8, 2), "MP"),
])  # fmt: skip
def test_what_a_header_declares_beyond_the_caps_costs_nothing(served, name, data, why):
    with wall_clock(30):
        tab = served.tab()
        try:
            served.reset_peak()
            before = served.rss_mb()
            tab.upload(tab.upload_button("Upload photo"), name, data)
            assert why in tab.notification("Upload rejected", timeout=20)["body"]
            assert served.peak_mb() - before < 50
        finally:
            tab.close()


def test_a_huge_photo_is_shrunk_before_it_becomes_float(served, huge_webp):
    with wall_clock(120):
        tab = served.tab()
        try:
            served.reset_peak()
            before = served.rss_mb()
            tab.upload(tab.upload_button("Upload photo"), "huge.webp", huge_webp)
            assert tab.notification("Done", timeout=100)
            # the decode holds 147 MB of uint8 and OpenCV's buffer (about 300 MB), the run at 1280x1280 and
            # the result the tab keeps 150-250 MB; one float32 copy at 7000x7000 would be 588 MB more (this
            # upload cost 1.5 GB before)
            assert served.peak_mb() - before < 600, served.peak_mb() - before
        finally:
            tab.close()


def test_a_large_exr_photo_costs_its_float32_copy_once(served, tmp_path):
    import OpenEXR

    h, w = 3000, 4000  # RGBA half: 96 MB in the file's samples, 192 MB as float32
    planes = {name: np.full((h, w), value, np.float16) for name, value in zip("RGBA", (0.2, 0.4, 0.6, 1.0))}
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, planes) as exr:
        exr.write(str(tmp_path / "big.exr"))
    del planes
    with wall_clock(120):
        tab = served.tab()
        try:
            served.reset_peak()
            before = served.rss_mb()
            tab.upload(tab.upload_button("Upload photo"), "big.exr", (tmp_path / "big.exr").read_bytes())
            assert tab.notification("Done", timeout=100)
            # OpenEXR's planes and one float32 array (about 300 MB) and the run and its kept result (150-250
            # MB); the concatenation and conversion this replaced held two more full-size copies (288 MB)
            assert served.peak_mb() - before < 600, served.peak_mb() - before
        finally:
            tab.close()


def test_uploads_from_many_tabs_are_decoded_one_at_a_time(monkeypatch, tmp_path, huge_webp):
    """Whatever the number of tabs uploading at once, one decode holds its memory at a time: the real
    decoder, watched for overlap, behind the tabs' real upload handlers."""
    from ghost_viz import tab as tab_module
    from ghost_viz.app import GhostVizApp
    from ghost_viz.tab import Tab
    from ghost_viz.testing import FakeClient, random_engine, set_upload

    active, overlap, lock = [0], [0], threading.Lock()

    def watched(data, name, *args, **kwargs):
        with lock:
            active[0] += 1
            overlap[0] = max(overlap[0], active[0])
        try:
            return decode(data, name, *args, **kwargs)
        finally:
            with lock:
                active[0] -= 1

    decode = tab_module.decode_image
    monkeypatch.setattr(tab_module, "decode_image", watched)
    app = GhostVizApp(random_engine(tmp_path / "weights"), port=0, session_dir=tmp_path / "s", preload=False)
    try:
        tabs = [Tab(app, FakeClient(app.server, client_id=300 + i)) for i in range(3)]
        for i, tab in enumerate(tabs):
            set_upload(tab.panels.input.photo, f"huge{i}.webp", huge_webp)
        with wall_clock(240):
            threads = [threading.Thread(target=tab._guarded(tab.on_photo), args=(None,)) for tab in tabs]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
        assert overlap[0] == 1
        assert all(tab.state.result is not None and tab.state.result.layers.input_size == (1280, 1280) for tab in tabs)
        reading = [n for tab in tabs for n in tab.client.notifications if n.title in ("Reading", "Waiting to read")]
        assert len(reading) == 3 and all(n.removed for n in reading)  # each tab's note went away
        for tab in tabs:
            tab.close()
    finally:
        app.stop()
