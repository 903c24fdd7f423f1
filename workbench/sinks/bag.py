"""The system's two outputs as ROS messages in a bag: the ranked poses and the robot-free cloud, with the input
stamps, and the reader that reads them back."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.frames import Frame, Result
from pipeline.geometry import transform_points
from workbench.ros import messages as m
from workbench.ros.bagfile import SIM_STAMP_ORIGIN_NS, BagWriter, open_reader

POSES_TOPIC = "/workbench/poses"
CLOUD_TOPIC = "/workbench/cloud_robot_free"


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
        _, positions, rotations, cloud_base = output_arrays(result)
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


def output_arrays(result: Result) -> tuple[list, np.ndarray, np.ndarray, np.ndarray]:
    """What the output sinks publish of a step: its poses best first, their (N, 3) positions and (N, 3, 3)
    rotations, and the (M, 3) float32 robot-free cloud, all in the base frame."""
    poses = sorted(result.poses, key=lambda p: p.rank)
    positions = np.array([p.pose.position_base for p in poses], np.float64).reshape(-1, 3)
    rotations = np.array([p.pose.R_base_pose for p in poses], np.float64).reshape(-1, 3, 3)
    cloud_base = transform_points(result.T_base_aux, result.cloud_scene_aux).astype(np.float32)
    return poses, positions, rotations, cloud_base


def output_stamps(source: object) -> Callable[[Frame], int]:
    """The stamps the output sinks write for `source`'s frames: a bag's or a live source's exact input stamps
    (their `stamp_ns(index)`); for any other source (the simulator, a recording of it) the simulator's time from
    `SIM_STAMP_ORIGIN_NS`, as `record_bag` stamps it, so that a run on the simulator and a run on its recorded bag
    write the same stamps."""
    if (stamp_ns := getattr(source, "stamp_ns", None)) is not None:
        return lambda frame: stamp_ns(frame.index)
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
    reader = open_reader(Path(path))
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
