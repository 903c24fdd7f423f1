"""Live frames from a ROS 2 network (`--source ros2[:DOMAIN]`): the rig's topics (the same topic map as bags, the ZED
ROS 2 wrapper's names by default) read over DDS (`workbench.ros.dds`), decoded and synchronised by the bags' code.

- Subscriptions: per camera its colour image (raw, and `<topic>/compressed`), its registered depth (raw, and
  `<topic>/compressedDepth`) and its CameraInfo, best effort (SensorDataQoS); the JointState, best effort;
  `/tf_static` transient local (what tf2's static listener uses); the visited poses (the topic map's
  `pose_visited`, geometry_msgs/PoseStamped in the base frame, reliable), which the run hands to
  `Pipeline.pose_visited`.
- Synchronisation (`bag_sync.Synchroniser`): colour with depth by stamp, the cameras within the topic map's
  tolerance, the joints interpolated to the first camera's stamp.
- Newest frame only: a frame completed while the pipeline still works on an earlier one replaces the one waiting,
  which is counted as dropped; the run never works through a backlog.
- Health: a stream silent for `stale_after_s` is reported stopped (a warning, the status topic), and resumed when
  it sends again; a stream whose newest stamp falls `lag_after_s` behind the newest of all is reported lagging.
- Extrinsics: a camera calibration file if given, else `/tf_static` (waited for up to `TF_WAIT_S` at the first
  frame), else the rig's; where the network and the rig disagree it is reported, as for bags.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.frames import CameraFrame, Frame
from pipeline.rig import Rig
from workbench.ros import messages as m
from workbench.ros.dds import LATCHED, SENSOR_DATA, Participant, QosProfile, RawReader, Waiter
from workbench.ros.topics import TopicMap
from workbench.sources import SourceArgs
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
    feed,
    rig_disagreements,
)

log = logging.getLogger("workbench.sources.ros2")

TF_WAIT_S = 2.0  # how long the first frame waits for /tf_static before the rig's extrinsics are used
RECEIVE_WAKE_S = 0.1  # the receiving thread checks the streams' health at least this often
KEPT_FRAMES = 256  # stamps and arrival times kept per emitted frame, back from the newest


@dataclass
class StreamHealth:
    """One input stream (a camera's colour, depth or info, or the joints) as the network delivers it."""

    name: str  # e.g. "left colour"
    topic: str
    messages: int = 0
    last_arrival_s: float | None = None  # time.monotonic() of the newest message
    newest_stamp_ns: int | None = None
    state: str = "waiting"  # waiting (nothing yet) | ok | stopped | lagging
    lag_s: float = 0.0  # how far its newest stamp is behind the newest of all streams


@dataclass
class LiveStats:
    """What the live source received, completed, dropped and skipped, and its streams' health."""

    frames: int = 0  # frames handed to the pipeline
    dropped: int = 0  # complete frames replaced by a newer one before the pipeline took them
    bag: BagStats = field(default_factory=BagStats)  # messages read, frames and skips by reason
    events: list[str] = field(default_factory=list)  # stream stops, resumptions and lags, in order


class Ros2Source:
    """Frames from live ROS 2 topics, as a `Source` (see the module doc). `latest_only`: the loop takes frames as
    they come rather than reading ahead, so that a frame is never older than the one the pipeline just finished."""

    latest_only = True

    def __init__(
        self,
        participant: Participant,
        topic_map: TopicMap,
        joint_names: tuple[str, ...],
        rig: Rig,
        camera_calibration: Path | None = None,
        stale_after_s: float = 1.0,
        lag_after_s: float = 0.5,
        stop_after_s: float = 0.0,
    ) -> None:
        self.participant = participant
        self.topic_map = topic_map
        self.joint_names = tuple(topic_map.joint_names or joint_names)
        self.camera_names = list(topic_map.cameras)
        self.rig = rig
        self.stale_after_s, self.lag_after_s, self.stop_after_s = stale_after_s, lag_after_s, stop_after_s
        self.base_frame = rig.machine_description().base_frame
        where = "localhost" if participant.localhost else "the network"
        self.name = f"ROS 2 domain {participant.domain} ({where})"
        self.stats = LiveStats()
        self.disagreements: list[str] = []
        self._compared = False  # whether the network's cameras were compared with the rig's
        self._skip = SkipLog(self.stats.bag, self.name, log)
        self._T_aux_cams: dict[str, np.ndarray] | None = None
        if camera_calibration is not None:
            from workbench.sources.bag import load_camera_extrinsics

            self._T_aux_cams = load_camera_extrinsics(camera_calibration, self.camera_names)
        self._tf_tree: dict[str, dict[str, np.ndarray]] = {}
        self._stamps: dict[int, int] = {}
        self._arrivals: dict[int, float] = {}
        self._visited: deque[np.ndarray] = deque()
        # The newest complete frame not yet taken: its captures (decoded when taken), joints and arrival time.
        self._latest: tuple[tuple[Capture, ...], np.ndarray, float] | None = None
        self._started = 0.0
        self._ready = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._readers: list[tuple[RawReader, str, str]] = []
        self.streams: dict[tuple[str, str], StreamHealth] = {}

    # -- subscriptions

    def subscribe(self) -> None:
        """Subscribe to every input (done when iteration starts, not before: what arrives while the run still sets
        up would only wait in the readers' short histories, and a player waits for these subscriptions)."""
        if self._readers:
            return
        p = self.participant

        def subscribe(topic: str, msgtype: str, camera: str, kind: str, qos: QosProfile = SENSOR_DATA) -> None:
            self._readers.append((p.reader(topic, msgtype, qos), camera, kind))

        for camera, topics in self.topic_map.cameras.items():
            image_topics = (("colour", topics.colour, "compressed"), ("depth", topics.depth, "compressedDepth"))
            for kind, topic, fallback in image_topics:
                if topic.endswith(f"/{fallback}"):
                    subscribe(topic, m.COMPRESSED_IMAGE, camera, kind)
                else:  # either may be published: image_transport's raw topic or its compressed sub-topic
                    subscribe(topic, m.IMAGE, camera, kind)
                    subscribe(f"{topic}/{fallback}", m.COMPRESSED_IMAGE, camera, kind)
                self.streams[(camera, kind)] = StreamHealth(f"{camera} {kind}", topic)
            subscribe(topics.camera_info, m.CAMERA_INFO, camera, "info")
            self.streams[(camera, "info")] = StreamHealth(f"{camera} camera info", topics.camera_info)
        subscribe(self.topic_map.joint_states, m.JOINT_STATE, "", "joints")
        self.streams[("", "joints")] = StreamHealth("joint states", self.topic_map.joint_states)
        subscribe(self.topic_map.tf_static, m.TF_MESSAGE, "", "tf", LATCHED)
        subscribe(self.topic_map.pose_visited, m.POSE_STAMPED, "", "visited", QosProfile(reliable=True, depth=10))
        self._waiter = Waiter(p, [r for r, _, _ in self._readers])

    # -- the receiving thread

    def _receive(self) -> None:
        sync = Synchroniser(
            self.camera_names,
            round(self.topic_map.camera_tolerance_s * 1e9),
            round(self.topic_map.joint_max_gap_s * 1e9),
            self._skip,
        )
        last_stamp: dict[str, int] = {}
        while not self._stop.is_set():
            self._waiter.wait(RECEIVE_WAKE_S)
            for reader, camera, kind in self._readers:
                for data in reader.take():
                    self._handle(sync, reader, data, camera, kind, last_stamp)
            for captures, q in sync.ready():
                with self._ready:
                    if self._latest is not None:
                        self.stats.dropped += 1
                    self._latest = (captures, q, time.monotonic())
                    self._ready.notify()
            self._check_health(time.monotonic())

    def _handle(
        self, sync: Synchroniser, reader: RawReader, data: bytes, camera: str, kind: str, last_stamp: dict[str, int]
    ) -> None:
        topic = reader.topic
        index = self.stats.bag.messages[topic]
        self.stats.bag.messages[topic] += 1
        try:
            msg = reader.decode(data)
            if kind == "tf":
                add_tf_edges(self._tf_tree, m.decode_tf(msg))
                return
            if kind == "visited":
                self._take_visited(msg, index)
                return
            message = Message(topic, index, m.stamp_ns(msg), reader.msgtype, msg)
        except Exception as e:  # a message that does not decode spoils itself only
            self._skip(f"{topic}: message undecodable", f"{topic} message {index}: {e}")
            return
        health = self.streams[(camera, kind)]
        health.messages += 1
        health.last_arrival_s = time.monotonic()
        health.newest_stamp_ns = max(message.stamp, health.newest_stamp_ns or message.stamp)
        feed(sync, message, camera, kind, self.joint_names, last_stamp, self._skip)

    def _take_visited(self, msg: object, index: int) -> None:
        topic = self.topic_map.pose_visited
        if (frame := m.frame_id(msg)) != self.base_frame:
            self._skip(
                f"{topic}: pose not in the base frame",
                f"{topic} message {index}: frame {frame!r}, expected {self.base_frame!r}",
            )
            return
        self._visited.append(m.decode_position(msg))

    def _check_health(self, now: float) -> None:
        """Move each stream between ok, stopped and lagging, reporting every change."""
        stamps = [s.newest_stamp_ns for s in self.streams.values() if s.newest_stamp_ns is not None]
        newest = max(stamps) if stamps else None
        for s in self.streams.values():
            if s.last_arrival_s is None:
                continue
            silent_s = now - s.last_arrival_s
            s.lag_s = (newest - s.newest_stamp_ns) / 1e9 if newest is not None and s.newest_stamp_ns else 0.0
            if silent_s > self.stale_after_s:
                state, why = "stopped", f"silent for {silent_s:.1f} s"
            elif s.lag_s > self.lag_after_s:
                state, why = "lagging", f"its newest stamp is {s.lag_s:.2f} s behind the newest input's"
            else:
                state, why = "ok", "receiving again"
            if state != s.state:
                was, s.state = s.state, state
                if was == "waiting" and state == "ok":
                    continue
                event = f"input {s.name} ({s.topic}) {'resumed' if state == 'ok' else state}: {why}"
                self.stats.events.append(event)
                (log.info if state == "ok" else log.warning)("%s: %s", self.name, event)

    # -- the consumer's side

    def __iter__(self) -> Iterator[Frame]:
        self.subscribe()
        self._stop.clear()
        self._started = last_frame = time.monotonic()
        self._thread = threading.Thread(target=self._receive, name="ros2-source", daemon=True)
        self._thread.start()
        try:
            while not self._stop.is_set():
                with self._ready:
                    self._ready.wait_for(lambda: self._latest is not None or self._stop.is_set(), timeout=0.2)
                    item, self._latest = self._latest, None
                if item is None:
                    idle_s = time.monotonic() - last_frame
                    if self.stop_after_s > 0 and idle_s > self.stop_after_s:
                        log.info("%s: no frame for %.1f s: the run ends", self.name, idle_s)
                        return
                    continue
                # Decoded when taken, not as received: a frame dropped later would have cost the cores its decoding.
                captures, q, arrived = item
                if (cameras := self._decode(captures)) is None:
                    continue
                stamp = captures[0].stamp
                index = self.stats.frames
                self.stats.frames += 1
                self._stamps[index], self._arrivals[index] = stamp, arrived
                # Kept for the frames the sinks may still ask about (those in flight), not for the run's lifetime.
                self._stamps.pop(index - KEPT_FRAMES, None)
                self._arrivals.pop(index - KEPT_FRAMES, None)
                last_frame = time.monotonic()
                yield Frame(index=index, stamp=stamp / 1e9, cameras=cameras, q=q)
        finally:
            self.stop()

    def stop(self) -> None:
        """End the iteration (from any thread, e.g. on Ctrl-C) and stop receiving."""
        self._stop.set()
        with self._ready:
            self._ready.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)

    def _decode(self, captures: tuple[Capture, ...]) -> tuple[CameraFrame, ...] | None:
        """The synchronised captures decoded into a frame's cameras; None (warned, counted) where they cannot be
        used. At the first frame, where the network and the rig disagree is reported."""
        T_aux_cams = self._extrinsics(captures)
        if T_aux_cams is None:
            return None
        try:
            cameras = camera_frames(captures, T_aux_cams)
        except Unusable as e:
            self._skip(e.reason, e.detail)
            return None
        if not self._compared:
            self._compared = True
            for capture in captures:
                info = m.decode_camera_info(capture.info.msg)
                for message in rig_disagreements(self.rig, capture.camera, T_aux_cams[capture.camera], info, "network"):
                    self.disagreements.append(message)
                    log.warning("%s: %s (the network's is used)", self.name, message)
        return cameras

    def _extrinsics(self, captures: tuple[Capture, ...]) -> dict[str, np.ndarray] | None:
        """camera -> T_aux_cam, decided at the first frame (see the module doc); None while /tf_static is waited
        for, or where no source gives a camera's pose (skipped, counted)."""
        if self._T_aux_cams is not None:
            return self._T_aux_cams
        frames = {c.camera: m.frame_id(c.colour.msg) for c in captures}
        from_tf = {c: chain_transforms(self._tf_tree, self.topic_map.aux_frame, f) for c, f in frames.items()}
        if all(T is not None for T in from_tf.values()):
            self._T_aux_cams = {c: T for c, T in from_tf.items() if T is not None}
            return self._T_aux_cams
        if time.monotonic() - self._started < TF_WAIT_S:
            self._skip(f"frame before {self.topic_map.tf_static} arrived", captures[0].colour.where)
            return None
        specs = {c: self.rig.camera(c) if c in self.rig.camera_names else None for c in frames}
        if all(s is not None and s.T_aux_cam is not None for s in specs.values()):
            tf = self.topic_map.tf_static
            log.info("%s: no %s connects the cameras: the rig's extrinsics are used", self.name, tf)
            self._T_aux_cams = {c: np.asarray(s.T_aux_cam, np.float64) for c, s in specs.items()}  # type: ignore[union-attr]
            return self._T_aux_cams
        missing = [c for c, T in from_tf.items() if T is None]
        self._skip(
            "camera extrinsics unknown",
            f"{self.topic_map.tf_static} does not connect {self.topic_map.aux_frame!r} to {missing}'s frames "
            f"{[frames[c] for c in missing]}, and the rig gives no pose for them; give a camera calibration file",
        )
        return None

    def stamp_ns(self, frame_index: int) -> int:
        """The exact stamp of an emitted frame [ns] (the first camera's header stamp)."""
        return self._stamps[frame_index]

    def arrived_s(self, frame_index: int) -> float:
        """When an emitted frame became complete (its last message received), on time.monotonic()."""
        return self._arrivals[frame_index]

    def take_visited(self, frame: Frame | None = None) -> list[np.ndarray]:
        """The visited poses (positions in the base frame) received since the last call, oldest first (all of
        them, whatever `frame`: the controller reports as it goes)."""
        out = []
        while self._visited:
            out.append(self._visited.popleft())
        return out

    def summary_lines(self) -> list[str]:
        s = self.stats
        out = [f"live: {s.frames} frames to the pipeline, {s.dropped} dropped (a newer frame was complete first)"]
        received = ", ".join(f"{n} {t}" for t, n in sorted(s.bag.messages.items()))
        out.append(f"live: messages received: {received or 'none'}")
        out += s.bag.lines()[1:]  # the skips by reason (the frame count is the line above)
        out += [f"live: {e}" for e in s.events[-10:]]
        out += [f"the network and the rig disagree: {d}" for d in self.disagreements]
        return out


def open_ros2_source(args: SourceArgs, rig: Rig, camera_calibration: Path | None = None) -> Ros2Source:
    """The rig's live topics (its topic map, or the file `args.topics` names over it) in `args`' domain."""
    from workbench.ros.dds import participant
    from workbench.ros.topics import load_topic_map, rig_topic_map

    base = rig_topic_map(rig)
    topic_map = load_topic_map(args.topics, base) if args.topics is not None else base
    joint_names = tuple(rig.machine_description().joint_names)
    return Ros2Source(
        participant(args.ros2_domain, args.ros_localhost),
        topic_map,
        joint_names,
        rig,
        camera_calibration,
        stale_after_s=args.ros_stale_s,
        stop_after_s=args.ros_stop_after_s,
    )
