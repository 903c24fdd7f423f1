"""ROS bags in and out: recorded machines as a frame source, the two outputs as ROS messages, the simulator as a bag.

Reading (`open_bag_source`): a ROS 2 bag (a folder with metadata.yaml, or a bare .mcap or .db3 file) or a ROS 1
.bag file, with per camera a colour image, a registered depth image and their CameraInfo, the hammer's JointState,
and the camera extrinsics from /tf_static (or a camera calibration file). A topic map (YAML or TOML) says which topic
is which; left out, it is the ZED ROS 2 wrapper's names for two cameras named left and right:

    cameras:                # in the pipeline's order (the paper's left camera first)
      left:
        colour: /left/zed_node/rgb/image_rect_color        # Image or CompressedImage; <topic>/compressed is tried
        depth: /left/zed_node/depth/depth_registered       # Image (32FC1 m, 16UC1 mm) or CompressedImage
        camera_info: /left/zed_node/rgb/camera_info        #   (<topic>/compressedDepth is tried)
      right: {...}          # a camera given without topics gets the wrapper's names under /<name>/zed_node/
    joint_states: /joint_states
    joint_names: [...]      # default: the machine description's four joints
    tf_static: /tf_static
    aux_frame: aux          # the frame the cameras' extrinsics are expressed in
    camera_tolerance_s: 0.02    # the cameras' captures are paired when their stamps are this close
    joint_max_gap_s: 0.25       # the joint state is interpolated between samples at most this far apart

Synchronisation, on header stamps: a camera's colour and depth are matched when their stamps agree within 1 ms; the
cameras' captures are paired within `camera_tolerance_s`; the joint angles are interpolated linearly to the first
camera's stamp from the samples on either side. Whatever cannot be paired is skipped and counted (`BagStats`), never
mixed. Frames are numbered 0, 1, ... in the order they are emitted; `Frame.stamp` is the first camera's stamp.

Bad input: what makes a run impossible (no such bag, a bag that cannot be opened, a missing topic, an unknown
encoding or a depth image that does not match its CameraInfo on a topic's first message, camera frames missing from
/tf_static, a bag unreadable part way) raises `BagError` with a message naming the bag, the topic and the message
index; what spoils one message later on (the same problems, a stamp not after its predecessor's on the same topic)
is logged as a warning naming the topic and message index, and the frame is skipped.

Writing: `BagSink` writes each step's ranked poses (geometry_msgs/PoseArray, best first) and robot-free cloud
(sensor_msgs/PointCloud2, float32 x y z) in the robot base frame, stamped with the input frame's stamp;
`record_bag` writes a simulated sequence with the topics of the default topic map. Where a bag is written:
`NAME.bag` is a ROS 1 bag, `NAME.mcap` (MCAP, zstd chunks) or `NAME.db3` (sqlite3) a single-file ROS 2 bag, any
other path a ROS 2 bag folder (metadata.yaml + MCAP). Bags are written under a temporary name and moved into place
when closed.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import shutil
import tempfile
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin

from pipeline.config import ConfigError, read_mapping
from pipeline.frames import CameraFrame, Frame, Result
from pipeline.geometry import invert, transform_points
from workbench import bag_messages as m
from workbench.bag_sync import BagStats, Capture, Message, Synchroniser

log = logging.getLogger("workbench.bags")

MAX_WARNINGS_PER_REASON = 10  # further warnings of the same kind are counted, not logged
SIM_STAMP_ORIGIN_NS = 1_700_000_000 * 1_000_000_000  # the simulator's t = 0 in a recorded bag (ROS time 0 is "unset")
POSES_TOPIC = "/workbench/poses"
CLOUD_TOPIC = "/workbench/cloud_robot_free"


class BagError(Exception):
    """A bag (or topic map) the workbench cannot use: the message names the bag, the topic and the message index.

    The CLI prints it without a traceback and exits non-zero."""


# ---------------------------------------------------------------------------------------------------------------
# The topic map


@dataclass(frozen=True)
class CameraTopics:
    colour: str
    depth: str
    camera_info: str

    @staticmethod
    def zed(camera: str) -> CameraTopics:
        """The ZED ROS 2 wrapper's topics for a camera launched with camera_name `camera`."""
        node = f"/{camera}/zed_node"
        return CameraTopics(f"{node}/rgb/image_rect_color", f"{node}/depth/depth_registered", f"{node}/rgb/camera_info")


