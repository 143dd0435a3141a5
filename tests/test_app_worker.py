"""The one model queue (ghost_viz.worker): order, places in the queue, cancellation, errors, a cap."""

from __future__ import annotations

import threading
import time
from concurrent.futures import CancelledError

import pytest

from ghost_viz.worker import ModelQueue, QueueFull


@pytest.fixture
def queue():
    q = ModelQueue(max_pending=4)
    yield q
    q.close()


def _blocker():
    release = threading.Event()
    started = threading.Event()

    def job():
        started.set()
        release.wait(5)
        return "first"

    return job, started, release


def test_jobs_run_one_at_a_time_in_order(queue):
    running, seen, lock = [0], [], threading.Lock()

    def job(i):
        def run():
            with lock:
                running[0] += 1
                assert running[0] == 1, "two model calls at once"
            time.sleep(0.01)
            with lock:
                running[0] -= 1
                seen.append(i)
            return i

        return run

    futures = [queue.submit(job(i)) for i in range(4)]
    assert [f.result(5) for f in futures] == [0, 1, 2, 3]
    assert seen == [0, 1, 2, 3]


def test_a_waiting_job_is_told_its_place(queue):
    job, started, release = _blocker()
    first = queue.submit(job)
    assert started.wait(5)
    places = []
    second = queue.submit(lambda: "second", on_position=places.append)
    third_places = []
    third = queue.submit(lambda: "third", on_position=third_places.append)
    assert places == [1] and third_places == [2]
    release.set()
    assert (first.result(5), second.result(5), third.result(5)) == ("first", "second", "third")
    assert places[-1] == 0 and third_places[-1] == 0
    assert 1 in third_places  # it moved up when the second started


def test_cancel_owner_drops_only_that_tabs_waiting_jobs(queue):
    job, started, release = _blocker()
    running = queue.submit(job, owner="a")
    assert started.wait(5)
    mine = queue.submit(lambda: 1, owner="a")
    theirs = queue.submit(lambda: 2, owner="b")
    assert queue.cancel_owner("a") == 1
    release.set()
    assert running.result(5) == "first"  # a running job finishes
    with pytest.raises(CancelledError):
        mine.result(5)
    assert theirs.result(5) == 2


def test_an_error_reaches_its_caller_and_the_queue_goes_on(queue):
    def boom():
        raise RuntimeError("model exploded")

    with pytest.raises(RuntimeError, match="exploded"):
        queue.submit(boom).result(5)
    assert queue.submit(lambda: "still alive").result(5) == "still alive"


def test_a_full_queue_refuses_politely(queue):
    job, started, release = _blocker()
    queue.submit(job)
    assert started.wait(5)
    for _ in range(4):
        queue.submit(lambda: None)
    with pytest.raises(QueueFull):
        queue.submit(lambda: None)
    release.set()


def test_a_failing_position_callback_does_not_stop_the_queue(queue):
    def bad(_):
        raise RuntimeError("tab vanished")

    assert queue.submit(lambda: 7, on_position=bad).result(5) == 7
