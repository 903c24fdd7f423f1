"""An observer of the live loop that never holds it up: for the live view, which may fall behind, not for a record.

A Rerun web viewer that reads its stream slower than the loop logs it (a browser rendering in software, a slow link)
blocks the gRPC server's sender, and with it whatever logs to that stream: measured here, a served `run` fell to
0.1 Hz and did not stop on SIGTERM within 3 minutes (docs/experiments/browser.md). The recording therefore goes to
its own sink, which keeps every frame, and the live view to a sink fed through `NewestOnly`, which skips the frames
that arrive while it is busy.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

log = logging.getLogger("workbench")


class NewestOnly:
    """Calls `observe(frame, result)` on a thread of its own with the newest frame handed to it, skipping those that
    arrived while the previous call ran or within `min_interval_s` of its start; `submit(fn, *args)` queues a call
    (e.g. a parameter change) that is never skipped, run before the next frame. A call that raises ends the feed,
    once said: the live view is lost, the run goes on.

    The interval bounds what the feed costs the cores the loop runs on: a live view takes as much CPU again as the
    recording's sink when it is sent every frame it can take (docs/experiments/performance.md)."""

    def __init__(self, observe: Callable[[Any, Any], object], name: str = "live view", min_interval_s: float = 0.0):
        if not min_interval_s >= 0:
            raise ValueError(f"NewestOnly: min_interval_s must be >= 0, got {min_interval_s}")
        self.name = name
        self.min_interval_s = min_interval_s
        self.sent = 0
        self.skipped = 0
        self.error: BaseException | None = None
        self._observe = observe
        self._frame: tuple[Any, Any] | None = None
        self._calls: deque[tuple[Callable[..., object], tuple]] = deque()
        self._closing = False
        self._ready = threading.Condition()
        self._thread = threading.Thread(target=self._run, name=f"newest-only {name}", daemon=True)
        self._thread.start()

    def __call__(self, frame: Any, result: Any) -> None:
        with self._ready:
            if self._closing or self.error is not None:
                return
            if self._frame is not None:
                self.skipped += 1
            self._frame = (frame, result)
            self._ready.notify()

    def submit(self, fn: Callable[..., object], *args: Any) -> None:
        with self._ready:
            if not self._closing and self.error is None:
                self._calls.append((fn, args))
                self._ready.notify()

    def _run(self) -> None:
        next_frame_at = 0.0  # monotonic time before which no frame is sent
        while True:
            with self._ready:
                while not self._calls and not self._closing:
                    if self._frame is None:
                        self._ready.wait()
                    elif (wait_s := next_frame_at - time.monotonic()) > 0:
                        self._ready.wait(wait_s)  # a newer frame may replace this one meanwhile
                    else:
                        break
                if self._calls:
                    fn, args = self._calls.popleft()
                elif self._frame is not None:
                    fn, args = self._observe, self._frame
                    self._frame = None
                    next_frame_at = time.monotonic() + self.min_interval_s
                else:
                    return
            try:
                fn(*args)
            except Exception as e:  # the live view is lost; the loop and the recording go on
                with self._ready:
                    self.error = e
                    self._calls.clear()
                    self._frame = None
                    closing = self._closing
                if not closing:  # a call ended by closing (its sink killed) is not news
                    log.warning("%s: stopped: %s", self.name, e)
                return
            if fn is self._observe:
                self.sent += 1

    def close(self, timeout_s: float) -> bool:
        """Stop taking frames and finish the calls in hand; whether that took less than `timeout_s` (a call stuck
        behind a slow viewer does not end)."""
        with self._ready:
            self._closing = True
            self._frame = None
            self._ready.notify()
        self._thread.join(timeout_s)
        return not self._thread.is_alive()
