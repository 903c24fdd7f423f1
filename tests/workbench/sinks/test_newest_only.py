"""NewestOnly: the live view's feed keeps the newest frame, never a submitted call, and never holds up its caller."""

from __future__ import annotations

import threading
import time

import pytest

from workbench.sinks.newest_only import NewestOnly


class BlockingObserver:
    """Records what it is called with; holds each call until released, as a viewer that reads slowly does."""

    def __init__(self) -> None:
        self.calls: list[object] = []
        self.entered = threading.Event()
        self.release = threading.Event()

    def __call__(self, frame: object, result: object) -> None:
        self.calls.append(frame)
        self.entered.set()
        assert self.release.wait(10)


def wait_until(condition, timeout_s: float = 5.0) -> None:
    t0 = time.monotonic()
    while not condition():
        assert time.monotonic() - t0 < timeout_s
        time.sleep(0.01)


def test_frames_that_arrive_while_a_call_runs_are_skipped_but_the_newest():
    observer = BlockingObserver()
    feed = NewestOnly(observer, "test")
    feed(0, None)
    assert observer.entered.wait(5)
    for i in range(1, 6):  # returns at once although the observer is stuck on frame 0
        feed(i, None)
    observer.release.set()
    wait_until(lambda: feed.sent == 2)
    assert feed.close(5)
    assert observer.calls == [0, 5]
    assert (feed.sent, feed.skipped) == (2, 4)


def test_submitted_calls_are_never_skipped_and_run_before_the_next_frame():
    observer = BlockingObserver()
    feed = NewestOnly(observer, "test")
    feed(0, None)
    assert observer.entered.wait(5)
    feed(1, None)
    for value in ("a", "b"):
        feed.submit(observer.calls.append, value)
    observer.release.set()
    wait_until(lambda: feed.sent == 2)
    assert feed.close(5)
    assert observer.calls == [0, "a", "b", 1]


def test_a_call_that_raises_ends_the_feed_once_and_the_caller_goes_on(caplog):
    seen = []

    def observe(frame, result):
        seen.append(frame)
        raise ConnectionError("viewer gone")

    feed = NewestOnly(observe, "test feed")
    feed(0, None)
    feed._thread.join(5)
    feed(1, None)
    feed.submit(seen.append, "never")
    assert feed.close(5)
    assert seen == [0]
    assert isinstance(feed.error, ConnectionError)
    assert [r.getMessage() for r in caplog.records] == ["test feed: stopped: viewer gone"]


def test_close_says_when_a_call_does_not_finish_in_time():
    observer = BlockingObserver()
    feed = NewestOnly(observer, "test")
    feed(0, None)
    assert observer.entered.wait(5)
    feed(1, None)
    assert not feed.close(0.2)  # and the frame still waiting is dropped: closing takes no new frames
    observer.release.set()
    feed._thread.join(5)
    assert observer.calls == [0]


def test_frames_within_the_interval_of_the_last_one_sent_wait_and_only_the_newest_goes():
    sent_at: list[tuple[object, float]] = []
    feed = NewestOnly(lambda frame, result: sent_at.append((frame, time.monotonic())), "test", min_interval_s=1.0)
    feed(0, None)
    wait_until(lambda: feed.sent == 1)
    called_at: list[float] = []
    for i in range(1, 4):  # all within the interval: they replace each other
        feed(i, None)
    feed.submit(lambda: called_at.append(time.monotonic()))  # a submitted call does not wait for the interval
    wait_until(lambda: feed.sent == 2)
    assert feed.close(5)
    assert [frame for frame, _ in sent_at] == [0, 3]
    assert called_at[0] < sent_at[0][1] + 1.0 <= sent_at[1][1] + 1e-3
    assert feed.skipped == 2


def test_a_negative_interval_is_refused():
    with pytest.raises(ValueError, match="min_interval_s"):
        NewestOnly(lambda frame, result: None, "test", min_interval_s=-1.0)
