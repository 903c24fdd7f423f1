"""The Rerun web viewer's page behind `WebViewer`, in a real headless Chromium: a link with a `frame` query opens the
live stream paused at that frame, also one not yet streamed, and holds it while newer frames arrive; without one the
viewer follows the newest.
The time cursor is read from the viewer's own state (its Viewer Control API's GetState answer, protobuf)."""

from __future__ import annotations

import time

import pytest
import rerun as rr
from support.rerun_viewer import frame_cursor, time_cursors, wait_for_cursor

from workbench.sinks.rerun.viewer import WebViewer, free_port, url_at_frame

pytestmark = pytest.mark.slow


def _log_frames(rec: rr.RecordingStream, frames: range) -> None:
    for i in frames:
        rec.set_time("frame", sequence=i)
        rec.log("value", rr.Scalars([float(i)]))
    rec.flush()


def test_a_frame_link_opens_the_live_run_paused_at_that_frame_also_before_it_has_arrived(browser):
    """Three pages on one live stream: one without a link follows the newest frame; one linked to a streamed frame
    and one linked to a frame still to come stay on theirs as newer frames arrive."""
    rec = rr.RecordingStream("test_frame_link")
    grpc_port = free_port("127.0.0.1")
    rec.set_sinks(rr.GrpcServerSink(bind_ip="127.0.0.1", port=grpc_port, newest_first=True))  # as RerunSink serves
    web = WebViewer("127.0.0.1", free_port("127.0.0.1"), f"rerun+http://127.0.0.1:{grpc_port}/proxy")
    try:
        _log_frames(rec, range(10))
        following = browser.new_page()
        following.goto(web.url)
        wait_for_cursor(following, 9)
        earlier = browser.new_page()
        earlier.goto(url_at_frame(web.url, 5))
        wait_for_cursor(earlier, 5)

        linked = browser.new_page()
        linked.goto(url_at_frame(web.url, 15))
        wait_for_cursor(linked, 15)
        assert not linked.evaluate("window.workbenchFrameLink.settled")  # frame 15 is not there yet
        _log_frames(rec, range(10, 20))
        wait_for_cursor(following, 19)
        deadline = time.monotonic() + 30
        while not linked.evaluate("window.workbenchFrameLink.settled") and time.monotonic() < deadline:
            time.sleep(0.25)
        assert linked.evaluate("window.workbenchFrameLink.settled"), linked.evaluate("window.workbenchFrameLink")
        assert frame_cursor(linked) == 15, "the linked page left its frame when newer ones arrived"
        assert frame_cursor(earlier) == 5 and earlier.evaluate("window.workbenchFrameLink.settled")
    finally:
        web.stop()
        rec.disconnect()


def test_the_decoder_reads_a_time_cursor_as_the_viewer_encodes_it():
    """The message shape `time_cursors` looks for, as the viewer's GetState answer held it for frame 4 on rerun-sdk
    0.41 (`1a 0f 0a 07 0a 05 "frame" 10 01 1a 02 08 04`, inside a recording's entry)."""
    cursor = bytes.fromhex("1a0f0a070a056672616d6510011a020804")
    assert time_cursors(b"\x0a\x00" + cursor) == [("frame", 4)]
    assert time_cursors(bytes.fromhex("1a0f0a070a056672616d6510011a021009")) == []  # a range, not a cursor