@dataclass(frozen=True)
class TopicMap:
    """Which bag topic is which (see the module doc for the file format)."""

    cameras: dict[str, CameraTopics] = field(
        default_factory=lambda: {name: CameraTopics.zed(name) for name in ("left", "right")}
    )
    joint_states: str = "/joint_states"
    joint_names: tuple[str, ...] | None = None  # None: the machine description's
    tf_static: str = "/tf_static"
    aux_frame: str = "aux"
    camera_tolerance_s: float = 0.02
    joint_max_gap_s: float = 0.25


_TOPIC_MAP_KEYS = {"cameras", "joint_states", "joint_names", "tf_static", "aux_frame"}
_TOPIC_MAP_KEYS |= {"camera_tolerance_s", "joint_max_gap_s"}
_CAMERA_KEYS = {"colour", "depth", "camera_info"}


def load_topic_map(path: Path) -> TopicMap:
    """A topic map file (YAML or TOML); keys left out keep the ZED defaults. Raises BagError naming the key."""
    try:
        data = read_mapping(Path(path))
    except ConfigError as e:
        raise BagError(f"topic map {e}") from None
    return topic_map_from_dict(data, str(path))


def topic_map_from_dict(data: dict[str, Any], where: str = "topic map") -> TopicMap:
    if unknown := set(data) - _TOPIC_MAP_KEYS:
        raise BagError(f"{where}: unknown keys {sorted(unknown)} (known: {sorted(_TOPIC_MAP_KEYS)})")
    kwargs: dict[str, Any] = {}
    if "cameras" in data:
        cameras = data["cameras"]
        if not isinstance(cameras, dict) or not cameras:
            raise BagError(f"{where}: cameras must map camera names to their topics")
        kwargs["cameras"] = {}
        for name, topics in cameras.items():
            topics = topics or {}
            if not isinstance(topics, dict) or (unknown := set(topics) - _CAMERA_KEYS):
                raise BagError(f"{where}: cameras.{name}: expected keys among {sorted(_CAMERA_KEYS)}")
            default = CameraTopics.zed(str(name))
            kwargs["cameras"][str(name)] = CameraTopics(
                **{k: str(topics.get(k, getattr(default, k))) for k in ("colour", "depth", "camera_info")}
            )
    for key in ("joint_states", "tf_static", "aux_frame"):
        if key in data:
            kwargs[key] = str(data[key])
    if "joint_names" in data:
        names = data["joint_names"]
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise BagError(f"{where}: joint_names must be a list of joint names")
        kwargs["joint_names"] = tuple(names)
    for key in ("camera_tolerance_s", "joint_max_gap_s"):
        if key in data:
            value = data[key]
            if not isinstance(value, int | float) or value < 0:
                raise BagError(f"{where}: {key} must be a non-negative number of seconds, got {value!r}")
            kwargs[key] = float(value)
    return TopicMap(**kwargs)


# ---------------------------------------------------------------------------------------------------------------
# Opening bags


def _open_reader(path: Path) -> AnyReader:
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    try:
        reader = AnyReader([path], default_typestore=m.typestore(ros1=False))
        reader.open()
    except Exception as e:  # rosbags raises many types for damaged files: all mean the same to the user
        raise BagError(
            f"{path}: cannot be opened as a ROS bag (truncated, corrupt or not a bag?): {type(e).__name__}: {e}. "
            + _repair_hint(path)
        ) from None
    return reader


def _repair_hint(path: Path) -> str:
    """How a bag whose recording was cut off (no index or summary at its end) can be repaired."""
    if path.suffix == ".bag":
        return "A ROS 1 bag cut off while recording can be repaired with `rosbag reindex`"
    if path.suffix == ".mcap" or (path.is_dir() and any(path.glob("*.mcap"))):
        return "An MCAP file cut off while recording can be repaired with `mcap recover`"
    return "A ROS 2 bag cut off while recording can be repaired with `ros2 bag reindex`"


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
            edges = m.decode_tf(reader.deserialize(raw, conn.msgtype))
        except Exception as e:
            raise BagError(f"{path}: {topic} message {i}: {e}") from None
        for parent, child, T in edges:
            tree.setdefault(parent, {})[child] = T
            tree.setdefault(child, {})[parent] = invert(T)
    return tree


def _chain(tree: dict[str, dict[str, np.ndarray]], root: str, target: str) -> np.ndarray | None:
    """T_root_target through the tree (breadth first), None when they are not connected."""
    if root == target:
        return np.eye(4)
    seen, frontier = {root: np.eye(4)}, deque([root])
    while frontier:
        frame = frontier.popleft()
        for neighbour, T in tree.get(frame, {}).items():
            if neighbour not in seen:
                seen[neighbour] = seen[frame] @ T
                if neighbour == target:
                    return seen[neighbour]
                frontier.append(neighbour)
    return None


