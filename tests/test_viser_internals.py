"""The app's uses of viser's private API (ghost_viz.viser_internals), each on a real server and a
real websocket client: a viser release that moves one fails here, by name."""

from __future__ import annotations

import time

import pytest
import viser

from ghost_viz import viser_internals
from ghost_viz.testing import WireClient


@pytest.fixture
def served():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    wire = WireClient(server.get_port())
    try:
        wire.send_camera()
        deadline = time.monotonic() + 15
        while not server.get_clients() and time.monotonic() < deadline:
            time.sleep(0.05)
        (client,) = server.get_clients().values()
        yield server, client, wire
    finally:
        wire.close()
        server.stop()


def test_the_viser_version_is_the_one_the_internals_were_checked_against():
    assert viser.__version__ == viser_internals.CHECKED_VISER_VERSION, (
        "viser changed: run tests/test_viser_internals.py, fix ghost_viz/viser_internals.py, "
        "then update CHECKED_VISER_VERSION"
    )


def test_each_private_use_still_reaches_what_it_needs(served):
    server, client, _ = served
    conn = viser_internals.connection(client)
    assert conn is not None, "ClientHandle._websock_connection moved"
    assert viser_internals.upload_states(client) == {}, "GuiApi._current_file_upload_states moved"
    assert viser_internals.messages.FileTransferPart.__name__ == "FileTransferPart"

    button = client.gui.add_upload_button("file")
    assert viser_internals.set_upload(button, "a.png", b"123"), "GuiUploadButtonHandle._impl moved"
    assert (button.value.name, button.value.content) == ("a.png", b"123")
    assert viser_internals.drop_upload_copy(button)
    assert (button.value.name, button.value.content) == ("a.png", b"")

    deadline = time.monotonic() + 15
    while not viser_internals.camera_reported(client.camera) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert viser_internals.camera_reported(client.camera), "the camera the client sent was not seen"
    assert getattr(client.camera, "_state", None) is not None, "CameraHandle._state moved"


def test_a_handler_registered_on_the_connection_sees_the_clients_messages(served):
    _, client, wire = served
    seen = []
    viser_internals.connection(client).register_handler(
        viser_internals.messages.ViewerCameraMessage, lambda _id, message: seen.append(message)
    )
    wire.send_camera()
    deadline = time.monotonic() + 15
    while not seen and time.monotonic() < deadline:
        time.sleep(0.05)
    assert seen and seen[0].image_width == 640
