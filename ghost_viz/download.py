"""A file on disk sent to one tab as a download, chunk by chunk, never loaded whole.

viser's ``send_file_download`` takes the file as bytes and queues all of its parts at once, so a
recording of a few hundred MB costs twice its size in the server. ``send_file`` speaks the same
messages (one ``FileTransferStartDownload``, then ``FileTransferPart``s) but reads one chunk at a time
and waits while more than ``MAX_QUEUED_PARTS`` of them are still waiting to go out, so the server holds
a few MB whatever the file's size.

The wait reads viser's per-client message buffer; where a viser release renames it, parts are sent
without waiting (the memory of the old behaviour, never an error). The connection itself comes from
``ghost_viz.viser_internals``.
"""

from __future__ import annotations

import math
import time
import uuid
from pathlib import Path
from typing import Any

from ghost_viz.viser_internals import connection as client_connection
from ghost_viz.viser_internals import messages as _messages

CHUNK_BYTES = 1024 * 1024
MAX_QUEUED_PARTS = 8


def _backlog(connection: Any) -> tuple[int, bool]:
    """(messages waiting to be sent to this client, whether its connection is closed)."""
    buffer = connection.get_message_buffer() if hasattr(connection, "get_message_buffer") else None
    messages = getattr(buffer, "message_from_id", None)
    return (len(messages) if isinstance(messages, dict) else 0), bool(getattr(buffer, "done", False))


def send_file(client: Any, path: Path, filename: str, *, timeout: float = 600.0) -> int:
    """Send ``path``'s bytes (its size when the call starts) to ``client``; returns the bytes sent.

    Raises TimeoutError when the browser takes longer than ``timeout`` to receive it, ConnectionError
    when the tab closes meanwhile.
    """
    connection = client_connection(client)
    if connection is None:
        raise ConnectionError(f"{filename}: this viser has no per-client connection to stream on")
    size = path.stat().st_size
    parts = math.ceil(size / CHUNK_BYTES)
    transfer = uuid.uuid4().hex
    connection.queue_message(
        _messages.FileTransferStartDownload(
            save_immediately=True,
            transfer_uuid=transfer,
            filename=filename,
            mime_type="application/octet-stream",
            part_count=parts,
            size_bytes=size,
        )
    )
    deadline = time.monotonic() + timeout
    with path.open("rb") as file:
        for index in range(parts):
            chunk = file.read(min(CHUNK_BYTES, size - index * CHUNK_BYTES))
            connection.queue_message(
                _messages.FileTransferPart(None, transfer_uuid=transfer, part_index=index, content=chunk)
            )
            client.flush()
            while True:
                waiting, closed = _backlog(connection)
                if closed:
                    raise ConnectionError(f"{filename}: the tab closed during the download")
                if waiting <= MAX_QUEUED_PARTS:
                    break
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{filename}: the browser took more than {timeout:.0f} s to receive it")
                time.sleep(0.005)
    return size