def _camera_calibration(path: Path, cameras: list[str]) -> dict[str, np.ndarray]:
    """camera -> T_aux_cam from a camera calibration file (as `workbench calibrate icp` writes), for every camera."""
    from pipeline.calibration import load_camera_calibration

    try:
        T_aux_cams = load_camera_calibration(Path(path)).T_aux_cams
    except ConfigError as e:
        raise BagError(f"camera calibration {e}") from None
    if missing := [c for c in cameras if c not in T_aux_cams]:
        raise BagError(f"{path}: T_aux_cams has no camera {missing} (it has {sorted(T_aux_cams)})")
    return {c: T_aux_cams[c] for c in cameras}


# ---------------------------------------------------------------------------------------------------------------
# The source


class _Unusable(Exception):
    """A message the frame cannot be made from: `reason` counts it, `detail` names the topic and message index."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason, self.detail = reason, detail


def _decode_capture(capture: Capture) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb, depth_m, K) of one camera's capture, checked against its CameraInfo; _Unusable otherwise."""
    try:
        intrinsics = m.decode_camera_info(capture.info.msg)
    except m.MessageError as e:
        raise _Unusable(f"{capture.info.topic}: camera info unusable", f"{capture.info.where}: {e}") from None
    images = []
    for message, decode in ((capture.colour, m.decode_colour), (capture.depth, m.decode_depth)):
        try:
            image = decode(message.msg, message.msgtype)
        except m.MessageError as e:
            raise _Unusable(f"{message.topic}: image undecodable", f"{message.where}: {e}") from None
        if image.shape[:2] != (intrinsics.height, intrinsics.width):
            h, w = image.shape[:2]
            size = f"image is {w}x{h} but its CameraInfo says {intrinsics.width}x{intrinsics.height}"
            raise _Unusable(f"{message.topic}: image size does not match the camera info", f"{message.where}: {size}")
        images.append(image)
    return images[0], images[1], intrinsics.K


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
    ) -> None:
        self.path = Path(path)
        self.topic_map = topic_map
        self.joint_names = tuple(topic_map.joint_names or joint_names)
        self.camera_names = list(topic_map.cameras)
        self.max_frames = max_frames
        self.name = f"bag {self.path}"
        self.stats = BagStats()
        self._stamps: dict[int, int] = {}
        self._warned: Counter[str] = Counter()
        reader = _open_reader(self.path)
        try:
            self.is_ros1 = not reader.is2
            self._find_topics(reader)
            optical_frames = self._check_first_messages(reader)
            self.T_aux_cams = self._extrinsics(reader, optical_frames, camera_calibration)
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
                _decode_capture(Capture(camera, first[colour], first[depth], first[info]))
            except _Unusable as e:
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
        """camera -> T_aux_cam, from the calibration file if given, else chained through the static transforms."""
        tm = self.topic_map
        if camera_calibration is not None:
            return _camera_calibration(camera_calibration, self.camera_names)
        if tm.tf_static not in reader.topics:
            raise BagError(
                f"{self.path}: no {tm.tf_static} in the bag for the camera extrinsics; give a camera calibration file"
            )
        tree = _tf_tree(reader, self.path, tm.tf_static, [c for c in reader.connections if c.topic == tm.tf_static])
        T_aux_cams = {}
        for camera, frame in optical_frames.items():
            T = _chain(tree, tm.aux_frame, frame)
            if T is None:
                raise BagError(
                    f"{self.path}: {tm.tf_static} does not connect the aux frame {tm.aux_frame!r} to {camera}'s "
                    f"frame {frame!r} (the header frame of {self.camera_topics[camera][0]}); its frames: "
                    f"{sorted(tree)}. Set aux_frame in the topic map or give a camera calibration file"
                )
            T_aux_cams[camera] = T
        return T_aux_cams

    # -- reading

    def stamp_ns(self, frame_index: int) -> int:
        """The exact stamp of an emitted frame [ns] (the first camera's header stamp)."""
        return self._stamps[frame_index]

    def summary_lines(self) -> list[str]:
        return self.stats.lines()

    def _skip(self, reason: str, detail: str) -> None:
        """Count a skipped message or frame under `reason`; the first few of each reason are logged."""
        self.stats.skipped[reason] += 1
        self._warned[reason] += 1
        if self._warned[reason] <= MAX_WARNINGS_PER_REASON:
            log.warning("%s: skipped %s: %s", self.path, reason, detail)
        if self._warned[reason] == MAX_WARNINGS_PER_REASON:
            log.warning("%s: further '%s' are counted, not logged", self.path, reason)

    def __iter__(self) -> Iterator[Frame]:
        frames = self._frames()
        try:
            yield from itertools.islice(frames, self.max_frames)
        finally:
            frames.close()  # closes the reader now, not when the generator is collected

    def _frames(self) -> Iterator[Frame]:
        """One pass over the bag: messages in, synchronised frames out; the statistics start afresh."""
        self.stats = BagStats()
        self._warned.clear()
        tm = self.topic_map
        sync = Synchroniser(
            self.camera_names, round(tm.camera_tolerance_s * 1e9), round(tm.joint_max_gap_s * 1e9), self._skip
        )
        last_stamp: dict[str, int] = {}  # topic -> the stamp of its last message kept
        reader = _open_reader(self.path)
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
        if topic in last_stamp and message.stamp <= last_stamp[topic]:
            previous = f"the previous message's stamp is {last_stamp[topic] / 1e9:.6f} s"
            self._skip(
                f"{topic}: stamp not after the previous message's (non-monotonic)", f"{message.where}: {previous}"
            )
            return
        last_stamp[topic] = message.stamp
        camera, kind = self.roles[topic]
        if kind == "joints":
            try:
                sync.add_joints(message.stamp, m.decode_joint_positions(msg, self.joint_names))
            except m.MessageError as e:
                self._skip(f"{topic}: joint state unusable", f"{message.where}: {e}")
        elif kind == "info":
            sync.add_info(camera, message)
        else:
            sync.add_image(camera, kind, message)

    def _frame(self, captures: tuple[Capture, ...], q: np.ndarray) -> Frame | None:
        """The synchronised set decoded into the next Frame; None (warned, counted) where a message is unusable."""
        cameras = []
        for capture in captures:
            try:
                rgb, depth, K = _decode_capture(capture)
            except _Unusable as e:
                self._skip(e.reason, e.detail)
                return None
            T = self.T_aux_cams[capture.camera]
            cameras.append(CameraFrame(capture.camera, rgb, depth, K, T, capture.stamp / 1e9))
        index = self.stats.frames
        self.stats.frames += 1
        self._stamps[index] = captures[0].stamp
        return Frame(index=index, stamp=captures[0].stamp / 1e9, cameras=tuple(cameras), q=q)


