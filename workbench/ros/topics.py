"""Which ROS topic and tf frame is which: the topic map of a rig's cameras and joints, shared by bags and live
ROS 2 (`rig_topic_map`: the rig's topics, the ZED ROS 2 wrapper's names where it gives none).

A topic map file (YAML or TOML) overrides some of them; keys left out keep the rig's:

    cameras:                # the rig's cameras (names as in the rig)
      left:
        colour: /left/zed_node/rgb/image_rect_color        # Image or CompressedImage; <topic>/compressed is tried
        depth: /left/zed_node/depth/depth_registered       # Image (32FC1 m, 16UC1 mm) or CompressedImage
        camera_info: /left/zed_node/rgb/camera_info        #   (<topic>/compressedDepth is tried)
      right: {...}          # a camera given without topics gets the wrapper's names under /<name>/zed_node/
    joint_states: /joint_states
    joint_names: [...]      # default: the machine description's four joints
    pose_visited: /workbench/pose_visited   # PoseStamped in the base frame: where the controller struck (optional)
    tf_static: /tf_static
    aux_frame: aux          # the frame the cameras' extrinsics are expressed in
    camera_tolerance_s: 0.02    # the cameras' captures are paired when their stamps are this close
    joint_max_gap_s: 0.25       # the joint state is interpolated between samples at most this far apart
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.config import ConfigError, read_mapping
from pipeline.rig import CameraTopics, Rig
from workbench.ros.bagfile import BagError


def zed_topics(camera: str) -> CameraTopics:
    """The ZED ROS 2 wrapper's topics for a camera launched with camera_name `camera`."""
    node = f"/{camera}/zed_node"
    return CameraTopics(f"{node}/rgb/image_rect_color", f"{node}/depth/depth_registered", f"{node}/rgb/camera_info")


@dataclass(frozen=True)
class TopicMap:
    """Which bag topic is which (see the module doc for the file format); `rig_topic_map` gives a rig's."""

    cameras: dict[str, CameraTopics]
    joint_states: str = "/joint_states"
    joint_names: tuple[str, ...] | None = None  # None: the machine description's
    pose_visited: str = "/workbench/pose_visited"
    tf_static: str = "/tf_static"
    aux_frame: str = "aux"
    camera_tolerance_s: float = 0.02
    joint_max_gap_s: float = 0.25


_TOPIC_MAP_KEYS = {"cameras", "joint_states", "joint_names", "tf_static", "aux_frame", "pose_visited"}
_TOPIC_MAP_KEYS |= {"camera_tolerance_s", "joint_max_gap_s"}
_CAMERA_KEYS = {"colour", "depth", "camera_info"}


def rig_topic_map(rig: Rig) -> TopicMap:
    """The rig's topics: each camera's (the ZED ROS 2 wrapper's where the rig names none), its joint states and
    static transforms."""
    return TopicMap(
        cameras={c.name: c.topics or zed_topics(c.name) for c in rig.cameras},
        joint_states=rig.joint_states_topic,
        tf_static=rig.tf_static_topic,
    )


def load_topic_map(path: Path, base: TopicMap) -> TopicMap:
    """A topic map file (YAML or TOML) over `base` (the rig's): keys left out keep its topics. Raises BagError
    naming the key."""
    try:
        data = read_mapping(Path(path))
    except ConfigError as e:
        raise BagError(f"topic map {e}") from None
    return topic_map_from_dict(data, base, str(path))


def topic_map_from_dict(data: dict[str, Any], base: TopicMap, where: str = "topic map") -> TopicMap:
    if unknown := set(data) - _TOPIC_MAP_KEYS:
        raise BagError(f"{where}: unknown keys {sorted(unknown)} (known: {sorted(_TOPIC_MAP_KEYS)})")
    kwargs: dict[str, Any] = {"cameras": base.cameras, "joint_states": base.joint_states, "tf_static": base.tf_static}
    kwargs["pose_visited"] = base.pose_visited
    if "cameras" in data:
        cameras = data["cameras"]
        if not isinstance(cameras, dict) or not cameras:
            raise BagError(f"{where}: cameras must map camera names to their topics")
        kwargs["cameras"] = {}
        for name, topics in cameras.items():
            topics = topics or {}
            if not isinstance(topics, dict) or (unknown := set(topics) - _CAMERA_KEYS):
                raise BagError(f"{where}: cameras.{name}: expected keys among {sorted(_CAMERA_KEYS)}")
            default = base.cameras.get(str(name)) or zed_topics(str(name))
            kwargs["cameras"][str(name)] = CameraTopics(
                **{k: str(topics.get(k, getattr(default, k))) for k in ("colour", "depth", "camera_info")}
            )
    for key in ("joint_states", "tf_static", "aux_frame", "pose_visited"):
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


# The ZED wrapper's tf tree below the mount: <cam>_camera_link (x forward, z up) -> the left lens's optical frame.
R_LINK_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def zed_frames(camera: str) -> tuple[str, str]:
    """(camera link, left optical frame) as the ZED ROS 2 wrapper names them for camera_name `camera`."""
    return f"{camera}_camera_link", f"{camera}_left_camera_frame_optical"
