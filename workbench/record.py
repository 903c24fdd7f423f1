"""`workbench record`: frames (a simulator scenario rendered once, or a recording or bag converted) saved as the
workbench's own recording folder or as a ROS bag a driver would have written (per camera colour, depth and
CameraInfo, the JointState and /tf_static).

Ctrl-C (SIGINT) or SIGTERM stops a recording after the frame in hand (`StopRecording`) and keeps what it holds: a
bag is closed (its index and summary written) and moved into place, a folder holds each frame written whole
already, so either has every frame completed before the signal. The command then prints what it wrote, as at the
end of its source, and exits with 128 + the signal's number (130 for SIGINT, 143 for SIGTERM), as a shell reports a
command a signal ended: a script can tell a recording cut short from a complete one. A second signal while the
source makes a frame gives that frame up at once; one while a frame is written waits for it (half a frame in a bag
would leave it unreadable).
"""

from __future__ import annotations

import dataclasses
import signal
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from pipeline.frames import Frame
from pipeline.geometry import invert
from pipeline.rig import Rig
from workbench.processes import HandlesStopSignals
from workbench.ros import messages as m
from workbench.ros.bagfile import BagWriter, is_bag_path
from workbench.ros.topics import R_LINK_OPTICAL, TopicMap, rig_topic_map, zed_frames, zed_topics
from workbench.sources import Source, SourceArgs


def write_frame_messages(
    writer: BagWriter,
    frame: Frame,
    topic_map: TopicMap,
    joint_names: tuple[str, ...],
    stamp_ns: int,
    colour: str = "jpeg",
    depth: str = "16UC1",
    jpeg_quality: int = 90,
    latency_ns: int = 20_000_000,
) -> None:
    """Write one frame as a driver would publish it: per camera colour, depth and CameraInfo, then the JointState.

    Colour "jpeg" goes to `<colour topic>/compressed` (CompressedImage), "raw" to the colour topic (rgb8); depth is
    "16UC1" (millimetres) or "32FC1" (metres, lossless). Images are logged `latency_ns` after their stamp, the joint
    state 1 ms after it, as a recorder receives them.
    """
    f = writer.factory
    for cam in frame.cameras:
        topics = topic_map.cameras[cam.name]
        _, optical = zed_frames(cam.name)
        h, w = cam.shape
        t_log = stamp_ns + latency_ns
        writer.write(topics.camera_info, m.CAMERA_INFO, t_log, f.camera_info(stamp_ns, optical, cam.K, h, w))
        if colour == "jpeg":
            data = m.encode_jpeg(cam.rgb, jpeg_quality)
            msg = f.compressed_image(stamp_ns, optical, data, "rgb8; jpeg compressed bgr8")
            writer.write(f"{topics.colour}/compressed", m.COMPRESSED_IMAGE, t_log, msg)
        elif colour == "raw":
            writer.write(topics.colour, m.IMAGE, t_log, f.image(stamp_ns, optical, cam.rgb, "rgb8"))
        else:
            raise ValueError(f"colour: {colour!r}, expected jpeg or raw")
        if depth == "16UC1":
            msg = f.image(stamp_ns, optical, m.metres_to_millimetres(cam.depth_m), "16UC1")
        elif depth == "32FC1":
            msg = f.image(stamp_ns, optical, np.nan_to_num(cam.depth_m, nan=0.0), "32FC1")
        else:
            raise ValueError(f"depth: {depth!r}, expected 16UC1 or 32FC1")
        writer.write(topics.depth, m.IMAGE, t_log, msg)
    writer.write(
        topic_map.joint_states, m.JOINT_STATE, stamp_ns + 1_000_000, f.joint_state(stamp_ns, joint_names, frame.q)
    )


def write_tf_static(writer: BagWriter, frame: Frame, topic_map: TopicMap, stamp_ns: int) -> None:
    """aux -> <cam>_camera_link -> <cam>_left_camera_frame_optical for every camera, as the ZED wrapper's tree."""
    T_link_optical = np.eye(4)
    T_link_optical[:3, :3] = R_LINK_OPTICAL
    T_link_optical[1, 3] = 0.06  # the left lens, half the 12 cm baseline to the link's left (+y)
    edges = []
    for cam in frame.cameras:
        link, optical = zed_frames(cam.name)
        edges += [(topic_map.aux_frame, link, cam.T_aux_cam @ invert(T_link_optical)), (link, optical, T_link_optical)]
    writer.write(topic_map.tf_static, m.TF_MESSAGE, stamp_ns, writer.factory.tf_message(stamp_ns, edges), latched=True)


