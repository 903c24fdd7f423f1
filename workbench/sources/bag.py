"""Recorded machines as a frame source: a ROS 2 bag (a folder with metadata.yaml, or a bare .mcap or .db3 file) or a
ROS 1 .bag file, with per camera a colour image, a registered depth image and their CameraInfo, the hammer's
JointState, and the camera extrinsics from /tf_static (or a camera calibration file). A topic map
(`workbench.ros.topics`) says which topic is which.

Synchronisation, on header stamps: a camera's colour and depth are matched when their stamps agree within 1 ms; the
cameras' captures are paired within `camera_tolerance_s`; the joint angles are interpolated linearly to the first
camera's stamp from the samples on either side. Whatever cannot be paired is skipped and counted (`BagStats`), never
mixed. Frames are numbered 0, 1, ... in the order they are emitted; `Frame.stamp` is the first camera's stamp.

Bad input: what makes a run impossible (no such bag, a bag that cannot be opened, a missing topic, an unknown
encoding or a depth image that does not match its CameraInfo on a topic's first message, camera frames missing from
/tf_static, a bag unreadable part way) raises `BagError` with a message naming the bag, the topic and the message
index; what spoils one message later on (the same problems, a stamp not after its predecessor's on the same topic)
is logged as a warning naming the topic and message index, and the frame is skipped.
"""

from __future__ import annotations

import itertools
import logging
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader

from pipeline.config import ConfigError
from pipeline.frames import Frame
from pipeline.rig import Rig
from workbench.ros import messages as m
from workbench.ros.bagfile import BagError, open_reader
from workbench.ros.topics import TopicMap, load_topic_map, rig_topic_map
from workbench.sources.bag_sync import (
    BagStats,
    Capture,
    Message,
    SkipLog,
    Synchroniser,
    Unusable,
    add_tf_edges,
    camera_frames,
    chain_transforms,
    decode_capture,
    feed,
    rig_disagreements,
)

log = logging.getLogger("workbench.sources.bag")


def _first_message(reader: AnyReader, path: Path, topic: str, conns: list) -> Message:
    try:
        conn, _, raw = next(reader.messages(connections=conns))
        msg = reader.deserialize(raw, conn.msgtype)
        return Message(topic, 0, m.stamp_ns(msg), conn.msgtype, msg)
    except StopIteration:
        raise BagError(f"{path}: topic {topic} has no messages") from None
    except Exception as e:
        raise BagError(f"{path}: {topic} message 0 cannot be read, the bag is corrupt: {e}") from None


def _tf_tree(reader: AnyReader, path: Path, topic: str, conns: list) -> dict[str, dict[str, np.ndarray]]:
    """frame -> neighbour -> T_frame_neighbour, from every message of the static-transform topic."""
    tree: dict[str, dict[str, np.ndarray]] = {}
    try:
        messages = list(reader.messages(connections=conns))
    except Exception as e:
        raise BagError(f"{path}: {topic} cannot be read: {e}") from None
    for i, (conn, _, raw) in enumerate(messages):
        try:
            add_tf_edges(tree, m.decode_tf(reader.deserialize(raw, conn.msgtype)))
        except Exception as e:
            raise BagError(f"{path}: {topic} message {i}: {e}") from None
    return tree


def load_camera_extrinsics(path: Path, cameras: list[str]) -> dict[str, np.ndarray]:
    """camera -> T_aux_cam from a camera calibration file (as `workbench calibrate icp` writes), for every camera."""
    from pipeline.calibration import load_camera_calibration

    try:
        T_aux_cams = load_camera_calibration(Path(path)).T_aux_cams
    except ConfigError as e:
        raise BagError(f"camera calibration {e}") from None
    if missing := [c for c in cameras if c not in T_aux_cams]:
        raise BagError(f"{path}: T_aux_cams has no camera {missing} (it has {sorted(T_aux_cams)})")
    return {c: T_aux_cams[c] for c in cameras}