def open_bag_source(
    path: Path,
    topic_map: Path | TopicMap | None = None,
    machine: Path | None = None,
    camera_calibration: Path | None = None,
    max_frames: int | None = None,
) -> BagSource:
    """The bag at `path` as a frame source, checked (BagError if it cannot be used).

    Args:
        path: ROS 2 bag folder, .mcap or .db3 file, or ROS 1 .bag file.
        topic_map: topic map file (or object); default: the ZED ROS 2 wrapper's topics for cameras left and right.
        machine: machine description whose joint names the JointState must carry; default: the simulated excavator.
        camera_calibration: camera calibration file (T_aux_cams) to use instead of the bag's /tf_static.
        max_frames: stop after this many frames (default: all).
    """
    from pipeline.config import load_machine
    from workbench.sim.source import DEFAULT_MACHINE

    if not isinstance(topic_map, TopicMap):
        topic_map = load_topic_map(topic_map) if topic_map is not None else TopicMap()
    try:
        joint_names = load_machine(machine or DEFAULT_MACHINE).joint_names
    except ConfigError as e:
        raise BagError(str(e)) from None
    return BagSource(Path(path), topic_map, tuple(joint_names), camera_calibration, max_frames)


def is_bag_path(path: Path) -> bool:
    """Whether `path` names a bag file by its suffix: .bag (ROS 1), .mcap or .db3 (one-file ROS 2)."""
    return Path(path).suffix in (".bag", ".mcap", ".db3")


# ---------------------------------------------------------------------------------------------------------------
# Writing


_UNSET = QosTime(0, 0)  # rmw's "unspecified": the middleware's default
_LATCHED_QOS = Qos(
    QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
    _UNSET, _UNSET, QosLiveliness.AUTOMATIC, _UNSET, False,
)  # fmt: skip