class StopRecording(HandlesStopSignals):
    """While in the block, the first SIGINT or SIGTERM (`signum`) asks for the recording to stop after the frame in
    hand (`frames`) and a live source to stop receiving (its `stop()`); a later one raises KeyboardInterrupt, unless
    a frame is being written. Only on the main thread (where Python delivers signals)."""

    def __init__(self, source: object) -> None:
        self.signum: int | None = None
        self._writing = False
        self._stop_source = getattr(source, "stop", None)

    def frames(self, source: Iterable[Frame]) -> Iterator[Frame]:
        """The frames of `source` until it ends or a signal asks to stop. The consumer writes each before it asks
        for the next: a second signal meanwhile is ignored (the recording stops after that frame anyway), one while
        the source makes a frame ends them there."""
        frames = iter(source)
        while True:
            try:
                self._writing = False
                if self.signum is not None:
                    return
                frame = next(frames)
                self._writing = True
            except StopIteration:
                return
            except KeyboardInterrupt:
                if self.signum is None:  # not ours: no handler was installed (off the main thread)
                    raise
                return
            yield frame

    def _handle(self, signum: int, _frame: object) -> None:
        if self.signum is not None:
            if not self._writing:
                raise KeyboardInterrupt
            return
        self.signum = signum
        print(f"{signal.Signals(signum).name}: stopping after the frame in hand", flush=True)
        if self._stop_source is not None:
            self._stop_source()


def record_bag(
    source: Source,
    out: Path,
    rig: Rig,
    colour: str = "jpeg",
    depth: str = "16UC1",
    jpeg_quality: int = 90,
    storage: str = "mcap",
    stop: StopRecording | None = None,
) -> tuple[Path, int]:
    """Write a source's frames as a bag with the rig's topics (`rig_topic_map`), the JointState named by its machine.

    `out`: NAME.bag (ROS 1), NAME.mcap (one-file ROS 2) or a folder (ROS 2). Stamps are those a `BagSink` writes
    for the source (a bag's own; the simulator's t = 0 at `SIM_STAMP_ORIGIN_NS`); /tf_static carries the first
    frame's extrinsics. The bag is written under a temporary name and appears at `out` only when complete, or when
    `stop` ends it early (the frames written till then); an error removes it. Returns the bag and the number of
    frames written."""
    from workbench.sinks.bag import output_stamps

    writer = BagWriter(out, storage)  # first: an existing `out` fails before any frame is made
    stamps = output_stamps(source)
    rig_topics = rig_topic_map(rig)
    joint_names = tuple(rig.machine_description().joint_names)
    written = 0
    try:
        for frame in source if stop is None else stop.frames(source):
            stamp = stamps(frame)
            if written == 0:
                cameras = {c.name: rig_topics.cameras.get(c.name) or zed_topics(c.name) for c in frame.cameras}
                topic_map = dataclasses.replace(rig_topics, cameras=cameras)
                write_tf_static(writer, frame, topic_map, stamp)
            write_frame_messages(writer, frame, topic_map, joint_names, stamp, colour, depth, jpeg_quality)
            written += 1
    except BaseException:
        writer.abort()
        raise
    return writer.close(), written


def record_folder(source: Source, out: Path, stop: StopRecording | None = None) -> int:
    """Write a source's frames into the workbench's own recording folder (every field of each frame, the simulator's
    ground truth included; `workbench.sources.recording`), until `stop` ends it if given. Returns the number of
    frames written."""
    from workbench.sources.recording import RecordingWriter

    writer = RecordingWriter(out, {"source": source.name})
    written = 0
    for frame in source if stop is None else stop.frames(source):
        writer.write(frame)
        written += 1
    return written


def record_source(source: Source, out: Path, rig: Rig, bag: bool, colour: str, depth: str) -> int:
    """The source's frames to a bag (`bag`, or `out` named as one) or a recording folder, and what was written
    printed; 0, or 128 + the number of the signal that stopped it (the module's docstring)."""
    with StopRecording(source) as stop:
        print(f"writing the frames of {source.name} to {out} (Ctrl-C stops after the frame in hand)", flush=True)
        if bag or is_bag_path(out):
            path, written = record_bag(source, out, rig, colour, depth, stop=stop)
            where = f"the bag {path}"
        else:
            written = record_folder(source, out, stop)
            where = str(out)
    for line in getattr(source, "summary_lines", list)():  # what a source skipped (a damaged recording, a bag's)
        print(line)
    print(f"wrote {written} frames of {source.name} to {where}")
    if stop.signum is None:
        return 0
    print(f"{signal.Signals(stop.signum).name}: stopped early; it holds every frame completed before the signal")
    return 128 + stop.signum


def record(source_args: SourceArgs, out: Path, rig: Rig, bag: bool, colour: str, depth: str) -> int:
    """`workbench record` (see its --help): the source's frames to a bag or a recording folder (`record_source`)."""
    try:
        source = source_args.open(rig, truth_depth_maps=True)
    except KeyboardInterrupt:  # before anything was written: nothing to keep
        print("SIGINT: stopped before the first frame, nothing written")
        return 128 + signal.SIGINT
    return record_source(source, out, rig, bag, colour, depth)
