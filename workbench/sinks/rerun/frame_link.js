// Opens the Rerun web viewer paused at the frame the page's `frame` query names (on the `timeline` query's timeline,
// "frame" by default). Served after re_viewer.js by workbench's WebViewer.
//
// It keeps the page's own WebHandle (window.workbenchViewer) and sends it Viewer Control requests, encoded and read
// by hand as protobuf; the field numbers are rerun-sdk 0.41's, checked by tests/workbench/sinks/rerun/test_frame_link.py:
// - ViewerControlRequest.set_time_cursor = 6: SetTimeCursorRequest {timeline = 2 {name = 1}, time = 3 {time = 1},
//   play_state = 5 (PLAY_STATE_PAUSED = 1)};
// - in viewer_state()'s GetStateResponse, at any depth, a timeline's entry {timeline = 1 {name = 1}, type = 2,
//   range = 3 {min = 1, max = 2}, cursor = 4 {time = 1}}.
// The cursor is set again, while the stream is still arriving, whenever the viewer has left it (it can go back to
// following the newest frame as data comes in), until the timeline holds the frame and the cursor is on it.
(function () {
  "use strict";
  const query = new URLSearchParams(window.location.search);
  const frame = query.get("frame") === null ? null : Number(query.get("frame"));
  const timeline = query.get("timeline") || "frame";
  const status = { frame, timeline, tries: 0, moved: false, settled: false, error: null };
  window.workbenchFrameLink = status;
  const linked = frame !== null && Number.isInteger(frame) && frame >= 0;

  function varint(value) {
    const bytes = [];
    let v = BigInt(value);
    do {
      let byte = Number(v & 0x7fn);
      v >>= 7n;
      if (v > 0n) byte |= 0x80;
      bytes.push(byte);
    } while (v > 0n);
    return bytes;
  }
  const tagged = (field, wireType) => varint((field << 3) | wireType);
  const lengthDelimited = (field, bytes) => [...tagged(field, 2), ...varint(bytes.length), ...bytes];
  const varintField = (field, value) => [...tagged(field, 0), ...varint(value)];
  const name = Array.from(new TextEncoder().encode(timeline));
  const setTimeCursorRequest = () => {
    const cursor = [
      ...lengthDelimited(2, lengthDelimited(1, name)),
      ...lengthDelimited(3, varintField(1, frame)),
      ...varintField(5, 1),
    ];
    return new Uint8Array(lengthDelimited(6, cursor));
  };

  // A message's fields as a Map of field number to values (numbers for varints, Uint8Array otherwise), or null
  // where the bytes are not one.
  function fields(bytes) {
    const found = new Map();
    let i = 0;
    const readVarint = () => {
      let value = 0n;
      let shift = 0n;
      for (;;) {
        if (i >= bytes.length) throw new RangeError();
        const byte = bytes[i++];
        value |= BigInt(byte & 0x7f) << shift;
        shift += 7n;
        if (!(byte & 0x80)) return value;
      }
    };
    try {
      while (i < bytes.length) {
        const key = Number(readVarint());
        const field = key >> 3;
        const wireType = key & 7;
        let value;
        if (wireType === 0) value = Number(readVarint());
        else if (wireType === 2) {
          const n = Number(readVarint());
          if (i + n > bytes.length) return null;
          value = bytes.subarray(i, i + n);
          i += n;
        } else if (wireType === 1 || wireType === 5) {
          i += wireType === 1 ? 8 : 4;
          continue;
        } else return null;
        if (!found.has(field)) found.set(field, []);
        found.get(field).push(value);
      }
    } catch (error) {
      return null;
    }
    return found;
  }
  const first = (map, field) => (map && map.has(field) ? map.get(field)[0] : undefined);

  // This timeline's {max, cursor} in a GetStateResponse, or null before the viewer lists it.
  function timelineEntry(bytes) {
    const map = fields(bytes);
    if (map === null) return null;
    const named = first(map, 1);
    const range = first(map, 3);
    if (named instanceof Uint8Array && range instanceof Uint8Array && first(map, 4) instanceof Uint8Array) {
      const label = first(fields(named), 1);
      if (label instanceof Uint8Array && new TextDecoder().decode(label) === timeline) {
        return { max: first(fields(range), 2) ?? 0, cursor: first(fields(first(map, 4)), 1) ?? 0 };
      }
    }
    for (const values of map.values()) {
      for (const value of values) {
        if (value instanceof Uint8Array && value.length > 1) {
          const entry = timelineEntry(value);
          if (entry !== null) return entry;
        }
      }
    }
    return null;
  }

  const RETRY_MS = 250;
  const GIVE_UP_MS = 300000;

  function step(handle, startedAt) {
    if (performance.now() - startedAt > GIVE_UP_MS) return;
    let entry = null;
    try {
      entry = timelineEntry(handle.viewer_state());
    } catch (error) {
      // The viewer answers no state while it starts or paints a frame.
    }
    if (status.moved && entry !== null && entry.cursor === frame && entry.max >= frame) {
      status.settled = true;
      return;
    }
    if (status.moved && entry !== null && entry.cursor === frame) {
      setTimeout(() => step(handle, startedAt), RETRY_MS);
      return;
    }
    status.tries += 1;
    handle
      .viewer_control(setTimeCursorRequest())
      .then(() => {
        status.moved = true;
        status.error = null;
      })
      .catch((error) => {
        status.error = String(error);
      })
      .finally(() => setTimeout(() => step(handle, startedAt), RETRY_MS));
  }

  const ViewerHandle = wasm_bindgen.WebHandle;
  wasm_bindgen.WebHandle = class extends ViewerHandle {
    constructor(options) {
      super(options);
      window.workbenchViewer = this;
    }
    start(canvas) {
      const started = super.start(canvas);
      if (linked) started.then(() => step(this, performance.now()));
      return started;
    }
  };
})();
