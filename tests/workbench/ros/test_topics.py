"""The topic map file (workbench/ros/topics.py): cameras in file order, defaults per camera, bad keys named."""

from __future__ import annotations

import dataclasses

import pytest

from workbench.ros.bagfile import BagError
from workbench.ros.topics import CameraTopics, load_topic_map, rig_topic_map, zed_topics
from workbench.sim.source import default_rig


def test_topic_map_file(tmp_path):
    (tmp_path / "topics.yaml").write_text(
        "cameras:\n  front:\n    colour: /front/color\n  back: {}\n"
        "joint_states: /arm/joints\ncamera_tolerance_s: 0.05\n"
    )
    base = rig_topic_map(default_rig())
    tm = load_topic_map(tmp_path / "topics.yaml", base)
    assert list(tm.cameras) == ["front", "back"]
    assert tm.cameras["front"] == CameraTopics("/front/color", *list(dataclasses.astuple(zed_topics("front")))[1:])
    assert tm.cameras["back"] == zed_topics("back")
    assert (tm.joint_states, tm.camera_tolerance_s, tm.tf_static) == ("/arm/joints", 0.05, "/tf_static")
    (tmp_path / "bad.yaml").write_text("camera: {}\n")
    with pytest.raises(BagError, match=r"unknown keys \['camera'\]"):
        load_topic_map(tmp_path / "bad.yaml", base)
    with pytest.raises(BagError, match="cannot read"):
        load_topic_map(tmp_path / "absent.yaml", base)
