"""Reading the Rerun web viewer's time cursor in a page: its Viewer Control API's GetState answer (protobuf), decoded
by its wire format, since the viewer's message definitions are not in the Python SDK."""

from __future__ import annotations

import time

READ_STATE = """() => {
  try {
    return window.workbenchViewer ? Array.from(window.workbenchViewer.viewer_state()) : [];
  } catch (error) {
    return [];
  }
}"""


def _fields(message: bytes) -> list[tuple[int, int | bytes]] | None:
    """A protobuf message's (field, value) pairs, varints as int and length-delimited fields as bytes; None where
    `message` does not parse as one."""
    fields, i = [], 0

    def varint() -> int:
        nonlocal i
        value, shift = 0, 0
        while True:
            if i >= len(message):
                raise ValueError
            byte = message[i]
            i += 1
            value |= (byte & 0x7F) << shift
            shift += 7
            if not byte & 0x80:
                return value

    try:
        while i < len(message):
            key = varint()
            field, wire_type = key >> 3, key & 7
            if wire_type == 0:
                fields.append((field, varint()))
            elif wire_type == 2:
                n = varint()
                if i + n > len(message):
                    return None
                fields.append((field, message[i : i + n]))
                i += n
            elif wire_type in (1, 5):
                i += 8 if wire_type == 1 else 4
            else:
                return None
    except ValueError:
        return None
    return fields


def time_cursors(state: bytes) -> list[tuple[str, int]]:
    """Every (timeline, time) time cursor in a GetState answer: a message {1: Timeline {1: name}, 2: type,
    3: {1: time}}, at any depth."""
    found = []
    fields = _fields(state) or []
    by_field = {f: v for f, v in fields}
    timeline, when = by_field.get(1), by_field.get(3)
    if isinstance(timeline, bytes) and isinstance(when, bytes) and isinstance(by_field.get(2), int):
        name, time_ = dict(_fields(timeline) or []), dict(_fields(when) or [])
        if isinstance(name.get(1), bytes) and list(time_) == [1] and isinstance(time_[1], int):
            found.append((name[1].decode(), time_[1]))
    for _, value in fields:
        if isinstance(value, bytes):
            found += time_cursors(value)
    return found


def frame_cursor(page) -> int | None:
    # viewer_state() throws while the viewer starts or paints a frame: that reads as no cursor yet.
    state = bytes(page.evaluate(READ_STATE))
    cursors = [t for name, t in time_cursors(state) if name == "frame"]
    return cursors[0] if cursors else None


def wait_for_cursor(page, expected: int, timeout_s: float = 60.0) -> None:
    t0, seen = time.monotonic(), None
    while time.monotonic() - t0 < timeout_s:
        seen = frame_cursor(page)
        if seen == expected:
            return
        time.sleep(0.25)
    link = page.evaluate("() => window.workbenchFrameLink ?? null")
    raise AssertionError(f"the viewer's frame cursor is {seen} after {timeout_s} s, not {expected} (link: {link})")
