"""Synchronising a recorded or live machine's streams into frames: a camera's colour and depth by stamp, the
cameras' captures within a tolerance, the joint state interpolated to the first camera's stamp; and what both the bag
and the live ROS 2 source decode the same way (a capture's images, the static transforms). No files, no network.

Each topic's stamps are taken to increase (the reader drops those that do not), so the oldest message at the head
of a queue can be given up as soon as a later one on the partner topic shows that no match will come.
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.frames import CameraFrame
from pipeline.geometry import invert
from pipeline.rig import Rig
from workbench.ros import messages as m

CAPTURE_TOLERANCE_NS = 1_000_000  # a camera's colour and depth belong together when their stamps are this close
JOINT_HISTORY_NS = 2_000_000_000  # joint samples kept behind the newest one, for frames completed late
MAX_PENDING = 64  # messages or captures held waiting for a partner before the oldest is given up
RIG_POSE_TOLERANCE_M = 0.01  # a source's camera poses and the rig's agree within a survey's error
RIG_ANGLE_TOLERANCE_DEG = 0.5
MAX_WARNINGS_PER_REASON = 10  # further warnings of the same kind are counted, not logged


# ---------------------------------------------------------------------------------------------------------------
# Joint-state interpolation


def interpolate_joints(
    stamps_ns: np.ndarray, positions: np.ndarray, t_ns: int, max_gap_ns: int
) -> tuple[np.ndarray | None, str]:
    """The joint angles at `t_ns`, linear between the samples on either side; (None, why) where there are none.

    `stamps_ns` (M,) increasing, `positions` (M, J). A sample at `t_ns` exactly is returned as it is; samples further
    apart than `max_gap_ns` are not interpolated between. Angle differences are wrapped to [-pi, pi), so a joint that
    crosses +-pi between two samples turns the short way.
    """
    stamps_ns = np.asarray(stamps_ns, np.int64)
    if len(stamps_ns) == 0:
        return None, "no joint state"
    j = int(np.searchsorted(stamps_ns, t_ns, side="left"))
    if j < len(stamps_ns) and stamps_ns[j] == t_ns:
        return np.array(positions[j], np.float64), ""
    if j == 0:
        return None, "before the first joint state"
    if j == len(stamps_ns):
        return None, "after the last joint state"
    t0, t1 = int(stamps_ns[j - 1]), int(stamps_ns[j])
    if t1 - t0 > max_gap_ns:
        return None, "between joint states further apart than joint_max_gap_s"
    s = (t_ns - t0) / (t1 - t0)
    q0, q1 = np.asarray(positions[j - 1], np.float64), np.asarray(positions[j], np.float64)
    dq = (q1 - q0 + np.pi) % (2 * np.pi) - np.pi
    return q0 + s * dq, ""


# ---------------------------------------------------------------------------------------------------------------
# Synchronisation


@dataclass(frozen=True, eq=False)
class Message:
    topic: str
    index: int  # among the topic's messages, from 0
    stamp: int  # header stamp [ns]
    msgtype: str
    msg: Any

    @property
    def where(self) -> str:
        return f"{self.topic} message {self.index} (stamp {self.stamp / 1e9:.6f} s)"


@dataclass(frozen=True, eq=False)
class Capture:
    camera: str
    colour: Message
    depth: Message
    info: Message

    @property
    def stamp(self) -> int:
        return self.colour.stamp


@dataclass
class BagStats:
    """What a pass over a bag read, emitted and skipped (the skip reasons with their counts)."""

    messages: Counter[str] = field(default_factory=Counter)  # topic -> messages read
    frames: int = 0
    skipped: Counter[str] = field(default_factory=Counter)  # reason -> count

    def lines(self) -> list[str]:
        read = ", ".join(f"{n} {t}" for t, n in sorted(self.messages.items()))
        out = [f"bag: {self.frames} frames; messages read: {read or 'none'}"]
        out += [f"bag: skipped {n}: {reason}" for reason, n in sorted(self.skipped.items())]
        return out


class Synchroniser:
    """Colour + depth per camera by stamp, captures across cameras within a tolerance, joints interpolated."""

    def __init__(self, cameras: list[str], tolerance_ns: int, joint_gap_ns: int, skip: Callable[[str, str], None]):
        self.cameras = cameras
        self.tolerance_ns = tolerance_ns
        self.joint_gap_ns = joint_gap_ns
        self.skip = skip  # (reason, detail)
        self.colour: dict[str, deque[Message]] = {c: deque() for c in cameras}
        self.depth: dict[str, deque[Message]] = {c: deque() for c in cameras}
        self.info: dict[str, Message | None] = dict.fromkeys(cameras)
        self.captures: dict[str, deque[Capture]] = {c: deque() for c in cameras}
        self.pending: deque[tuple[Capture, ...]] = deque()  # paired, waiting for the joint state after them
        self.joint_stamps: list[int] = []
        self.joint_positions: list[np.ndarray] = []

    def add_image(self, camera: str, kind: str, message: Message) -> None:
        queue = (self.colour if kind == "colour" else self.depth)[camera]
        queue.append(message)
        if len(queue) > MAX_PENDING:
            other = "depth" if kind == "colour" else "colour"
            self.skip(f"{camera} {kind} without {other}", queue.popleft().where)
        self._match(camera)

    def add_info(self, camera: str, message: Message) -> None:
        self.info[camera] = message
        self._match(camera)

    def add_joints(self, stamp: int, q: np.ndarray) -> None:
        self.joint_stamps.append(stamp)
        self.joint_positions.append(q)

    def _match(self, camera: str) -> None:
        colour, depth = self.colour[camera], self.depth[camera]
        info = self.info[camera]
        while colour and depth and info is not None:
            c, d = colour[0], depth[0]
            if abs(c.stamp - d.stamp) <= CAPTURE_TOLERANCE_NS:
                colour.popleft(), depth.popleft()
                self.captures[camera].append(Capture(camera, c, d, info))
            elif c.stamp < d.stamp:  # stamps increase per topic: nothing later on depth can match this colour
                self.skip(f"{camera} colour without depth", colour.popleft().where)
            else:
                self.skip(f"{camera} depth without colour", depth.popleft().where)
        self._pair()

    def _pair(self) -> None:
        queues = [self.captures[c] for c in self.cameras]
        while all(queues):
            heads = [q[0] for q in queues]
            stamps = [h.stamp for h in heads]
            if max(stamps) - min(stamps) <= self.tolerance_ns:
                self.pending.append(tuple(q.popleft() for q in queues))
                continue
            oldest = queues[int(np.argmin(stamps))].popleft()
            self.skip(f"{oldest.camera} capture without a partner within the tolerance", oldest.colour.where)
        for q in queues:
            while len(q) > MAX_PENDING:
                oldest = q.popleft()
                self.skip(f"{oldest.camera} capture without a partner within the tolerance", oldest.colour.where)
        while len(self.pending) > MAX_PENDING:  # the joint states stopped: these frames will not get one
            self.skip("frame after the last joint state", self.pending.popleft()[0].colour.where)

    def ready(self, end: bool = False) -> Iterator[tuple[tuple[Capture, ...], np.ndarray]]:
        """Paired captures with their interpolated joint angles; at `end`, the rest is given up."""
        last = self.joint_stamps[-1] if self.joint_stamps else None
        while self.pending and (end or (last is not None and last >= self.pending[0][0].stamp)):
            captures = self.pending.popleft()
            q, why = interpolate_joints(
                np.asarray(self.joint_stamps), np.asarray(self.joint_positions), captures[0].stamp, self.joint_gap_ns
            )
            if q is None:
                self.skip(f"frame {why}", captures[0].colour.where)
                continue
            yield captures, q
        # Joint samples are kept from one before the oldest frame still waiting, and for JOINT_HISTORY_NS before the
        # newest (a frame completes when its last image is read, which a recorder may log after later joint states).
        if last is None:
            return
        keep_from = last - JOINT_HISTORY_NS
        if self.pending:
            keep_from = min(keep_from, self.pending[0][0].stamp)
        k = max(0, int(np.searchsorted(np.asarray(self.joint_stamps, np.int64), keep_from, side="right")) - 1)
        if k > 0:
            del self.joint_stamps[:k], self.joint_positions[:k]

    def give_up(self) -> None:
        """At the end of the bag: what is still unmatched is counted."""
        for camera in self.cameras:
            for message in self.colour[camera]:
                self.skip(f"{camera} colour without depth", message.where)
            for message in self.depth[camera]:
                self.skip(f"{camera} depth without colour", message.where)
            for capture in self.captures[camera]:
                self.skip(f"{camera} capture without a partner within the tolerance", capture.colour.where)


class SkipLog:
    """Counts what a source skips, by reason, into `stats.skipped`; the first few of each reason are logged with
    `where` (the bag or the network) in front."""

    def __init__(self, stats: BagStats, where: str, log: logging.Logger) -> None:
        self.stats, self.where, self.log = stats, where, log
        self._warned: Counter[str] = Counter()

    def __call__(self, reason: str, detail: str) -> None:
        self.stats.skipped[reason] += 1
        self._warned[reason] += 1
        if self._warned[reason] <= MAX_WARNINGS_PER_REASON:
            self.log.warning("%s: skipped %s: %s", self.where, reason, detail)
        if self._warned[reason] == MAX_WARNINGS_PER_REASON:
            self.log.warning("%s: further '%s' are counted, not logged", self.where, reason)


def feed(
    sync: Synchroniser,
    message: Message,
    camera: str,
    kind: str,
    joint_names: tuple[str, ...],
    last_stamp: dict[str, int],
    skip: Callable[[str, str], None],
) -> None:
    """Hand one decoded message to `sync` as `camera`'s `kind` ("colour", "depth", "info") or as the joints
    ("joints"); a message whose stamp does not increase on its topic, or an unusable joint state, is skipped."""
    topic = message.topic
    if topic in last_stamp and message.stamp <= last_stamp[topic]:
        previous = f"the previous message's stamp is {last_stamp[topic] / 1e9:.6f} s"
        skip(f"{topic}: stamp not after the previous message's (non-monotonic)", f"{message.where}: {previous}")
        return
    last_stamp[topic] = message.stamp
    if kind == "joints":
        try:
            sync.add_joints(message.stamp, m.decode_joint_positions(message.msg, joint_names))
        except m.MessageError as e:
            skip(f"{topic}: joint state unusable", f"{message.where}: {e}")
    elif kind == "info":
        sync.add_info(camera, message)
    else:
        sync.add_image(camera, kind, message)


class Unusable(Exception):
    """A message the frame cannot be made from: `reason` counts it, `detail` names the topic and message index."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason, self.detail = reason, detail


