"""Classes 5 and 6: uploads are limited by the bytes received, and a tab closed however early is released."""

from __future__ import annotations

import io
import subprocess
import sys
import threading
import time

import numpy as np
from PIL import Image

from ghost_viz.uploads import MAX_BUFFERED_BYTES

from .conftest import wall_clock

MB = 2**20


def _png() -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(np.full((120, 160, 3), 100, np.uint8)).save(buffer, "PNG")
    return buffer.getvalue()


def _final_ack(tab, transfer: str) -> dict:
    return tab.wait_for(
        lambda m: (
            m.get("type") == "FileTransferPartAck"
            and m["transfer_uuid"] == transfer
            and m["transferred_bytes"] >= m["total_bytes"]
        ),
        timeout=30,
    )


def test_parts_beyond_the_declared_size_are_dropped_as_they_arrive(served):
    with wall_clock(120):
        tab = served.tab()
        try:
            served.reset_peak()
            before = served.rss_mb()
            photo = tab.upload_button("Upload photo")
            transfer = tab.upload(photo, "liar.png", b"", declared=1 * MB, parts=[b"\x00" * (8 * MB)] * 30)
            assert "declared" in tab.notification("Upload rejected", timeout=30)["body"]
            _final_ack(tab, transfer)  # the browser's spinner ends
            time.sleep(1)  # the last parts are still being read
            assert served.peak_mb() - before < 120, served.peak_mb() - before  # 240 MB were sent
            start = len(tab.messages)
            tab.upload(photo, "fine.png", _png())
            assert tab.notification("Done", timeout=60, start=start)
        finally:
            tab.close()


def test_an_oversize_declaration_is_refused_at_once_and_the_spinner_ends(served):
    with wall_clock(60):
        tab = served.tab()
        try:
            transfer = tab.upload(
                tab.upload_button("Upload photo"), "big.png", b"", declared=200 * MB, parts=[b"\x00" * MB] * 3
            )
            assert "200 MB" in tab.notification("Upload rejected", timeout=30)["body"]
            ack = _final_ack(tab, transfer)
            assert ack["total_bytes"] == 200 * MB
        finally:
            tab.close()


def test_a_transfer_in_a_million_tiny_parts_is_refused_at_once(served):
    from ghost_viz.viser_internals import messages as _messages

    with wall_clock(60):
        tab = served.tab()
        try:
            photo = tab.upload_button("Upload photo")
            transfer = "tiny-parts"
            tab.send(
                _messages.FileTransferStartUpload(
                    source_component_uuid=photo,
                    transfer_uuid=transfer,
                    filename="dust.png",
                    mime_type="image/png",
                    part_count=1_000_000,
                    size_bytes=MB,
                )
            )
            for index in range(2000):  # each buffered part would cost a Python object
                tab.send(
                    _messages.FileTransferPart(
                        source_component_uuid=photo, transfer_uuid=transfer, part_index=index, content=b"\x00"
                    )
                )
            assert "parts" in tab.notification("Upload rejected", timeout=30)["body"]
            _final_ack(tab, transfer)
        finally:
            tab.close()


def test_many_transfers_at_once_are_capped_per_tab(served):
    with wall_clock(120):
        tab = served.tab()
        try:
            served.reset_peak()
            before = served.rss_mb()
            buttons = [
                tab.upload_button(label)
                for label in ("Upload photo", "Upload mask", "Upload depth", "Upload intrinsics")
            ]
            senders = [
                threading.Thread(
                    target=tab.upload,
                    args=(buttons[i % 4], f"part{i}.png", b""),
                    kwargs={"declared": 45 * MB, "parts": [b"\x00" * (5 * MB)] * 9},
                )
                for i in range(12)
            ]  # 12 transfers of 45 MB: 540 MB if all were buffered
            for sender in senders:
                sender.start()
            for sender in senders:
                sender.join()
            tab.notification("Upload rejected", timeout=30)
            time.sleep(2)
            # what the tab may buffer, plus the parts being read and decoded on the event loop
            assert served.peak_mb() - before < MAX_BUFFERED_BYTES / MB + 150, served.peak_mb() - before
        finally:
            tab.close()


def test_tabs_closed_right_after_connecting_are_released(served):
    with wall_clock(120):
        before = served.rss_mb()
        for _ in range(20):
            client = served.client()
            client.send_camera()
            time.sleep(0.05)
            client.close()
        deadline = time.monotonic() + 60
        while list(served.session_dir.glob("*.rrd.open")) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert not list(served.session_dir.glob("*.rrd.open")), "a tab closed early kept its recording open"
        assert served.rss_mb() - before < 80, served.rss_mb() - before
        for recording in served.session_dir.glob("*.rrd"):  # each closed with its footer
            run = subprocess.run(
                [sys.executable, "-m", "rerun", "rrd", "verify", str(recording)],
                capture_output=True,
                text=True,
                timeout=60,
            )
            assert run.returncode == 0, run.stderr[-500:]
        tab = served.tab()  # and the app still serves
        tab.close()
