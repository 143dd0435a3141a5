"""ModelQueue: one worker thread that runs jobs first come first served, for every tab.

The GHOST pipeline and the depth models are not thread-safe, and two runs at once on two cores would
only slow each other down; viser, however, runs callbacks on a pool of 32 threads. Every job that
touches a model therefore goes through the app's model queue, and every upload decode through its
decode queue (so concurrent uploads hold one decode's memory, not one each). A job's owner (its tab)
is told its place while it waits, and a closed tab's waiting jobs are cancelled.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)

MAX_PENDING = 32


class QueueFull(RuntimeError):
    """More jobs wait than the queue accepts; the tab is asked to try again later."""


@dataclass(eq=False)
class _Job:
    fn: Callable[[], Any]
    owner: object
    on_position: Callable[[int], None] | None
    future: Future = field(default_factory=Future)


class ModelQueue:
    """A single worker thread; ``submit(fn, owner=tab, on_position=cb) -> Future``.

    ``on_position(n)`` is called with the number of jobs ahead of this one (0 = running now) when the
    job is queued and whenever it moves up; it runs on the worker thread and must not block.
    """

    def __init__(self, *, max_pending: int = MAX_PENDING, name: str = "ghost-viz-models") -> None:
        self.max_pending = max_pending
        self._pending: deque[_Job] = deque()
        self._running: _Job | None = None
        self._cv = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(
        self, fn: Callable[[], Any], *, owner: object = None, on_position: Callable[[int], None] | None = None
    ) -> Future:
        job = _Job(fn, owner, on_position)
        with self._cv:
            if self._closed:
                raise RuntimeError("the model queue is closed")
            if len(self._pending) >= self.max_pending:
                raise QueueFull(f"{len(self._pending)} runs are waiting already; try again in a moment")
            self._pending.append(job)
            ahead = len(self._pending) - 1 + (self._running is not None)
            self._cv.notify()
        self._tell(job, ahead)
        return job.future

    def waiting(self) -> int:
        """Jobs queued and not yet started."""
        with self._cv:
            return len(self._pending)

    def cancel_owner(self, owner: object) -> int:
        """Cancel the waiting jobs of ``owner`` (a closed tab); returns how many. A running job finishes."""
        with self._cv:
            dropped = [job for job in self._pending if job.owner is owner]
            for job in dropped:
                self._pending.remove(job)
        for job in dropped:
            job.future.cancel()
        self._announce()
        return len(dropped)

    def close(self, timeout: float | None = 5.0) -> None:
        with self._cv:
            self._closed = True
            dropped = list(self._pending)
            self._pending.clear()
            self._cv.notify_all()
        for job in dropped:
            job.future.cancel()
        self._thread.join(timeout)

    def _tell(self, job: _Job, ahead: int) -> None:
        if job.on_position is None:
            return
        try:
            job.on_position(ahead)
        except Exception:  # a tab that vanished mid-notification must not stop the queue
            log.exception("queue position callback failed")

    def _announce(self) -> None:
        with self._cv:
            snapshot = list(self._pending)
            busy = self._running is not None
        for index, job in enumerate(snapshot):
            self._tell(job, index + busy)

    def _loop(self) -> None:
        while True:
            with self._cv:
                while not self._pending and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                job = self._pending.popleft()
                self._running = job
            self._announce()
            if job.future.set_running_or_notify_cancel():
                self._tell(job, 0)
                try:
                    job.future.set_result(job.fn())
                except BaseException as error:  # the caller decides what an error means
                    job.future.set_exception(error)
            with self._cv:
                self._running = None