def decode_capture(capture: Capture) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb, depth_m, K) of one camera's capture, checked against its CameraInfo; Unusable otherwise."""
    try:
        intrinsics = m.decode_camera_info(capture.info.msg)
    except m.MessageError as e:
        raise Unusable(f"{capture.info.topic}: camera info unusable", f"{capture.info.where}: {e}") from None
    images = []
    for message, decode in ((capture.colour, m.decode_colour), (capture.depth, m.decode_depth)):
        try:
            image = decode(message.msg, message.msgtype)
        except m.MessageError as e:
            raise Unusable(f"{message.topic}: image undecodable", f"{message.where}: {e}") from None
        if image.shape[:2] != (intrinsics.height, intrinsics.width):
            h, w = image.shape[:2]
            size = f"image is {w}x{h} but its CameraInfo says {intrinsics.width}x{intrinsics.height}"
            raise Unusable(f"{message.topic}: image size does not match the camera info", f"{message.where}: {size}")
        images.append(image)
    return images[0], images[1], intrinsics.K


def camera_frames(captures: tuple[Capture, ...], T_aux_cams: dict[str, np.ndarray]) -> tuple[CameraFrame, ...]:
    """The synchronised captures decoded into the frame's cameras (Unusable where one cannot be used)."""
    cameras = []
    for capture in captures:
        rgb, depth, K = decode_capture(capture)
        cameras.append(CameraFrame(capture.camera, rgb, depth, K, T_aux_cams[capture.camera], capture.stamp / 1e9))
    return tuple(cameras)


