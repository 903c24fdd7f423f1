"""The DDS transport: the ROS 2 type names and topic names, and the bags' CDR bytes read by Cyclone's own decoder
as the same message (what a Cyclone-based ROS 2 node receives from us)."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.ros import DdsError
from workbench.ros import messages as m
from workbench.ros.dds import dds_topic, dds_type_name, domain_id, idl_type
from workbench.sources import SourceError, ros2_domain


def test_ros_2_names_on_the_wire():
    assert dds_topic("/left/zed_node/rgb/camera_info") == "rt/left/zed_node/rgb/camera_info"
    assert dds_type_name("sensor_msgs/msg/Image") == "sensor_msgs::msg::dds_::Image_"
    assert idl_type("sensor_msgs/msg/Image").__idl_typename__ == "sensor_msgs::msg::dds_::Image_"
    with pytest.raises(DdsError, match="unknown ROS 2 message type"):
        idl_type("nope_msgs/msg/Nothing")


def test_domains_from_the_argument_or_ros_domain_id(monkeypatch):
    assert ros2_domain("ros2") is None and ros2_domain("ros2:7") == 7
    with pytest.raises(SourceError, match="0 to 232"):
        ros2_domain("ros2:lab")
    monkeypatch.setenv("ROS_DOMAIN_ID", "42")
    assert domain_id(None) == 42 and domain_id(3) == 3
    monkeypatch.setenv("ROS_DOMAIN_ID", "x")
    with pytest.raises(DdsError, match="ROS_DOMAIN_ID"):
        domain_id(None)


def test_cyclones_decoder_reads_the_bags_cdr_as_the_same_message():
    f = m.MessageFactory(ros1=False)
    K = np.array([[500.0, 0, 320], [0, 501.0, 240], [0, 0, 1]])
    messages = {
        m.CAMERA_INFO: f.camera_info(1_700_000_000_123_456_789, "left_optical", K, 480, 640),
        m.IMAGE: f.image(5, "cam", np.arange(24, dtype=np.float32).reshape(4, 6), "32FC1"),
        m.JOINT_STATE: f.joint_state(7, ("swing", "boom"), np.array([0.1, -0.2])),
        m.POSE_ARRAY: f.pose_array(9, "base", np.ones((2, 3)), np.stack([np.eye(3)] * 2)),
        m.DIAGNOSTIC_ARRAY: f.diagnostics(11, [(1, "workbench: pipeline", "lagging", {"frames": "3"})]),
    }
    for msgtype, msg in messages.items():
        data = bytes(f.serialize(msg, msgtype))
        decoded = idl_type(msgtype).deserialize(data)
        assert decoded.header.stamp.nanosec == msg.header.stamp.nanosec
        assert decoded.header.frame_id == msg.header.frame_id

    def cyclone(msgtype):
        return idl_type(msgtype).deserialize(bytes(f.serialize(messages[msgtype], msgtype)))

    info = cyclone(m.CAMERA_INFO)
    assert (info.height, info.width) == (480, 640) and list(info.k) == K.reshape(-1).tolist()
    status = cyclone(m.DIAGNOSTIC_ARRAY)
    assert status.status[0].message == "lagging" and status.status[0].values[0].value == "3"
