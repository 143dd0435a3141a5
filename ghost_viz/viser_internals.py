"""Every use of viser's private API in the app, each where the public API has no way to do it.

Checked against viser ``CHECKED_VISER_VERSION``; ``tests/test_viser_internals.py`` runs each one on a
real server and a real websocket client, so a viser release that moves one fails that test by name
instead of breaking the app silently. Each accessor returns None (or False) when the internal is
gone, and its caller falls back to the public behaviour.

- ``connection``: a client's websocket connection. The upload limits register handlers on it, next to
  viser's own, and the streamed download queues its messages on it (``ghost_viz.uploads``,
  ``ghost_viz.download``).
- ``upload_states``: viser's buffers of unfinished uploads, which the upload limits drop.
- ``drop_upload_copy``: an upload button keeps the last file's bytes in its value; the app empties it
  once it has taken them, so a tab does not hold every upload twice.
- ``camera_reported``: whether the browser has sent its camera yet (a view set before is overwritten).
- ``messages``: viser's wire message classes (``viser._messages``).
"""

from __future__ import annotations

from typing import Any

import viser
from viser import _messages as messages

CHECKED_VISER_VERSION = "1.1.1"

__all__ = ["CHECKED_VISER_VERSION", "camera_reported", "connection", "drop_upload_copy", "messages",
           "set_upload", "upload_states"]  # fmt: skip


def connection(client: viser.ClientHandle) -> Any | None:
    """The client's websocket connection (``register_handler``, ``queue_message``), or None."""
    conn = getattr(client, "_websock_connection", None)
    return conn if hasattr(conn, "register_handler") and hasattr(conn, "queue_message") else None


def upload_states(client: viser.ClientHandle) -> dict | None:
    """viser's unfinished uploads of this client, by transfer id, or None."""
    states = getattr(client.gui, "_current_file_upload_states", None)
    return states if isinstance(states, dict) else None


def set_upload(handle: viser.GuiUploadButtonHandle, name: str, content: bytes) -> bool:
    """Set an upload button's value as viser does when a file arrives; False where that is not possible."""
    impl = getattr(handle, "_impl", None)
    if impl is None or not hasattr(impl, "value"):
        return False
    impl.value = viser.UploadedFile(name=name, content=content)
    return True


def drop_upload_copy(handle: viser.GuiUploadButtonHandle) -> bool:
    """Empty the bytes an upload button keeps of its last file (its name stays)."""
    return set_upload(handle, handle.value.name, b"")


def camera_reported(camera: viser.CameraHandle) -> bool:
    """Whether the browser has reported this camera; True where that cannot be told (the old behaviour)."""
    state = getattr(camera, "_state", None)
    return state is None or getattr(state, "update_timestamp", 1.0) != 0.0
