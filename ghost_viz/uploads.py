"""Upload limits enforced on the bytes a tab sends, not on the sizes it declares.

viser buffers an upload's parts in memory until all of them have arrived and only then compares their
total with the declared size; it has no limit of its own. ``UploadLimits`` watches the same messages on
the tab's connection (its handlers run right after viser's, on the event loop) and drops a transfer, with
its buffered parts, as soon as:
- its declared size is over ``MAX_UPLOAD_BYTES``, or it declares more than ``MAX_PARTS`` parts (each
  buffered part costs a Python object besides its bytes; viser's browser client sends 512 KiB parts);
- the bytes received so far pass its declared size or ``MAX_UPLOAD_BYTES``;
- the tab would hold more than ``MAX_TRANSFERS`` transfers or ``MAX_BUFFERED_BYTES`` at once.
Dropping it also tells the browser that the transfer is over (a final acknowledgement), so its
"Uploading" spinner ends, and the tab gets a red notification that says why.

This reaches into viser's upload bookkeeping (``ghost_viz.viser_internals``); if a viser release renames
it, the watch is not installed and uploads are still capped after they arrive (``inputs.check_size``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from ghost_viz import viser_internals
from ghost_viz.export import safe_stem
from ghost_viz.inputs import MAX_UPLOAD_BYTES
from ghost_viz.viser_internals import messages as _messages

log = logging.getLogger(__name__)

MAX_TRANSFERS = 5  # the input panel has four upload buttons, the Multi-view tab one
MAX_BUFFERED_BYTES = 2 * MAX_UPLOAD_BYTES  # what one tab may hold in unfinished uploads at once
MAX_PARTS = 4096  # 12.5 KB a part on average for a 50 MB file


class UploadLimits:
    """Install with ``UploadLimits.watch(client, notify)``; ``notify(title, body)`` reaches the tab."""

    def __init__(self, connection: Any, uploads: dict, notify: Callable[[str, str], None]) -> None:
        self.connection, self.uploads, self.notify = connection, uploads, notify
        self.dropped: list[str] = []  # why each dropped transfer was dropped, newest last

    @classmethod
    def watch(cls, client: Any, notify: Callable[[str, str], None]) -> UploadLimits | None:
        connection, uploads = viser_internals.connection(client), viser_internals.upload_states(client)
        if connection is None or uploads is None:
            return None
        limits = cls(connection, uploads, notify)
        connection.register_handler(_messages.FileTransferStartUpload, limits.on_start)
        connection.register_handler(_messages.FileTransferPart, limits.on_part)
        return limits

    def on_start(self, client_id: int, message: _messages.FileTransferStartUpload) -> None:
        name = safe_stem(message.filename, "the upload")
        if message.size_bytes > MAX_UPLOAD_BYTES:
            self._drop(
                message.transfer_uuid,
                message.source_component_uuid,
                message.size_bytes,
                f"{name} is {message.size_bytes / 2**20:.0f} MB; the limit is {MAX_UPLOAD_BYTES / 2**20:.0f} MB",
            )
        elif message.part_count > MAX_PARTS:
            self._drop(
                message.transfer_uuid,
                message.source_component_uuid,
                message.size_bytes,
                f"{name} is sent in {message.part_count:,} parts; at most {MAX_PARTS:,} are accepted",
            )
        elif len(self.uploads) > MAX_TRANSFERS:
            self._drop(
                message.transfer_uuid,
                message.source_component_uuid,
                message.size_bytes,
                f"{name}: {MAX_TRANSFERS} uploads are already under way in this tab; wait for them",
            )

    def on_part(self, client_id: int, message: _messages.FileTransferPart) -> None:
        state = self.uploads.get(message.transfer_uuid)
        if state is None:
            return
        received, declared = state.get("transferred_bytes", 0), state.get("total_bytes", 0)
        name = safe_stem(str(state.get("filename", "")), "the upload")
        if received > min(declared, MAX_UPLOAD_BYTES):
            self._drop(
                message.transfer_uuid,
                message.source_component_uuid,
                declared,
                f"{name} sent {received / 2**20:.1f} MB but declared {declared / 2**20:.1f} MB",
            )
            return
        buffered = sum(s.get("transferred_bytes", 0) for s in list(self.uploads.values()))
        if buffered > MAX_BUFFERED_BYTES:
            self._drop(
                message.transfer_uuid,
                message.source_component_uuid,
                declared,
                f"{name}: this tab's unfinished uploads hold {buffered / 2**20:.0f} MB; "
                f"the limit is {MAX_BUFFERED_BYTES / 2**20:.0f} MB",
            )

    def _drop(self, transfer_uuid: str, component_uuid: str | None, declared: int, why: str) -> None:
        self.uploads.pop(transfer_uuid, None)
        self.dropped.append(why)
        log.info("upload dropped: %s", why)
        if component_uuid is not None:  # the browser's spinner waits for transferred == total
            self.connection.queue_message(
                _messages.FileTransferPartAck(
                    source_component_uuid=component_uuid,
                    transfer_uuid=transfer_uuid,
                    transferred_bytes=declared,
                    total_bytes=declared,
                )
            )
        self.notify("Upload rejected", why)
