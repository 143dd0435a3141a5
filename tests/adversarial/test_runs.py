"""Classes 4 and 9: bad intrinsics end as one line in the tab with no spinner left, whichever stage
fails; the browser is sent at most the display budget of points while exports keep every pixel."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from PIL import Image

from .conftest import wall_clock

KINDS = ("NotificationShowMessage", "NotificationUpdateMessage")


def _png(h: int = 120, w: int = 160) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)).save(buffer, "PNG")
    return buffer.getvalue()


def _spinners(tab) -> dict[str, dict]:
    """Each notification's latest props, by uuid, of those still shown (not removed)."""
    latest: dict[str, dict] = {}
    for message in tab.messages:
        if message.get("type") in KINDS:
            latest[message["uuid"]] = message["props"]
        elif message.get("type") == "RemoveNotificationMessage":
            latest.pop(message["uuid"], None)
    return {uuid: props for uuid, props in latest.items() if props.get("loading")}


@pytest.mark.parametrize("name, text", [
    ("zero.json", json.dumps({"fx": 500, "fy": 500, "cx": 80, "cy": 60, "xres": 0, "yres": 120})),
    ("huge.json", '{"fx": 500, "fy": 500, "cx": 80, "cy": 60, "xres": 1e400, "yres": 120}'),
    ("deep.json", "[" * 50_000 + "]" * 50_000),
    ("singular.json", json.dumps({"K": [[500, 0, 80], [0, 500, 60], [0, 0, 0]]})),
    ("negative.json", json.dumps({"fx": 500, "fy": 500, "cx": 80, "cy": 60, "xres": -640, "yres": -480})),
    ("tiny.json", json.dumps({"fx": 1e-300, "fy": 1e-300, "cx": 80, "cy": 60})),
    ("mirrored.json", json.dumps({"fx": -500, "fy": 500, "cx": 80, "cy": 60})),
])  # fmt: skip
def test_bad_intrinsics_are_one_line_and_leave_no_spinner(served, name, text):
    with wall_clock(90):
        tab = served.tab()
        try:
            start = len(tab.messages)
            tab.upload(tab.upload_button("Upload photo"), "photo.png", _png())
            tab.notification("Done", timeout=60, start=start)
            start = len(tab.messages)
            tab.upload(tab.upload_button("Upload intrinsics"), name, text.encode())
            body = tab.notification("Upload rejected", timeout=30, start=start)["body"]
            assert "\n" not in body and len(body) < 300 and "Error" not in body  # no raw exception name
            assert not _spinners(tab), _spinners(tab)
        finally:
            tab.close()


def test_a_failure_after_the_models_ends_the_spinner_and_the_bar(monkeypatch, tmp_path):
    """The LinAlgError class: a stage after the run fails; the note and the progress bar end with it."""
    from ghost_viz import tab as tab_module
    from ghost_viz.app import GhostVizApp
    from ghost_viz.tab import Tab
    from ghost_viz.testing import FakeClient, random_engine, set_upload

    app = GhostVizApp(random_engine(tmp_path / "weights"), port=0, session_dir=tmp_path / "s", preload=False)
    try:
        tab = Tab(app, FakeClient(app.server, client_id=7))

        def broken(*args, **kwargs):
            raise np.linalg.LinAlgError("Singular matrix")

        monkeypatch.setattr(tab_module, "build_clouds", broken)
        set_upload(tab.panels.input.photo, "photo.png", _png())
        tab._guarded(tab.on_photo)(None)
        failed = tab.client.notifications[-1]
        assert failed.title == "Run failed" and "Singular matrix" in failed.body and not failed.loading
        assert tab.panels.input.progress.value == 0.0
        assert not [n for n in tab.client.notifications if n.loading and not n.removed]
        tab.close()
    finally:
        app.stop()


def test_the_browser_gets_the_display_budget_and_exports_every_pixel(served):
    with wall_clock(120):
        tab = served.tab()
        try:
            start = len(tab.messages)
            tab.upload(tab.upload_button("Upload photo"), "big.png", _png(720, 1280))
            tab.notification("Done", timeout=90, start=start)
            clouds = [m for m in tab.messages[start:] if m.get("type") == "PointCloudMessage"]
            counts = [m["props"]["points"]["nbytes"] // (3 * 2) for m in clouds]  # float16 xyz
            assert counts and max(counts) <= 80_000, counts  # 230 k valid pixels a cloud
            start = len(tab.messages)
            tab.click("Cloud: raw photo")
            name, data = tab.download(start=start)
            header = data[: data.index(b"end_header")].decode()
            assert int(header.split("element vertex ")[1].split()[0]) > 200_000
            start = len(tab.messages)
            tab.click("Cloud: ground truth")  # this upload has none: the title says what failed
            assert "no ground-truth depth" in tab.notification("Cloud export failed", timeout=30, start=start)["body"]
        finally:
            tab.close()