class BagSource:
    """Frames from a ROS bag, as a `Source` (see the module doc). Checks the bag when made, reads it when iterated.

    `stats` counts the messages read and the frames emitted and skipped by the last pass; `stamp_ns(index)` is a
    frame's exact stamp in nanoseconds (`Frame.stamp` is float seconds), for writing outputs with the input stamps.
    """

    def __init__(
        self,
        path: Path,
        topic_map: TopicMap,
        joint_names: tuple[str, ...],
        camera_calibration: Path | None = None,
        max_frames: int | None = None,
        rig: Rig | None = None,
    ) -> None:
        self.path = Path(path)
        self.rig = rig
        self.disagreements: list[str] = []  # where the bag and the rig disagree (reported, the bag's used)
        self.topic_map = topic_map
        self.joint_names = tuple(topic_map.joint_names or joint_names)
        self.camera_names = list(topic_map.cameras)
        self.max_frames = max_frames
        self.name = f"bag {self.path}"
        self.stats = BagStats()
        self._stamps: dict[int, int] = {}
        reader = open_reader(self.path)
        try:
            self.is_ros1 = not reader.is2
            self._find_topics(reader)
            optical_frames = self._check_first_messages(reader)
            self.T_aux_cams = self._extrinsics(reader, optical_frames, camera_calibration)
            self._compare_with_rig(reader)
        finally:
            reader.close()

    # -- checks made once, before the run

    def _resolve(self, reader: AnyReader, topic: str, role: str, allowed: tuple[str, ...], fallback: str = "") -> str:
        """The topic as found in the bag (or its image_transport `fallback` sub-topic), of an `allowed` type."""
        topics = reader.topics
        if topic not in topics and fallback and f"{topic}/{fallback}" in topics:
            log.info("%s: %s not in the bag, reading %s/%s", self.path, topic, topic, fallback)
            topic = f"{topic}/{fallback}"
        if topic not in topics:
            have = ", ".join(f"{t} ({i.msgtype})" for t, i in sorted(topics.items())) or "no topics"
            raise BagError(f"{self.path}: topic {topic} ({role}) is not in the bag; the bag has: {have}")
        msgtype = topics[topic].msgtype
        if msgtype not in allowed:
            raise BagError(f"{self.path}: topic {topic} ({role}) is {msgtype}, expected {' or '.join(allowed)}")
        if topics[topic].msgcount == 0:
            raise BagError(f"{self.path}: topic {topic} ({role}) has no messages")
        return topic

    def _find_topics(self, reader: AnyReader) -> None:
        """`roles`: bag topic -> (camera, "colour" | "depth" | "info") or ("", "joints"); `camera_topics` per camera."""
        self.roles: dict[str, tuple[str, str]] = {}
        self.camera_topics: dict[str, tuple[str, str, str]] = {}
        for camera, topics in self.topic_map.cameras.items():
            colour = self._resolve(reader, topics.colour, f"{camera} colour", m.IMAGE_TYPES, "compressed")
            depth = self._resolve(reader, topics.depth, f"{camera} depth", m.IMAGE_TYPES, "compressedDepth")
            info = self._resolve(reader, topics.camera_info, f"{camera} camera info", (m.CAMERA_INFO,))
            self.camera_topics[camera] = (colour, depth, info)
            for topic, kind in ((colour, "colour"), (depth, "depth"), (info, "info")):
                if topic in self.roles:
                    raise BagError(f"{self.path}: topic {topic} is mapped twice (as {camera} {kind} too)")
                self.roles[topic] = (camera, kind)
        joints = self._resolve(reader, self.topic_map.joint_states, "joint states", (m.JOINT_STATE,))
        self.roles[joints] = ("", "joints")
        visited = reader.topics.get(self.topic_map.pose_visited)
        if visited is not None and visited.msgtype == m.POSE_STAMPED and visited.msgcount > 0:
            self.roles[self.topic_map.pose_visited] = ("", "visited")  # optional: the controller's reports

    def _check_first_messages(self, reader: AnyReader) -> dict[str, str]:
        """Decode every topic's first message: a problem there is a problem with every message, and the run stops.
        Returns each camera's optical frame (its colour image's header frame)."""
        first = {
            topic: _first_message(reader, self.path, topic, [c for c in reader.connections if c.topic == topic])
            for topic in self.roles
        }
        frames = {}
        for camera, (colour, depth, info) in self.camera_topics.items():
            try:
                decode_capture(Capture(camera, first[colour], first[depth], first[info]))
            except Unusable as e:
                raise BagError(f"{self.path}: {e.detail}") from None
            frames[camera] = m.frame_id(first[colour].msg)
            if (depth_frame := m.frame_id(first[depth].msg)) != frames[camera]:
                log.warning(
                    "%s: %s is in frame %r, %s in %r: the depth must be registered to the colour image",
                    *(self.path, depth, depth_frame, colour, frames[camera]),
                )
        joints = first[self.topic_map.joint_states]
        try:
            m.decode_joint_positions(joints.msg, self.joint_names)
        except m.MessageError as e:
            raise BagError(f"{self.path}: {joints.where}: {e} (set joint_names in the topic map)") from None
        return frames

    def _extrinsics(
        self, reader: AnyReader, optical_frames: dict[str, str], camera_calibration: Path | None
    ) -> dict[str, np.ndarray]:
        """camera -> T_aux_cam, from the calibration file if given, else chained through the static transforms, else
        the rig's."""
        tm = self.topic_map
        if camera_calibration is not None:
            return load_camera_extrinsics(camera_calibration, self.camera_names)
        if tm.tf_static not in reader.topics:
            rig_poses = self._rig_extrinsics()
            if rig_poses is not None:
                log.info("%s: no %s in the bag: the rig's camera extrinsics are used", self.path, tm.tf_static)
                return rig_poses
            raise BagError(
                f"{self.path}: no {tm.tf_static} in the bag for the camera extrinsics; give a camera calibration file"
            )
        tree = _tf_tree(reader, self.path, tm.tf_static, [c for c in reader.connections if c.topic == tm.tf_static])
        T_aux_cams = {}
        for camera, frame in optical_frames.items():
            T = chain_transforms(tree, tm.aux_frame, frame)
            if T is None:
                raise BagError(
                    f"{self.path}: {tm.tf_static} does not connect the aux frame {tm.aux_frame!r} to {camera}'s "
                    f"frame {frame!r} (the header frame of {self.camera_topics[camera][0]}); its frames: "
                    f"{sorted(tree)}. Set aux_frame in the topic map or give a camera calibration file"
                )
            T_aux_cams[camera] = T
        return T_aux_cams

    def _rig_extrinsics(self) -> dict[str, np.ndarray] | None:
        """The rig's T_aux_cam of every camera, None where it lacks a camera or its pose."""
        if self.rig is None:
            return None
        try:
            specs = [self.rig.camera(name) for name in self.camera_names]
        except KeyError:
            return None
        if any(s.T_aux_cam is None for s in specs):
            return None
        return {s.name: np.asarray(s.T_aux_cam, np.float64) for s in specs}

    def _compare_with_rig(self, reader: AnyReader) -> None:
        """Report (log and `disagreements`) where the bag's extrinsics or CameraInfo differ from the rig's by more
        than a survey's error; the bag's are used."""
        if self.rig is None:
            return
        for name in self.camera_names:
            info_topic = self.camera_topics[name][2]
            first = _first_message(
                reader, self.path, info_topic, [c for c in reader.connections if c.topic == info_topic]
            )
            intrinsics = m.decode_camera_info(first.msg)
            for message in rig_disagreements(self.rig, name, self.T_aux_cams[name], intrinsics, "bag"):
                self._disagree(message)

    def _disagree(self, message: str) -> None:
        self.disagreements.append(message)
        log.warning("%s: %s (the bag's is used)", self.path, message)

    # -- reading

    def stamp_ns(self, frame_index: int) -> int:
        """The exact stamp of an emitted frame [ns] (the first camera's header stamp)."""
        return self._stamps[frame_index]

    def summary_lines(self) -> list[str]:
        return self.stats.lines() + [f"the bag and the rig disagree: {d}" for d in self.disagreements]

    def __iter__(self) -> Iterator[Frame]:
        frames = self._frames()
        try:
            yield from itertools.islice(frames, self.max_frames)
        finally:
            frames.close()  # closes the reader now, not when the generator is collected

    def _frames(self) -> Iterator[Frame]:
        """One pass over the bag: messages in, synchronised frames out; the statistics start afresh."""
        self.stats = BagStats()
        self._visited: deque[tuple[int, np.ndarray]] = deque()  # (stamp, position) read, not handed over yet
        self._skip = SkipLog(self.stats, str(self.path), log)
        tm = self.topic_map
        sync = Synchroniser(
            self.camera_names, round(tm.camera_tolerance_s * 1e9), round(tm.joint_max_gap_s * 1e9), self._skip
        )
        last_stamp: dict[str, int] = {}  # topic -> the stamp of its last message kept
        reader = open_reader(self.path)
        try:
            for conn, raw in self._read(reader):
                self._feed(sync, reader, conn, raw, last_stamp)
                for captures, q in sync.ready():
                    if (frame := self._frame(captures, q)) is not None:
                        yield frame
            for captures, q in sync.ready(end=True):
                if (frame := self._frame(captures, q)) is not None:
                    yield frame
            sync.give_up()
        finally:
            reader.close()

    def _read(self, reader: AnyReader) -> Iterator[tuple[Any, bytes]]:
        """The mapped topics' raw messages in bag order; BagError where the bag stops being readable."""
        # Connections belong to their reader: those of this one, for the mapped topics.
        messages = reader.messages(connections=[c for c in reader.connections if c.topic in self.roles])
        last = "before the first message"
        while True:
            try:
                conn, _, raw = next(messages)
            except StopIteration:
                return
            except Exception as e:
                raise BagError(
                    f"{self.path}: unreadable after {sum(self.stats.messages.values())} messages "
                    f"(the last read: {last}), truncated or corrupt: {type(e).__name__}: {e}"
                ) from None
            last = f"{conn.topic} message {self.stats.messages[conn.topic]}"
            yield conn, raw

    def _feed(self, sync: Synchroniser, reader: AnyReader, conn: Any, raw: bytes, last_stamp: dict[str, int]) -> None:
        """Deserialise one message, drop it if its stamp does not increase on its topic, hand it to `sync`."""
        topic = conn.topic
        index = self.stats.messages[topic]
        self.stats.messages[topic] += 1
        try:
            msg = reader.deserialize(raw, conn.msgtype)
            message = Message(topic, index, m.stamp_ns(msg), conn.msgtype, msg)
        except Exception as e:
            self._skip(f"{topic}: message undecodable", f"{topic} message {index}: {e}")
            return
        camera, kind = self.roles[topic]
        if kind == "visited":
            base = self.rig.machine_description().base_frame if self.rig is not None else m.frame_id(msg)
            try:
                if m.frame_id(msg) != base:
                    raise m.MessageError(f"frame {m.frame_id(msg)!r}, expected the base frame {base!r}")
                self._visited.append((message.stamp, m.decode_position(msg)))
            except m.MessageError as e:
                self._skip(f"{topic}: visited pose unusable", f"{message.where}: {e}")
            return
        feed(sync, message, camera, kind, self.joint_names, last_stamp, self._skip)

    def take_visited(self, frame: Frame) -> list[np.ndarray]:
        """The controller's visited poses (the topic map's `pose_visited`, base frame) stamped up to `frame`'s stamp
        and not handed over yet, oldest first."""
        stamp = self.stamp_ns(frame.index)
        out = []
        while self._visited and self._visited[0][0] <= stamp:
            out.append(self._visited.popleft()[1])
        return out

    def _frame(self, captures: tuple[Capture, ...], q: np.ndarray) -> Frame | None:
        """The synchronised set decoded into the next Frame; None (warned, counted) where a message is unusable."""
        try:
            cameras = camera_frames(captures, self.T_aux_cams)
        except Unusable as e:
            self._skip(e.reason, e.detail)
            return None
        index = self.stats.frames
        self.stats.frames += 1
        self._stamps[index] = captures[0].stamp
        return Frame(index=index, stamp=captures[0].stamp / 1e9, cameras=cameras, q=q)


def open_bag_source(
    path: Path,
    rig: Rig,
    topic_map: Path | TopicMap | None = None,
    camera_calibration: Path | None = None,
    max_frames: int | None = None,
) -> BagSource:
    """The bag at `path`, recorded on `rig`, as a frame source, checked (BagError if it cannot be used).

    Args:
        path: ROS 2 bag folder, .mcap or .db3 file, or ROS 1 .bag file.
        rig: the rig the bag was recorded on: its cameras, topics, machine (whose joint names the JointState must
            carry) and the extrinsics and intrinsics it gives, which the bag's are checked against.
        topic_map: topic map file (or object) over the rig's topics.
        camera_calibration: camera calibration file (T_aux_cams) to use instead of the bag's /tf_static.
        max_frames: stop after this many frames (default: all).
    """
    if not isinstance(topic_map, TopicMap):
        base = rig_topic_map(rig)
        topic_map = load_topic_map(topic_map, base) if topic_map is not None else base
    try:
        joint_names = rig.machine_description().joint_names
    except ConfigError as e:
        raise BagError(str(e)) from None
    return BagSource(Path(path), topic_map, tuple(joint_names), camera_calibration, max_frames, rig)