class BagWriter:
    """A ROS bag being written: `NAME.bag` ROS 1 (lz4 chunks), `NAME.mcap` one MCAP file, else a ROS 2 folder.

    ROS 2 bags are MCAP with zstd-compressed chunks (`storage="sqlite3"` for a folder with a .db3). The bag is
    written under a temporary name beside `path` and appears at `path` on `close()`; `abort()` removes it.
    """

    def __init__(self, path: Path, storage: str = "mcap") -> None:
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"{self.path}: exists already, not overwriting")
        if storage not in ("mcap", "sqlite3"):
            raise BagError(f"{self.path}: unknown storage {storage!r} (mcap or sqlite3)")
        self.ros1 = self.path.suffix == ".bag"
        self.single_file = self.path.suffix in (".mcap", ".db3")
        if self.single_file:
            storage = self.path.suffix[1:].replace("db3", "sqlite3")
        self.factory = m.MessageFactory(self.ros1)
        self._connections: dict[str, Any] = {}
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._tmp = Path(tempfile.mkdtemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp"))
            if self.ros1:
                self._writer: Any = Writer1(self._tmp / self.path.name)
                self._writer.set_compression(Writer1.CompressionFormat.LZ4)
            else:
                plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
                self._writer = Writer2(self._tmp / "bag", version=9, storage_plugin=plugin)
                if storage == "mcap":
                    self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            self._writer.open()
        except OSError as e:
            raise BagError(f"{self.path}: cannot be written ({e})") from None

    def write(self, topic: str, msgtype: str, log_time_ns: int, msg: object, latched: bool = False) -> None:
        """Append `msg` at bag time `log_time_ns`; a `latched` topic (static transforms) reaches late subscribers
        on playback (ROS 1 latching, ROS 2 transient-local durability)."""
        if topic not in self._connections:
            if self.ros1:
                extra: dict[str, Any] = {"latching": 1} if latched else {}
            else:
                extra = {"offered_qos_profiles": [_LATCHED_QOS]} if latched else {}
            self._connections[topic] = self._writer.add_connection(
                topic, msgtype, typestore=self.factory.store, **extra
            )
        self._writer.write(self._connections[topic], int(log_time_ns), self.factory.serialize(msg, msgtype))

    def close(self) -> Path:
        """Finish the bag and move it to `path`."""
        self._writer.close()
        if self.ros1:
            os.replace(self._tmp / self.path.name, self.path)
        elif self.single_file:
            (data,) = (self._tmp / "bag").glob("bag.*")
            os.replace(data, self.path)
        else:
            os.replace(self._tmp / "bag", self.path)
        shutil.rmtree(self._tmp, ignore_errors=True)
        return self.path

    def abort(self) -> None:
        """Give the bag up: nothing appears at `path`."""
        with contextlib.suppress(Exception):
            self._writer.abort()
        shutil.rmtree(self._tmp, ignore_errors=True)


class BagSink:
    """Writes each step's two outputs as ROS messages: an observer for the live loop, like `RerunSink`.

    - `poses_topic` (geometry_msgs/PoseArray): `Result.poses` in rank order (best first); each pose's z axis is the
      strike direction.
    - `cloud_topic` (sensor_msgs/PointCloud2, float32 x y z): the robot-free cloud `Result.cloud_scene_aux`,
      moved into the base frame with the step's `Result.T_base_aux`.
    Both carry frame_id `base_frame` (the machine's base link) and the input frame's stamp, as header stamp and as
    bag time. `stamp_ns(frame)` gives that stamp (default: `Frame.stamp` rounded to ns; a `BagSource`'s exact
    stamps with `stamp_ns=lambda f: source.stamp_ns(f.index)`).
    """

    def __init__(
        self,
        path: Path,
        base_frame: str = "base",
        stamp_ns: Callable[[Frame], int] | None = None,
        poses_topic: str = POSES_TOPIC,
        cloud_topic: str = CLOUD_TOPIC,
    ) -> None:
        self.writer = BagWriter(path)
        self.path = self.writer.path
        self.base_frame = base_frame
        self.stamp_ns = stamp_ns or (lambda frame: round(frame.stamp * 1e9))
        self.poses_topic, self.cloud_topic = poses_topic, cloud_topic
        self.frames = 0
        self._closed = False

    def log_frame(self, frame: Frame, result: Result) -> None:
        stamp = int(self.stamp_ns(frame))
        poses = sorted(result.poses, key=lambda p: p.rank)
        positions = np.array([p.pose.position_base for p in poses], np.float64).reshape(-1, 3)
        rotations = np.array([p.pose.R_base_pose for p in poses], np.float64).reshape(-1, 3, 3)
        cloud_base = transform_points(result.T_base_aux, result.cloud_scene_aux).astype(np.float32)
        f = self.writer.factory
        self.writer.write(
            self.poses_topic, m.POSE_ARRAY, stamp, f.pose_array(stamp, self.base_frame, positions, rotations)
        )
        self.writer.write(self.cloud_topic, m.POINT_CLOUD2, stamp, f.point_cloud(stamp, self.base_frame, cloud_base))
        self.frames += 1

    def close(self) -> None:
        """Finish the bag (safe to call twice)."""
        if not self._closed:
            self._closed = True
            self.writer.close()


def output_stamps(source: object) -> Callable[[Frame], int]:
    """The stamps a `BagSink` writes for `source`'s frames: a bag's exact input stamps; for any other source (the
    simulator, a recording of it) the simulator's time from `SIM_STAMP_ORIGIN_NS`, as `record_bag` stamps it, so
    that a run on the simulator and a run on its recorded bag write the same stamps."""
    if isinstance(source, BagSource):
        return lambda frame: source.stamp_ns(frame.index)
    return lambda frame: SIM_STAMP_ORIGIN_NS + round(frame.stamp * 1e9)


@dataclass(frozen=True, eq=False)
class OutputMessage:
    stamp_ns: int
    frame_id: str
    positions: np.ndarray | None = None  # (N, 3) poses, rank order
    rotations: np.ndarray | None = None  # (N, 3, 3)
    cloud: np.ndarray | None = None  # (M, 3) float32


def read_output_bag(
    path: Path, poses_topic: str = POSES_TOPIC, cloud_topic: str = CLOUD_TOPIC
) -> tuple[list[OutputMessage], list[OutputMessage]]:
    """The pose arrays and clouds a `BagSink` wrote, in bag order."""
    reader = _open_reader(Path(path))
    poses, clouds = [], []
    try:
        conns = [c for c in reader.connections if c.topic in (poses_topic, cloud_topic)]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == poses_topic:
                positions, rotations = m.decode_pose_array(msg)
                poses.append(OutputMessage(m.stamp_ns(msg), m.frame_id(msg), positions, rotations))
            else:
                clouds.append(OutputMessage(m.stamp_ns(msg), m.frame_id(msg), cloud=m.decode_point_cloud(msg)))
    finally:
        reader.close()
    return poses, clouds


# ---------------------------------------------------------------------------------------------------------------
# Recording the simulator

# The ZED wrapper's tf tree below the mount: <cam>_camera_link (x forward, z up) -> the left lens's optical frame.
R_LINK_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def zed_frames(camera: str) -> tuple[str, str]:
    """(camera link, left optical frame) as the ZED ROS 2 wrapper names them for camera_name `camera`."""
    return f"{camera}_camera_link", f"{camera}_left_camera_frame_optical"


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


def record_bag(
    scenario: str,
    frames: int,
    seed: int,
    out: Path,
    machine: Path | None = None,
    colour: str = "jpeg",
    depth: str = "16UC1",
    jpeg_quality: int = 90,
    storage: str = "mcap",
) -> tuple[Path, str]:
    """Render a simulator scenario and write it as a bag with the default topic map's topics (ZED names).

    `out`: NAME.bag (ROS 1), NAME.mcap (one-file ROS 2) or a folder (ROS 2). The simulator's t = 0 is recorded as
    `SIM_STAMP_ORIGIN_NS`; /tf_static carries the cameras' reported extrinsics. Returns the bag and the source name.
    """
    from pipeline.config import load_machine
    from workbench.sim.source import DEFAULT_MACHINE, SimSource

    machine = machine or DEFAULT_MACHINE
    writer = BagWriter(out, storage)  # first: an existing `out` fails before the rendering starts
    try:
        source = SimSource(scenario, frames, seed, machine)
        joint_names = tuple(load_machine(machine).joint_names)
        topic_map = TopicMap(cameras={c.name: CameraTopics.zed(c.name) for c in source.cameras})
        for frame in source:
            stamp = SIM_STAMP_ORIGIN_NS + round(frame.stamp * 1e9)
            if frame.index == 0:
                write_tf_static(writer, frame, topic_map, stamp)
            write_frame_messages(writer, frame, topic_map, joint_names, stamp, colour, depth, jpeg_quality)
    except BaseException:
        writer.abort()
        raise
    return writer.close(), source.name