def add_tf_edges(tree: dict[str, dict[str, np.ndarray]], edges: list[tuple[str, str, np.ndarray]]) -> None:
    """Add (parent, child, T_parent_child) edges to a frame -> neighbour -> T_frame_neighbour tree, both ways."""
    for parent, child, T in edges:
        tree.setdefault(parent, {})[child] = T
        tree.setdefault(child, {})[parent] = invert(T)


def chain_transforms(tree: dict[str, dict[str, np.ndarray]], root: str, target: str) -> np.ndarray | None:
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


def rig_disagreements(rig: Rig, camera: str, T_aux_cam: np.ndarray, intrinsics: m.Intrinsics, what: str) -> list[str]:
    """Where `what`'s (a bag's, the network's) camera pose or CameraInfo differ from the rig's by more than a
    survey's error: one sentence each."""
    try:
        spec = rig.camera(camera)
    except KeyError:
        return [f"camera {camera} is not in rig {rig.name} (cameras: {rig.camera_names})"]
    out = []
    if spec.T_aux_cam is not None:
        D = invert(np.asarray(spec.T_aux_cam, np.float64)) @ T_aux_cam
        moved_m = float(np.linalg.norm(D[:3, 3]))
        turned_deg = float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))
        if moved_m > RIG_POSE_TOLERANCE_M or turned_deg > RIG_ANGLE_TOLERANCE_DEG:
            offset = f"{moved_m * 100:.1f} cm / {turned_deg:.2f} deg"
            out.append(f"camera {camera}: the {what}'s pose is {offset} from the rig's")
    if spec.K is not None and not np.allclose(intrinsics.K, spec.K, rtol=0.01, atol=1.0):
        out.append(f"camera {camera}: the {what}'s CameraInfo K differs from the rig's by more than 1 %")
    if (spec.width_px, spec.height_px) != (intrinsics.width, intrinsics.height):
        out.append(
            f"camera {camera}: the {what}'s images are {intrinsics.width}x{intrinsics.height}, the rig says "
            f"{spec.width_px}x{spec.height_px}"
        )
    return out
